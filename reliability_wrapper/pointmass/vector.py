"""Many copies of the point-mass task stepped at once in numpy.

- :class:`PointMassBatch`: the numpy core (state arrays, one vectorised step, no
  autoreset); :mod:`reliability_wrapper.pointmass.rollout` rolls out from it directly.
- :class:`PointMassVecEnv`: a :class:`gymnasium.vector.VectorEnv` with autoreset in
  ``SAME_STEP`` mode by default (what TorchRL's ``GymWrapper`` accepts), laid out like
  :class:`gymnasium.vector.SyncVectorEnv`: ``infos["final_obs"]`` and
  ``infos["final_info"]`` with their ``_``-masks on the steps that end episodes;
  ``NEXT_STEP`` and ``DISABLED`` as gymnasium defines them.
- :mod:`reliability_wrapper.pointmass.sb3`: an SB3 ``VecEnv`` over it.

The step uses the functions of :mod:`reliability_wrapper.pointmass.env`, so its
numbers equal :class:`~reliability_wrapper.pointmass.env.PointMassGoalEnv`'s for
the same starts and actions. Copy ``i`` draws its ring starts from its own
generator, seeded with ``seed + i`` like ``SyncVectorEnv`` seeds its envs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .._validation import check_flag
from .env import (
    FRAME_DIM,
    GOAL_RADIUS,
    MAX_STEPS,
    N_ACTIONS,
    N_FRAMES,
    NO_RENDER,
    OBS_DIM,
    as_point,
    check_starts,
    flatten_frames,
    frame_from_state,
    goal_distance,
    initial_frames,
    is_outside,
    physics_step,
    push_frame,
    ring_starts,
    speed_of,
    step_reward,
)

INFO_KEYS = ("position", "velocity", "distance", "reached", "is_success", "outside")


@dataclass
class BatchStep:
    """What one :meth:`PointMassBatch.step` returns (arrays over the batch).

    :param obs: float32 observations after the step, ``(B, 20)``.
    :param reward: rewards, ``(B,)``.
    :param terminated: goal reached or (with ``terminate_outside``) arena left.
    :param truncated: step limit hit without termination.
    :param reached: ``d_{t+1} < 10``.
    :param distance: ``d_{t+1}``.
    """

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    reached: np.ndarray
    distance: np.ndarray


class PointMassBatch:
    """State of ``num_envs`` copies of the task, stepped together; no autoreset.

    :param num_envs: number of copies.
    :param terminate_outside: whether leaving the arena terminates (and pays -10).
    :param max_steps: steps after which a copy is truncated.
    """

    def __init__(self, num_envs: int, terminate_outside: bool = True, max_steps: int = MAX_STEPS) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        self.num_envs = int(num_envs)
        self.terminate_outside = check_flag("terminate_outside", terminate_outside)
        self.max_steps = int(max_steps)
        self.pos = np.zeros((self.num_envs, 2))
        self.vel = np.zeros((self.num_envs, 2))
        self.frames = np.zeros((self.num_envs, N_FRAMES, FRAME_DIM))
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.reached = np.zeros(self.num_envs, dtype=bool)

    def set_state(self, index: np.ndarray | slice, pos: np.ndarray, vel: np.ndarray | None = None) -> None:
        """Start new episodes in the copies ``index``.

        :param index: indices (or a slice or boolean mask) of the copies.
        :param pos: start positions, broadcastable to ``(len(index), 2)``.
        :param vel: start velocities (zero when ``None``).
        """
        self.pos[index] = pos
        self.vel[index] = 0.0 if vel is None else vel
        self.frames[index] = initial_frames(frame_from_state(self.pos[index], self.vel[index]))
        self.steps[index] = 0
        self.reached[index] = False

    def observations(self) -> np.ndarray:
        """Current float32 observations, ``(B, 20)`` (a new array)."""
        return flatten_frames(self.frames)

    def step(self, actions: np.ndarray) -> BatchStep:
        """Step every copy once.

        :param actions: int array ``(B,)`` in ``0..8`` (not checked here).
        :return: the step's arrays.
        """
        d_before = goal_distance(self.pos)
        self.pos, self.vel = physics_step(self.pos, self.vel, actions)
        d_after = goal_distance(self.pos)
        self.reached = d_after < GOAL_RADIUS
        left = is_outside(self.pos) & self.terminate_outside
        reward = step_reward(d_before, d_after, speed_of(self.vel), left)
        self.frames = push_frame(self.frames, frame_from_state(self.pos, self.vel))
        self.steps += 1
        terminated = self.reached | left
        truncated = ~terminated & (self.steps >= self.max_steps)
        return BatchStep(self.observations(), reward, terminated, truncated, self.reached.copy(), d_after)

    def info(self) -> dict[str, np.ndarray]:
        """Info arrays of the current states, keyed as :data:`INFO_KEYS`."""
        return {
            "position": self.pos.copy(),
            "velocity": self.vel.copy(),
            "distance": goal_distance(self.pos),
            "reached": self.reached.copy(),
            "is_success": self.reached.copy(),
            "outside": is_outside(self.pos),
        }


class PointMassVecEnv(VectorEnv):
    """Batched :class:`~reliability_wrapper.pointmass.env.PointMassGoalEnv` (gymnasium vector API).

    Autoreset is ``SAME_STEP`` by default: the observation returned on an ending step is the
    next episode's first one; the ending observation is in ``infos["final_obs"]`` (object
    array, ``None`` elsewhere) and its info in ``infos["final_info"]``. ``NEXT_STEP``
    (gymnasium's default, which its observation wrappers need) returns the ending observation
    and resets on the copy's next step (reward 0, action ignored); ``DISABLED`` never resets:
    call ``reset(options={"reset_mask": mask})``. Every mode gives what
    :class:`gymnasium.vector.SyncVectorEnv` of the single env gives in that mode.

    :param num_envs: number of copies.
    :param quadrant: ``None`` for the whole ring, ``1..4`` for Eq. 19.
    :param start: a fixed start ``(x, y)`` for every episode instead of the ring.
    :param terminate_outside: whether leaving the arena ends the episode with -10.
    :param max_steps: episode length limit.
    :param render_mode: only ``None`` is supported.
    :param autoreset_mode: ``SAME_STEP`` (default; what TorchRL's ``GymWrapper`` and the SB3
        adapter read), ``NEXT_STEP`` or ``DISABLED`` (an :class:`~gymnasium.vector.AutoresetMode` or its value).
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        num_envs: int,
        *,
        quadrant: int | None = None,
        start: Sequence[float] | np.ndarray | None = None,
        terminate_outside: bool = True,
        max_steps: int = MAX_STEPS,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"PointMassVecEnv has no render modes, got render_mode={render_mode!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            modes = [m.value for m in AutoresetMode]
            raise ValueError(f"autoreset_mode must be an AutoresetMode or one of {modes}, got {autoreset_mode!r}") from None
        self._core = PointMassBatch(num_envs, terminate_outside, max_steps)
        self.num_envs = self._core.num_envs
        self.quadrant, self.start = check_starts(quadrant, start)
        self.terminate_outside = self._core.terminate_outside
        self.max_steps = self._core.max_steps
        self.render_mode = None
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.autoreset_mode = mode  # read by TorchRL's GymWrapper
        self.single_observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.single_action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: list[np.random.Generator] | None = None
        self._needs_reset = True
        self._ended = np.zeros(self.num_envs, dtype=bool)  # ended, not yet reset (NEXT_STEP, DISABLED)

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every copy, or the copies of ``options["reset_mask"]``.

        :param seed: ``int`` seeds copy ``i`` with ``seed + i``; a list gives one seed
            per copy (``None`` keeps that copy's generator); ``None`` keeps them all. With a
            ``reset_mask`` only the masked copies are seeded.
        :param options: ``{"start": (x, y)}`` for all copies or ``{"starts": (B, 2)}``
            per copy, this reset only (autoresets draw from the ring, or ``start``);
            ``{"reset_mask": (B,) bool array}`` resets only those copies (as ``SyncVectorEnv``).
        :return: ``(observations, infos)``; with a mask the infos cover the masked copies.
        """
        opts = dict(options or {})
        mask = self._reset_mask(opts.pop("reset_mask", None))
        start, starts = opts.pop("start", None), opts.pop("starts", None)
        if opts:
            raise ValueError(f"unknown reset options {sorted(opts)}; known: 'start', 'starts', 'reset_mask'")
        if start is not None and starts is not None:
            raise ValueError("give either options['start'] or options['starts'], not both")
        pos = None if starts is None else np.asarray(starts, dtype=np.float64)
        if pos is not None and (pos.shape != (self.num_envs, 2) or not np.all(np.isfinite(pos))):
            raise ValueError(f"options['starts'] must be finite with shape ({self.num_envs}, 2), got {pos.shape}")
        point = None if start is None else as_point(start, "options['start']")
        self._seed(seed, mask)
        index = np.flatnonzero(mask)
        if pos is not None:
            self._core.set_state(index, pos[index])
        elif point is not None:
            self._core.set_state(index, point)
        else:
            self._reset_copies(index)
        self._ended[index] = False
        self._needs_reset = False
        return self._core.observations(), self._masked(self._core.info(), mask)

    def _reset_mask(self, mask: Any) -> np.ndarray:
        if mask is None:
            return np.ones(self.num_envs, dtype=bool)
        if not isinstance(mask, np.ndarray) or mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},) with a True, got {mask!r}")
        if self._needs_reset:
            raise RuntimeError("reset() every copy once before resetting some with options['reset_mask']")
        return mask.copy()

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every copy; with ``SAME_STEP`` copies whose episode ends are reset in the same call.

        :param actions: integers in ``0..8``, shape ``(num_envs,)``.
        :return: ``(observations, rewards, terminations, truncations, infos)``.
        """
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions)
        if a.shape != (self.num_envs,) or a.dtype.kind not in "iu":
            raise ValueError(f"actions must be {self.num_envs} integers, got shape {a.shape} dtype {a.dtype}")
        if a.size and (a.min() < 0 or a.max() >= N_ACTIONS):
            raise ValueError(f"actions must lie in [0, {N_ACTIONS - 1}], got min {a.min()} max {a.max()}")
        if self.autoreset_mode is AutoresetMode.DISABLED and self._ended.any():
            raise RuntimeError(
                f"copies {np.flatnonzero(self._ended).tolist()} have ended and autoreset is DISABLED; "
                "reset them with reset(options={'reset_mask': mask})"
            )
        out = self._core.step(a)
        if self.autoreset_mode is not AutoresetMode.SAME_STEP:
            return self._step_next_or_disabled(out)
        done = out.terminated | out.truncated
        infos: dict[str, Any] = {}
        obs = out.obs
        if done.any():
            idx = np.flatnonzero(done)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in idx:
                final_obs[i] = obs[i].copy()
            final_info = self._masked(self._core.info(), done)  # the ending states, before the reset
            self._reset_copies(idx)
            obs = self._core.observations()
            infos.update({"final_obs": final_obs, "_final_obs": done.copy()})
            infos.update({"final_info": final_info, "_final_info": done.copy()})
        infos.update(self._with_masks(self._core.info()))
        return obs, out.reward, out.terminated, out.truncated, infos

    def _step_next_or_disabled(self, out: BatchStep) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """NEXT_STEP: the copies that ended on the last step are reset now (reward 0, not done); DISABLED: none."""
        reward, terminated, truncated, obs = out.reward, out.terminated, out.truncated, out.obs
        idx = np.flatnonzero(self._ended)
        if idx.size:  # only in NEXT_STEP: DISABLED refused the step
            self._reset_copies(idx)
            reward[idx], terminated[idx], truncated[idx] = 0.0, False, False
            obs = self._core.observations()
        self._ended = terminated | truncated
        return obs, reward, terminated, truncated, self._with_masks(self._core.info())

    def render(self) -> None:
        """Not supported: the env has no render modes.

        :raises NotImplementedError: always.
        """
        raise NotImplementedError(NO_RENDER.format(type(self).__name__))

    def _with_masks(self, info: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self._masked(info, np.ones(self.num_envs, dtype=bool))

    @staticmethod
    def _masked(info: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
        """``SyncVectorEnv``'s layout: each key's values where ``mask`` (zeros elsewhere) and its ``_key`` mask."""
        out: dict[str, np.ndarray] = {}
        for key, value in info.items():
            if mask.all():
                out[key] = value
            else:
                out[key] = np.zeros_like(value)
                out[key][mask] = value[mask]
            out[f"_{key}"] = mask.copy()
        return out

    def _seed(self, seed: int | Sequence[int | None] | None, mask: np.ndarray) -> None:
        if self._rngs is None:
            self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        if seed is None:
            return
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            self._np_random, self._np_random_seed = seeding.np_random(int(seed))
            seeds: Sequence[int | None] = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or {self.num_envs} seeds, got {len(seeds)}")
        for i, s in enumerate(seeds):
            if s is not None and mask[i]:
                self._rngs[i] = seeding.np_random(int(s))[0]

    def _reset_copies(self, idx: np.ndarray) -> None:
        if self.start is not None:
            self._core.set_state(idx, self.start)
            return
        assert self._rngs is not None
        pos = np.empty((len(idx), 2))
        for row, i in enumerate(idx):
            pos[row] = ring_starts(1, self._rngs[i], self.quadrant)[0]
        self._core.set_state(idx, pos)
