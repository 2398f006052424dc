"""Franka Kitchen (gymnasium-robotics' ``FrankaKitchen-v1``, MuJoCo) and scripted experts for it.

The environment has no expert of its own. Ours move the Franka's end effector through per-task waypoints with
a Cartesian controller: the end effector's position error (with a small integral term, which takes up the sag
of the position-controlled joints) and its orientation error to the start pose, through the damped
pseudo-inverse of the site Jacobian (MuJoCo's ``mj_jacSite``) to joint velocities, which are the environment's
actions (normalized by its actuator range).

Experts (:data:`EXPERTS`): a handle puller (:func:`handle_expert`: approach the handle along the front's normal,
grasp it, move it along its joint, and take it again where it slips) for the microwave and the slide cabinet;
phased motions (:func:`phased_expert`) that push the light switch's lever round its axis, grasp a burner knob's
ridge and turn the wrist (bottom and top burner), and carry the kettle by its handle to the back burner. The
hinge cabinet has none: the lowest end of its handle is out of the arm's reach (see
docs/benchmark_findings.md). :class:`KitchenEpisode` is the recorder's view of an episode
(``p2r-sim record --env kitchen``), with the same bag contract as Meta-World's.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

#: Our task names -> FrankaKitchen-v1's.
KITCHEN_TASKS = {'microwave': 'microwave', 'slide-cabinet': 'slide cabinet', 'hinge-cabinet': 'hinge cabinet',
                 'kettle': 'kettle', 'light-switch': 'light switch', 'bottom-burner': 'bottom burner',
                 'top-burner': 'top burner'}
MAX_STEPS = 280  # the environment's own episode length


def make_kitchen_env(task: str, max_steps: int = MAX_STEPS) -> Any:
    """``FrankaKitchen-v1`` with ``task`` the only one to complete (our name; :data:`KITCHEN_TASKS`); it runs its
    ``max_steps`` whether the task is done or not."""
    if task not in KITCHEN_TASKS:
        msg = f'unknown Franka Kitchen task {task!r}; choose from {", ".join(KITCHEN_TASKS)}'
        raise ValueError(msg)
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make('FrankaKitchen-v1', tasks_to_complete=[KITCHEN_TASKS[task]], max_episode_steps=max_steps,
                    terminate_on_tasks_completed=False, remove_task_when_completed=False)


def goal_distance(data: Any, task: str) -> float:
    """How far the task's joints are from their goal (the norm the environment tests, without its sensor noise)."""
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    name = KITCHEN_TASKS[task]
    return float(np.linalg.norm(data.qpos[OBS_ELEMENT_INDICES[name]] - OBS_ELEMENT_GOALS[name]))


def task_done(data: Any, task: str) -> bool:
    """The environment's completion test: the task's joints within its threshold of their goal."""
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH

    return goal_distance(data, task) < BONUS_THRESH


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class CartesianController:
    """End-effector position (and fixed orientation) control of the Franka through its Jacobian."""

    def __init__(self, env: Any, *, gain: float = 4.0, integral_gain: float = 6.0, max_speed: float = 0.5,
                 damping: float = 1e-2, rotation_weight: float = 1.0, target_offset: Any = (0.0, 0.0, 0.0)) -> None:
        import mujoco

        self._mujoco = mujoco
        self.robot = env.unwrapped.robot_env
        self.model, self.data = self.robot.model, self.robot.data
        self.site = self.model.site('end_effector').id
        # The orientation to hold: the end effector's at the environment's home pose (not at a start a seed moved).
        home = mujoco.MjData(self.model)
        home.qpos[:] = self.robot.init_qpos
        mujoco.mj_kinematics(self.model, home)
        self.R0 = home.site_xmat[self.site].reshape(3, 3).copy()
        self.R_target = self.R0.copy()
        self.gain, self.integral_gain, self.max_speed, self.damping = gain, integral_gain, max_speed, damping
        #: How much the orientation counts against the position (below 1, the wrist gives way to reach further).
        self.rotation_weight = float(rotation_weight)
        #: Added to every target (m): an expert that aims beside its object (a near miss).
        self.target_offset = np.asarray(target_offset, float)
        self._integral = np.zeros(3)

    def turn_about(self, axis: np.ndarray, angle: float) -> None:
        """Make the orientation to hold the start one turned by ``angle`` rad about the world ``axis``."""
        a = np.asarray(axis, float) / np.linalg.norm(axis)
        K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        self.R_target = (np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K) @ self.R0

    @property
    def position(self) -> np.ndarray:
        return self.data.site_xpos[self.site].copy()

    def _rotation_error(self) -> np.ndarray:
        """The rotation vector that takes the end effector's orientation to the one to hold (world frame)."""
        q = np.zeros(4)
        self._mujoco.mju_mat2Quat(q, (self.R_target @ self.data.site_xmat[self.site].reshape(3, 3).T).ravel())
        return 2.0 * (q[1:] if q[0] >= 0 else -q[1:])

    def action(self, target: np.ndarray, grip: float) -> np.ndarray:
        """The action (9 normalized joint velocities) that moves the end effector toward ``target`` (world, m),
        with the fingers opening (``grip`` > 0) or closing (< 0)."""
        err = np.asarray(target, float) + self.target_offset - self.position
        self._integral = np.clip(self._integral + err * self.robot.dt, -0.05, 0.05)
        v = self.gain * err + self.integral_gain * self._integral
        speed = np.linalg.norm(v)
        if speed > self.max_speed:
            v *= self.max_speed / speed
        jp = np.zeros((3, self.model.nv))
        jr = np.zeros((3, self.model.nv))
        self._mujoco.mj_jacSite(self.model, self.data, jp, jr, self.site)
        w = self.rotation_weight
        J = np.vstack([jp[:, :7], w * jr[:, :7]])
        twist = np.concatenate([v, w * 2.0 * self._rotation_error()])
        qd = J.T @ np.linalg.solve(J @ J.T + self.damping * np.eye(6), twist)
        out = np.zeros(9)
        out[:7] = qd / self.robot.act_rng[:7]
        out[7:] = grip
        return np.clip(out, -1.0, 1.0)


def handle_expert(ctl: CartesianController, site: str, pull: Callable[[Any, np.ndarray], np.ndarray],
                  front: Callable[[Any], np.ndarray]) -> Callable[[Any, int], np.ndarray]:
    """A policy ``(obs, step) -> action`` that takes the handle at ``site`` and moves it: approach along
    ``front(data)`` (the unit vector from the handle toward where the gripper comes from), close the fingers on it,
    then follow ``pull(data, handle)`` (where the handle should go next); where it slips, take it again."""
    data = ctl.data
    state = {'phase': 'approach', 'since': 0}

    def policy(_obs: Any, step: int) -> np.ndarray:
        handle = data.site(site).xpos.copy()
        ee, phase, since = ctl.position, state['phase'], state['since']
        nxt = phase
        if phase == 'approach':
            target, grip = handle + 0.08 * front(data), 1.0
            if np.linalg.norm(ee - target) < 0.03 or step - since > 40:
                nxt = 'insert'
        elif phase == 'insert':
            target, grip = handle, 1.0
            if np.linalg.norm(ee - target) < 0.015 or step - since > 25:
                nxt = 'grasp'
        elif phase == 'grasp':
            target, grip = handle, -1.0
            if step - since > 8:
                nxt = 'pull'
        else:
            target, grip = pull(data, handle), -1.0
            if np.linalg.norm(ee - handle) > 0.05:
                nxt = 'approach'
        if nxt != phase:
            state['phase'], state['since'] = nxt, step
        return ctl.action(target, grip)

    return policy


_TOWARD_ROBOT = np.array([0.0, -1.0, 0.0])  # the fronts face the robot (-y) when closed


def _door(hinge_body: str, qpos: int, step: float) -> tuple[Callable, Callable]:
    """``pull`` and ``front`` for a door on a vertical hinge: the handle ``step`` rad further round the hinge, and
    the door's front as it turns."""
    def pull(data: Any, handle: np.ndarray) -> np.ndarray:
        hinge = data.body(hinge_body).xpos
        return hinge + _rz(step) @ (handle - hinge)

    def front(data: Any) -> np.ndarray:
        return _rz(float(data.qpos[qpos])) @ _TOWARD_ROBOT

    return pull, front


def microwave_expert(ctl: CartesianController) -> Callable[[Any, int], np.ndarray]:
    """Open the microwave: its door turns about a vertical hinge (joint ``microwave``, to -0.75 rad)."""
    return handle_expert(ctl, 'microhandle_site', *_door('microdoorroot', 22, -0.12))


def slide_cabinet_expert(ctl: CartesianController) -> Callable[[Any, int], np.ndarray]:
    """Open the slide cabinet: its door slides along +x (joint ``slide_cabinet``, to 0.37 m)."""
    return handle_expert(ctl, 'slide_site', lambda data, h: h + np.array([0.08, 0.0, 0.0]), lambda data: _TOWARD_ROBOT)


#: A phase of a scripted motion: ``target(data)`` (world, m), the grip (> 0 open, < 0 closed), and
#: ``until(ee, target, steps)``, true when the next phase begins (``steps`` in this one); the last phase lasts.
Phase = tuple[Callable[[Any], np.ndarray], float, Callable[[np.ndarray, np.ndarray, int], bool]]


def _near(tol: float, most_steps: int) -> Callable[[np.ndarray, np.ndarray, int], bool]:
    """Done when the end effector is within ``tol`` m of the target, or after ``most_steps`` steps."""
    return lambda ee, target, steps: bool(np.linalg.norm(ee - target) < tol or steps >= most_steps)


def _after(n: int) -> Callable[[np.ndarray, np.ndarray, int], bool]:
    return lambda ee, target, steps: steps >= n


def phased_expert(ctl: CartesianController, phases: list[Phase],
                  each_step: Callable[[int, int], None] | None = None) -> Callable[[Any, int], np.ndarray]:
    """A policy ``(obs, step) -> action`` that runs ``phases`` in order; ``each_step(phase, steps)`` runs before
    each action (to turn the wrist, say)."""
    state = {'phase': 0, 'steps': 0}

    def policy(_obs: Any, step: int) -> np.ndarray:
        i = state['phase']
        target_of, grip, until = phases[i]
        target = target_of(ctl.data)
        if i < len(phases) - 1 and until(ctl.position, target, state['steps']):
            state['phase'], state['steps'] = i + 1, 0
            i = i + 1
            target_of, grip, _ = phases[i]
            target = target_of(ctl.data)
        if each_step is not None:
            each_step(i, state['steps'])
        state['steps'] += 1
        return ctl.action(target, grip)

    return policy


def light_switch_expert(ctl: CartesianController) -> Callable[[Any, int], np.ndarray]:
    """Turn the light on: the switch's lever turns about a vertical axis (joint ``light_switch``, to -0.69 rad); the
    closed fingers push its tip from the side it turns away from, round the axis."""
    beside = lambda d: d.site('light_site').xpos + np.array([0.06, -0.01, 0.0])  # noqa: E731

    def round_the_axis(d: Any) -> np.ndarray:
        axis = d.body('lightswitchroot').xpos
        return axis + _rz(-0.3) @ (beside(d) - axis)

    return phased_expert(ctl, [(lambda d: beside(d) + np.array([0.0, -0.08, 0.0]), -1.0, _near(0.02, 40)),
                               (beside, -1.0, _near(0.012, 60)),
                               (round_the_axis, -1.0, _after(0))])


#: How far the wrist turns a knob at most (rad; its goal is about 0.9, and the grip slips a little).
KNOB_TURN_RAD = 1.2
#: The knob expert stops turning once its knob is this near its goal (rad).
KNOB_WITHIN_RAD = 0.05


def knob_expert(ctl: CartesianController, site: str, task: str,
                holds_itself: bool = False) -> Callable[[Any, int], np.ndarray]:
    """Turn a burner on: grasp its knob's ridge (the knob at ``site``; its joint turns to about -0.9 rad about the
    knob's axis, which points at the robot) and turn the wrist about that axis until the knob is at its goal, and
    further wherever it slips back. ``holds_itself``: so it holds the knob once the task is done (the recorder goes
    on asking it; for a knob at the arm's reach, where a new controller lets the arm sag and the knob slip)."""
    knob = lambda d: d.site(site).xpos.copy()  # noqa: E731
    front = np.array([0.0, -0.1, 0.0])
    on_ridge = np.array([0.0, -0.03, 0.0])
    last = 3
    turned = {'rad': 0.0}

    def turn(phase: int, steps: int) -> None:
        if phase == last and goal_distance(ctl.data, task) > KNOB_WITHIN_RAD:
            turned['rad'] = min(KNOB_TURN_RAD, turned['rad'] + 0.05)
            ctl.turn_about([0.0, 1.0, 0.0], turned['rad'])

    policy = phased_expert(ctl, [(lambda d: knob(d) + front, 1.0, _near(0.02, 50)),
                                 (lambda d: knob(d) + on_ridge, 1.0, _near(0.01, 60)),
                                 (lambda d: knob(d) + on_ridge, -1.0, _after(8)),
                                 (lambda d: knob(d) + on_ridge, -1.0, _after(0))], each_step=turn)
    policy.holds_itself = holds_itself  # type: ignore[attr-defined]
    return policy


def bottom_burner_expert(ctl: CartesianController) -> Callable[[Any, int], np.ndarray]:
    """The bottom burner's knob (``knob2_site``, joint ``knob_Joint_2``, to -0.88 rad)."""
    return knob_expert(ctl, 'knob2_site', 'bottom-burner')


def top_burner_expert(ctl: CartesianController) -> Callable[[Any, int], np.ndarray]:
    """The top burner's knob (``knob4_site``, joint ``knob_Joint_4``, to -0.92 rad)."""
    return knob_expert(ctl, 'knob4_site', 'top-burner', holds_itself=True)


def kettle_expert(ctl: CartesianController) -> Callable[[Any, int], np.ndarray]:
    """Move the kettle to the back burner (its free joint's position, to y 0.75 m): with the wrist turned a quarter
    round (the fingers closing across the handle's bar), take the handle from the front, lift it a little and carry
    it back."""
    ctl.turn_about([0.0, 1.0, 0.0], np.pi / 2)
    handle = lambda d: d.site('kettle_site').xpos.copy()  # noqa: E731
    lift = np.array([0.0, 0.0, 0.02])

    def carry(d: Any) -> np.ndarray:
        h = handle(d)
        return np.array([h[0], min(0.75, h[1] + 0.06), h[2]]) + lift

    return phased_expert(ctl, [(lambda d: handle(d) + np.array([0.0, -0.12, 0.0]), 1.0, _near(0.02, 50)),
                               (handle, 1.0, _near(0.01, 30)),
                               (handle, -1.0, _after(10)),
                               (carry, -1.0, _after(0))])


EXPERTS: dict[str, Callable[[CartesianController], Callable[[Any, int], np.ndarray]]] = {
    'microwave': microwave_expert, 'slide-cabinet': slide_cabinet_expert, 'light-switch': light_switch_expert,
    'bottom-burner': bottom_burner_expert, 'top-burner': top_burner_expert, 'kettle': kettle_expert}


def require_expert(task: str) -> None:
    """Raise a ValueError naming the tasks that have one unless ``task`` has a scripted expert."""
    if task not in EXPERTS:
        msg = f'no scripted expert for the kitchen task {task!r} yet; there is one for: {", ".join(EXPERTS)}'
        raise ValueError(msg)


def make_expert(task: str, env: Any, **controller: Any) -> Callable[[Any, int], np.ndarray]:
    """The scripted expert of ``task`` for ``env`` (after its reset); ``controller``: the
    :class:`CartesianController`'s settings (``target_offset``, say)."""
    require_expert(task)
    policy = EXPERTS[task](CartesianController(env, **controller))
    policy.holds_itself = getattr(policy, 'holds_itself', False)  # type: ignore[attr-defined]
    return policy


#: How far a seed moves the start (FrankaKitchen-v1's own reset varies only its sensor noise): the arm's joints
#: (rad) and the kettle's position on its burner (m).
START_JOINT_RAD = 0.08
START_KETTLE_M = 0.02
#: Once the task is done, the recorder's episode goes on to within this distance of the goal before it holds.
HOLD_INSIDE = 0.15
#: Physics steps (2 ms each) that let the moved start come to rest before the episode begins.
SETTLE_STEPS = 250


def reset_kitchen(env: Any, seed: int) -> Any:
    """Reset ``env`` from ``seed``, with the arm's joints and the kettle moved by the seed (see
    :data:`START_JOINT_RAD`); returns the observation of the moved start."""
    env.reset(seed=seed)
    robot = env.unwrapped.robot_env
    rng = np.random.default_rng([seed, 7])
    qpos = robot.data.qpos.copy()
    qpos[:7] += rng.uniform(-START_JOINT_RAD, START_JOINT_RAD, 7)
    lo, hi = robot.model.jnt_range[:7].T
    qpos[:7] = np.clip(qpos[:7], lo + 1e-3, hi - 1e-3)
    kettle = robot.model.jnt_qposadr[robot.model.joint('kettle').id]
    qpos[kettle:kettle + 2] += rng.uniform(-START_KETTLE_M, START_KETTLE_M, 2)
    robot.set_state(qpos, np.zeros_like(robot.data.qvel))
    # Let the moved kettle come to rest (its settling would count as a motion), the arm held where it is.
    import mujoco

    robot.data.ctrl[:9] = qpos[:9]
    for _ in range(SETTLE_STEPS):
        mujoco.mj_step(robot.model, robot.data)
    # The robot's next position targets start from its last observed joints: observe the moved start.
    return env.unwrapped._get_obs(robot._get_obs())


def run_expert(task: str, seed: int, max_steps: int = MAX_STEPS) -> tuple[bool, int]:
    """``(completed, steps)`` of the expert on ``task`` from ``seed`` (the environment's own completion test)."""
    env = make_kitchen_env(task, max_steps)
    try:
        obs = reset_kitchen(env, seed)
        policy = make_expert(task, env)
        data = env.unwrapped.robot_env.data
        for step in range(max_steps):
            obs, *_ = env.step(policy(obs, step))
            if task_done(data, task):
                return True, step + 1
        return False, max_steps
    finally:
        env.close()


#: The recorder's kitchen cameras (``p2r-sim record --env kitchen --camera NAME``): where each stands (world, m).
#: Each is put in the model's ``left_cap`` camera and turned to look at the scene's middle, or at the task's object
#: with ``aim_at_object``.
CAMERAS = {'front': (-0.2, -1.0, 2.7), 'left': (-1.3, -0.4, 2.6), 'right': (0.7, -0.6, 2.6)}
SCENE_MIDDLE = (-0.3, 0.5, 2.1)
CAMERA_FOVY = 45.0
#: The site of each task's object (what ``aim_at_object`` looks at).
TASK_SITES = {'microwave': 'microhandle_site', 'slide-cabinet': 'slide_site', 'hinge-cabinet': 'hinge_site2',
              'kettle': 'kettle_site', 'light-switch': 'light_site', 'bottom-burner': 'knob2_site',
              'top-burner': 'knob4_site'}
#: An aimed-beside expert's offset for ``wrong_way``: the kitchen's objects start at a joint limit, so there is
#: no other way to move them (Meta-World's fallback for such tasks, larger).
WRONG_WAY_OFFSET_M = (0.10, 0.0, 0.0)


def require_camera(name: str) -> None:
    """Raise a ValueError naming the kitchen's cameras unless ``name`` is one of :data:`CAMERAS`."""
    if name not in CAMERAS:
        raise ValueError(f'unknown kitchen camera {name!r}; choose from {", ".join(CAMERAS)}')


def agent_bodies(model: Any) -> set[int]:
    """The Franka's bodies: ``panda0_link0`` and everything below it."""
    from p2r_ros.sim.recorder import _descendants

    return _descendants(model, {model.body('panda0_link0').id})


def kitchen_policy(task: str, mode: str, params: dict[str, Any], rng: np.random.Generator,
                   env: Any) -> Callable[[Any, int], np.ndarray]:
    """``policy(obs, step) -> action (9,)`` for the recorder's ``mode`` (the modes of
    :mod:`p2r_ros.sim.policies`): the expert aimed beside the object for ``offset_target`` and ``wrong_way``."""
    from p2r_ros.sim.policies import MODES

    if mode not in MODES:
        raise ValueError(f'unknown policy mode {mode!r}; choose one of {", ".join(MODES)}')
    if mode == 'random':
        return lambda obs, t: rng.uniform(-1, 1, 9).astype(np.float32)
    offset = {'offset_target': params.get('offset', (0.05, 0.0, 0.0)), 'wrong_way': WRONG_WAY_OFFSET_M}.get(mode)
    expert = make_expert(task, env, **({'target_offset': offset} if offset is not None else {}))
    def as_expert(policy: Callable[[Any, int], np.ndarray]) -> Callable[[Any, int], np.ndarray]:
        """``policy`` with the expert's ``holds_itself`` (see :meth:`KitchenEpisode.hold`)."""
        policy.holds_itself = expert.holds_itself  # type: ignore[attr-defined]
        return policy

    if mode == 'noisy':
        sigma = float(params.get('sigma', 0.3))
        return as_expert(lambda obs, t: np.clip(expert(obs, t) + rng.normal(0, sigma, 9), -1, 1)
                         .astype(np.float32))
    if mode in ('stop_after', 'stop_short'):
        k = int(params['k'])
        last = {'grip': 1.0}

        def stopper(obs: Any, t: int) -> np.ndarray:
            if t < k:
                a = expert(obs, t)
                last['grip'] = float(a[7])
                return a.astype(np.float32)
            out = np.zeros(9, np.float32)  # the arm stops (and sags a little under its load, as a stopped one does)
            out[7:] = last['grip']
            return out

        return as_expert(stopper)
    return as_expert(lambda obs, t: expert(obs, t).astype(np.float32))


class KitchenEpisode:
    """A Franka Kitchen episode for the recorder (the interface of :class:`p2r_ros.sim.recorder.MetaWorldEpisode`).

    Its reward is the task's distance to its goal, negated (the environment's own reward is the count of tasks
    done, 0 or 1 here), and its success the environment's completion test (:func:`task_done`). The observation
    is the environment's 59 numbers (the robot's and the objects' joint positions and velocities)."""

    def __init__(self, spec: Any) -> None:
        require_expert(spec.task)
        self.spec = spec
        self.env = make_kitchen_env(spec.task, spec.max_steps + 1)
        self.obs = reset_kitchen(env=self.env, seed=spec.seed)['observation'].astype(np.float32)
        robot = self.env.unwrapped.robot_env
        self.model, self.data, self.dt = robot.model, robot.data, float(robot.dt)
        self.agent = agent_bodies(self.model)
        from p2r_ros.sim.recorder import object_bodies

        self.objects = object_bodies(self.model, self.agent)
        self._holder: CartesianController | None = None
        self._hold_at = np.zeros(3)
        self._policy: Callable[[Any, int], np.ndarray] | None = None
        self._steps = 0
        self._hold_trail: list[float] = []

    def camera(self) -> str:
        """Place the model's ``left_cap`` camera where :data:`CAMERAS` says, and aim it."""
        import mujoco

        from p2r_ros.sim.recorder import aim_camera

        spec = self.spec
        require_camera(spec.camera)
        cam_id = self.model.camera('left_cap').id
        self.model.cam_pos[cam_id] = CAMERAS[spec.camera]
        target = self.data.site(TASK_SITES[spec.task]).xpos.copy() if spec.aim_at_object else np.array(SCENE_MIDDLE)
        aim_camera(self.model, cam_id, target, spec.fovy or CAMERA_FOVY)
        mujoco.mj_forward(self.model, self.data)
        return 'left_cap'

    def policy(self, mode: str, params: dict[str, Any], rng: np.random.Generator) -> Callable[[Any, int], np.ndarray]:
        self._policy = kitchen_policy(self.spec.task, mode, params, rng, self.env)
        return self._policy

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        self._steps += 1
        obs, *_ = self.env.step(np.asarray(action, np.float64))
        self.obs = obs['observation'].astype(np.float32)
        return self.obs, -goal_distance(self.data, self.spec.task), task_done(self.data, self.spec.task)

    def hold(self, action: np.ndarray) -> np.ndarray:
        """Asked each step once the task is done: the policy goes on while it brings the task's joints nearer
        their goal, until they are within :data:`HOLD_INSIDE` of it (the environment's threshold is wide, and a
        stopped arm sags a little), and always where it ``holds_itself``; then the end effector is held where it
        is (a new Cartesian controller), the fingers as ``action`` had them."""
        d = goal_distance(self.data, self.spec.task)
        self._hold_trail.append(d)
        gaining = len(self._hold_trail) < 4 or d < min(self._hold_trail[:-3]) - 1e-3
        if self._policy is not None and (getattr(self._policy, 'holds_itself', False)
                                         or (self._holder is None and d > HOLD_INSIDE and gaining)):
            return self._policy(self.obs, self._steps)
        if self._holder is None:
            self._holder = CartesianController(self.env)
            self._holder.R_target = self.data.site_xmat[self._holder.site].reshape(3, 3).copy()
            self._hold_at = self._holder.position
        out = self._holder.action(self._hold_at, 0.0).astype(np.float32)
        out[7:] = np.asarray(action)[7:9]
        return out

    def close(self) -> None:
        self.env.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m p2r_ros.sim.kitchen --task microwave --episodes 20``: the expert's success rate over seeds."""
    import argparse

    p = argparse.ArgumentParser(prog='python -m p2r_ros.sim.kitchen', description=main.__doc__)
    p.add_argument('--task', choices=sorted(EXPERTS), default='microwave')
    p.add_argument('--episodes', type=int, default=20)
    p.add_argument('--seed', type=int, default=0)
    args = p.parse_args(argv)
    runs = [run_expert(args.task, args.seed + i) for i in range(args.episodes)]
    done = [s for ok, s in runs if ok]
    print(f'{args.task}: the expert completed {len(done)} of {len(runs)} episodes'
          + (f', in {min(done)}-{max(done)} steps' if done else ''))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
