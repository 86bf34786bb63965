"""A sparse-reward variant of the point-mass task, for exploration bonuses.

The dynamics, actions and observation are the task's (:mod:`reliability_wrapper.pointmass.env`);
what changes:

- reward: 1 on the step that reaches the goal (``d < goal_radius``), 0 on every other step, no
  shaping and no penalty (leaving the arena still ends the episode, with 0);
- starts: uniform in area on the far ring ``far_inner <= d <= far_outer`` (default 250-350,
  the arena's edge is 400 away along the axes), at rest;
- the goal disc is wider (radius 40 by default) so that a policy that covers the arena can find it.

Registered as ``reliability_wrapper/SparsePointMass-v0`` (:class:`SparsePointMassEnv`; its
vector entry point :class:`SparsePointMassVecEnv`). The single env steps a batch of one, so
both give the same numbers.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

from .._validation import check_number
from .env import MAX_STEPS, N_ACTIONS, NO_RENDER, OBS_DIM, goal_distance, is_outside, physics_step, push_frame, frame_from_state
from .vector import BatchStep, PointMassBatch, PointMassVecEnv, INFO_KEYS

SPARSE_GOAL_RADIUS = 40.0
FAR_INNER = 250.0
FAR_OUTER = 350.0


def far_starts(n: int, rng: np.random.Generator, inner: float = FAR_INNER, outer: float = FAR_OUTER) -> np.ndarray:
    """``n`` start positions uniform in area on the ring ``inner <= d <= outer``.

    :param n: number of starts.
    :param rng: the generator to draw from.
    :param inner: inner radius.
    :param outer: outer radius.
    :return: ``(n, 2)`` positions.
    """
    d = np.sqrt(rng.uniform(inner**2, outer**2, size=n))
    theta = rng.uniform(0.0, 2.0 * np.pi, size=n)
    return np.stack([d * np.cos(theta), d * np.sin(theta)], axis=1)


def _check_radii(goal_radius: float, inner: float, outer: float) -> None:
    for name, value in (("goal_radius", goal_radius), ("far_inner", inner), ("far_outer", outer)):
        check_number(name, value)  # a real, finite number (inf would draw infinite starts)
    if not (0 < goal_radius < inner <= outer):
        raise ValueError(f"need 0 < goal_radius < far_inner <= far_outer, got {goal_radius}, {inner}, {outer}")


class SparseBatch(PointMassBatch):
    """:class:`PointMassBatch` with the sparse reward: 1 on reaching ``goal_radius``, else 0.

    :param num_envs: number of copies.
    :param goal_radius: radius of the goal disc.
    :param max_steps: episode length limit.
    """

    def __init__(self, num_envs: int, goal_radius: float = SPARSE_GOAL_RADIUS, max_steps: int = MAX_STEPS) -> None:
        super().__init__(num_envs, terminate_outside=True, max_steps=max_steps)
        self.goal_radius = float(goal_radius)

    def step(self, actions: np.ndarray) -> BatchStep:
        """Step every copy once (actions not checked here)."""
        self.pos, self.vel = physics_step(self.pos, self.vel, actions)
        distance = goal_distance(self.pos)
        self.reached = distance < self.goal_radius
        terminated = self.reached | is_outside(self.pos)
        self.frames = push_frame(self.frames, frame_from_state(self.pos, self.vel))
        self.steps += 1
        truncated = ~terminated & (self.steps >= self.max_steps)
        return BatchStep(self.observations(), self.reached.astype(np.float64), terminated, truncated, self.reached.copy(), distance)


class SparsePointMassVecEnv(PointMassVecEnv):
    """Batched sparse task (gymnasium vector API, autoreset modes as :class:`PointMassVecEnv`, ``SAME_STEP`` by default).

    :param num_envs: number of copies.
    :param goal_radius: radius of the goal disc.
    :param far_inner: inner radius of the start ring.
    :param far_outer: outer radius of the start ring.
    :param max_steps: episode length limit.
    :param render_mode: only ``None`` is supported.
    :param autoreset_mode: as :class:`PointMassVecEnv`'s.
    """

    def __init__(
        self,
        num_envs: int,
        *,
        goal_radius: float = SPARSE_GOAL_RADIUS,
        far_inner: float = FAR_INNER,
        far_outer: float = FAR_OUTER,
        max_steps: int = MAX_STEPS,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
    ) -> None:
        _check_radii(goal_radius, far_inner, far_outer)
        super().__init__(num_envs, max_steps=max_steps, render_mode=render_mode, autoreset_mode=autoreset_mode)
        self._core = SparseBatch(self.num_envs, goal_radius, self.max_steps)
        self.goal_radius, self.far_inner, self.far_outer = float(goal_radius), float(far_inner), float(far_outer)

    def _reset_copies(self, idx: np.ndarray) -> None:
        assert self._rngs is not None
        pos = np.empty((len(idx), 2))
        for row, i in enumerate(idx):
            pos[row] = far_starts(1, self._rngs[i], self.far_inner, self.far_outer)[0]
        self._core.set_state(idx, pos)


class SparsePointMassEnv(gym.Env[np.ndarray, np.int64]):
    """The sparse task as a single gymnasium env (a batch of one inside).

    ``info`` holds ``position``, ``velocity``, ``distance``, ``reached``, ``is_success`` and ``outside``.

    :param goal_radius: radius of the goal disc.
    :param far_inner: inner radius of the start ring.
    :param far_outer: outer radius of the start ring.
    :param max_steps: episode length limit.
    :param render_mode: only ``None`` is supported.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        goal_radius: float = SPARSE_GOAL_RADIUS,
        far_inner: float = FAR_INNER,
        far_outer: float = FAR_OUTER,
        max_steps: int = MAX_STEPS,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"SparsePointMassEnv has no render modes, got render_mode={render_mode!r}")
        _check_radii(goal_radius, far_inner, far_outer)
        self._core = SparseBatch(1, goal_radius, max_steps)
        self.far_inner, self.far_outer = float(far_inner), float(far_outer)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.render_mode = None
        self._done = True

    def render(self) -> None:
        """Not supported: the env has no render modes.

        :raises NotImplementedError: always.
        """
        raise NotImplementedError(NO_RENDER.format(type(self).__name__))

    def _info(self) -> dict[str, Any]:
        info = self._core.info()
        return {k: (info[k][0].copy() if info[k].ndim > 1 else info[k][0].item()) for k in INFO_KEYS}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode at rest on the far ring (``options={"start": (x, y)}`` for a fixed start)."""
        super().reset(seed=seed)
        opts = dict(options or {})
        start = opts.pop("start", None)
        if opts:
            raise ValueError(f"unknown reset options {sorted(opts)}; known: 'start'")
        pos = far_starts(1, self.np_random, self.far_inner, self.far_outer) if start is None else np.asarray(start, float)[None]
        if pos.shape != (1, 2) or not np.all(np.isfinite(pos)):
            raise ValueError(f"options['start'] must be two finite numbers, got {start!r}")
        self._core.set_state(slice(None), pos)
        self._done = False
        return self._core.observations()[0], self._info()

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply one of the nine forces; reward 1 on reaching the goal, else 0."""
        if self._done:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {N_ACTIONS - 1}], got {action!r}")
        out = self._core.step(np.array([int(action)]))
        terminated, truncated = bool(out.terminated[0]), bool(out.truncated[0])
        self._done = terminated or truncated
        return out.obs[0], float(out.reward[0]), terminated, truncated, self._info()
