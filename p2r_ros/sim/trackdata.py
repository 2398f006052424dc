"""Training clips for the learned point tracker: videos with true tracks and visibility.

Two sources, both rendered by MuJoCo on the CPU and measured against the simulator's truth
(:class:`p2r_ros.sim.truth.SceneTruth`: the body under each pixel, its depth and every body's pose):

- **randomized scenes** (:func:`random_scene`): a textured floor, 3-7 primitive objects (boxes,
  spheres, cylinders, capsules, ellipsoids) with procedural textures or none, random lighting and a
  random camera, and an arm (a forearm, a wrist and two fingers) that sweeps over and in front of
  the objects, sometimes carrying one. Some objects slide or turn about an edge, as a drawer or a
  door does. Everything is kinematic (mocap bodies), so every pose is known exactly.
- **Meta-World episodes** of the tasks in :data:`TRAIN_TASKS` only, recorded by the bag recorder.

A clip is an ``.npz``: ``rgb (T, H, W, 3) uint8``, ``tracks (T, N, 2) float32`` pixels (u, v),
``visible (T, N) bool``, with every point visible in frame 0 (the query frame). ``kind`` says
which source made it.
"""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np

#: Meta-World tasks that may reach a trained model (none of the benchmark's six, nor of the held-out tasks).
TRAIN_TASKS = (
    'assembly-v3', 'basketball-v3', 'box-close-v3', 'coffee-button-v3', 'coffee-pull-v3', 'coffee-push-v3',
    'dial-turn-v3', 'disassemble-v3', 'door-lock-v3', 'door-unlock-v3', 'faucet-close-v3', 'hand-insert-v3',
    'handle-press-v3', 'handle-press-side-v3', 'lever-pull-v3', 'peg-insert-side-v3', 'peg-unplug-side-v3',
    'pick-out-of-hole-v3', 'pick-place-v3', 'pick-place-wall-v3', 'plate-slide-back-v3',
    'plate-slide-back-side-v3', 'plate-slide-side-v3', 'push-v3', 'push-back-v3', 'push-wall-v3', 'reach-v3',
    'reach-wall-v3', 'shelf-place-v3', 'soccer-v3', 'stick-pull-v3', 'stick-push-v3', 'sweep-v3',
    'sweep-into-v3', 'window-close-v3',
)

#: A Meta-World episode that takes longer than this (s) to record is given up.
EPISODE_TIMEOUT_S = 90
#: Points sampled per clip (a mix: anywhere, on moving bodies, on the arm, on background the arm passes over).
POINTS_PER_CLIP = 256


def check_train_tasks(tasks: Sequence[str]) -> None:
    """Raise :class:`~p2r_ros.errors.InputError` for a task outside :data:`TRAIN_TASKS`."""
    from p2r_ros.errors import InputError

    bad = [t for t in tasks if t not in TRAIN_TASKS]
    if bad:
        msg = (f'task(s) {", ".join(bad)} may not be used to train a model (the benchmark\'s and the held-out '
               f'tasks never reach one); choose from {", ".join(TRAIN_TASKS)}')
        raise InputError(msg)


# --------------------------------------------------------------------------- procedural textures


def procedural_texture(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """``(size, size, 3) uint8``: noise at a random scale, stripes, a checker, blobs, or one flat colour."""
    kind = rng.choice(['noise', 'noise', 'stripes', 'checker', 'blobs', 'flat'])
    c1, c2 = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    grey = rng.uniform(0, 1)  # from saturated colours to the greys and browns of a lab
    c1, c2 = (c * (1 - grey) + c.mean() * grey for c in (c1, c2))
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if kind == 'noise':
        cells = int(rng.integers(2, 32))
        small = rng.uniform(0, 1, (cells, cells, 1)).astype(np.float32)
        a = cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)[..., None]
        fine = rng.uniform(0, 1, (size, size, 1)).astype(np.float32)
        a = np.clip(0.8 * a + 0.2 * fine * rng.uniform(0, 1), 0, 1)
    elif kind == 'stripes':
        th, k = rng.uniform(0, np.pi), rng.uniform(3, 20)
        a = (0.5 + 0.5 * np.sin(2 * np.pi * k * (np.cos(th) * xx + np.sin(th) * yy)))[..., None]
    elif kind == 'checker':
        k = int(rng.integers(2, 10))
        a = (((xx * k).astype(int) + (yy * k).astype(int)) % 2).astype(np.float32)[..., None]
    elif kind == 'blobs':
        a = np.zeros((size, size, 1), np.float32)
        for _ in range(int(rng.integers(3, 15))):
            cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.03, 0.2)
            a[((xx - cx) ** 2 + (yy - cy) ** 2) < r * r] = rng.uniform(0, 1)
    else:
        a = np.zeros((size, size, 1), np.float32)
    img = c1 * (1 - a) + c2 * a
    return np.clip(img, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- randomized scenes


@dataclass
class SceneSpec:
    """One randomized clip: its seed, length, image size and where it goes."""

    out: str
    seed: int
    frames: int = 24
    size: int = 128


def _look_at(pos: np.ndarray, target: np.ndarray) -> str:
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return ' '.join(f'{v:.5f}' for v in np.r_[x, y])


def _smooth(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """0 before ``t0``, 1 after ``t1``, a smooth step between (``t`` in [0, 1])."""
    s = np.clip((t - t0) / max(t1 - t0, 1e-6), 0, 1)
    return s * s * (3 - 2 * s)


def _yaw_quat(angle: float) -> np.ndarray:
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def random_scene(rng: np.random.Generator, tex_dir: Path, frames: int) -> tuple[str, dict[str, Any]]:
    """An MJCF scene and its motion plan (``plan['mocap'][body] = (pos (T, 3), quat (T, 4))``)."""
    n_tex = 10
    for i in range(n_tex):
        cv2.imwrite(str(tex_dir / f't{i}.png'), procedural_texture(rng)[..., ::-1])
    assets = [f'<texture name="t{i}" type="2d" file="{tex_dir / f"t{i}.png"}"/>' for i in range(n_tex)]
    for i in range(n_tex):
        rep = rng.uniform(0.5, 4)
        assets.append(f'<material name="m{i}" texture="t{i}" texrepeat="{rep:.2f} {rep:.2f}" '
                      f'specular="{rng.uniform(0, 0.5):.2f}" shininess="{rng.uniform(0, 0.5):.2f}"/>')
    t = np.linspace(0, 1, frames)
    mocap: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    bodies = []
    # The floor, and sometimes a back wall (background texture behind the objects).
    floor = f'<geom name="floor" type="plane" size="2 2 0.1" material="m{rng.integers(n_tex)}"/>'
    wall = ''
    if rng.uniform() < 0.4:
        wall = (f'<geom name="wall" type="box" pos="0 {rng.uniform(0.4, 0.7):.2f} 0.3" size="1.5 0.01 0.6" '
                f'material="m{rng.integers(n_tex)}"/>')
    n_obj = int(rng.integers(3, 8))
    placed: list[np.ndarray] = []
    for k in range(n_obj):
        for _ in range(20):
            p = np.r_[rng.uniform(-0.28, 0.28, 2), 0.0]
            if all(np.linalg.norm(p[:2] - q[:2]) > 0.1 for q in placed):
                break
        placed.append(p)
        kind = rng.choice(['box', 'box', 'sphere', 'cylinder', 'capsule', 'ellipsoid'])
        s = rng.uniform(0.025, 0.11, 3)
        if kind == 'box':
            size, half_h = f'{s[0]:.3f} {s[1]:.3f} {s[2] * 0.8:.3f}', s[2] * 0.8
        elif kind == 'sphere':
            size, half_h = f'{s[0]:.3f}', s[0]
        elif kind in ('cylinder', 'capsule'):
            size, half_h = f'{s[0] * 0.7:.3f} {s[1] * 0.7:.3f}', s[1] * 0.7 + (s[0] * 0.7 if kind == 'capsule' else 0)
        else:
            size, half_h = f'{s[0]:.3f} {s[1]:.3f} {s[2] * 0.7:.3f}', s[2] * 0.7
        if rng.uniform() < 0.25:  # textureless
            look = f'rgba="{rng.uniform(0.1, 1):.2f} {rng.uniform(0.1, 1):.2f} {rng.uniform(0.1, 1):.2f} 1"'
        else:
            look = f'material="m{rng.integers(n_tex)}"'
        name = f'obj{k}'
        bodies.append(f'<body name="{name}" mocap="true" pos="0 0 0"><geom type="{kind}" size="{size}" {look}/></body>')
        base = p + np.array([0, 0, half_h])
        yaw0 = rng.uniform(-np.pi, np.pi)
        pos = np.repeat(base[None], frames, 0)
        yaw = np.full(frames, yaw0)
        motion = rng.choice(['static', 'static', 'slide', 'turn', 'hinge'])
        t0 = rng.uniform(0, 0.6)
        t1 = min(1.0, t0 + rng.uniform(0.1, 0.5))
        a = _smooth(t, t0, t1)
        if motion == 'slide':
            d = rng.normal(size=2)
            d = d / np.linalg.norm(d) * rng.uniform(0.03, 0.2)
            pos = pos + a[:, None] * np.r_[d, 0.0]
        elif motion == 'turn':
            yaw = yaw + a * rng.uniform(-1.2, 1.2)
        elif motion == 'hinge':  # about a vertical edge, as a door
            ang = a * rng.uniform(-1.4, 1.4)
            arm = np.array([rng.uniform(0.04, 0.12), 0.0])
            rot = np.stack([np.cos(ang + yaw0), -np.sin(ang + yaw0), np.sin(ang + yaw0), np.cos(ang + yaw0)], 1)
            rot0 = np.array([np.cos(yaw0), -np.sin(yaw0), np.sin(yaw0), np.cos(yaw0)])
            pivot = base[:2] - rot0.reshape(2, 2) @ arm
            pos = pos.copy()
            pos[:, :2] = pivot + np.einsum('tij,j->ti', rot.reshape(-1, 2, 2), arm)
            yaw = yaw0 + ang
        mocap[name] = (pos, np.stack([_yaw_quat(y) for y in yaw]))
    # The arm: waypoints over the objects, low enough to cover them, sometimes carrying one.
    n_way = int(rng.integers(3, 6))
    way = [np.r_[rng.uniform(-0.5, 0.5, 2), rng.uniform(0.2, 0.4)]]
    for _ in range(n_way - 1):
        target = placed[int(rng.integers(len(placed)))]
        way.append(np.r_[target[:2] + rng.normal(0, 0.04, 2), rng.uniform(0.03, 0.2)])
    knots = np.sort(rng.uniform(0, 1, n_way - 2)) if n_way > 2 else np.zeros(0)
    knots = np.r_[0.0, knots, 1.0]
    tip = np.stack([np.interp(t, knots, [w[i] for w in way]) for i in range(3)], axis=1)
    tip = cv2.GaussianBlur(tip.astype(np.float64)[:, None, :], (1, 5), 0)[:, 0, :] if frames >= 5 else tip
    arm_yaw = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0, 0.05, frames))
    mocap['arm'] = (tip, np.stack([_yaw_quat(y) for y in arm_yaw]))
    if rng.uniform() < 0.5:
        # Carry an object: from the frame the tip comes closest to it, the object keeps its offset to the tip.
        k = int(rng.integers(len(placed)))
        name = f'obj{k}'
        pos, quat = mocap[name]
        dist = np.linalg.norm(tip[:, :2] - pos[:, :2], axis=1)
        g = int(np.argmin(dist))
        if dist[g] < 0.08 and g < frames - 2:
            pos = pos.copy()
            lift = np.clip(tip[g:] - tip[g], -0.3, 0.3)
            lift[:, 2] = np.maximum(lift[:, 2], 0.0)
            pos[g:] = pos[g] + lift
            mocap[name] = (pos, quat)
    arm_rgb = rng.choice([[0.1, 0.1, 0.1], [0.6, 0.1, 0.1], [0.7, 0.7, 0.7], [0.2, 0.2, 0.6]]) * rng.uniform(0.7, 1.3)
    arm_look = (f'material="m{rng.integers(n_tex)}"' if rng.uniform() < 0.3 else
                'rgba="{:.2f} {:.2f} {:.2f} 1"'.format(*np.clip(arm_rgb, 0, 1)))
    fw = rng.uniform(0.02, 0.04)
    bodies.append(
        '<body name="arm" mocap="true" pos="0 0 0">'
        f'<geom type="capsule" fromto="0 0 0.05 {rng.uniform(-0.15, 0.15):.3f} {rng.uniform(-0.15, 0.15):.3f} 0.6" '
        f'size="{rng.uniform(0.025, 0.05):.3f}" {arm_look}/>'
        f'<geom type="box" pos="0 0 0.045" size="{fw * 1.6:.3f} {fw:.3f} 0.015" rgba="0.15 0.15 0.15 1"/>'
        f'<geom type="box" pos="{fw:.3f} 0 0.015" size="0.006 {fw * 0.6:.3f} 0.025" rgba="0.3 0.3 0.3 1"/>'
        f'<geom type="box" pos="{-fw:.3f} 0 0.015" size="0.006 {fw * 0.6:.3f} 0.025" rgba="0.3 0.3 0.3 1"/>'
        '</body>')
    # Camera: around the scene, looking down at it from 25 to 70 degrees.
    az, el, dist = rng.uniform(-np.pi, np.pi), np.deg2rad(rng.uniform(25, 70)), rng.uniform(0.55, 1.2)
    cam_pos = np.array([dist * np.cos(el) * np.cos(az), dist * np.cos(el) * np.sin(az), dist * np.sin(el)])
    target = np.r_[rng.normal(0, 0.05, 2), 0.03]
    fovy = rng.uniform(35, 60)
    lights = ''.join(
        f'<light directional="true" pos="0 0 2" dir="{d[0]:.2f} {d[1]:.2f} -1" '
        f'diffuse="{v:.2f} {v:.2f} {v:.2f}"/>'
        for d, v in ((rng.normal(0, 0.6, 2), rng.uniform(0.2, 0.7)) for _ in range(int(rng.integers(1, 3)))))
    amb = rng.uniform(0.1, 0.5)
    xml = f"""<mujoco model="p2r_trackdata">
  <visual><headlight ambient="{amb:.2f} {amb:.2f} {amb:.2f}" diffuse="{rng.uniform(0.1, 0.5):.2f} 0.3 0.3"/>
    <map znear="0.01" zfar="20"/></visual>
  <asset>{''.join(assets)}</asset>
  <worldbody>{lights}{floor}{wall}
    <camera name="cam" pos="{cam_pos[0]:.4f} {cam_pos[1]:.4f} {cam_pos[2]:.4f}" xyaxes="{_look_at(cam_pos, target)}"
            fovy="{fovy:.1f}"/>
    {''.join(bodies)}
  </worldbody>
</mujoco>"""
    return xml, {'mocap': mocap}


def render_scene(spec: SceneSpec) -> tuple[np.ndarray, Any]:
    """Render one randomized clip: ``rgb (T, H, W, 3) uint8`` and its :class:`SceneTruth`."""
    rng = np.random.default_rng(spec.seed)
    with tempfile.TemporaryDirectory() as tmp:
        xml, plan = random_scene(rng, Path(tmp), spec.frames)
        return render_plan(xml, plan['mocap'], spec.frames, spec.size)


def render_plan(xml: str, mocap: dict[str, tuple[np.ndarray, np.ndarray]], frames: int, size: int, *,
                camera: str = 'cam', agent: str = 'arm') -> tuple[np.ndarray, Any]:
    """Render a kinematic scene: ``mocap[body] = (pos (T, 3), quat (T, 4) wxyz)`` drives each mocap body.

    Returns ``rgb (T, size, size, 3) uint8`` and the :class:`~p2r_ros.sim.truth.SceneTruth` of the clip: the
    bodies that moved more than 5 mm (not ``agent``) are its moved bodies, ``agent`` its agent."""
    from p2r_ros.sim.recorder import Camera, configure_gl

    configure_gl()
    import mujoco

    from p2r_ros.sim.truth import SceneTruth

    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    cam = Camera(model, camera, size, size)
    rgbs, depths, segs, bpos, brot = [], [], [], [], []
    try:
        for f in range(frames):
            for name, (pos, quat) in mocap.items():
                mid = int(model.body_mocapid[model.body(name).id])
                data.mocap_pos[mid] = pos[f]
                data.mocap_quat[mid] = quat[f]
            mujoco.mj_forward(model, data)
            if f == 0:
                cam.update_flip(data)
                cam_t, cam_R = cam.pose_in_world(data)
            rgb, depth, _, bodies = cam.render(data)
            rgbs.append(rgb)
            depths.append(depth)
            segs.append(bodies)
            bpos.append(np.array(data.xpos))
            brot.append(np.array(data.xmat).reshape(-1, 3, 3))
    finally:
        cam.close()
    names = [model.body(b).name for b in range(model.nbody)]
    arm = [names.index(agent)] if agent in names else []
    moving = [b for b in range(1, model.nbody)
              if np.ptp(np.stack(bpos)[:, b], axis=0).max() > 0.005 and b not in arm]
    truth = SceneTruth(stamps_ns=np.arange(frames, dtype=np.int64), K=cam.K, cam_R=cam_R, cam_t=cam_t,
                       depth=np.stack(depths), segmentation=np.stack(segs), body_pos=np.stack(bpos),
                       body_rot=np.stack(brot), summary={'moved_bodies': moving, 'agent_bodies': arm})
    return np.stack(rgbs), truth


# --------------------------------------------------------------------------- clips from any truth


def sample_queries(truth: Any, start: int, frames: int, rng: np.random.Generator,
                   n: int = POINTS_PER_CLIP) -> np.ndarray:
    """``(m, 2)`` pixels of frame ``start`` to track: a mix of anywhere, moving bodies, the agent, and
    background that the agent covers later in the window (the case a tracker must let go of)."""
    h, w = truth.size
    seg = truth.segmentation[start].astype(int) - 1
    later = truth.segmentation[start + 1:start + frames].astype(int) - 1
    agent = np.isin(seg, truth.agent_bodies)
    moved = np.isin(seg, truth.moved_bodies) & ~agent
    covered = (seg >= 0) & ~agent & np.isin(later, truth.agent_bodies).any(axis=0)
    pools = [(np.ones((h, w), bool) & (seg >= 0), 0.4), (moved, 0.3), (covered, 0.2), (agent, 0.1)]
    pts = []
    for mask, share in pools:
        ys, xs = np.nonzero(mask)
        k = min(len(xs), int(round(share * n)))
        if k == 0:
            continue
        idx = rng.choice(len(xs), k, replace=False)
        pts.append(np.stack([xs[idx], ys[idx]], 1) + rng.uniform(-0.45, 0.45, (k, 2)))
    if not pts:
        return np.zeros((0, 2), np.float32)
    return np.concatenate(pts).astype(np.float32)


def clip_from_truth(rgb: np.ndarray, truth: Any, start: int, frames: int,
                    rng: np.random.Generator, crop: int | None = None) -> dict[str, np.ndarray] | None:
    """One clip of ``frames`` frames from ``start``: queries in frame ``start``, their true tracks and visibility
    (points not visible in the query frame are left out). ``crop``: a random ``crop x crop`` window of the images
    (a large render seen at a small clip's cost). None when no point is left."""
    from p2r_ros.sim.truth import SceneTruth

    sub = SceneTruth(stamps_ns=truth.stamps_ns[start:start + frames], K=truth.K, cam_R=truth.cam_R,
                     cam_t=truth.cam_t, depth=truth.depth[start:start + frames],
                     segmentation=truth.segmentation[start:start + frames],
                     body_pos=truth.body_pos[start:start + frames], body_rot=truth.body_rot[start:start + frames],
                     summary=truth.summary)
    q = sample_queries(sub, 0, frames, rng)
    tt = sub.tracks(q)
    keep = tt.visible[0] & np.isfinite(tt.tracks).all(axis=(0, 2))
    tracks, vis, images = tt.tracks[:, keep], tt.visible[:, keep], rgb[start:start + frames]
    body, depth, K = np.asarray(tt.body)[keep], sub.depth, np.array(truth.K, np.float64)
    if crop is not None and (images.shape[1] > crop or images.shape[2] > crop):
        h, w = images.shape[1:3]
        # Centred near the agent and the moving bodies (where the tracking is hard), with some jitter.
        seg = sub.segmentation[0].astype(int) - 1
        ys, xs = np.nonzero(np.isin(seg, list(sub.agent_bodies) + list(sub.moved_bodies)))
        cy, cx = (np.median(ys), np.median(xs)) if len(xs) else (h / 2, w / 2)
        y0 = int(np.clip(cy - crop / 2 + rng.normal(0, crop / 6), 0, h - crop))
        x0 = int(np.clip(cx - crop / 2 + rng.normal(0, crop / 6), 0, w - crop))
        images, depth = images[:, y0:y0 + crop, x0:x0 + crop], depth[:, y0:y0 + crop, x0:x0 + crop]
        K[0, 2] -= x0
        K[1, 2] -= y0
        tracks = tracks - np.array([x0, y0])
        inside = (tracks >= 0).all(-1) & (tracks[..., 0] <= crop - 1) & (tracks[..., 1] <= crop - 1)
        vis = vis & inside
        ok = vis[0]
        tracks, vis, body = tracks[:, ok], vis[:, ok], body[ok]
    if tracks.shape[1] == 0:
        return None
    return {'rgb': np.ascontiguousarray(images), 'tracks': tracks.astype(np.float32), 'visible': vis,
            'depth': np.ascontiguousarray(depth, np.float32), 'K': K, 'body': body.astype(np.int32),
            'moved_bodies': np.array(sub.moved_bodies, np.int32), 'agent_bodies': np.array(sub.agent_bodies, np.int32)}


def _write_clip(path: Path, clip: dict[str, np.ndarray], kind: str) -> None:
    from p2r_ros.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, 'wb') as fh:
            np.savez_compressed(fh, kind=np.array(kind), **clip)


def make_scene_clip(spec: SceneSpec | dict[str, Any]) -> dict[str, Any]:
    """Render and write one randomized clip; its summary (or ``error``)."""
    if isinstance(spec, dict):
        spec = SceneSpec(**spec)
    t0 = time.time()
    try:
        rgb, truth = render_scene(spec)
        clip = clip_from_truth(rgb, truth, 0, spec.frames, np.random.default_rng(spec.seed + 1))
        if clip is None:
            return {'out': spec.out, 'error': 'no point visible in the first frame'}
        _write_clip(Path(spec.out), clip, 'scene')
    except Exception as err:  # reported per clip; the set goes on
        return {'out': spec.out, 'error': f'{type(err).__name__}: {err}'}
    return {'out': spec.out, 'points': int(clip['tracks'].shape[1]), 'seconds': round(time.time() - t0, 2)}


@dataclass
class EpisodeClipSpec:
    """Clips cut from one Meta-World episode of a training task."""

    task: str
    out: str
    seed: int
    mode: str = 'expert'
    camera: str = 'corner3'
    size: int = 128
    aim_at_object: bool = False
    frames: int = 24
    clips: int = 3


def make_episode_clips(spec: EpisodeClipSpec | dict[str, Any]) -> dict[str, Any]:
    """Record one Meta-World episode (a temporary bag), cut ``clips`` clips of it at random starts."""
    if isinstance(spec, dict):
        spec = EpisodeClipSpec(**spec)
    from p2r_ros.io.bag import read_frames
    from p2r_ros.sim.recorder import EpisodeSpec, record_episode
    from p2r_ros.sim.truth import read_truth

    check_train_tasks([spec.task])
    t0 = time.time()
    rng = np.random.default_rng(spec.seed)
    params = {'sigma': float(rng.uniform(0.1, 0.6))} if spec.mode == 'noisy' else {}
    written = []
    import signal

    def _too_long(*_: Any) -> None:
        raise TimeoutError(f'the episode took over {EPISODE_TIMEOUT_S} s (some Meta-World resets loop forever '
                           'on a frozen random vector)')

    previous = signal.signal(signal.SIGALRM, _too_long)
    signal.alarm(EPISODE_TIMEOUT_S)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            bag = Path(tmp) / 'ep'
            record_episode(EpisodeSpec(task=spec.task, out=str(bag), seed=spec.seed, mode=spec.mode, params=params,
                                       camera=spec.camera, width=spec.size, height=spec.size, stride=2,
                                       max_steps=150, depth_encoding='32FC1', aim_at_object=spec.aim_at_object,
                                       role='train'))
            frames = read_frames(bag)
            truth = read_truth(bag)
        rgb = np.stack([f.rgb for f in frames])
        T = len(rgb)
        for c in range(spec.clips):
            start = int(rng.integers(0, max(1, T - spec.frames)))
            clip = clip_from_truth(rgb, truth, start, spec.frames, rng, crop=128)
            if clip is None:
                continue
            path = Path(f'{spec.out}_{c}.npz')
            _write_clip(path, clip, 'metaworld')
            written.append(str(path))
    except Exception as err:
        return {'out': spec.out, 'error': f'{type(err).__name__}: {err}'}
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    return {'out': spec.out, 'clips': written, 'seconds': round(time.time() - t0, 2)}


def plan_trackdata(out: str | Path, *, scenes: int, episodes: int, seed: int = 0, frames: int = 24,
                   tasks: Sequence[str] = TRAIN_TASKS, episode_frames: int | None = None,
                   clips_per_episode: int = 3) -> tuple[list[SceneSpec], list[EpisodeClipSpec]]:
    """The specs of a training (or validation, with another ``seed``) set, deterministic in its arguments.

    ``episode_frames``: the Meta-World clips' length, if not ``frames`` (an episode has about 76 frames, so clips
    that long teach the tracker the gaps between a query and a late frame that a whole episode has)."""
    check_train_tasks(tasks)
    out = Path(out)
    rng = np.random.default_rng(seed)
    scene_specs = [SceneSpec(out=str(out / f'scene_{seed}_{i:05d}.npz'), seed=seed * 1_000_003 + i, frames=frames,
                             size=int(rng.choice([128, 128, 160])))
                   for i in range(scenes)]
    ep_specs = []
    for i in range(episodes):
        task = tasks[i % len(tasks)]
        ep_specs.append(EpisodeClipSpec(
            task=task, out=str(out / f'mw_{seed}_{i:04d}_{task}'), seed=seed * 7919 + 31 * i + 5,
            mode=str(rng.choice(['expert', 'noisy', 'noisy'])),
            camera=str(rng.choice(['corner', 'corner2', 'corner3', 'corner4'])),
            size=int(rng.choice([128, 256])), aim_at_object=bool(rng.uniform() < 0.5),
            frames=int(episode_frames or frames), clips=int(clips_per_episode)))
    return scene_specs, ep_specs


def build_trackdata(scene_specs: Sequence[SceneSpec], ep_specs: Sequence[EpisodeClipSpec], *, workers: int = 2,
                    log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Make every clip not yet on disk, ``workers`` processes at a time (one renderer per process)."""
    todo: list[tuple[Callable[[Any], dict[str, Any]], dict[str, Any]]] = []
    for s in scene_specs:
        if not Path(s.out).is_file():
            Path(s.out).parent.mkdir(parents=True, exist_ok=True)
            todo.append((make_scene_clip, asdict(s)))
    for e in ep_specs:
        if not Path(f'{e.out}_0.npz').is_file():
            Path(e.out).parent.mkdir(parents=True, exist_ok=True)
            todo.append((make_episode_clips, asdict(e)))
    log(f'{len(todo)} jobs to run with {workers} worker(s)')
    results = []
    t0 = time.time()
    with mp.get_context('spawn').Pool(max(1, workers), maxtasksperchild=20) as pool:
        for i, res in enumerate(pool.imap_unordered(_run, todo), start=1):
            results.append(res)
            if 'error' in res or i % 50 == 0 or i == len(todo):
                log(f'[{i}/{len(todo)}] {res.get("error") or "ok"} ({time.time() - t0:.0f} s)')
    return results


def _run(job: tuple[Callable[[Any], dict[str, Any]], dict[str, Any]]) -> dict[str, Any]:
    fn, spec = job
    return fn(spec)


def in_fresh_process(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a new (spawned) process: one MuJoCo renderer per process under OSMesa, and a GL backend
    chosen before mujoco is imported there."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=mp.get_context('spawn')) as pool:
        return pool.submit(fn, *args).result()


def load_clip(path: str | Path, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """A clip written by this module: ``rgb (T, H, W, 3)``, ``tracks (T, n, 2)``, ``visible (T, n)`` and ``kind``;
    in clips written since they were added, also ``depth (T, H, W)`` metres, the intrinsics ``K``, each point's
    true ``body`` and the scene's ``moved_bodies`` and ``agent_bodies``. ``keys``: only these (those it has)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files if keys is None or k in keys}


def index_clips(folder: str | Path) -> list[Path]:
    return sorted(Path(folder).rglob('*.npz'))


__all__ = ['TRAIN_TASKS', 'SceneSpec', 'EpisodeClipSpec', 'build_trackdata', 'clip_from_truth', 'index_clips',
           'load_clip', 'make_episode_clips', 'make_scene_clip', 'plan_trackdata', 'procedural_texture',
           'in_fresh_process', 'random_scene', 'render_plan', 'render_scene', 'sample_queries']
