"""Franka Kitchen (gymnasium-robotics' ``FrankaKitchen-v1``, MuJoCo) and scripted experts for it.

The environment has no expert of its own. Ours move the Franka's end effector through per-task waypoints with
a Cartesian controller: the end effector's position error (with a small integral term, which takes up the sag
of the position-controlled joints) and its orientation error to the start pose, through the damped
pseudo-inverse of the site Jacobian (MuJoCo's ``mj_jacSite``) to joint velocities, which are the environment's
actions (normalized by its actuator range).

What is here today: the environment by our task names (:data:`KITCHEN_TASKS`), the controller, and one
handle-pulling expert (:func:`handle_expert`: approach the handle along the front's normal, grasp it, move it
along its joint, and take it again where it slips) for the microwave and the slide cabinet. The hinge cabinet's
handle (at z 2.6 m, above the microwave) is out of this controller's reach from the approach it takes; the
kettle, the light switch and the burner knobs need other motions. The recorder's bag contract is not wired
for the kitchen yet.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

#: Our task names -> FrankaKitchen-v1's.
KITCHEN_TASKS = {'microwave': 'microwave', 'slide-cabinet': 'slide cabinet', 'hinge-cabinet': 'hinge cabinet',
                 'kettle': 'kettle', 'light-switch': 'light switch', 'bottom-burner': 'bottom burner'}
MAX_STEPS = 280  # the environment's own episode length


def make_kitchen_env(task: str, max_steps: int = MAX_STEPS) -> Any:
    """``FrankaKitchen-v1`` with ``task`` the only one to complete (our name; :data:`KITCHEN_TASKS`)."""
    if task not in KITCHEN_TASKS:
        msg = f'unknown Franka Kitchen task {task!r}; choose from {", ".join(KITCHEN_TASKS)}'
        raise ValueError(msg)
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make('FrankaKitchen-v1', tasks_to_complete=[KITCHEN_TASKS[task]], max_episode_steps=max_steps)


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class CartesianController:
    """End-effector position (and fixed orientation) control of the Franka through its Jacobian."""

    def __init__(self, env: Any, *, gain: float = 4.0, integral_gain: float = 6.0, max_speed: float = 0.5,
                 damping: float = 1e-2) -> None:
        import mujoco

        self._mujoco = mujoco
        self.robot = env.unwrapped.robot_env
        self.model, self.data = self.robot.model, self.robot.data
        self.site = self.model.site('end_effector').id
        self.R0 = self.data.site_xmat[self.site].reshape(3, 3).copy()
        self.gain, self.integral_gain, self.max_speed, self.damping = gain, integral_gain, max_speed, damping
        self._integral = np.zeros(3)

    @property
    def position(self) -> np.ndarray:
        return self.data.site_xpos[self.site].copy()

    def _rotation_error(self) -> np.ndarray:
        """The rotation vector that takes the end effector's orientation to the start one (world frame)."""
        q = np.zeros(4)
        self._mujoco.mju_mat2Quat(q, (self.R0 @ self.data.site_xmat[self.site].reshape(3, 3).T).ravel())
        return 2.0 * (q[1:] if q[0] >= 0 else -q[1:])

    def action(self, target: np.ndarray, grip: float) -> np.ndarray:
        """The action (9 normalized joint velocities) that moves the end effector toward ``target`` (world, m),
        with the fingers opening (``grip`` > 0) or closing (< 0)."""
        err = np.asarray(target, float) - self.position
        self._integral = np.clip(self._integral + err * self.robot.dt, -0.05, 0.05)
        v = self.gain * err + self.integral_gain * self._integral
        speed = np.linalg.norm(v)
        if speed > self.max_speed:
            v *= self.max_speed / speed
        jp = np.zeros((3, self.model.nv))
        jr = np.zeros((3, self.model.nv))
        self._mujoco.mj_jacSite(self.model, self.data, jp, jr, self.site)
        J = np.vstack([jp[:, :7], jr[:, :7]])
        twist = np.concatenate([v, 2.0 * self._rotation_error()])
        qd = J.T @ np.linalg.solve(J @ J.T + self.damping * np.eye(6), twist)
        out = np.zeros(9)
        out[:7] = qd / self.robot.act_rng[:7]
        out[7:] = grip
        return np.clip(out, -1.0, 1.0)


def handle_expert(env: Any, site: str, pull: Callable[[Any, np.ndarray], np.ndarray],
                  front: Callable[[Any], np.ndarray]) -> Callable[[Any, int], np.ndarray]:
    """A policy ``(obs, step) -> action`` that takes the handle at ``site`` and moves it: approach along
    ``front(data)`` (the unit vector from the handle toward where the gripper comes from), close the fingers on it,
    then follow ``pull(data, handle)`` (where the handle should go next); where it slips, take it again."""
    ctl = CartesianController(env)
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


def microwave_expert(env: Any) -> Callable[[Any, int], np.ndarray]:
    """Open the microwave: its door turns about a vertical hinge (joint ``microwave``, to -0.75 rad)."""
    return handle_expert(env, 'microhandle_site', *_door('microdoorroot', 22, -0.12))


def slide_cabinet_expert(env: Any) -> Callable[[Any, int], np.ndarray]:
    """Open the slide cabinet: its door slides along +x (joint ``slide_cabinet``, to 0.37 m)."""
    return handle_expert(env, 'slide_site', lambda data, h: h + np.array([0.08, 0.0, 0.0]), lambda data: _TOWARD_ROBOT)


EXPERTS: dict[str, Callable[[Any], Callable[[Any, int], np.ndarray]]] = {
    'microwave': microwave_expert, 'slide-cabinet': slide_cabinet_expert}


def make_expert(task: str, env: Any) -> Callable[[Any, int], np.ndarray]:
    """The scripted expert of ``task`` for ``env`` (after its reset)."""
    if task not in EXPERTS:
        msg = f'no scripted expert for the kitchen task {task!r} yet; there is one for: {", ".join(EXPERTS)}'
        raise ValueError(msg)
    return EXPERTS[task](env)


def run_expert(task: str, seed: int, max_steps: int = MAX_STEPS) -> tuple[bool, int]:
    """``(completed, steps)`` of the expert on ``task`` from ``seed`` (the environment's own completion test)."""
    env = make_kitchen_env(task, max_steps)
    try:
        obs, _ = env.reset(seed=seed)
        policy = make_expert(task, env)
        for step in range(max_steps):
            obs, _, terminated, truncated, info = env.step(policy(obs, step))
            if KITCHEN_TASKS[task] in info.get('episode_task_completions', []):
                return True, step + 1
            if terminated or truncated:
                break
        return False, max_steps
    finally:
        env.close()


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
