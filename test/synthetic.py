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


# A textureless door on a hinge: the case a point tracker cannot follow (docs/benchmark_findings.md).
DOOR_HINGE = np.array([0.12, 0.0, 0.9])  # camera frame, metres; the hinge is vertical (along y)
DOOR_WIDTH, DOOR_HALF_HEIGHT = 0.22, 0.14
DOOR_WALL_Z = 1.1  # the textured wall behind it


def _door_axis(theta: float) -> tuple[np.ndarray, np.ndarray]:
    """The door's unit direction from the hinge to its free edge, and its normal (towards the camera)."""
    d = np.array([-np.cos(theta), 0.0, -np.sin(theta)])
    n = np.cross(d, [0.0, 1.0, 0.0])
    return d, (n if n[2] < 0 else -n)


def door_frame(theta: float, *, bar_x: float | None = None, stamp_ns: int = 0,
               mask: bool = False) -> tuple[Frame, np.ndarray]:
    """The door opened by ``theta`` rad towards the camera, an untextured grey lit by its angle, before a
    textured wall; a textured bar 0.5 m from the camera, 12 px wide, with its left edge at ``bar_x`` px (the
    agent; its mask with ``mask``, as a simulated demo has it). Returns the frame and the door's ``(H, W, 2)`` surface coordinates (s along
    the door, y up it; NaN off the door)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    d, n = _door_axis(theta)
    lam = (n @ DOOR_HINGE) / (rays @ n)
    p = rays * lam[..., None]
    s, y = (p - DOOR_HINGE) @ d, p[..., 1]
    on = (lam > 0) & (s >= 0) & (s <= DOOR_WIDTH) & (np.abs(y) <= DOOR_HALF_HEIGHT) & (p[..., 2] < DOOR_WALL_Z)
    wall = np.repeat(texture(H, W, 5, blur=1.5)[..., None], 3, axis=2).astype(np.float32)
    shade = 60.0 + 120.0 * abs(n[2])
    rgb = np.where(on[..., None], shade, wall)
    depth = np.where(on, p[..., 2], DOOR_WALL_Z).astype(np.float32)
    agent = np.zeros((H, W), bool)
    if bar_x is not None:
        cols = slice(max(0, int(round(bar_x))), max(0, min(W, int(round(bar_x)) + 12)))
        rgb[:, cols] = np.repeat(texture(H, 12, 9)[..., None], 3, axis=2)[:, : rgb[:, cols].shape[1]]
        depth[:, cols] = 0.5
        agent[:, cols] = True
    coords = np.where(on[..., None], np.stack([s, y], axis=-1), np.nan)
    return Frame(rgb=rgb.astype(np.uint8), depth=depth, K=K.copy(), stamp_ns=stamp_ns,
                 agent_mask=agent if mask else None), coords


def door_pixels(theta: float, coords: np.ndarray) -> np.ndarray:
    """``(n, 2)`` pixels of door surface points ``(s, y)`` with the door opened by ``theta``."""
    d, _ = _door_axis(theta)
    X = DOOR_HINGE + coords[:, :1] * d + coords[:, 1:2] * np.array([0.0, 1.0, 0.0])
    return np.stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], axis=1)


def door_episode(final_theta: float, n: int = 30, *, bar: bool = True,
                 mask: bool = False) -> tuple[list[Frame], np.ndarray]:
    """The door opening from 0 to ``final_theta`` between frames 8 and 22, while the bar sweeps across it over
    frames 2 to 12 (``bar``). Returns the frames and each frame's angle."""
    thetas = final_theta * np.clip((np.arange(n) - 8) / 14.0, 0.0, 1.0)
    frames = []
    for t, th in enumerate(thetas):
        bar_x = 20 + 8.0 * (t - 2) if bar and 2 <= t <= 12 else None
        frames.append(door_frame(float(th), bar_x=bar_x, stamp_ns=t * 50_000_000, mask=mask)[0])
    return frames, thetas
