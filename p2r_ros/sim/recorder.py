"""Record Meta-World 3 episodes as rosbag2 MCAP bags (headless MuJoCo rendering).

One episode per process: under OSMesa only one renderer per process renders correctly, so
:func:`record_episode` is meant to run in a fresh worker (see :mod:`p2r_ros.sim.dataset`).
Object positions come from the episode seed; the env's reset randomness is frozen to that
sample, so an episode is reproducible from its spec.

Topics (stamped with simulation time):
``/camera/color/image_raw`` rgb8, ``/camera/depth/image_raw`` 32FC1 m (or 16UC1 mm),
``/camera/color/camera_info``, ``/camera/agent_mask`` mono8 (255 on the robot),
``/sim/reward`` Float32 and ``/sim/success`` Bool for every sim step, and
``/sim/object_points`` PointCloud2 (x, y, z float32, metres, camera optical frame) holding points
on the task's movable objects from the simulator state, for the oracle.

Ground truth for points (:mod:`p2r_ros.sim.truth` turns it into true tracks, visibility and
correspondences): ``/sim/segmentation`` 16UC1, the MuJoCo body under each pixel plus one (0 where
no geometry is hit), and ``/sim/body_poses`` PoseArray, the pose of every body in the world frame
(index = body id), both with every frame; ``/tf_static`` TFMessage, the camera's optical frame in
the world frame (``world`` -> ``<camera>_optical_frame``), once. The summary in the bag's metadata
names the bodies and says which are the agent's, which the task can move, and which moved.
"""

from __future__ import annotations

import ctypes.util
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SIM_VERSION = '2'
#: A task body that moved by more than this (any point of its geometry, metres) moved in the episode.
MOVED_BODY_M = 0.005


def configure_gl() -> str:
    """Pick a headless GL backend before mujoco is imported: OSMesa where present, else EGL."""
    if 'MUJOCO_GL' in os.environ:
        return os.environ['MUJOCO_GL']
    backend = 'osmesa' if ctypes.util.find_library('OSMesa') else 'egl'
    os.environ['MUJOCO_GL'] = backend
    os.environ.setdefault('PYOPENGL_PLATFORM', backend)
    return backend


@dataclass
class EpisodeSpec:
    """Everything that defines one recorded episode."""

    task: str
    out: str
    seed: int = 0
    mode: str = 'expert'
    params: dict[str, Any] = field(default_factory=dict)
    camera: str = 'corner3'
    width: int = 128
    height: int = 128
    stride: int = 1
    max_steps: int = 150
    depth_encoding: str = '32FC1'
    appearance: dict[str, Any] = field(default_factory=dict)
    role: str = 'rollout'
    #: Vertical field of view override, degrees (None keeps the camera's own), and whether to turn
    #: the camera, from where it stands, to look at the task object (a camera set up for the task).
    fovy: float | None = None
    aim_at_object: bool = False
    #: Write ``/camera/agent_mask`` (a demo by another embodiment, filmed by a plain camera, has none), and
    #: the colour frames as ``<out>.mp4`` too (a phone video of the same demo: RGB only).
    agent_mask: bool = True
    video: bool = False
    #: The simulator: ``metaworld`` (Meta-World 3) or ``kitchen`` (Franka Kitchen, :mod:`p2r_ros.sim.kitchen`).
    env: str = 'metaworld'


def _make_env(task: str, seed: int) -> Any:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[task](render_mode=None)
    env._partially_observable = False
    try:
        del env.sawyer_observation_space  # cached property: recompute with the goal observable
    except AttributeError:
        pass
    seed_env(env, seed)
    return env


def seed_env(env: Any, seed: int) -> None:
    """Set an environment of :func:`_make_env` to the episode of ``seed`` (its object and goal positions), as a
    new one of that seed would be (building one costs about 1.7 s, this nothing)."""
    rng = np.random.default_rng(seed)
    space = env._random_reset_space
    env._last_rand_vec = rng.uniform(space.low, space.high)
    env._freeze_rand_vec = True
    env._set_task_called = True
    env.seed(seed)


class MetaWorldEpisode:
    """What the recorder needs of a Meta-World episode (the interface :class:`p2r_ros.sim.kitchen.KitchenEpisode`
    has too): the model and data, the step length, the agent's and the task's bodies, the camera, the policy of a
    mode, a step, and the action that holds still."""

    def __init__(self, spec: EpisodeSpec) -> None:
        self.spec = spec
        self.env = _make_env(spec.task, spec.seed)
        self.obs, _ = self.env.reset()
        self.model, self.data, self.dt = self.env.model, self.env.data, float(self.env.dt)
        self.agent = agent_bodies(self.model)
        self.objects = object_bodies(self.model, self.agent)

    def camera(self) -> str:
        """The model camera to film with, aimed at the task object or with its field of view set if the spec says."""
        spec, model = self.spec, self.model
        if spec.aim_at_object or spec.fovy is not None:
            cam_id = model.camera(spec.camera).id
            if model.cam_bodyid[cam_id] != 0:
                raise ValueError(f'camera {spec.camera} moves with a body; aim_at_object and fovy need a fixed camera')
            if spec.aim_at_object:
                aim_camera(model, cam_id, np.asarray(self.env.obj_init_pos, np.float64), spec.fovy)
            else:
                model.cam_fovy[cam_id] = float(spec.fovy)
            import mujoco

            mujoco.mj_forward(model, self.data)
        return spec.camera

    def policy(self, mode: str, params: dict[str, Any], rng: np.random.Generator) -> Any:
        from p2r_ros.sim.policies import make_policy

        return make_policy(self.spec.task, mode, params, rng, self.env)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """``(observation, reward, success)`` after ``action``."""
        self.obs, reward, _, _, info = self.env.step(action)
        return self.obs, float(reward), bool(info['success'])

    @staticmethod
    def hold(action: np.ndarray) -> np.ndarray:
        """The action that holds the arm still (asked each step once the task is done), the gripper as ``action``,
        the last one before, had it."""
        out = np.zeros(4, np.float32)
        out[3] = action[3]
        return out

    def close(self) -> None:
        self.env.close()


def open_episode(spec: EpisodeSpec) -> Any:
    """The episode of ``spec`` in its simulator (:class:`MetaWorldEpisode`, or the kitchen's), reset to its seed."""
    if spec.env == 'metaworld':
        return MetaWorldEpisode(spec)
    if spec.env == 'kitchen':
        from p2r_ros.sim.kitchen import KitchenEpisode

        return KitchenEpisode(spec)
    raise ValueError(f'unknown simulator {spec.env!r}; choose metaworld or kitchen')


def _descendants(model: Any, roots: set[int]) -> set[int]:
    out = set(roots)
    changed = True
    while changed:
        changed = False
        for b in range(model.nbody):
            if b not in out and int(model.body_parentid[b]) in out:
                out.add(b)
                changed = True
    return out


def agent_bodies(model: Any) -> set[int]:
    """Bodies of the Sawyer robot: everything below its ``base`` (or ``right_arm_base_link``)."""
    names = {model.body(i).name: i for i in range(model.nbody)}
    roots = {names[n] for n in ('base', 'right_arm_base_link') if n in names}
    return _descendants(model, roots)


def object_bodies(model: Any, agent: set[int]) -> list[int]:
    """Movable task bodies: not the robot, not mocap, with a joint on themselves or an ancestor."""
    out = []
    for b in range(1, model.nbody):
        if b in agent or model.body_mocapid[b] >= 0:
            continue
        a, jointed = b, False
        while a > 0:
            if model.body_jntnum[a] > 0:
                jointed = True
                break
            a = int(model.body_parentid[a])
        if jointed and model.body_geomnum[b] > 0:
            out.append(b)
    return out


def _object_local_points(model: Any, bodies: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Geom ids and ``(g, 9, 3)`` local points (centre and 8 AABB corners) of visible object geoms."""
    geoms, pts = [], []
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) in bodies and model.geom_rgba[g, 3] > 0 and model.geom_group[g] < 3:
            c, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
            geoms.append(g)
            pts.append(np.vstack([c, c + signs * half]))
    return np.array(geoms, int), np.array(pts, np.float64).reshape(-1, 9, 3)


def aim_camera(model: Any, cam_id: int, target: np.ndarray, fovy: float | None) -> None:
    """Turn a world-fixed camera to look at ``target`` (world, m), keeping its position and up = +z."""
    import mujoco

    pos = model.cam_pos[cam_id].copy()
    z = pos - np.asarray(target, np.float64)  # MuJoCo cameras look along -z
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([x, y, z], axis=1).ravel())
    model.cam_quat[cam_id] = quat
    if fovy is not None:
        model.cam_fovy[cam_id] = float(fovy)


def _recolour(model: Any, bodies: set[int], rgb: Any, *, untextured: bool = False) -> None:
    """Give every geom of ``bodies`` (and its material) the colour ``rgb``; ``untextured`` drops the material's
    textures too (every texture role), leaving a plain surface."""
    rgb = np.asarray(rgb, np.float64)
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) in bodies:
            model.geom_rgba[g, :3] = rgb
            mid = int(model.geom_matid[g])
            if mid >= 0:
                model.mat_rgba[mid, :3] = rgb
                if untextured:
                    model.mat_texid[mid] = -1


def _apply_appearance(model: Any, appearance: dict[str, Any], objects: list[int], agent: list[int]) -> None:
    """Tier-C appearance gap: light intensity, object colour and table tint; tier E's embodiment gap: the
    agent's colour (``agent_rgb``), untextured, so that it looks unlike the rollouts' robot."""
    if not appearance:
        return
    if 'agent_rgb' in appearance:
        _recolour(model, set(agent), appearance['agent_rgb'], untextured=True)
    scale = float(appearance.get('light_scale', 1.0))
    model.light_diffuse[:] = np.clip(model.light_diffuse * scale, 0, 1)
    model.light_ambient[:] = np.clip(model.light_ambient * scale + float(appearance.get('ambient', 0.0)), 0, 1)
    if 'object_rgb' in appearance:
        _recolour(model, set(objects), appearance['object_rgb'])
    if 'table_rgb' in appearance:
        table = {model.body(i).name: i for i in range(model.nbody)}.get('tablelink')
        if table is not None:
            _recolour(model, {table}, appearance['table_rgb'])


class _VideoOut:
    """The colour frames as an mp4 file (OpenCV's mp4v codec), written as they are rendered."""

    def __init__(self, path: Path, fps: float) -> None:
        import cv2

        self.path, self.fps, self._cv2, self._writer = path, fps, cv2, None

    def write(self, rgb: np.ndarray) -> None:
        cv2 = self._cv2
        if self._writer is None:
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*'mp4v'), self.fps,
                                           (rgb.shape[1], rgb.shape[0]))
            if not self._writer.isOpened():
                raise RuntimeError(f'OpenCV cannot write the mp4 video {self.path}')
        self._writer.write(np.ascontiguousarray(rgb[..., ::-1]))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()


class Camera:
    """Renders RGB, metric depth and the agent mask of one MuJoCo camera, upright."""

    def __init__(self, model: Any, name: str, width: int, height: int, *, renderer: Any = None,
                 agent: set[int] | None = None) -> None:
        """``renderer``: a ``mujoco.Renderer`` of this size to share (several cameras of one scene, one renderer
        per process under OSMesa); by default the camera makes its own, closed with it. ``agent``: the robot's
        bodies (by default the Sawyer's, :func:`agent_bodies`)."""
        import mujoco

        self.mujoco = mujoco
        self.model = model
        self.name = name
        self.cam_id = model.camera(name).id
        self._owns_renderer = renderer is None
        self.renderer = renderer if renderer is not None else mujoco.Renderer(model, height, width)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self.renderer.scene.flags[flag] = 0
        self.option = mujoco.MjvOption()
        self.option.sitegroup[:] = 0
        self.width, self.height = width, height
        fovy = np.deg2rad(float(model.cam_fovy[self.cam_id]))
        f = 0.5 * height / np.tan(fovy / 2)
        self.K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)
        agent = agent_bodies(model) if agent is None else agent
        self.agent_geoms = np.array([int(model.geom_bodyid[g]) in agent for g in range(model.ngeom)], bool)
        self.flip = False

    def update_flip(self, data: Any) -> None:
        # Some Meta-World cameras are mounted upside-down: rotate their images by 180 degrees
        # (a physical camera rolled by 180 degrees, so the intrinsics stay valid).
        up = data.cam_xmat[self.cam_id].reshape(3, 3)[:, 1]
        self.flip = bool(up[2] < 0)

    def _orient(self, img: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(img[::-1, ::-1]) if self.flip else img

    def render(self, data: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``rgb (H, W, 3) uint8``, ``depth (H, W) float32`` m (NaN: no surface), ``agent mask (H, W) bool``
        and ``body ids (H, W) uint16``: the body under each pixel plus one, 0 where no geometry is hit."""
        r = self.renderer
        r.update_scene(data, camera=self.name, scene_option=self.option)
        rgb = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(data, camera=self.name, scene_option=self.option)
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        r.update_scene(data, camera=self.name, scene_option=self.option)
        seg = r.render()
        r.disable_segmentation_rendering()
        ids, types = seg[..., 0], seg[..., 1]
        is_geom = (types == int(self.mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        mask = np.zeros(ids.shape, bool)
        mask[is_geom] = self.agent_geoms[ids[is_geom]]
        bodies = np.zeros(ids.shape, np.uint16)
        bodies[is_geom] = self.model.geom_bodyid[ids[is_geom]] + 1
        far = float(self.model.vis.map.zfar * self.model.stat.extent)
        depth[~np.isfinite(depth) | (depth <= 0) | (depth >= 0.999 * far)] = np.nan  # no surface: no return
        return self._orient(rgb), self._orient(depth), self._orient(mask), self._orient(bodies)

    def pose_in_world(self, data: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(3,)`` position and ``(3, 3)`` rotation of the (oriented) image's optical frame in the world:
        ``world = R @ optical + position`` (the inverse of :meth:`to_camera_frame`)."""
        R = data.cam_xmat[self.cam_id].reshape(3, 3)
        axes = np.array([-1.0, 1.0, -1.0]) if self.flip else np.array([1.0, -1.0, -1.0])
        return data.cam_xpos[self.cam_id].copy(), R * axes[None, :]

    def to_camera_frame(self, data: Any, world: np.ndarray) -> np.ndarray:
        """``(n, 3)`` world points to the optical frame of the (oriented) image, metres."""
        pos = data.cam_xpos[self.cam_id]
        R = data.cam_xmat[self.cam_id].reshape(3, 3)
        p = (world - pos) @ R  # MuJoCo camera axes: x right, y up, looking along -z
        x, y, z = p[:, 0], -p[:, 1], -p[:, 2]
        if self.flip:
            x, y = -x, -y
        return np.stack([x, y, z], axis=1)

    def close(self) -> None:
        if self._owns_renderer:
            self.renderer.close()


def record_episode(spec: EpisodeSpec | dict[str, Any]) -> dict[str, Any]:
    """Simulate and write one episode bag to ``spec.out``; returns its summary."""
    if isinstance(spec, dict):
        spec = EpisodeSpec(**spec)
    configure_gl()
    from p2r_ros.io.bag import make_header, make_image_msg, open_writer, typestore

    params = dict(spec.params)
    if spec.mode == 'stop_short':
        params['k'] = max(1, _expert_success_step(spec) - int(params.get('margin', 4)))
    ep = open_episode(spec)
    obs = ep.obs
    rng = np.random.default_rng(spec.seed + 7919)
    policy = ep.policy(spec.mode, params, rng)
    model, data = ep.model, ep.data
    agent, objects = ep.agent, ep.objects
    _apply_appearance(model, spec.appearance, objects, agent)
    geoms, local = _object_local_points(model, objects)
    camera = ep.camera()
    cam = Camera(model, camera, spec.width, spec.height, agent=agent)
    cam.update_flip(data)
    ts = typestore()
    T = ts.types
    dt_ns = int(round(ep.dt * 1e9))
    t0 = 1_000_000_000
    frame_id = f'{spec.camera}_optical_frame'
    out = Path(spec.out)
    writer = open_writer(out)
    rewards: list[float] = []
    successes: list[bool] = []
    frames = 0
    with writer:
        c_rgb = writer.add_connection('/camera/color/image_raw', 'sensor_msgs/msg/Image', typestore=ts)
        c_depth = writer.add_connection('/camera/depth/image_raw', 'sensor_msgs/msg/Image', typestore=ts)
        c_info = writer.add_connection('/camera/color/camera_info', 'sensor_msgs/msg/CameraInfo', typestore=ts)
        c_mask = (writer.add_connection('/camera/agent_mask', 'sensor_msgs/msg/Image', typestore=ts)
                  if spec.agent_mask else None)
        video = _VideoOut(out.with_suffix('.mp4'), 1e9 / (dt_ns * spec.stride)) if spec.video else None
        c_rew = writer.add_connection('/sim/reward', 'std_msgs/msg/Float32', typestore=ts)
        c_succ = writer.add_connection('/sim/success', 'std_msgs/msg/Bool', typestore=ts)
        c_obj = writer.add_connection('/sim/object_points', 'sensor_msgs/msg/PointCloud2', typestore=ts)
        c_seg = writer.add_connection('/sim/segmentation', 'sensor_msgs/msg/Image', typestore=ts)
        c_poses = writer.add_connection('/sim/body_poses', 'geometry_msgs/msg/PoseArray', typestore=ts)
        c_tf = writer.add_connection('/tf_static', 'tf2_msgs/msg/TFMessage', typestore=ts)
        c_act = writer.add_connection(ACTION_TOPIC, ARRAY_TYPE, typestore=ts)
        c_obs = writer.add_connection(OBSERVATION_TOPIC, ARRAY_TYPE, typestore=ts)
        cam_pos, cam_rot = cam.pose_in_world(data)
        writer.write(c_tf, t0, ts.serialize_cdr(_tf_message(ts, t0, 'world', frame_id, cam_pos, cam_rot),
                                                'tf2_msgs/msg/TFMessage'))
        body_start = np.array(data.xpos), np.array(data.xmat).reshape(-1, 3, 3)
        body_motion = np.zeros(model.nbody)

        def write_frame(step: int) -> None:
            stamp = t0 + step * dt_ns
            rgb, depth, mask, bodies = cam.render(data)
            header = make_header(ts, stamp, frame_id)
            if video is not None:
                video.write(rgb)
            for conn, arr, enc in ((c_rgb, rgb, 'rgb8'), (c_depth, depth, spec.depth_encoding),
                                   (c_mask, mask, 'mono8'), (c_seg, bodies, '16UC1')):
                if conn is None:
                    continue
                msg = make_image_msg(ts, arr, enc, stamp, frame_id)
                writer.write(conn, stamp, ts.serialize_cdr(msg, msg.__msgtype__))
            writer.write(c_info, stamp, ts.serialize_cdr(camera_info_msg(ts, header, cam.K, spec.width, spec.height),
                                                         'sensor_msgs/msg/CameraInfo'))
            world = (np.einsum('gij,gkj->gki', data.geom_xmat[geoms].reshape(-1, 3, 3), local)
                     + data.geom_xpos[geoms][:, None, :]).reshape(-1, 3)
            pts = cam.to_camera_frame(data, world).astype('<f4')
            PF = T['sensor_msgs/msg/PointField']
            cloud = T['sensor_msgs/msg/PointCloud2'](
                header=header, height=1, width=len(pts),
                fields=[PF(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate('xyz')],
                is_bigendian=False, point_step=12, row_step=12 * len(pts),
                data=np.frombuffer(pts.tobytes(), np.uint8), is_dense=True)
            writer.write(c_obj, stamp, ts.serialize_cdr(cloud, 'sensor_msgs/msg/PointCloud2'))
            writer.write(c_poses, stamp, ts.serialize_cdr(_pose_array(ts, make_header(ts, stamp, 'world'), data),
                                                          'geometry_msgs/msg/PoseArray'))
            body_motion[:] = np.maximum(body_motion, _body_displacement(model, data, *body_start))

        def write_array(conn: Any, stamp: int, values: Any, label: str) -> None:
            writer.write(conn, stamp, ts.serialize_cdr(array_msg(ts, values, label), ARRAY_TYPE))

        write_frame(0)
        frames += 1
        held: np.ndarray | None = None
        for step in range(1, spec.max_steps + 1):
            action = policy(obs, step - 1)
            if held is not None:
                action = ep.hold(held)  # the task is done: hold still so the scene stays at the goal
            # What behaviour cloning learns from: the observation the action was chosen on, and the action
            # applied, both stamped at the state they belong to (the step before the transition).
            write_array(c_obs, t0 + (step - 1) * dt_ns, obs, 'observation')
            write_array(c_act, t0 + (step - 1) * dt_ns, action, 'action')
            obs, reward, success = ep.step(action)
            stamp = t0 + step * dt_ns
            rewards.append(reward)
            successes.append(success)
            if success and held is None:
                held = action
            writer.write(c_rew, stamp, ts.serialize_cdr(T['std_msgs/msg/Float32'](data=float(reward)),
                                                        'std_msgs/msg/Float32'))
            writer.write(c_succ, stamp, ts.serialize_cdr(T['std_msgs/msg/Bool'](data=success),
                                                         'std_msgs/msg/Bool'))
            if step % spec.stride == 0 or step == spec.max_steps:
                write_frame(step)
                frames += 1
        write_array(c_obs, t0 + spec.max_steps * dt_ns, obs, 'observation')  # the last state, with no action
        if video is not None:
            video.close()
        summary = {
            'env': spec.env, 'task': spec.task, 'mode': spec.mode, 'params': params, 'seed': spec.seed, 'camera': spec.camera,
            'width': spec.width, 'height': spec.height, 'stride': spec.stride, 'max_steps': spec.max_steps,
            'depth_encoding': spec.depth_encoding, 'appearance': spec.appearance, 'role': spec.role,
            'success': bool(successes[-1]), 'ever_success': bool(any(successes)),
            'env_return': float(np.mean(rewards)), 'frames': frames, 'sim_version': SIM_VERSION,
            'observation_dim': int(np.asarray(obs).size), 'action_dim': int(np.asarray(action).size),
            'hard': spec.mode in ('offset_target', 'stop_short', 'wrong_way'),
            'fovy': spec.fovy, 'aim_at_object': spec.aim_at_object, 'agent_mask': spec.agent_mask,
            'video': str(out.with_suffix('.mp4')) if spec.video else None,
            'bodies': [model.body(b).name for b in range(model.nbody)],
            'agent_bodies': sorted(int(b) for b in agent), 'task_bodies': [int(b) for b in objects],
            'moved_bodies': [int(b) for b in objects if body_motion[b] > MOVED_BODY_M],
            'body_motion_m': {str(b): round(float(body_motion[b]), 5) for b in objects},
        }
        writer.set_custom_data('p2r_sim', json.dumps(summary))
    cam.close()
    ep.close()
    summary['path'] = str(out)
    return summary


#: Per sim step, what behaviour cloning needs (std_msgs/Float32MultiArray, one dimension): the action applied and
#: the low-dimensional observation it was chosen on, stamped at the step's state; one more observation at the end.
ACTION_TOPIC = '/sim/action'
OBSERVATION_TOPIC = '/sim/observation'
ARRAY_TYPE = 'std_msgs/msg/Float32MultiArray'


def array_msg(ts: Any, values: Any, label: str) -> Any:
    """A std_msgs/Float32MultiArray of the flat ``values``, its one dimension named ``label``."""
    T = ts.types
    data = np.asarray(values, dtype=np.float32).ravel()
    dim = T['std_msgs/msg/MultiArrayDimension'](label=label, size=len(data), stride=len(data))
    return T[ARRAY_TYPE](layout=T['std_msgs/msg/MultiArrayLayout'](dim=[dim], data_offset=0), data=data)


def camera_info_msg(ts: Any, header: Any, K: np.ndarray, width: int, height: int) -> Any:
    """A sensor_msgs/CameraInfo of an undistorted pinhole camera of intrinsics ``K``."""
    T = ts.types
    return T['sensor_msgs/msg/CameraInfo'](
        header=header, height=height, width=width, distortion_model='plumb_bob', d=np.zeros(5), k=K.ravel(),
        r=np.eye(3).ravel(), p=np.hstack([K, np.zeros((3, 1))]).ravel(), binning_x=0, binning_y=0,
        roi=T['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def _pose_array(ts: Any, header: Any, data: Any) -> Any:
    """Every body's pose in the world frame (index = body id; MuJoCo quaternions are w, x, y, z)."""
    T = ts.types
    Pose, Point, Quat = T['geometry_msgs/msg/Pose'], T['geometry_msgs/msg/Point'], T['geometry_msgs/msg/Quaternion']
    poses = [Pose(position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                  orientation=Quat(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
             for p, q in zip(data.xpos, data.xquat)]
    return T['geometry_msgs/msg/PoseArray'](header=header, poses=poses)


def _tf_message(ts: Any, stamp_ns: int, parent: str, child: str, position: np.ndarray, rotation: np.ndarray) -> Any:
    """A tf2_msgs/TFMessage with one transform: ``child`` in ``parent`` (``parent = R @ child + t``)."""
    import mujoco

    from p2r_ros.io.bag import make_header

    T = ts.types
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rotation, np.float64).ravel())
    tf = T['geometry_msgs/msg/Transform'](
        translation=T['geometry_msgs/msg/Vector3'](x=float(position[0]), y=float(position[1]), z=float(position[2])),
        rotation=T['geometry_msgs/msg/Quaternion'](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
    stamped = T['geometry_msgs/msg/TransformStamped'](header=make_header(ts, stamp_ns, parent), child_frame_id=child,
                                                      transform=tf)
    return T['tf2_msgs/msg/TFMessage'](transforms=[stamped])


def _body_displacement(model: Any, data: Any, pos0: np.ndarray, rot0: np.ndarray) -> np.ndarray:
    """``(nbody,)`` metres: the largest displacement of a corner of each body's geometry box since
    the poses ``pos0 (nbody, 3)``, ``rot0 (nbody, 3, 3)``."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    out = np.zeros(model.nbody)
    rot = np.array(data.xmat).reshape(-1, 3, 3)
    for b in range(model.nbody):
        g0, n = int(model.body_geomadr[b]), int(model.body_geomnum[b])
        if n == 0:
            continue
        # corners of a cube around each geom's bounding sphere, in the body frame
        local = (model.geom_pos[g0:g0 + n, None, :]
                 + corners[None] * model.geom_rbound[g0:g0 + n, None, None]).reshape(-1, 3)
        now = local @ rot[b].T + data.xpos[b]
        then = local @ rot0[b].T + pos0[b]
        out[b] = float(np.linalg.norm(now - then, axis=1).max())
    return out


def _expert_success_step(spec: EpisodeSpec) -> int:
    """First step at which the plain expert succeeds on this spec's scene (no rendering)."""
    ep = open_episode(spec)
    try:
        expert = ep.policy('expert', {}, np.random.default_rng(0))
        obs = ep.obs
        for step in range(1, spec.max_steps + 1):
            obs, _, success = ep.step(expert(obs, step - 1))
            if success:
                return step
        return spec.max_steps
    finally:
        ep.close()
