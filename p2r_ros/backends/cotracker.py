"""``cotracker`` tracker: CoTracker3 online, loaded with ``torch.hub.load`` from a local clone.

CoTracker's licence is non-commercial (CC BY-NC 4.0), so its code is never vendored here: the user
clones facebookresearch/co-tracker and downloads ``scaled_online.pth`` (see docs/backends.md).

The online predictor consumes frames in chunks: every ``step`` frames (``window_len / 2``, 8 for
CoTracker3 online) it runs on the last ``2 * step`` frames and returns tracks for every frame so far.
:meth:`CoTrackerOnline.step` still returns one output per frame: the newest estimate of that
frame's points. A frame's own estimate exists once its chunk has run, so the reported positions
lag by up to ``step`` frames (:attr:`latency_frames`); between chunks they repeat the last estimate.
:meth:`flush` runs the last partial chunk and returns the whole sequence (for demo preparation).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from p2r_ros.core.track import TrackStep
from p2r_ros.core.types import Frame
from p2r_ros.errors import BackendError, InputError

HINT = ('on a machine with internet: git clone https://github.com/facebookresearch/co-tracker and download '
        'https://huggingface.co/facebook/cotracker3/resolve/main/scaled_online.pth, then set cotracker_repo '
        'to the clone and cotracker_checkpoint to the file')


def load_predictor(repo: str | Path, checkpoint: str | Path, device: str) -> Any:
    """``torch.hub.load(repo, 'cotracker3_online', source='local', pretrained=False)`` plus the local weights."""
    try:
        import torch
    except ImportError as err:
        raise BackendError('the cotracker tracker needs torch: pip install torch==2.13.0') from err
    repo, checkpoint = Path(repo) if repo else None, Path(checkpoint) if checkpoint else None
    if repo is None or not (repo / 'hubconf.py').is_file():
        msg = f'CoTracker repository {repo} not found (no hubconf.py); {HINT}'
        raise BackendError(msg)
    if checkpoint is None or not checkpoint.is_file():
        msg = f'CoTracker checkpoint {checkpoint} not found; {HINT}'
        raise BackendError(msg)
    try:
        predictor = torch.hub.load(str(repo), 'cotracker3_online', source='local', pretrained=False)
    except Exception as err:
        msg = f'torch.hub.load of cotracker3_online from {repo} failed ({type(err).__name__}: {err}); {HINT}'
        raise BackendError(msg) from err
    try:
        state = torch.load(checkpoint, map_location='cpu', weights_only=True)
        if isinstance(state, dict) and 'model' in state:
            state = state['model']
        predictor.model.load_state_dict(state)
    except Exception as err:
        msg = f'CoTracker checkpoint {checkpoint} does not load into the model ({type(err).__name__}: {err}); {HINT}'
        raise BackendError(msg) from err
    if device == 'auto':
        device = 'cuda' if torch.cuda.is_available() else 'cpu'
    return predictor.to(device).eval()


class CoTrackerOnline:
    """Online CoTracker3 behind the :class:`~p2r_ros.core.track.PointTracker` interface."""

    name = 'cotracker'

    def __init__(self, predictor: Any) -> None:
        import torch

        self.torch = torch
        self.predictor = predictor
        self.step_len = int(getattr(predictor, 'step', 8))
        self.latency_frames = self.step_len
        self.device = next(predictor.parameters(), torch.zeros(0)).device
        self._frames: list[np.ndarray] = []
        self._queries: Any = None
        self._first = True
        self._tracks: np.ndarray | None = None  # (T_done, n, 2)
        self._vis: np.ndarray | None = None
        self._start_points: np.ndarray | None = None
        self._t = 0

    @classmethod
    def from_config(cls, config: Any) -> CoTrackerOnline:
        return cls(load_predictor(config.cotracker_repo, config.cotracker_checkpoint, config.device))

    def start(self, frame: Frame, points: np.ndarray) -> None:
        pts = np.asarray(points, np.float32).reshape(-1, 2)
        self._frames = [frame.rgb]
        self._start_points = pts.copy()
        q = np.concatenate([np.zeros((len(pts), 1), np.float32), pts], axis=1)  # (n, 3): t, x, y
        self._queries = self.torch.from_numpy(q)[None].to(self.device)
        self._first = True
        self._tracks = pts[None].copy()
        self._vis = np.ones((1, len(pts)), bool)
        self._t = 0

    def _run(self, frames: list[np.ndarray]) -> None:
        torch = self.torch
        video = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)[None].float().to(self.device)
        with torch.inference_mode():
            out = self.predictor(video, is_first_step=self._first, queries=self._queries)
        self._first = False
        if out is None or out[0] is None:
            return
        tracks, vis = out
        self._tracks = tracks[0].float().cpu().numpy()
        self._vis = vis[0].cpu().numpy() > 0.5 if vis.dtype != torch.bool else vis[0].cpu().numpy()

    def step(self, frame: Frame) -> TrackStep:
        if self._start_points is None:
            raise InputError('tracker stepped before start(); call start(first_frame, points) first')
        if frame.rgb.shape != self._frames[0].shape:
            raise InputError('frame size changed during tracking; end the episode and start a new one')
        self._t += 1
        if self._t % self.step_len == 0:
            # As CoTracker's online demo: every `step` frames, run on the last 2*step frames received
            # before this one (the very first call only registers the queries).
            self._run(self._frames[-self.step_len * 2:])
        self._frames.append(frame.rgb)
        if len(self._frames) > self.step_len * 2 + 1:
            del self._frames[0]  # bounded: only the frames the next chunk needs
        k = min(self._t, len(self._tracks) - 1)
        return TrackStep(self._tracks[k].astype(np.float32), np.asarray(self._vis[k], bool))

    def flush(self) -> tuple[np.ndarray, np.ndarray]:
        """Run the last partial chunk; ``(T, n, 2)`` and ``(T, n)`` for every frame given so far."""
        T = self._t + 1
        if len(self._tracks) < T:
            rem = self._t % self.step_len
            self._run(self._frames[-(rem + self.step_len + 1):])
        tracks, vis = self._tracks, self._vis
        if len(tracks) < T:  # the model returned fewer frames: repeat its last estimate
            tracks = np.concatenate([tracks, np.repeat(tracks[-1:], T - len(tracks), 0)])
            vis = np.concatenate([vis, np.repeat(vis[-1:], T - len(vis), 0)])
        return tracks[:T].astype(np.float32), vis[:T].astype(bool)
