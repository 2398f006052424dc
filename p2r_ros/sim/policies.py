"""Policy modes of the sim recorder: the scripted expert and ways to make it fail, easily or narrowly.

Modes (``params`` in brackets):

- ``expert``: the scripted ``metaworld.policies`` policy;
- ``noisy`` [sigma]: expert plus Gaussian action noise;
- ``stop_after`` [k]: expert for k steps, then the arm holds still;
- ``random``: uniform random actions;
- ``offset_target`` [offset xyz, metres]: the expert sees the object shifted by ``offset`` and
  so reaches and pushes beside it (a near miss);
- ``stop_short`` [margin]: expert until ``margin`` steps before the step at which the expert
  would succeed (found by a dry run), then it holds still (a near miss);
- ``wrong_way``: moves the object the other way where the task allows (the opposite task's
  expert, or the goal mirrored), else an offset target.

In every mode the arm holds still from the first step at which the task succeeds, so that a
successful episode ends in the goal configuration (Meta-World's door, for one, swings past its
success region when the expert keeps pushing).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

MODES = ('expert', 'noisy', 'stop_after', 'random', 'offset_target', 'stop_short', 'wrong_way')
HARD_MODES = ('offset_target', 'stop_short', 'wrong_way')

#: Task -> the expert whose motion is the reverse one in the same scene.
OPPOSITE_TASK = {
    'drawer-open-v3': 'drawer-close-v3',
    'door-open-v3': 'door-close-v3',
    'window-open-v3': 'window-close-v3',
    'faucet-open-v3': 'faucet-close-v3',
    'faucet-close-v3': 'faucet-open-v3',
    'window-close-v3': 'window-open-v3',
}


def expert_for(task: str) -> Any:
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[task]()


def make_policy(task: str, mode: str, params: dict[str, Any], rng: np.random.Generator,
                env: Any) -> Callable[[np.ndarray, int], np.ndarray]:
    """``policy(obs, step) -> action (4,)`` in [-1, 1] for ``mode`` (see the module doc)."""
    raw = _make_raw_policy(task, mode, params, rng, env)
    return lambda obs, t: np.clip(raw(obs, t), -1.0, 1.0).astype(np.float32)


def _make_raw_policy(task: str, mode: str, params: dict[str, Any], rng: np.random.Generator,
                     env: Any) -> Callable[[np.ndarray, int], np.ndarray]:
    expert = expert_for(task)
    hold = {'action': None}

    def holding(a: np.ndarray) -> np.ndarray:
        out = np.zeros(4, np.float32)
        out[3] = a[3]
        return out

    if mode == 'expert':
        return lambda obs, t: expert.get_action(obs)
    if mode == 'noisy':
        sigma = float(params.get('sigma', 0.3))
        return lambda obs, t: np.clip(expert.get_action(obs) + rng.normal(0, sigma, 4), -1, 1).astype(np.float32)
    if mode in ('stop_after', 'stop_short'):
        k = int(params['k'])

        def stopper(obs: np.ndarray, t: int) -> np.ndarray:
            a = expert.get_action(obs)
            if t < k:
                hold['action'] = a
                return a
            return holding(hold['action'] if hold['action'] is not None else a)

        return stopper
    if mode == 'random':
        return lambda obs, t: rng.uniform(-1, 1, 4).astype(np.float32)
    if mode == 'offset_target':
        offset = np.asarray(params.get('offset', [0.05, 0.0, 0.0]), dtype=np.float64)

        def offset_policy(obs: np.ndarray, t: int) -> np.ndarray:
            o = obs.copy()
            o[4:7] += offset
            return expert.get_action(o)

        return offset_policy
    if mode == 'wrong_way':
        if task in OPPOSITE_TASK:
            other = expert_for(OPPOSITE_TASK[task])
            return lambda obs, t: other.get_action(obs)
        if task.startswith('plate-slide'):
            # The goal is observed last; mirror it about the plate's start so the plate goes away from it.
            def mirrored(obs: np.ndarray, t: int, start: list = []) -> np.ndarray:
                o = obs.copy()
                if not start:
                    start.append(obs[4:7].copy())
                o[-3:] = 2 * start[0] - obs[-3:]
                return expert.get_action(o)

            return mirrored
        offset = np.array([0.10, 0.0, 0.0])
        return lambda obs, t: expert.get_action(np.r_[obs[:4], obs[4:7] + offset, obs[7:]])
    msg = f'unknown policy mode {mode!r}; choose one of {", ".join(MODES)}'
    raise ValueError(msg)


SCHEDULES = {
    # Mixed quality; three of every nine rollouts are hard near-misses.
    'mixed': ('expert', 'stop_after', 'offset_target', 'noisy', 'stop_short', 'random',
              'noisy', 'wrong_way', 'stop_after'),
    # The committed fixtures: two that succeed, two that fail.
    'fixture': ('expert', 'stop_after', 'noisy_low', 'wrong_way'),
}


def dataset_schedule(index: int, rng: np.random.Generator, max_steps: int,
                     schedule: str = 'mixed') -> tuple[str, dict[str, Any]]:
    """Mode and parameters of rollout ``index`` of a dataset under ``schedule`` (see :data:`SCHEDULES`)."""
    cycle = SCHEDULES[schedule]
    mode = cycle[index % len(cycle)]
    if mode == 'noisy_low':
        return 'noisy', {'sigma': 0.1}
    if mode == 'noisy':
        return mode, {'sigma': float(rng.choice([0.2, 0.5, 1.0, 1.5]))}
    if mode == 'stop_after':
        return mode, {'k': int(rng.uniform(0.15, 0.6) * max_steps)}
    if mode == 'offset_target':
        ang = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(0.03, 0.07)
        return mode, {'offset': [float(r * np.cos(ang)), float(r * np.sin(ang)), 0.0]}
    if mode == 'stop_short':
        return mode, {'margin': int(rng.integers(2, 10))}
    return mode, {}
