"""Per-step rewards from aligned rollout points and the demo's tracks (paper eq. 1 and ablations).

Every reward here is incremental: :meth:`StepReward.step` takes the aligned rollout points of one
frame and returns that frame's reward. Distances are the mean point-wise Euclidean distance over
the points that are finite in both sets (pixels for 2-D, metres for 3-D); the paper sums over the
``n`` points, which for a fixed point set only rescales the reward.
"""

from __future__ import annotations

from collections import deque
from typing import Callable, Protocol

import numpy as np

from p2r_ros.errors import ConfigError


def pointwise_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean Euclidean distance between corresponding rows of ``a`` and ``b`` (``(n, d)``).

    Rows with NaN in either are skipped; NaN when none is left.
    """
    ok = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    if not ok.any():
        return float('nan')
    return float(np.sqrt(((a[ok] - b[ok]) ** 2).sum(axis=1)).mean())


def frame_costs(x: np.ndarray, demo: np.ndarray) -> np.ndarray:
    """``(H,)`` mean point-wise distance of one rollout frame ``x`` ``(n, d)`` to each demo frame."""
    ok = np.isfinite(x).all(axis=1)[None, :] & np.isfinite(demo).all(axis=2)
    dist = np.linalg.norm(demo - x[None], axis=2)
    dist = np.where(ok, dist, 0.0)
    cnt = ok.sum(axis=1)
    return np.where(cnt > 0, dist.sum(axis=1) / np.maximum(cnt, 1), np.nan)


def goal_distance_reward(x: np.ndarray, goal: np.ndarray) -> float:
    """Paper eq. 1 for one step: ``-d(S(T_rollout)[t], T_demo[H])``."""
    return -pointwise_distance(x, goal)


class StepReward(Protocol):
    """An incremental reward: one frame's aligned points in, that frame's reward out."""

    name: str

    def step(self, x: np.ndarray) -> float:
        """``x``: ``(n, d)`` aligned rollout points of this frame."""


class GoalDistance:
    """``r_t = -d(x_t, goal)``: the paper's reward."""

    name = 'goal_distance'

    def __init__(self, demo: np.ndarray, **_: object) -> None:
        self.goal = demo[-1]

    def step(self, x: np.ndarray) -> float:
        return goal_distance_reward(x, self.goal)


class GoalDistanceDelta:
    """``r_t = d(x_{t-1}, goal) - d(x_t, goal)``: the reduction of the goal distance (0 at t=0)."""

    name = 'goal_distance_delta'

    def __init__(self, demo: np.ndarray, **_: object) -> None:
        self.goal = demo[-1]
        self.prev: float | None = None

    def step(self, x: np.ndarray) -> float:
        d = pointwise_distance(x, self.goal)
        r = 0.0 if self.prev is None or not np.isfinite(d) else self.prev - d
        if np.isfinite(d):
            self.prev = d
        return float(r)


class OnlineDTW:
    """Dynamic time warping against the demo, one rollout frame at a time.

    Keeps one column of the DTW matrix (``O(H)`` memory). The reward is minus the cost of this
    frame against the demo frame that ends the cheapest warping path so far.
    """

    name = 'dtw'

    def __init__(self, demo: np.ndarray, **_: object) -> None:
        self.demo = demo
        self.col: np.ndarray | None = None

    def step(self, x: np.ndarray) -> float:
        c = frame_costs(x, self.demo)
        c = np.nan_to_num(c, nan=float(np.nanmax(np.r_[c, 0.0])))
        if self.col is None:
            col = np.cumsum(c)
        else:
            col = np.empty_like(c)
            prev = self.col
            col[0] = c[0] + prev[0]
            for j in range(1, len(c)):
                col[j] = c[j] + min(prev[j], prev[j - 1], col[j - 1])
        self.col = col
        return -float(c[int(np.argmin(col))])


def sinkhorn_plan(cost: np.ndarray, epsilon: float, iterations: int = 100) -> np.ndarray:
    """Entropic OT plan between uniform marginals for a ``(T, H)`` cost (log-domain Sinkhorn)."""
    T, H = cost.shape
    scale = float(np.mean(cost)) or 1.0
    k = -cost / (epsilon * scale)
    log_a, log_b = -np.log(T) * np.ones(T), -np.log(H) * np.ones(H)
    f, g = np.zeros(T), np.zeros(H)
    for _ in range(iterations):
        f = log_a - _logsumexp(k + g[None, :], axis=1)
        g = log_b - _logsumexp(k + f[:, None], axis=0)
    return np.exp(k + f[:, None] + g[None, :])


def _logsumexp(a: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(a, axis=axis, keepdims=True)
    return (m + np.log(np.exp(a - m).sum(axis=axis, keepdims=True))).squeeze(axis)


class SinkhornOT:
    """ROT-style optimal-transport reward: the OT plan between the rollout so far and the demo.

    The reward of frame t is minus its transport cost, ``-sum_j P[t, j] C[t, j]`` scaled by the
    number of rollout frames. The history is bounded by ``max_frames``.
    """

    name = 'sinkhorn'

    def __init__(self, demo: np.ndarray, *, epsilon: float, max_frames: int, **_: object) -> None:
        self.demo = demo
        self.epsilon = epsilon
        self.rows: deque[np.ndarray] = deque(maxlen=max_frames)

    def step(self, x: np.ndarray) -> float:
        c = frame_costs(x, self.demo)
        c = np.nan_to_num(c, nan=float(np.nanmax(np.r_[c, 0.0])))
        self.rows.append(c)
        cost = np.stack(self.rows)
        plan = sinkhorn_plan(cost, self.epsilon)
        return -float((plan[-1] * cost[-1]).sum() * len(self.rows))


class HudorDisplacement:
    """HuDOR+ (paper Sec. 5.1): minus the difference of mean point displacement from the first frame
    between the rollout at t and the demo at the same time step (clamped to the demo's end)."""

    name = 'hudor'

    def __init__(self, demo: np.ndarray, **_: object) -> None:
        self.demo = demo
        self.first: np.ndarray | None = None
        self.t = 0

    def step(self, x: np.ndarray) -> float:
        if self.first is None:
            self.first = x.copy()
        j = min(self.t, len(self.demo) - 1)
        self.t += 1
        ok = np.isfinite(x).all(1) & np.isfinite(self.first).all(1) & np.isfinite(self.demo[j]).all(1) \
            & np.isfinite(self.demo[0]).all(1)
        if not ok.any():
            return float('nan')
        dr = (x[ok] - self.first[ok]).mean(axis=0)
        dd = (self.demo[j][ok] - self.demo[0][ok]).mean(axis=0)
        return -float(np.linalg.norm(dr - dd))


REWARD_CLASSES: dict[str, Callable[..., StepReward]] = {
    'goal_distance': GoalDistance,
    'goal_distance_delta': GoalDistanceDelta,
    'dtw': OnlineDTW,
    'sinkhorn': SinkhornOT,
    'hudor': HudorDisplacement,
}


def make_reward(name: str, demo: np.ndarray, *, epsilon: float, max_frames: int) -> StepReward:
    """A fresh incremental reward called ``name`` over demo tracks ``(H, n, d)``."""
    try:
        cls = REWARD_CLASSES[name]
    except KeyError:
        msg = f'unknown reward {name!r}; choose one of {", ".join(REWARD_CLASSES)}'
        raise ConfigError(msg) from None
    return cls(demo, epsilon=epsilon, max_frames=max_frames)


class RunningSum:
    """The episode return kept as a running sum, in constant memory: :attr:`mean` is
    :func:`episode_return` of every reward added (NaN ones count in the length, not in the sum), to the
    rounding of a compensated (Neumaier) float64 sum however long the episode."""

    def __init__(self) -> None:
        self.count = 0
        self._sum = 0.0
        self._carry = 0.0

    def add(self, reward: float) -> None:
        self.count += 1
        if reward != reward:  # NaN
            return
        total = self._sum + reward
        if abs(self._sum) >= abs(reward):
            self._carry += (self._sum - total) + reward
        else:
            self._carry += (reward - total) + self._sum
        self._sum = total

    @property
    def mean(self) -> float:
        return float('nan') if self.count == 0 else (self._sum + self._carry) / self.count


def episode_return(rewards: np.ndarray) -> float:
    """Sum of the rewards divided by the rollout length (paper eq. 1); NaN rewards are skipped."""
    r = np.asarray(rewards, dtype=np.float64)
    if r.size == 0:
        return float('nan')
    return float(np.nansum(r) / r.size)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (average ranks for ties) over the pairs where both are finite; NaN for fewer than 3
    such pairs or a constant."""
    from scipy.stats import spearmanr

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.ptp(a[ok]) == 0 or np.ptp(b[ok]) == 0:
        return float('nan')
    return float(spearmanr(a[ok], b[ok]).statistic)


def value_order_correlation(rewards: np.ndarray) -> float:
    """GVL's Value-Order Correlation: the Spearman correlation of an episode's rewards with their order in time.

    1 where the reward rises with every step, -1 where it falls; a check of a reward curve that needs no ground
    truth (GVL, Ma et al. 2024). NaN rewards are left out; NaN with fewer than 3 finite rewards or a constant curve.
    """
    r = np.asarray(rewards, np.float64)
    return spearman(r, np.arange(len(r), dtype=np.float64))
