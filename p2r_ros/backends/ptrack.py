"""``ptrack`` tracker: an online, occlusion-aware point tracker trained here on the simulator's true tracks.

After the TAP models (TAPIR, LocoTrack, CoTracker3), cut down to what two CPU cores can train and run:

- a small fully convolutional encoder gives unit-length features at strides 2, 4 and 8 of the image
  (resized so that its longer side is at most ``max_side_px``);
- each point keeps two templates: its feature in the query frame (found again after any occlusion), and a
  second one, which is the query's too by default (``update_template`` makes it follow the point's look; that
  drifted on held-out clips, docs/benchmark_findings.md);
- every frame, the templates are correlated with a window of each level around the point's last position
  (radius 3, 3 and 4 cells: +-6, +-12 and +-32 px at the network's scale). A small network reads the six
  correlation windows, their soft arg-max and peaks, and gives an offset and a visibility logit; a
  second pass around the new estimate refines it below a pixel;
- a point that the network calls hidden keeps its last visible position: it is not dragged by what
  covers it, and the window search finds it again when it reappears (within +-32 px);
- where Lucas-Kanade passes its forward-backward check and lands within ``agree_px`` of the network's
  estimate, its position is taken (``motion='lk'``, the default).

It is causal: each :meth:`PtrackTracker.step` takes one frame and returns that frame's positions
(``latency_frames = 0``). ``p2r-train tracker`` (:mod:`p2r_ros.train.tracker`) trains the network on
``p2r-sim trackdata`` clips; the shipped weights (``p2r_ros/weights/ptrack.pt``) say in their report what
they saw. torch is imported only when this backend is used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from p2r_ros.backends.checkpoint import read_checkpoint, require_torch
from p2r_ros.core.track import TrackStep, dilate_mask, mask_at
from p2r_ros.core.types import Frame
from p2r_ros.errors import BackendError, InputError

#: The weights shipped with the package.
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / 'weights' / 'ptrack.pt'
FORMAT = 'p2r-ptrack-1'
#: Feature strides and the correlation window radius at each (cells).
STRIDES = (2, 4, 8)
RADII = (3, 3, 4)
#: From this many points on, a step correlates the templates with whole feature maps (measured faster).
DENSE_FROM_POINTS = 256
DEFAULT_ARCH = {'widths': [32, 64, 96], 'dims': [32, 48, 64], 'hidden': 384}


def _torch() -> Any:
    return require_torch('ptrack tracker')


def _offsets(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1, dtype=np.float32)
    yy, xx = np.meshgrid(r, r, indexing='ij')
    return np.stack([xx.ravel(), yy.ravel()], 1)  # (K, 2) cells (dx, dy)


def build_net(arch: dict[str, Any] | None = None) -> Any:
    """The tracker network (see the module doc); ``arch`` as :data:`DEFAULT_ARCH`."""
    torch = _torch()
    nn = torch.nn
    F = torch.nn.functional
    arch = {**DEFAULT_ARCH, **(arch or {})}
    w1, w2, w3 = arch['widths']
    d1, d2, d3 = arch['dims']
    hidden = int(arch['hidden'])
    n_corr = sum((2 * r + 1) ** 2 for r in RADII)
    n_in = 2 * n_corr + 2 * 3 * 3 + 2  # correlations; per template and level soft arg-max (2) and peak (1); extras

    def block(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> Any:
        return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation), nn.ReLU(inplace=True))

    class Head(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.mlp = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden // 2),
                                     nn.ReLU(inplace=True), nn.Linear(hidden // 2, 3))

        def forward(self, x: Any) -> Any:
            return self.mlp(x)

    class PtrackNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.enc1 = nn.Sequential(block(3, w1, 2), block(w1, w1))
            self.enc2 = nn.Sequential(block(w1, w2, 2), block(w2, w2))
            self.enc3 = nn.Sequential(block(w2, w3, 2), block(w3, w3, dilation=2), block(w3, w3, dilation=4))
            self.lat3 = nn.Conv2d(w3, d3, 1)
            self.lat2 = nn.Conv2d(w2, d2, 1)
            self.lat1 = nn.Conv2d(w1, d1, 1)
            self.top2 = nn.Conv2d(w3, d2, 1)
            self.top1 = nn.Conv2d(w2, d1, 1)
            self.heads = nn.ModuleList([Head(), Head()])
            for r in RADII:
                self.register_buffer(f'off{r}', torch.from_numpy(_offsets(r)), persistent=False)

        def encode(self, x: Any) -> list[Any]:
            """``(B, 3, H, W)`` normalised RGB -> unit features at strides 2, 4, 8."""
            e1 = self.enc1(x)
            e2 = self.enc2(e1)
            e3 = self.enc3(e2)
            up = lambda a, ref: F.interpolate(a, size=ref.shape[-2:], mode='bilinear', align_corners=False)  # noqa: E731
            f3 = self.lat3(e3)
            f2 = self.lat2(e2) + up(self.top2(e3), e2)
            f1 = self.lat1(e1) + up(self.top1(e2), e1)
            return [F.normalize(f, dim=1) for f in (f1, f2, f3)]

        @staticmethod
        def sample(feat: Any, pts: Any, stride: int) -> Any:
            """Bilinear features ``(B, N, K, C)`` at pixels ``pts (B, N, K, 2)`` of a ``(B, C, h, w)`` map."""
            h, w = feat.shape[-2:]
            g = torch.stack([2 * (pts[..., 0] / stride) / max(w - 1, 1) - 1,
                             2 * (pts[..., 1] / stride) / max(h - 1, 1) - 1], -1)
            out = F.grid_sample(feat, g, mode='bilinear', padding_mode='zeros', align_corners=True)
            return out.permute(0, 2, 3, 1)

        def query(self, feats: list[Any], pts: Any) -> list[Any]:
            """Each level's ``(B, N, C)`` feature at ``pts (B, N, 2)`` pixels."""
            return [self.sample(f, pts[:, :, None], s)[:, :, 0] for f, s in zip(feats, STRIDES)]

        def refine(self, feats: list[Any], q0: list[Any], qt: list[Any], centre: Any, extra: Any,
                   dense: bool = False, extra_passes: int = 0) -> tuple[Any, Any]:
            """Two passes from ``centre (B, N, 2)``: ``[(B, N, 2) positions]`` and ``[(B, N) visibility logits]``.

            ``dense``: correlate the templates with the whole maps once, then sample the correlation (the same
            figures, as bilinear sampling is linear; cheaper to train with many points on small maps). Otherwise
            sample the features in the windows, then correlate (cheaper for a few points on a large image)."""
            maps = None
            if dense:
                maps = [torch.stack([torch.einsum('bnc,bchw->bnhw', a, f), torch.einsum('bnc,bchw->bnhw', b, f)], 2)
                        for f, a, b in zip(feats, q0, qt)]  # (B, N, 2, h, w)
            positions, logits = [], []
            c = centre
            B, N = c.shape[:2]
            for head in [*self.heads, *[self.heads[-1]] * extra_passes]:
                parts, stats = [], []
                for lvl, (f, s, r) in enumerate(zip(feats, STRIDES, RADII)):
                    off = getattr(self, f'off{r}') * s  # (K, 2) px
                    at = c[:, :, None, :] + off  # (B, N, K, 2)
                    if maps is not None:
                        m = maps[lvl]
                        corr2 = self.sample(m.reshape(B * N, 2, *m.shape[-2:]), at.reshape(B * N, 1, -1, 2), s)
                        corr2 = corr2.reshape(B, N, -1, 2)  # (B, N, K, 2)
                        pair = (corr2[..., 0], corr2[..., 1])
                    else:
                        win = self.sample(f, at, s)  # (B, N, K, C)
                        pair = tuple((win * q[lvl][:, :, None, :]).sum(-1) for q in (q0, qt))
                    for corr in pair:
                        parts.append(corr)
                        p = torch.softmax(corr * 10.0, dim=-1)
                        stats += [(p @ off) / (s * r), corr.max(-1, keepdim=True)[0]]
                x = torch.cat(parts + stats + [extra], -1)
                out = head(x)
                c = c + out[..., :2] * 4.0
                positions.append(c)
                logits.append(out[..., 2])
            return positions, logits

    return PtrackNet()


def normalise(rgb: np.ndarray) -> np.ndarray:
    """``(..., H, W, 3) uint8`` -> ``(..., 3, H, W) float32``, centred and scaled as in training."""
    x = (rgb.astype(np.float32) / 255.0 - 0.45) / 0.25
    return np.moveaxis(x, -1, -3)


def save_weights(net: Any, path: str | Path, *, arch: dict[str, Any], max_side_px: int,
                 info: dict[str, Any] | None = None) -> None:
    """Write the network's weights and what rebuilds it (written whole, then renamed into place)."""
    torch = _torch()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + '.tmp')
    torch.save({'format': FORMAT, 'arch': dict(arch), 'max_side_px': int(max_side_px),
                'state_dict': {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
                'info': dict(info or {})}, tmp)
    tmp.replace(path)


def load_weights(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """The network of a weights file in eval mode, and its header (arch, max_side_px, info).

    Every failure is one :class:`BackendError` line that names the file and what to do."""
    _torch()
    hint = 'train them with p2r-train tracker, or set ptrack_weights to a file it wrote'
    blob = read_checkpoint(path, what='ptrack weights', kind='ptrack weights', fmt=FORMAT, hint=hint)
    net = build_net(blob.get('arch'))
    try:
        net.load_state_dict(blob['state_dict'], strict=True)
    except (RuntimeError, KeyError) as err:
        reason = str(err).strip().splitlines()[0][:160]
        raise BackendError(f'ptrack weights {path} do not fit their network ({reason}); {hint}') from None
    header = {k: blob.get(k) for k in ('arch', 'max_side_px', 'info')}
    return net.eval(), header


def work_size(h: int, w: int, max_side_px: int) -> tuple[int, int]:
    """``(height, width)`` the network sees: the longer side at most ``max_side_px``, both multiples of 8."""
    s = min(1.0, max_side_px / max(h, w))
    return max(8, int(round(h * s / 8)) * 8), max(8, int(round(w * s / 8)) * 8)


_NETS: dict[tuple[str, int], tuple[Any, dict[str, Any]]] = {}


def cached_net(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """:func:`load_weights`, once per file and modification time (a tracker per episode costs no reload)."""
    p = Path(path)
    key = (str(p.resolve()), p.stat().st_mtime_ns if p.is_file() else 0)
    if key not in _NETS:
        _NETS.clear()
        _NETS[key] = load_weights(p)
    return _NETS[key]


class PtrackTracker:
    """The trained network behind the :class:`~p2r_ros.core.track.PointTracker` interface."""

    name = 'ptrack'
    latency_frames = 0

    def __init__(self, net: Any, header: dict[str, Any], *, visible_threshold: float = 0.5,
                 use_agent_mask: bool = False, agent_mask_dilate_px: int = 2, threads: int = 0,
                 extra_passes: int = 0, motion: str = 'lk', lk_window_px: int = 9, lk_levels: int = 2,
                 lk_fb_threshold_px: float = 1.0, agree_px: float = 2.0, update_template: bool = False) -> None:
        self.torch = _torch()
        self.net = net
        self.max_side = int(header.get('max_side_px') or 256)
        self.threshold = float(visible_threshold)
        self.use_agent_mask = bool(use_agent_mask)
        self.mask_dilate = int(agent_mask_dilate_px)
        self.threads = int(threads)
        #: More refinement passes than trained (the last head again), each around the previous estimate.
        self.extra_passes = int(extra_passes)
        #: Whether the second template follows the point's look (else it stays the query frame's).
        self.update_template = bool(update_template)
        #: Where a visible point's position comes from: 'lk' (Lucas-Kanade's, where it passes its forward-backward
        #: check and agrees with the network within ``agree_px``; the network's elsewhere) or 'net' (the network's).
        self.motion = motion
        self.lk = (int(lk_window_px), int(lk_levels), float(lk_fb_threshold_px))
        self.agree_px = float(agree_px)
        self._gray: np.ndarray | None = None
        self._size: tuple[int, int] | None = None
        self._work: tuple[int, int] | None = None
        self._scale = np.ones(2, np.float32)
        self._pos: np.ndarray | None = None  # (n, 2) work px
        self._q0: list[Any] | None = None
        self._qt: list[Any] | None = None
        self._hidden_for: np.ndarray | None = None

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> PtrackTracker:
        path = getattr(config, 'ptrack_weights', '') or DEFAULT_WEIGHTS
        net, header = cached_net(path)
        args = {'visible_threshold': getattr(config, 'ptrack_visible_threshold', 0.5),
                'motion': getattr(config, 'ptrack_motion', 'lk'),
                'lk_window_px': int(getattr(config, 'lk_window_px', 9)), 'lk_levels': int(getattr(config, 'lk_levels', 2)),
                'lk_fb_threshold_px': float(getattr(config, 'lk_fb_threshold_px', 1.0)),
                'use_agent_mask': bool(getattr(config, 'agent_occlusion', False)),
                'agent_mask_dilate_px': int(getattr(config, 'agent_mask_dilate_px', 2))}
        return cls(net, header, **{**args, **overrides})

    def _work_image(self, rgb: np.ndarray) -> np.ndarray:
        """``rgb`` at the size the network sees (:func:`work_size`)."""
        import cv2

        h, w = self._work
        return rgb if rgb.shape[:2] == (h, w) else cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)

    def _features(self, img: np.ndarray) -> list[Any]:
        """The network's features of a work-size image."""
        torch = self.torch
        x = torch.from_numpy(np.ascontiguousarray(normalise(img)))[None]
        with torch.inference_mode():
            return self.net.encode(x)

    def start(self, frame: Frame, points: np.ndarray) -> None:
        torch = self.torch
        pts = np.asarray(points, np.float32).reshape(-1, 2)
        h, w = frame.rgb.shape[:2]
        self._size = (h, w)
        self._work = work_size(h, w, self.max_side)
        self._scale = np.array([self._work[1] / w, self._work[0] / h], np.float32)
        self._pos = pts * self._scale
        img = self._work_image(frame.rgb)
        feats = self._features(img)
        with torch.inference_mode():
            self._q0 = self.net.query(feats, torch.from_numpy(self._pos)[None])
        self._qt = [q.clone() for q in self._q0]
        self._hidden_for = np.zeros(len(pts), np.float32)
        self._gray = self._to_gray(img)

    def _to_gray(self, img: np.ndarray) -> np.ndarray | None:
        """A work-size image in gray, for Lucas-Kanade (None with ``motion='net'``)."""
        if self.motion != 'lk':
            return None
        import cv2

        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)

    def _lucas_kanade(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lucas-Kanade with its forward-backward check from the last positions: ``(n, 2)`` work px and ``(n,)`` ok."""
        import cv2

        win, levels, fb = self.lk
        prev = np.ascontiguousarray(self._pos, np.float32)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._gray, gray, prev.reshape(-1, 1, 2), None, winSize=(win, win),
                                              maxLevel=levels, criteria=crit)
        p0, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self._gray, p1, None, winSize=(win, win), maxLevel=levels,
                                              criteria=crit)
        p1, p0 = p1.reshape(-1, 2), p0.reshape(-1, 2)
        # Both directions converged and the round trip within fb px. (Not the lk tracker's kernels.lk_verdict: that
        # also refuses a point outside the image, which here the visibility check after the network does.)
        ok = (st1.ravel() > 0) & (st2.ravel() > 0) & (np.linalg.norm(p0 - prev, axis=1) < fb) & np.isfinite(p1).all(1)
        return p1, ok

    def correct(self, which: np.ndarray, points: np.ndarray) -> None:
        """Move the points ``which`` to ``points`` ``(k, 2)`` pixels of the frame last stepped into."""
        if self._pos is None or len(which) == 0:
            return
        self._pos[which] = np.asarray(points, np.float32) * self._scale

    def step(self, frame: Frame) -> TrackStep:
        if self._pos is None or self._q0 is None:
            raise InputError('tracker stepped before start(); call start(first_frame, points) first')
        if frame.rgb.shape[:2] != self._size:
            h, w = frame.rgb.shape[:2]
            msg = (f'frame size changed from {self._size[1]}x{self._size[0]} to {w}x{h} px during tracking; '
                   'end the episode and start a new one')
            raise InputError(msg)
        torch = self.torch
        n = len(self._pos)
        if n == 0:
            return TrackStep(self._pos.copy(), np.zeros(0, bool))
        prev_threads = torch.get_num_threads()
        if self.threads:
            torch.set_num_threads(self.threads)
        img = self._work_image(frame.rgb)
        gray = self._to_gray(img)
        lk_pos, lk_ok = self._lucas_kanade(gray) if gray is not None else (self._pos, np.zeros(n, bool))
        try:
            feats = self._features(img)
            with torch.inference_mode():
                # The search starts where Lucas-Kanade puts the point (where it is sure), else at its last position.
                centre = torch.from_numpy(np.where(lk_ok[:, None], lk_pos, self._pos).astype(np.float32))[None]
                extra = torch.from_numpy(np.stack([np.minimum(self._hidden_for, 20.0) / 20.0,
                                                   np.ones(n, np.float32)], 1))[None]
                # Many points: correlate with the whole maps once (the same figures, less work per point).
                positions, logits = self.net.refine(feats, self._q0, self._qt, centre, extra,
                                                    dense=n >= DENSE_FROM_POINTS, extra_passes=self.extra_passes)
                pos = positions[-1][0].numpy()
                prob = torch.sigmoid(logits[-1][0]).numpy()
        finally:
            if self.threads:
                torch.set_num_threads(prev_threads)
        if gray is not None:
            # Lucas-Kanade is the more precise where it holds and the network sees the point where it does.
            agree = lk_ok & (np.linalg.norm(pos - lk_pos, axis=1) <= self.agree_px)
            pos = np.where(agree[:, None], lk_pos, pos)
            self._gray = gray
        hw = np.array([self._work[1] - 1, self._work[0] - 1], np.float32)
        inside = np.isfinite(pos).all(1) & (pos >= 0).all(1) & (pos <= hw).all(1)
        visible = (prob > self.threshold) & inside
        if self.use_agent_mask and frame.agent_mask is not None:
            mask = dilate_mask(frame.agent_mask, self.mask_dilate)
            visible &= ~mask_at(mask, pos / self._scale)
        new = np.where(visible[:, None], pos, self._pos).astype(np.float32)
        if visible.any() and self.update_template:
            # The template follows the point where it is seen well (a turning face changes its look).
            sure = np.flatnonzero(visible & (prob > 0.8))
            if len(sure):
                with torch.inference_mode():
                    q = self.net.query(feats, torch.from_numpy(new[sure])[None])
                for lvl in range(len(self._qt)):
                    self._qt[lvl][0, sure] = q[lvl][0]
        self._hidden_for = np.where(visible, 0.0, self._hidden_for + 1.0).astype(np.float32)
        self._pos = new
        return TrackStep((new / self._scale).astype(np.float32), visible)
