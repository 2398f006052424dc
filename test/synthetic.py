"""Synthetic scenes with known motion for the core tests.

A textured object moves over a textured background plane while an "agent" bar sweeps in
from the side; the agent has a mask; depth is metric (plane at 1.0 m, object at 0.8 m).
"""

from __future__ import annotations

import numpy as np
import cv2

from p2r_ros.core.types import Frame

H, W = 96, 128
K = np.array([[110.0, 0.0, (W - 1) / 2], [0.0, 110.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def texture(h: int, w: int, seed: int, blur: float = 1.2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 255, (h, w)).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), blur)
    t = (t - t.min()) / (t.max() - t.min() + 1e-6) * 200 + 28
    return t.astype(np.uint8)


BACKGROUND = texture(H, W, 1, blur=1.5)
OBJECT = texture(28, 28, 2, blur=1.0)


def render(obj_xy: tuple[float, float], agent_x: float | None, *, depth: bool = True,
           agent_mask: bool = True, stamp_ns: int = 0, bg: np.ndarray | None = None) -> Frame:
    """One frame: object top-left at ``obj_xy`` (sub-pixel, px), agent bar left edge at ``agent_x``."""
    bg = BACKGROUND if bg is None else bg
    img = bg.astype(np.float32).copy()
    z = np.full((H, W), 1.0, np.float32)
    ox, oy = obj_xy
    M = np.float32([[1, 0, ox], [0, 1, oy]])
    warped = cv2.warpAffine(OBJECT.astype(np.float32), M, (W, H), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    support = cv2.warpAffine(np.ones_like(OBJECT, np.float32), M, (W, H), flags=cv2.INTER_LINEAR)
    img = np.where(support > 0.5, np.clip(warped, 0, 255), img)
    z[support > 0.5] = 0.8
    mask = np.zeros((H, W), bool)
    if agent_x is not None:
        a0 = int(round(agent_x))
        stripes = (np.arange(H)[:, None] // 4 % 2) * 120 + 60
        sl = slice(max(0, a0), min(W, a0 + 14))
        img[:34, sl] = stripes[:34]
        z[:34, sl] = 0.6
        mask[:34, sl] = True
    rgb = np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)
    return Frame(rgb=rgb, depth=z if depth else None, K=K.copy() if depth else None,
                 agent_mask=mask if agent_mask else None, stamp_ns=stamp_ns)


def episode(start: tuple[float, float], end: tuple[float, float], n: int = 20, *, agent: bool = True,
            stop_fraction: float = 1.0, onset: float = 0.25, **kw) -> tuple[list[Frame], np.ndarray]:
    """The agent sweeps in from frame 0; from ``onset`` (fraction of the episode) the object moves
    linearly from ``start`` toward ``end`` and stops at ``stop_fraction`` of the way.

    Returns frames and the true object top-left per frame ``(n, 2)``.
    """
    frames, truth = [], []
    for t in range(n):
        a = min(max(0.0, (t / (n - 1) - onset) / (1 - onset)), stop_fraction)
        xy = (start[0] + a * (end[0] - start[0]), start[1] + a * (end[1] - start[1]))
        agent_x = (5 + 3.0 * t) if agent else None
        frames.append(render(xy, agent_x, stamp_ns=t * 100_000_000, **kw))
        truth.append(xy)
    return frames, np.array(truth)
