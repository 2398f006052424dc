"""``descriptors`` matcher: dense per-pixel descriptors from a small fully convolutional network trained here
(Dense Object Nets; Florence, Manuelli and Tedrake, CoRL 2018), self-supervised from multi-view RGB-D with
known correspondences (``p2r-train descriptors``, :mod:`p2r_ros.train.descriptors`).

Each demo point takes the descriptor under it in the demo's first frame; its match is the rollout pixel of
the nearest descriptor, refined below a cell by a soft arg-min, with a confidence from the descriptor
distance and a mutual nearest-neighbour check. The pixels around the demo's points (every 2 px, 12 px
around them at 128 px) are matched alike, and each point then follows a similarity fitted (RANSAC) to the
matches nearest to it, as the sift matcher carries its points. The network sees images resized so that their longer side is
``descriptor_input_px`` (the training size), and gives descriptors at half that resolution.

The weights that ship with the package (``p2r_ros/weights/descriptors.pt``) were trained by the command in
docs/backends.md on Meta-World tasks that are not the benchmark's. torch is imported only when this backend
is chosen.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from p2r_ros.backends.checkpoint import read_checkpoint, require_torch
from p2r_ros.backends.dinov2 import soft_argmax_rows
from p2r_ros.core.match import ContentCache, MatchResult, _check_inputs, carry_points
from p2r_ros.errors import BackendError

#: The weights shipped with the package.
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / 'weights' / 'descriptors.pt'
FORMAT = 'p2r-descriptors-1'


def _torch() -> Any:
    return require_torch('descriptors matcher')


def build_net(dim: int = 16, widths: tuple[int, int, int] = (32, 64, 96)) -> Any:
    """The descriptor network: ``(B, 3, H, W)`` normalised RGB -> ``(B, dim, H/2, W/2)`` descriptors.

    A three-level encoder (strides 2, 4, 8; a dilated convolution at the bottom widens the view) and a decoder
    with skip connections back to stride 2. H and W must be multiples of 8.
    """
    torch = _torch()
    nn = torch.nn
    c1, c2, c3 = widths

    def block(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> Any:
        return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation), nn.ReLU(inplace=True))

    class DescriptorNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.enc1 = nn.Sequential(block(3, c1, 2), block(c1, c1))
            self.enc2 = nn.Sequential(block(c1, c2, 2), block(c2, c2))
            self.enc3 = nn.Sequential(block(c2, c3, 2), block(c3, c3, dilation=2), block(c3, c3, dilation=4))
            self.dec2 = block(c3 + c2, c2)
            self.dec1 = block(c2 + c1, c1)
            self.head = nn.Conv2d(c1, dim, 1)

        def forward(self, x: Any) -> Any:
            f = torch.nn.functional
            e1 = self.enc1(x)
            e2 = self.enc2(e1)
            e3 = self.enc3(e2)
            d2 = self.dec2(torch.cat([f.interpolate(e3, size=e2.shape[-2:], mode='bilinear', align_corners=False),
                                      e2], 1))
            d1 = self.dec1(torch.cat([f.interpolate(d2, size=e1.shape[-2:], mode='bilinear', align_corners=False),
                                      e1], 1))
            return self.head(d1)

    return DescriptorNet()


def normalise(rgb: np.ndarray) -> np.ndarray:
    """``(H, W, 3) uint8`` -> ``(3, H, W) float32``, centred and scaled as in training."""
    return ((rgb.astype(np.float32) / 255.0 - 0.5) / 0.25).transpose(2, 0, 1)


def save_weights(net: Any, path: str | Path, *, dim: int, widths: tuple[int, int, int], input_px: int,
                 info: dict[str, Any] | None = None) -> None:
    """Write the network's weights and what rebuilds it (written whole, then renamed into place)."""
    torch = _torch()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + '.tmp')
    torch.save({'format': FORMAT, 'dim': int(dim), 'widths': [int(w) for w in widths], 'input_px': int(input_px),
                'state_dict': {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
                'info': dict(info or {})}, tmp)
    tmp.replace(path)


def load_weights(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """The network of a weights file in eval mode, and the file's header (dim, widths, input_px, info)."""
    _torch()
    path = Path(path)
    hint = 'train them with p2r-train descriptors, or set descriptors_weights to a file it wrote'
    blob = read_checkpoint(path, what='descriptor weights', kind='descriptors', fmt=FORMAT, hint=hint)
    net = build_net(int(blob['dim']), tuple(int(w) for w in blob['widths']))
    try:
        net.load_state_dict(blob['state_dict'], strict=True)
    except (RuntimeError, KeyError) as err:
        reason = str(err).strip().splitlines()[0][:160]
        raise BackendError(f'descriptor weights {path} do not fit their network ({reason}); {hint}') from None
    header = {k: blob[k] for k in ('dim', 'widths', 'input_px', 'info')}
    return net.eval(), header


def input_size(h: int, w: int, input_px: int) -> tuple[int, int]:
    """``(H', W')``: the image resized so that its longer side is near ``input_px``, both multiples of 8."""
    s = input_px / max(h, w)
    return max(8, int(round(h * s / 8)) * 8), max(8, int(round(w * s / 8)) * 8)


class DescriptorMatcher:
    """Nearest descriptor in the rollout's first frame for each demo point."""

    name = 'descriptors'

    #: Descriptor maps of recent demo frames, by content (each episode start computes only the rollout's).
    _demo_cache = ContentCache()

    def __init__(self, net: Any, *, input_px: int, temperature: float = 0.05, margin: float = 0.5,
                 consensus: bool = True, anchor_step_px: float = 2.0, anchor_margin_px: float = 12.0,
                 weights_id: str = '') -> None:
        self.torch = _torch()
        self.consensus = consensus
        self.anchor_step_px = anchor_step_px
        self.anchor_margin_px = anchor_margin_px
        self.net = net.eval()
        self.input_px = int(input_px)
        self.temperature = temperature
        self.margin = margin
        self.weights_id = weights_id

    @classmethod
    def from_config(cls, config: Any) -> DescriptorMatcher:
        path = Path(config.descriptors_weights) if config.descriptors_weights else DEFAULT_WEIGHTS
        net, header = load_weights(path)
        digest = hashlib.blake2b(path.read_bytes(), digest_size=8).hexdigest()
        return cls(net, input_px=int(config.descriptor_input_px or header['input_px']),
                   consensus=bool(config.descriptor_consensus), weights_id=digest)

    def descriptors(self, rgb: np.ndarray) -> np.ndarray:
        """``(h, w, dim) float32`` descriptor map at half the network's input size."""
        import cv2

        torch = self.torch
        hr, wr = input_size(rgb.shape[0], rgb.shape[1], self.input_px)
        img = rgb if (hr, wr) == rgb.shape[:2] else cv2.resize(rgb, (wr, hr), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(normalise(img)[None])
        with torch.inference_mode():
            out = self.net(x)[0]
        return out.permute(1, 2, 0).contiguous().numpy()

    def prepare_demo(self, demo_rgb: np.ndarray) -> None:
        """Compute the demo frame's descriptors now (they are cached), not at the first episode start."""
        self._demo_descriptors(demo_rgb)

    def _demo_descriptors(self, rgb: np.ndarray) -> np.ndarray:
        return self._demo_cache.get(rgb, (self.input_px, self.weights_id), self.descriptors)

    def match(self, demo_rgb, demo_points, rollout_rgb, *, demo_mask=None, rollout_mask=None):
        pts = _check_inputs(demo_rgb, demo_points, rollout_rgb)
        if len(pts) == 0:
            return MatchResult(pts.copy(), np.zeros(0, np.float32))
        fd = self._demo_descriptors(demo_rgb)
        fr = self.descriptors(rollout_rgb)
        raw, conf = self.nearest(fd, demo_rgb.shape[:2], pts, fr, rollout_rgb.shape[:2])
        if not self.consensus:
            return MatchResult(raw, conf)
        # Each point follows the matches of the pixels around it (a local similarity, RANSAC), which averages
        # out the error of single nearest neighbours.
        h, w = demo_rgb.shape[:2]
        lo = np.maximum(np.floor(pts.min(axis=0)) - self.anchor_margin_px, 0)
        hi = np.minimum(np.ceil(pts.max(axis=0)) + self.anchor_margin_px, [w - 1, h - 1])
        step = max(1.0, self.anchor_step_px * max(h, w) / 128.0)
        uu, vv = np.meshgrid(np.arange(lo[0], hi[0] + 1e-6, step), np.arange(lo[1], hi[1] + 1e-6, step))
        anchors = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float32)
        moved, aconf = self.nearest(fd, demo_rgb.shape[:2], anchors, fr, rollout_rgb.shape[:2])
        good = aconf > 0.5
        if good.sum() < 6:
            return MatchResult(raw, conf)
        out, cconf = carry_points(pts, anchors[good], moved[good])
        return MatchResult(out, np.minimum(cconf, 1.0).astype(np.float32))

    def nearest(self, fd: np.ndarray, demo_size: tuple[int, int], pts: np.ndarray, fr: np.ndarray,
                rollout_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Each point's nearest rollout descriptor: ``(n, 2)`` rollout pixels and ``(n,)`` confidences (from the
        distance, and lower where the match is not mutual)."""
        gh, gw, c = fr.shape
        # Pixel (u, v) of an image of width W sits at map coordinate (u + 0.5) * gw / W - 0.5.
        sd = np.array([fd.shape[1] / demo_size[1], fd.shape[0] / demo_size[0]], np.float64)
        sr = np.array([gw / rollout_size[1], gh / rollout_size[0]], np.float64)
        src = (pts + 0.5) * sd - 0.5
        q = bilinear(fd, src)  # (n, c)
        flat = fr.reshape(-1, c)
        d2 = np.maximum((q * q).sum(1)[:, None] + (flat * flat).sum(1)[None, :] - 2.0 * q @ flat.T, 0.0)
        best = d2.argmin(axis=1)
        # Mutual check: the rollout cell's nearest demo cell lies next to the demo point.
        fdf = fd.reshape(-1, c)
        r = flat[best]
        back = ((r * r).sum(1)[:, None] + (fdf * fdf).sum(1)[None, :] - 2.0 * r @ fdf.T).argmin(axis=1)
        bi, bj = np.divmod(back, fd.shape[1])
        mutual = np.hypot(bj - src[:, 0], bi - src[:, 1]) <= 1.5
        # The sub-cell minimum: the soft arg-max of the negated squared distances around the nearest cell.
        fi, fj = soft_argmax_rows(-d2, best, gh, gw, temperature=self.temperature)
        out = ((np.stack([fj, fi], axis=1) + 0.5) / sr - 0.5).astype(np.float32)
        dist = np.sqrt(d2[np.arange(len(pts)), best])
        conf = np.clip(1.0 - dist / self.margin, 0.0, 1.0) * np.where(mutual, 1.0, 0.3)
        return out, conf.astype(np.float32)


def bilinear(fmap: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``(n, c)``: ``fmap (h, w, c)`` sampled bilinearly at map coordinates ``xy (n, 2)`` (clamped to the map)."""
    h, w = fmap.shape[:2]
    x = np.clip(xy[:, 0], 0, w - 1)
    y = np.clip(xy[:, 1], 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - ay) * ((1 - ax) * fmap[y0, x0] + ax * fmap[y0, x1])
            + ay * ((1 - ax) * fmap[y1, x0] + ax * fmap[y1, x1])).astype(np.float32)

