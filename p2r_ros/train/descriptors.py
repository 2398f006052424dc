"""Training the ``descriptors`` matcher's network on multi-view RGB-D bags (Dense Object Nets).

Input: bags in which several calibrated RGB-D cameras film one scene at the same instants
(``p2r-sim multiview`` records them; a robot cell with two or more RGB-D cameras and ``/tf_static`` records the
same). Cameras are found by topic name: every ``<ns>/color/image_raw`` with a ``<ns>/depth/image_raw`` and a
``<ns>/color/camera_info`` (the suffixes are options). Frames of two cameras with the same stamp (within
``sync_ns``) form a pair; depth, intrinsics and both poses give its true correspondences
(:func:`p2r_ros.core.views.correspondence`).

Loss (per pair, as in Dense Object Nets): matching pixels pulled together, ``mean |d_a - d_b|^2``, and pixels
that do not match pushed at least ``margin`` apart, ``mean max(0, margin - |d_a - d_b'|)^2``. Half the matches
are drawn where the depth changes (object edges and parts), half anywhere; non-matches are the true
counterpart's pixel displaced by 2.5 to 30 px (hard) or anywhere (easy). Colour is jittered per image
(brightness, contrast, channel gains, now and then grey), so that descriptors do not hang on one colour.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from p2r_ros.core.views import correspondence
from p2r_ros.errors import InputError


@dataclass
class View:
    """One camera's frame of a multi-view scene."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    pose: np.ndarray
    camera: str


def find_cameras(bag: str | Path, *, color: str = '/color/image_raw', depth: str = '/depth/image_raw',
                 info: str = '/color/camera_info') -> list[str]:
    """The camera namespaces of a bag that have colour, depth and camera_info topics."""
    from p2r_ros.io.bag import open_bag

    with open_bag(bag) as reader:
        topics = {c.topic for c in reader.connections}
    return sorted(t[: -len(color)] for t in topics
                  if t.endswith(color) and t[: -len(color)] + depth in topics and t[: -len(color)] + info in topics)


def load_scenes(bags: Sequence[str | Path], *, color: str = '/color/image_raw', depth: str = '/depth/image_raw',
                info: str = '/color/camera_info', sync_ns: int = 5_000_000) -> list[list[View]]:
    """Every instant seen by at least two calibrated cameras, as the list of its views."""
    from p2r_ros.io.bag import CameraTopics, read_frames

    scenes: list[list[View]] = []
    for bag in bags:
        cams = find_cameras(bag, color=color, depth=depth, info=info)
        if len(cams) < 2:
            raise InputError(f'{bag}: {len(cams)} camera(s) with {color}, {depth} and {info} topics; training '
                             'descriptors needs bags in which at least two calibrated RGB-D cameras film one scene '
                             '(p2r-sim multiview records them)')
        per_cam: dict[str, list[Any]] = {}
        for ns in cams:
            frames = read_frames(bag, CameraTopics(color=ns + color, depth=ns + depth, camera_info=ns + info,
                                                   agent_mask=''))
            frames = [f for f in frames if f.depth is not None and f.K is not None and f.camera_pose is not None]
            if frames:
                per_cam[ns] = frames
        if len(per_cam) < 2:
            raise InputError(f'{bag}: fewer than two cameras have depth, camera_info and a pose in /tf_static')
        ref = max(per_cam, key=lambda ns: len(per_cam[ns]))
        for f in per_cam[ref]:
            views = []
            for ns, frames in per_cam.items():
                stamps = np.array([g.stamp_ns for g in frames])
                k = int(np.abs(stamps - f.stamp_ns).argmin())
                if abs(int(stamps[k]) - f.stamp_ns) <= sync_ns:
                    g = frames[k]
                    views.append(View(g.rgb, g.depth, g.K, g.camera_pose, ns))
            if len(views) >= 2:
                scenes.append(views)
    if not scenes:
        raise InputError('no instant is seen by two cameras: check the stamps of the bags\' cameras')
    return scenes


def _jitter(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = rgb.astype(np.float32) / 255.0
    if rng.random() < 0.2:
        x = np.repeat(x.mean(axis=2, keepdims=True), 3, axis=2)
    x = x * rng.uniform(0.75, 1.25, 3)[None, None, :]
    mean = x.mean()
    x = (x - mean) * rng.uniform(0.7, 1.3) + mean + rng.uniform(-0.12, 0.12)
    return (np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def _edges(depth: np.ndarray) -> np.ndarray:
    """Pixels where depth changes by more than 1 cm to a neighbour (object edges and parts)."""
    d = np.nan_to_num(depth.astype(np.float32), nan=0.0)
    gx = np.abs(np.diff(d, axis=1, prepend=d[:, :1]))
    gy = np.abs(np.diff(d, axis=0, prepend=d[:1]))
    return (np.maximum(gx, gy) > 0.01) & np.isfinite(depth)


def sample_pair(scenes: list[list[View]], rng: np.random.Generator, n_match: int, n_non: int,
                min_matches: int = 64) -> dict[str, np.ndarray] | None:
    """A random pair of views of one scene, with sampled matches and non-matches; None when they overlap too
    little."""
    scene = scenes[int(rng.integers(len(scenes)))]
    ia, ib = rng.choice(len(scene), 2, replace=False)
    a, b = scene[int(ia)], scene[int(ib)]
    uv_b, valid = correspondence(a.depth, a.K, a.pose, b.depth, b.K, b.pose)
    ys, xs = np.nonzero(valid)
    if len(ys) < min_matches:
        return None
    edge = _edges(a.depth)[ys, xs]
    n_edge = n_match // 2 if edge.any() else 0
    pick = np.concatenate([rng.choice(np.flatnonzero(edge), n_edge) if n_edge else np.zeros(0, int),
                           rng.integers(len(ys), size=n_match - n_edge)])
    pa = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float32)
    pb = uv_b[ys[pick], xs[pick]]
    h, w = b.depth.shape
    k = pick[rng.integers(len(pick), size=n_non)]
    na = np.stack([xs[k], ys[k]], axis=1).astype(np.float32)
    nb = uv_b[ys[k], xs[k]].copy()
    hard = rng.random(n_non) < 0.5
    ang = rng.uniform(0, 2 * np.pi, n_non)
    rad = rng.uniform(2.5, 30, n_non)
    nb[hard] += np.stack([np.cos(ang), np.sin(ang)], axis=1)[hard] * rad[hard, None]
    nb[~hard] = rng.uniform([0, 0], [w - 1, h - 1], ((~hard).sum(), 2))
    nb = np.clip(nb, [0, 0], [w - 1, h - 1])
    far = np.linalg.norm(nb - uv_b[ys[k], xs[k]], axis=1) > 2.0
    return {'rgb_a': _jitter(a.rgb, rng), 'rgb_b': _jitter(b.rgb, rng), 'pa': pa, 'pb': pb,
            'na': na[far], 'nb': nb[far].astype(np.float32)}


def _sample(torch: Any, fmap: Any, uv: np.ndarray, size: tuple[int, int]) -> Any:
    """``(n, dim)`` descriptors of ``fmap (dim, h, w)`` at image pixels ``uv`` of an image of ``size (H, W)``."""
    H, W = size
    g = torch.from_numpy(np.stack([(uv[:, 0] + 0.5) / W * 2 - 1, (uv[:, 1] + 0.5) / H * 2 - 1], axis=1))
    out = torch.nn.functional.grid_sample(fmap[None], g[None, None].float(), mode='bilinear', align_corners=False)
    return out[0, :, 0].T


def pair_loss(torch: Any, fa: Any, fb: Any, pair: dict[str, np.ndarray], size: tuple[int, int],
              margin: float) -> tuple[Any, float, float]:
    """The contrastive loss of one pair and its match / non-match parts (as floats)."""
    da, db = _sample(torch, fa, pair['pa'], size), _sample(torch, fb, pair['pb'], size)
    match = ((da - db) ** 2).sum(1).mean()
    if len(pair['na']):
        na, nb = _sample(torch, fa, pair['na'], size), _sample(torch, fb, pair['nb'], size)
        dist = ((na - nb) ** 2).sum(1).clamp_min(1e-12).sqrt()
        non = torch.relu(margin - dist).pow(2).mean()
    else:
        non = match * 0
    return match + non, float(match.detach()), float(non.detach())


def train(scenes: list[list[View]], *, iters: int = 4000, batch: int = 4, lr: float = 1e-3, seed: int = 0,
          dim: int = 16, widths: tuple[int, int, int] = (32, 64, 96), margin: float = 0.5, n_match: int = 512,
          n_non: int = 1024, threads: int | None = None,
          log: Callable[[str], None] | None = None, log_every: int = 100) -> tuple[Any, list[float]]:
    """Train a descriptor network; returns it (eval mode) and the loss of every iteration. Deterministic in its
    arguments for a given torch build and thread count."""
    from p2r_ros.backends.descriptors import _torch

    torch = _torch()
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        return _train(torch, scenes, iters=iters, batch=batch, lr=lr, seed=seed, dim=dim, widths=widths,
                      margin=margin, n_match=n_match, n_non=n_non, log=log, log_every=log_every)
    finally:
        torch.set_num_threads(before)  # the caller's process keeps its own setting


def _train(torch: Any, scenes: list[list[View]], *, iters: int, batch: int, lr: float, seed: int, dim: int,
           widths: tuple[int, int, int], margin: float, n_match: int, n_non: int,
           log: Callable[[str], None] | None, log_every: int) -> tuple[Any, list[float]]:
    from p2r_ros.backends.descriptors import build_net, normalise

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = build_net(dim, widths)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 0.5 * (1 + math.cos(math.pi * min(i, iters) / iters)))
    losses: list[float] = []
    t0 = time.time()
    net.train()
    for it in range(iters):
        pairs = []
        while len(pairs) < batch:
            p = sample_pair(scenes, rng, n_match, n_non)
            if p is not None:
                pairs.append(p)
        xa = torch.from_numpy(np.stack([normalise(p['rgb_a']) for p in pairs]))
        xb = torch.from_numpy(np.stack([normalise(p['rgb_b']) for p in pairs]))
        out = net(torch.cat([xa, xb]))
        size = tuple(xa.shape[-2:])
        total = 0
        parts = np.zeros(2)
        for k, p in enumerate(pairs):
            loss, m, n = pair_loss(torch, out[k], out[batch + k], p, size, margin)
            total = total + loss / batch
            parts += (m / batch, n / batch)
        opt.zero_grad()
        total.backward()
        opt.step()
        sched.step()
        losses.append(float(total.detach()))
        if log is not None and (it + 1) % log_every == 0:
            recent = float(np.mean(losses[-log_every:]))
            log(f'iter {it + 1}/{iters}: loss {recent:.4f} (match {parts[0]:.4f}, non-match {parts[1]:.4f}), '
                f'{time.time() - t0:.0f} s')
    return net.eval(), losses


def train_from_bags(bags: Sequence[str | Path], out: str | Path, *, input_px: int = 128,
                    topics: dict[str, str] | None = None, log: Callable[[str], None] | None = print,
                    **kwargs: Any) -> dict[str, Any]:
    """Load the bags' scenes, train, write the weights to ``out`` and a JSON report beside them. ``topics``:
    the camera topics' suffixes (``color``, ``depth``, ``info``; see :func:`find_cameras`)."""
    from p2r_ros.backends.descriptors import input_size, save_weights

    t0 = time.time()
    scenes = load_scenes(bags, **(topics or {}))
    sizes = {v.rgb.shape[:2] for s in scenes for v in s}
    bad = [s for s in sizes if s != input_size(s[0], s[1], input_px) or max(s) != input_px]
    if bad:
        raise InputError(f'training images must be {input_px} px on their longer side, multiples of 8 (got '
                         f'{sorted(sizes)}); record them at that size or set --input-px')
    if log:
        log(f'{len(scenes)} scenes, {sum(len(s) for s in scenes)} views from {len(bags)} bags '
            f'({time.time() - t0:.0f} s)')
    net, losses = train(scenes, log=log, **kwargs)
    dim = kwargs.get('dim', 16)
    widths = tuple(kwargs.get('widths', (32, 64, 96)))
    report = {'bags': len(bags), 'scenes': len(scenes), 'iters': len(losses), 'seconds': round(time.time() - t0, 1),
              'loss_first_100': round(float(np.mean(losses[:100])), 4),
              'loss_last_100': round(float(np.mean(losses[-100:])), 4),
              'settings': {k: (list(v) if isinstance(v, tuple) else v) for k, v in kwargs.items()}}
    save_weights(net, out, dim=dim, widths=widths, input_px=input_px, info=report)
    Path(str(out) + '.json').write_text(json.dumps({**report, 'loss': [round(x, 5) for x in losses]}, indent=1))
    return report
