"""A stand-in for facebookresearch/co-tracker's hubconf: CoTracker3 online's interface and shapes.

``cotracker3_online(pretrained=False)`` returns a predictor with ``step``, a ``model`` submodule
(whose state dict the glue loads), and ``forward(video_chunk, is_first_step, queries)`` that on
the first call registers the queries and returns ``(None, None)``, then returns tracks
``(1, T_seen, N, 2)`` and visibility ``(1, T_seen, N)`` for every frame seen so far, the window
overlapping the previous one by ``step`` frames, as CoTracker's online predictor does.
Point k moves by ``(k + 1, 0.5)`` px per frame; point 0 is invisible on odd frames.
"""

import torch

dependencies = ['torch']


class FakeOnlinePredictor(torch.nn.Module):
    def __init__(self, step=4):
        super().__init__()
        self.step = step
        self.model = torch.nn.Linear(2, 2)
        self.queries = None
        self.seen = 0
        self.calls = []

    def forward(self, video_chunk, is_first_step=False, queries=None, **kwargs):
        B, T, C, H, W = video_chunk.shape
        assert B == 1 and C == 3, video_chunk.shape
        self.calls.append((T, is_first_step))
        if is_first_step:
            self.queries = queries.clone()
            self.seen = 0
            return None, None
        self.seen = T if self.seen == 0 else self.seen + T - self.step
        t = torch.arange(self.seen, dtype=torch.float32)[:, None, None]
        n = self.queries.shape[1]
        vel = torch.stack([torch.arange(1, n + 1, dtype=torch.float32), torch.full((n,), 0.5)], dim=1)
        tracks = self.queries[0, None, :, 1:] + t * vel[None]
        vis = torch.ones(self.seen, n, dtype=torch.bool)
        vis[1::2, 0] = False
        return tracks[None], vis[None]


def cotracker3_online(pretrained=True, **kwargs):
    assert not pretrained, 'the glue must not ask hub code to download weights'
    return FakeOnlinePredictor()
