"""Multi-view RGB-D recordings: one Meta-World scene filmed by several calibrated cameras at once.

This is the training data of the ``descriptors`` matcher (``p2r-train descriptors``): the cameras see
the same scene at the same instant, so depth, intrinsics and the cameras' poses give every pixel its
true counterpart in each other view (:func:`p2r_ros.core.views.correspondence`). A robot cell with
several calibrated RGB-D cameras records the same thing, so a user can train on their own bags.

One bag per episode. For each camera ``C`` (frame id ``C_optical_frame``):
``/C/color/image_raw`` rgb8, ``/C/depth/image_raw`` 16UC1 mm, ``/C/color/camera_info``, all with the
same stamps; ``/tf_static`` holds every camera's optical frame in ``world``. The bag's metadata
(``p2r_multiview``) lists the cameras. The cameras are Meta-World's fixed ones, each moved by up to
``jitter_m`` and turned by up to ``jitter_deg`` (drawn per episode from its seed), so that a network
trained on them does not learn a handful of viewpoints by heart.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from p2r_ros.sim.recorder import Camera, _make_env, _tf_message, camera_info_msg, configure_gl

#: Meta-World's cameras that stand still in the world (``behindGripper`` and ``gripperPOV`` ride the arm).
FIXED_CAMERAS = ('corner', 'corner2', 'corner3', 'corner4', 'topview')
#: Meta-World tasks for training descriptors: eleven of the tasks allowed to reach a model
#: (:data:`p2r_ros.sim.trackdata.TRAIN_TASKS`; none of the benchmark's six, nor of the held-out tasks).
TRAIN_TASKS = ('door-lock-v3', 'door-unlock-v3', 'window-close-v3', 'faucet-close-v3', 'handle-press-side-v3',
               'plate-slide-back-v3', 'coffee-button-v3', 'handle-press-v3', 'lever-pull-v3', 'push-v3',
               'dial-turn-v3')


@dataclass
class MultiViewSpec:
    """One multi-view episode: an expert (with action noise ``noise``) filmed by ``cameras``."""

    task: str
    out: str
    seed: int = 0
    cameras: tuple[str, ...] = FIXED_CAMERAS
    jitter_m: float = 0.08
    jitter_deg: float = 8.0
    size: int = 128
    stride: int = 8
    max_steps: int = 150
    noise: float = 0.3
    params: dict[str, Any] = field(default_factory=dict)


def camera_topics(camera: str) -> dict[str, str]:
    """The colour, depth and camera_info topics of ``camera`` in a multi-view bag."""
    return {'color': f'/{camera}/color/image_raw', 'depth': f'/{camera}/depth/image_raw',
            'camera_info': f'/{camera}/color/camera_info'}


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation about a random axis by up to ``max_deg`` degrees (Rodrigues)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.deg2rad(rng.uniform(0.0, max_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)


def jitter_cameras(model: Any, cameras: tuple[str, ...], rng: np.random.Generator, jitter_m: float,
                   jitter_deg: float) -> None:
    """Move each fixed camera by up to ``jitter_m`` (uniform in a ball) and turn it by up to ``jitter_deg``."""
    import mujoco

    for name in cameras:
        cam = model.camera(name).id
        if model.cam_bodyid[cam] != 0:
            raise ValueError(f'camera {name} rides a body; a multi-view recording needs fixed cameras')
        d = rng.normal(size=3)
        model.cam_pos[cam] += d / np.linalg.norm(d) * jitter_m * rng.uniform(0, 1) ** (1 / 3)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.cam_quat[cam])
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, (_small_rotation(rng, jitter_deg) @ rot.reshape(3, 3)).ravel())
        model.cam_quat[cam] = quat


def record_multiview(spec: MultiViewSpec | dict[str, Any]) -> dict[str, Any]:
    """Simulate one episode and write every ``stride``-th step from every camera to the bag ``spec.out``."""
    if isinstance(spec, dict):
        spec = MultiViewSpec(**spec)
    configure_gl()
    import mujoco

    from p2r_ros.io.bag import make_header, make_image_msg, open_writer, typestore
    from p2r_ros.sim.policies import make_policy

    env = _make_env(spec.task, spec.seed)
    obs, _ = env.reset()
    rng = np.random.default_rng(spec.seed + 104_729)
    params = {'sigma': spec.noise, **spec.params} if spec.noise > 0 else dict(spec.params)
    policy = make_policy(spec.task, 'noisy' if spec.noise > 0 else 'expert', params, rng, env)
    model, data = env.model, env.data
    jitter_cameras(model, spec.cameras, rng, spec.jitter_m, spec.jitter_deg)
    mujoco.mj_forward(model, data)
    renderer = mujoco.Renderer(model, spec.size, spec.size)
    cams = [Camera(model, name, spec.size, spec.size, renderer=renderer) for name in spec.cameras]
    for cam in cams:
        cam.update_flip(data)
    ts = typestore()
    T = ts.types
    dt_ns = int(round(env.dt * 1e9))
    t0 = 1_000_000_000
    out = Path(spec.out)
    frames = 0
    try:
        with open_writer(out) as writer:
            conns = {}
            for cam in cams:
                topics = camera_topics(cam.name)
                conns[cam.name] = (
                    writer.add_connection(topics['color'], 'sensor_msgs/msg/Image', typestore=ts),
                    writer.add_connection(topics['depth'], 'sensor_msgs/msg/Image', typestore=ts),
                    writer.add_connection(topics['camera_info'], 'sensor_msgs/msg/CameraInfo', typestore=ts))
            c_tf = writer.add_connection('/tf_static', 'tf2_msgs/msg/TFMessage', typestore=ts)
            transforms = []
            for cam in cams:
                pos, rot = cam.pose_in_world(data)
                transforms += _tf_message(ts, t0, 'world', f'{cam.name}_optical_frame', pos, rot).transforms
            writer.write(c_tf, t0, ts.serialize_cdr(T['tf2_msgs/msg/TFMessage'](transforms=transforms),
                                                    'tf2_msgs/msg/TFMessage'))

            def write_frame(step: int) -> None:
                stamp = t0 + step * dt_ns
                for cam in cams:
                    frame_id = f'{cam.name}_optical_frame'
                    rgb, depth, _, _ = cam.render(data)
                    c_rgb, c_depth, c_info = conns[cam.name]
                    for conn, arr, enc in ((c_rgb, rgb, 'rgb8'), (c_depth, depth, '16UC1')):
                        msg = make_image_msg(ts, arr, enc, stamp, frame_id)
                        writer.write(conn, stamp, ts.serialize_cdr(msg, msg.__msgtype__))
                    info = camera_info_msg(ts, make_header(ts, stamp, frame_id), cam.K, spec.size, spec.size)
                    writer.write(c_info, stamp, ts.serialize_cdr(info, 'sensor_msgs/msg/CameraInfo'))

            for step in range(spec.max_steps + 1):
                if step:
                    obs, _, _, _, _ = env.step(policy(obs, step - 1))
                if step % spec.stride == 0:
                    write_frame(step)
                    frames += 1
            summary = {**asdict(spec), 'cameras': list(spec.cameras), 'frames': frames}
            writer.set_custom_data('p2r_multiview', json.dumps(summary))
    finally:
        for cam in cams:
            cam.close()
        renderer.close()
        env.close()
    return summary


def plan_multiview(tasks: tuple[str, ...] | list[str], episodes: int, out: str | Path, *, seed: int = 0,
                   **kwargs: Any) -> list[MultiViewSpec]:
    """``episodes`` multi-view episodes of each task, at ``OUT/<task>/mv_000``, ...; deterministic."""
    out = Path(out)
    return [MultiViewSpec(task=task, out=str(out / task / f'mv_{i:03d}'), seed=seed + 1000 * ti + i, **kwargs)
            for ti, task in enumerate(tasks) for i in range(episodes)]


def build_multiview(specs: list[MultiViewSpec], *, workers: int = 2) -> list[dict[str, Any]]:
    """Record the specs not yet on disk, each in a fresh process (one renderer per process under OSMesa)."""
    import multiprocessing as mp

    todo = [asdict(s) for s in specs if not (Path(s.out) / 'metadata.yaml').is_file()]
    ctx = mp.get_context('spawn')
    with ctx.Pool(max(1, workers), maxtasksperchild=1) as pool:
        return list(pool.imap_unordered(_record, todo))


def _record(spec: dict[str, Any]) -> dict[str, Any]:
    try:
        return record_multiview(spec)
    except Exception as err:  # reported per episode; the rest go on
        return {'out': spec['out'], 'error': f'{type(err).__name__}: {err}'}
