"""Roll out a batched policy on the point-mass task and map its scores (paper Eq. 13, Figs. 3-5).

A policy is any callable ``policy(obs) -> actions`` or ``policy(obs) -> (actions,
scores)`` with ``obs`` a float32 ``(n, 20)`` array, ``actions`` ``n`` ints in ``0..8``
and ``scores`` a dict of name -> ``(n,)`` arrays (e.g. reliability, RND
uncertainty). Only the copies still running are passed, so ``n`` shrinks as
episodes end; ``rollout(..., env_ids=True)`` calls ``policy(obs, env_ids)`` with the
start index of each row, for policies that keep state per episode (a guard's or a
switch's hysteresis). A score recorded at step ``t`` belongs to the state the action of
step ``t`` was chosen in; the state reached by the last step is not scored.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.stats import binned_statistic_2d

from .._validation import check_int, check_number
from .env import MAX_STEPS, N_ACTIONS, grid_starts, ring_starts
from .env import is_outside as _is_outside
from .vector import PointMassBatch

PolicyOutput = np.ndarray | tuple[np.ndarray, Mapping[str, np.ndarray]]
Policy = Callable[[np.ndarray], PolicyOutput]
GRID_EXTENT = (-735.0, 735.0, -735.0, 735.0)
"""Map extent whose 21 x 21 cells of 70 centre on the Eq. 13 starts."""


@dataclass
class RolloutResult:
    """Roll-outs of ``B`` episodes of at most ``T`` steps.

    :param starts: start positions, ``(B, 2)``.
    :param positions: positions, ``(B, T + 1, 2)``, NaN after the episode ended;
        ``None`` when trajectories were not recorded.
    :param step_mask: ``(B, T)``, True where step ``t`` was taken.
    :param actions: ``(B, T)`` int, -1 where no step was taken.
    :param rewards: ``(B, T)``, NaN where no step was taken.
    :param reached: ``(B,)``, the goal was reached.
    :param steps_to_goal: ``(B,)`` float, steps until the goal, NaN if not reached.
    :param lengths: ``(B,)`` int, steps taken.
    :param returns: ``(B,)``, undiscounted sum of rewards.
    :param left_arena: ``(B,)``, the episode was outside the arena at some step.
    :param scores: name -> ``(B, T)`` per-step scores, NaN where no step was taken.
    :param start_scores: name -> ``(B,)``, the score at the start state.
    :param max_steps: ``T``.
    """

    starts: np.ndarray
    positions: np.ndarray | None
    step_mask: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    reached: np.ndarray
    steps_to_goal: np.ndarray
    lengths: np.ndarray
    returns: np.ndarray
    left_arena: np.ndarray
    scores: dict[str, np.ndarray] = field(default_factory=dict)
    start_scores: dict[str, np.ndarray] = field(default_factory=dict)
    max_steps: int = MAX_STEPS

    @property
    def num_episodes(self) -> int:
        """``B``."""
        return int(self.starts.shape[0])

    @property
    def goal_ratio(self) -> float:
        """Fraction of episodes that reached the goal."""
        return float(np.mean(self.reached)) if self.num_episodes else float("nan")


@dataclass(frozen=True)
class ScoreMap:
    """Per-cell mean of a score over the states passed through.

    :param values: ``(ny, nx)``, ``values[j, i]`` is the mean over states with ``y`` in
        y-bin ``j`` and ``x`` in x-bin ``i`` (row = y, ready for ``imshow(origin="lower")``);
        NaN where no state was visited.
    :param counts: ``(ny, nx)`` number of states per cell.
    :param x_edges: ``(nx + 1,)`` bin edges in x.
    :param y_edges: ``(ny + 1,)`` bin edges in y.
    :param key: the score's name.
    """

    values: np.ndarray
    counts: np.ndarray
    x_edges: np.ndarray
    y_edges: np.ndarray
    key: str = ""

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)``, as matplotlib's ``imshow`` takes it."""
        return (float(self.x_edges[0]), float(self.x_edges[-1]), float(self.y_edges[0]), float(self.y_edges[-1]))


def _split_output(out: Any, n: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    if isinstance(out, tuple):
        if len(out) != 2 or not isinstance(out[1], Mapping):
            raise TypeError("a policy returns actions or (actions, scores) with scores a dict of name -> array")
        actions, scores = out
    else:
        actions, scores = out, {}
    a = np.asarray(actions)
    if a.shape != (n,) or a.dtype.kind not in "iu":
        raise ValueError(f"policy must return {n} integer actions, got shape {a.shape} dtype {a.dtype}")
    if n and (a.min() < 0 or a.max() >= N_ACTIONS):
        raise ValueError(f"policy actions must lie in [0, {N_ACTIONS - 1}], got min {a.min()} max {a.max()}")
    out_scores: dict[str, np.ndarray] = {}
    for name, value in scores.items():
        v = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value, dtype=np.float64)
        if v.shape != (n,):
            raise ValueError(f"score {name!r} must have shape ({n},), got {v.shape}")
        out_scores[str(name)] = v
    return a.astype(np.int64), out_scores


def _bins(bins: Any) -> tuple[int, int]:
    pair = (bins, bins) if not isinstance(bins, (tuple, list)) else tuple(bins)
    if len(pair) != 2:
        raise ValueError(f"bins must be a positive int or a pair (nx, ny) of them, got {bins!r}")
    return check_int("bins[0]", pair[0]), check_int("bins[1]", pair[1])


def _extent(extent: Any) -> tuple[float, float, float, float]:
    e = tuple(extent) if isinstance(extent, (tuple, list, np.ndarray)) else ()
    if len(e) != 4:
        raise ValueError(f"extent must be (xmin, xmax, ymin, ymax), got {extent!r}")
    x0, x1, y0, y1 = (check_number(f"extent[{i}]", v, low=-math.inf) for i, v in enumerate(e))
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"extent must be (xmin, xmax, ymin, ymax) with xmin < xmax and ymin < ymax, got {extent!r}")
    return x0, x1, y0, y1


def rollout(
    policy: Policy,
    starts: np.ndarray,
    *,
    max_steps: int = MAX_STEPS,
    terminate_outside: bool = False,
    record_trajectories: bool = True,
    env_ids: bool = False,
) -> RolloutResult:
    """Run one episode from each start, all at once, with zero initial velocity.

    :param policy: batched policy (see the module docstring).
    :param starts: start positions, ``(B, 2)``.
    :param max_steps: step limit ``T``.
    :param terminate_outside: whether leaving the arena ends an episode with -10
        (False in the paper's evaluation).
    :param record_trajectories: keep ``positions`` (needed by :func:`score_map`).
    :param env_ids: call ``policy(obs, ids)`` with ``ids`` the ``(n,)`` start index of each
        row passed (rows are the episodes still running).
    :return: the :class:`RolloutResult`.
    """
    starts = np.asarray(starts, dtype=np.float64)
    if starts.ndim != 2 or starts.shape[1] != 2 or not np.all(np.isfinite(starts)):
        raise ValueError(f"starts must be finite with shape (B, 2), got {starts.shape}")
    b = starts.shape[0]
    core = PointMassBatch(max(b, 1), terminate_outside=terminate_outside, max_steps=max_steps)
    t_max = core.max_steps
    core.set_state(slice(0, b), starts)
    positions = np.full((b, t_max + 1, 2), np.nan) if record_trajectories else None
    if positions is not None:
        positions[:, 0] = starts
    step_mask = np.zeros((b, t_max), dtype=bool)
    actions = np.full((b, t_max), -1, dtype=np.int64)
    rewards = np.full((b, t_max), np.nan)
    reached = np.zeros(b, dtype=bool)
    steps_to_goal = np.full(b, np.nan)
    left = _is_outside(starts)
    scores: dict[str, np.ndarray] = {}
    alive = np.ones(b, dtype=bool)
    full_actions = np.zeros(core.num_envs, dtype=np.int64)
    for t in range(t_max):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        obs = core.observations()[idx]
        act, step_scores = _split_output(policy(obs, idx.copy()) if env_ids else policy(obs), idx.size)
        if t == 0:
            scores = {k: np.full((b, t_max), np.nan) for k in step_scores}
        if set(step_scores) != set(scores):
            raise ValueError(f"policy score names changed from {sorted(scores)} to {sorted(step_scores)} at step {t}")
        for k, v in step_scores.items():
            scores[k][idx, t] = v
        full_actions[:] = 0
        full_actions[idx] = act
        out = core.step(full_actions)
        step_mask[idx, t] = True
        actions[idx, t] = act
        rewards[idx, t] = out.reward[idx]
        if positions is not None:
            positions[idx, t + 1] = core.pos[idx]
        left[idx] |= _is_outside(core.pos[idx])
        hit = idx[out.reached[idx]]
        reached[hit] = True
        steps_to_goal[hit] = t + 1
        alive[idx[(out.terminated | out.truncated)[idx]]] = False
    return RolloutResult(
        starts=starts.copy(),
        positions=positions,
        step_mask=step_mask,
        actions=actions,
        rewards=rewards,
        reached=reached,
        steps_to_goal=steps_to_goal,
        lengths=step_mask.sum(axis=1),
        returns=np.where(step_mask, rewards, 0.0).sum(axis=1),
        left_arena=left,
        scores=scores,
        start_scores={k: v[:, 0].copy() for k, v in scores.items()},
        max_steps=t_max,
    )


def evaluate_grid(policy: Policy, **kwargs: Any) -> RolloutResult:
    """Roll out from the 441 starts of Eq. 13 (x-major order, see ``grid_starts``).

    :param policy: batched policy.
    :param kwargs: passed to :func:`rollout`.
    :return: the :class:`RolloutResult`.
    """
    return rollout(policy, grid_starts(), **kwargs)


def evaluate_ring(policy: Policy, n: int, seed: int | None, quadrant: int | None = None, **kwargs: Any) -> RolloutResult:
    """Roll out from ``n`` random starts on the ring (Eq. 4) or a quadrant of it (Eq. 19).

    :param policy: batched policy.
    :param n: number of starts.
    :param seed: seed of the numpy generator drawing the starts.
    :param quadrant: ``None`` or ``1..4``.
    :param kwargs: passed to :func:`rollout`.
    :return: the :class:`RolloutResult`.
    """
    return rollout(policy, ring_starts(n, np.random.default_rng(seed), quadrant), **kwargs)


def score_map(
    result: RolloutResult,
    key: str,
    bins: int | tuple[int, int] = 21,
    extent: tuple[float, float, float, float] = GRID_EXTENT,
) -> ScoreMap:
    """Mean score per spatial cell over every scored state of every trajectory (Fig. 4).

    States outside ``extent`` are left out.

    :param result: a roll-out recorded with ``record_trajectories=True``.
    :param key: name of a score in ``result.scores``.
    :param bins: number of cells per axis, or ``(nx, ny)``.
    :param extent: ``(xmin, xmax, ymin, ymax)``.
    :return: the :class:`ScoreMap`.
    """
    if result.positions is None:
        raise ValueError("score_map needs positions: roll out with record_trajectories=True")
    if key not in result.scores:
        raise KeyError(f"no score {key!r} in the result; it has {sorted(result.scores)}")
    nx, ny = _bins(bins)
    extent = _extent(extent)
    rng = [[extent[0], extent[1]], [extent[2], extent[3]]]
    mask = result.step_mask & np.isfinite(result.scores[key])
    xy = result.positions[:, :-1][mask]
    vals = result.scores[key][mask]
    x_edges, y_edges = np.linspace(extent[0], extent[1], nx + 1), np.linspace(extent[2], extent[3], ny + 1)
    if vals.size == 0:
        return ScoreMap(np.full((ny, nx), np.nan), np.zeros((ny, nx), dtype=np.int64), x_edges, y_edges, key)
    mean = binned_statistic_2d(xy[:, 0], xy[:, 1], vals, statistic="mean", bins=[nx, ny], range=rng)
    count = binned_statistic_2d(xy[:, 0], xy[:, 1], vals, statistic="count", bins=[nx, ny], range=rng)
    return ScoreMap(mean.statistic.T.copy(), count.statistic.T.astype(np.int64), mean.x_edge, mean.y_edge, key)
