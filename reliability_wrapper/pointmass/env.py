"""The point-mass goal task of Yoshioka & Hashimoto (Sec. 3.1-3.3, Eqs. 4-13, 19).

One gymnasium env, :class:`PointMassGoalEnv`, and the numpy functions it is built
from. The batched env in :mod:`reliability_wrapper.pointmass.vector` calls the same
functions on ``(B, ...)`` arrays, so both produce the same numbers.

Physics (semi-implicit Euler, ``dt = 1``, ``m = 10``, ``kappa = 2``):
``v <- v + (f - kappa v) / m``, then ``p <- p + v dt``. The goal is at the origin.

Actions (Eq. 7): ``a = 0`` is no force; ``a = k`` for ``k = 1..8`` is the force
``10 * (sin(theta), cos(theta))`` with ``theta = (k - 1) pi / 4``, so ``1`` = +y,
``2`` = (+x, +y), ``3`` = +x, ``4`` = (+x, -y), ``5`` = -y, ``6`` = (-x, -y),
``7`` = -x, ``8`` = (-x, +y). The terminal speed is ``10 / 2 = 5``.

Reward of the step ``t -> t + 1`` (Eqs. 8-11): ``r_dev = -d_t / (400 sqrt 2) - 0.1``
with the distance *before* the step; if ``d_{t+1} <= d_t`` add
``r_dec = 0.03 + 0.07 |1 - arccos(clip((d_{t+1} - d_t) / |v_{t+1}|, -1, 1)) / (pi/2)|``;
when ``|v_{t+1}| = 0`` (then ``d_{t+1} = d_t``) the ratio is taken as 0, so
``r_dec = 0.03``; ``-10`` on the step that leaves the arena (``|x| > 400`` or
``|y| > 400`` after the step), paid only when leaving ends the episode.

Observation (Eq. 12): the frame ``[vx/5, vy/5, dx/800, dy/800]`` with
``(dx, dy) = goal - position``, stacked with the previous four frames, oldest
first and newest last (20 float32 values). At reset the four past frames repeat
the first frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .._validation import check_flag, check_int

ARENA_HALF = 400.0
GOAL_RADIUS = 10.0
GOAL = (0.0, 0.0)
MASS = 10.0
KAPPA = 2.0
DT = 1.0
FORCE = 10.0
TERMINAL_SPEED = FORCE / KAPPA
VEL_SCALE = 5.0
POS_SCALE = 800.0
N_ACTIONS = 9
FRAME_DIM = 4
N_FRAMES = 5
OBS_DIM = FRAME_DIM * N_FRAMES
MAX_STEPS = 240
RING_INNER = 200.0
RING_OUTER = 300.0
OUT_PENALTY = -10.0
DEV_SCALE = 400.0 * math.sqrt(2.0)
GRID_COORDS = np.arange(-700.0, 701.0, 70.0)
NO_RENDER = (
    "{} has no render modes (render_mode must be None); draw roll-outs with "
    "reliability_wrapper.pointmass.plots (trajectories, score maps) instead"
)


def _make_forces() -> np.ndarray:
    theta = np.arange(8) * (np.pi / 4.0)
    f = FORCE * np.stack([np.sin(theta), np.cos(theta)], axis=1)
    f[np.abs(f) < 1e-9] = 0.0  # sin(pi) is 1.2e-16, not 0: make the axes exact
    out = np.vstack([np.zeros((1, 2)), f])
    out.setflags(write=False)
    return out


FORCES = _make_forces()
"""``(9, 2)`` force of each action, ``FORCES[a] = (f_x, f_y)`` (Eq. 7)."""


def physics_step(pos: np.ndarray, vel: np.ndarray, actions: np.ndarray | int) -> tuple[np.ndarray, np.ndarray]:
    """One semi-implicit Euler step: ``v <- v + (f - kappa v) / m``, ``p <- p + v dt``.

    :param pos: positions, shape ``(..., 2)``.
    :param vel: velocities, shape ``(..., 2)``.
    :param actions: action indices in ``0..8``, shape ``(...)``.
    :return: the new ``(pos, vel)``.
    """
    force = FORCES[actions]
    new_vel = vel + (force - KAPPA * vel) / MASS
    return pos + new_vel * DT, new_vel


def goal_distance(pos: np.ndarray) -> np.ndarray:
    """Euclidean distance to the goal.

    :param pos: positions, shape ``(..., 2)``.
    :return: distances, shape ``(...)``.
    """
    dx = GOAL[0] - pos[..., 0]
    dy = GOAL[1] - pos[..., 1]
    return np.sqrt(dx * dx + dy * dy)


def speed_of(vel: np.ndarray) -> np.ndarray:
    """Length of velocities ``(..., 2)``, shape ``(...)``."""
    return np.sqrt(vel[..., 0] * vel[..., 0] + vel[..., 1] * vel[..., 1])


def is_outside(pos: np.ndarray) -> np.ndarray:
    """Whether a position lies outside the arena of Eq. 5 (``|x| > 400`` or ``|y| > 400``).

    :param pos: positions, shape ``(..., 2)``.
    :return: boolean array, shape ``(...)``.
    """
    return (np.abs(pos[..., 0]) > ARENA_HALF) | (np.abs(pos[..., 1]) > ARENA_HALF)


def approach_bonus(d_before: np.ndarray, d_after: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """``r_dec`` of Eq. 9, without the ``d_{t+1} <= d_t`` condition.

    The ratio ``(d_after - d_before) / speed`` is clipped to ``[-1, 1]``; at
    ``speed == 0`` it is taken as 0 (``arccos = pi/2``, bonus 0.03).

    :param d_before: distance ``d_t`` before the step.
    :param d_after: distance ``d_{t+1}`` after the step.
    :param speed: ``|v_{t+1}|``, the length of the step's displacement.
    :return: the bonus, in ``[0.03, 0.1]``.
    """
    speed = np.asarray(speed, dtype=np.float64)
    moving = speed > 0.0
    ratio = np.where(moving, (d_after - d_before) / np.where(moving, speed, 1.0), 0.0)
    ratio = np.clip(ratio, -1.0, 1.0)
    return 0.03 + 0.07 * np.abs(1.0 - np.arccos(ratio) / (np.pi / 2.0))


def reward_terms(
    d_before: np.ndarray, d_after: np.ndarray, speed: np.ndarray, penalised: np.ndarray | bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three reward terms of Eqs. 8-11.

    :param d_before: distance ``d_t`` before the step.
    :param d_after: distance ``d_{t+1}`` after the step.
    :param speed: ``|v_{t+1}|``.
    :param penalised: whether the step pays the ``-10`` for leaving the arena.
    :return: ``(r_dev, r_dec, r_done)``; ``r_dec`` is 0 where the distance grew.
    """
    r_dev = -np.asarray(d_before, dtype=np.float64) / DEV_SCALE - 0.1
    r_dec = np.where(d_after <= d_before, approach_bonus(d_before, d_after, speed), 0.0)
    r_done = np.where(penalised, OUT_PENALTY, 0.0)
    return r_dev, r_dec, r_done


def step_reward(
    d_before: np.ndarray, d_after: np.ndarray, speed: np.ndarray, penalised: np.ndarray | bool
) -> np.ndarray:
    """Total reward of Eq. 11, ``r_dev + r_dec + r_done``; parameters as in :func:`reward_terms`."""
    r_dev, r_dec, r_done = reward_terms(d_before, d_after, speed, penalised)
    return r_dev + r_dec + r_done


def frame_from_state(pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """One observation frame of Eq. 12, ``[vx/5, vy/5, dx/800, dy/800]`` (float64).

    :param pos: positions, shape ``(..., 2)``.
    :param vel: velocities, shape ``(..., 2)``.
    :return: frames, shape ``(..., 4)``.
    """
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.asarray(vel, dtype=np.float64)
    return np.stack(
        [
            vel[..., 0] / VEL_SCALE,
            vel[..., 1] / VEL_SCALE,
            (GOAL[0] - pos[..., 0]) / POS_SCALE,
            (GOAL[1] - pos[..., 1]) / POS_SCALE,
        ],
        axis=-1,
    )


def initial_frames(frame: np.ndarray) -> np.ndarray:
    """The frame stack at reset: the first frame five times.

    :param frame: frames, shape ``(..., 4)``.
    :return: stacks, shape ``(..., 5, 4)``.
    """
    return np.repeat(np.asarray(frame)[..., None, :], N_FRAMES, axis=-2)


def push_frame(frames: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Drop the oldest frame and append ``frame`` as the newest.

    :param frames: stacks, shape ``(..., 5, 4)``, oldest first.
    :param frame: new frames, shape ``(..., 4)``.
    :return: new stacks, shape ``(..., 5, 4)``.
    """
    return np.concatenate([frames[..., 1:, :], frame[..., None, :]], axis=-2)


def flatten_frames(frames: np.ndarray) -> np.ndarray:
    """Frame stacks as network input.

    :param frames: stacks, shape ``(..., 5, 4)``.
    :return: float32 observations, shape ``(..., 20)``.
    """
    return frames.reshape(*frames.shape[:-2], OBS_DIM).astype(np.float32)


def observation_from_state(pos: Any, vel: Any, past_frames: np.ndarray | None = None) -> np.ndarray:
    """The 20-value observation of a state.

    :param pos: positions, shape ``(..., 2)``.
    :param vel: velocities, shape ``(..., 2)``.
    :param past_frames: the four previous frames, shape ``(..., 4, 4)``, oldest first;
        ``None`` repeats the current frame (the stack right after reset).
    :return: float32 observations, shape ``(..., 20)``.
    """
    frame = frame_from_state(pos, vel)
    if past_frames is None:
        return flatten_frames(initial_frames(frame))
    past = np.asarray(past_frames, dtype=np.float64)
    if past.shape[-2:] != (N_FRAMES - 1, FRAME_DIM):
        raise ValueError(f"past_frames must have shape (..., 4, 4), got {past.shape}")
    return flatten_frames(np.concatenate([past, frame[..., None, :]], axis=-2))


def decode_observation(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity of the newest frame of observations.

    :param obs: observations, shape ``(..., 20)``.
    :return: ``(pos, vel)``, each ``(..., 2)`` float64.
    """
    obs = np.asarray(obs, dtype=np.float64)
    if obs.shape[-1] != OBS_DIM:
        raise ValueError(f"observations must have {OBS_DIM} values in the last axis, got shape {obs.shape}")
    vel = obs[..., -4:-2] * VEL_SCALE
    pos = np.asarray(GOAL) - obs[..., -2:] * POS_SCALE
    return pos, vel


def check_quadrant(quadrant: int | None) -> int | None:
    """Validate a quadrant index of Eq. 19.

    :param quadrant: ``None`` (the whole ring) or ``1..4``.
    :return: the quadrant.
    """
    if quadrant is None:
        return None
    try:
        return check_int("quadrant", quadrant, low=1, high=4)
    except ValueError:
        raise ValueError(f"quadrant must be None or one of the ints 1, 2, 3, 4, got {quadrant!r}") from None


def check_starts(quadrant: int | None, start: Sequence[float] | np.ndarray | None) -> tuple[int | None, np.ndarray | None]:
    """Validate an env's start choice: ring starts in ``quadrant`` (or the whole ring), or one fixed ``start``.

    :return: ``(quadrant, start)`` checked; both given is refused (one would be ignored).
    """
    quadrant = check_quadrant(quadrant)
    point = None if start is None else as_point(start, "start")
    if quadrant is not None and point is not None:
        raise ValueError(f"pass quadrant= (ring starts in quadrant {quadrant}) or start= (one fixed start), not both")
    return quadrant, point


def ring_starts(n: int, rng: np.random.Generator | int | None, quadrant: int | None = None) -> np.ndarray:
    """Random start positions on the ring ``200 <= d <= 300`` (Eq. 4) or one quadrant of it (Eq. 19).

    Uniform in area: ``d = sqrt(U(200^2, 300^2))``, then the angle uniform on
    ``[0, 2 pi)`` or on ``[pi/2 (i-1), pi/2 i)`` for quadrant ``i``. Draws ``d`` for
    all ``n`` first, then the angles.

    :param n: number of starts.
    :param rng: a numpy generator, or a seed for a new one.
    :param quadrant: ``None`` for the whole ring, ``1..4`` for Eq. 19.
    :return: positions, shape ``(n, 2)``.
    """
    quadrant = check_quadrant(quadrant)
    n = check_int("n", n, low=0)
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)
    lo, hi = (0.0, 2.0 * np.pi) if quadrant is None else (np.pi / 2.0 * (quadrant - 1), np.pi / 2.0 * quadrant)
    d = np.sqrt(rng.uniform(RING_INNER**2, RING_OUTER**2, size=n))
    theta = rng.uniform(lo, hi, size=n)
    return np.stack([d * np.cos(theta), d * np.sin(theta)], axis=1)


def grid_starts() -> np.ndarray:
    """The 441 evaluation starts of Eq. 13, x-major: row ``21 i + j`` is ``(x_i, y_j)``.

    ``x_i = y_i = -700 + 70 i`` for ``i = 0..20``.

    :return: positions, shape ``(441, 2)``.
    """
    xs, ys = np.meshgrid(GRID_COORDS, GRID_COORDS, indexing="ij")
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def as_point(value: Any, what: str) -> np.ndarray:
    """A finite ``(2,)`` float64 array, or a ``ValueError`` naming ``what``.

    :param value: anything array-like with two numbers.
    :param what: name used in the error message.
    :return: the point.
    """
    p = np.asarray(value, dtype=np.float64)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{what} must be two finite numbers (x, y), got {value!r}")
    return p.copy()


class PointMassGoalEnv(gym.Env[np.ndarray, np.int64]):
    """The point-mass goal task (gymnasium 1.x); see the module docstring for the equations.

    Ends with ``terminated=True`` when the goal is reached (``d < 10``) or the arena
    is left (only with ``terminate_outside``), and with ``truncated=True`` after
    ``max_steps`` steps otherwise. With ``terminate_outside=False`` (the evaluation
    mode of Eq. 13) leaving the arena neither ends the episode nor pays the -10.
    ``info`` holds ``position``, ``velocity``, ``distance``, ``reached``,
    ``is_success`` (= ``reached``, for SB3) and ``outside`` (outside the arena now).

    :param quadrant: ``None`` to start anywhere on the ring (Eq. 4), ``1..4`` for Eq. 19.
    :param start: a fixed start ``(x, y)`` instead of the ring (Eq. 13 evaluation); not with ``quadrant``.
    :param terminate_outside: whether leaving the arena ends the episode with -10.
    :param max_steps: episode length limit.
    :param render_mode: only ``None`` is supported.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        quadrant: int | None = None,
        start: Sequence[float] | np.ndarray | None = None,
        terminate_outside: bool = True,
        max_steps: int = MAX_STEPS,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"PointMassGoalEnv has no render modes, got render_mode={render_mode!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        self.quadrant, self.start = check_starts(quadrant, start)
        self.terminate_outside = check_flag("terminate_outside", terminate_outside)
        self.max_steps = int(max_steps)
        self.render_mode = None
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._pos: np.ndarray | None = None
        self._vel = np.zeros(2)
        self._frames = np.zeros((N_FRAMES, FRAME_DIM))
        self._steps = 0
        self._done = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode.

        :param seed: seed of the env's generator (only used to draw ring starts).
        :param options: ``{"start": (x, y)}`` for a fixed start this episode,
            ``{"velocity": (vx, vy)}`` for a non-zero initial velocity.
        :return: ``(observation, info)``.
        """
        super().reset(seed=seed)
        opts = dict(options or {})
        start = opts.pop("start", None)
        velocity = opts.pop("velocity", None)
        if opts:
            raise ValueError(f"unknown reset options {sorted(opts)}; known: 'start', 'velocity'")
        if start is not None:
            pos = as_point(start, "options['start']")
        elif self.start is not None:
            pos = self.start.copy()
        else:
            pos = ring_starts(1, self.np_random, self.quadrant)[0]
        self._pos = pos
        self._vel = np.zeros(2) if velocity is None else as_point(velocity, "options['velocity']")
        self._frames = initial_frames(frame_from_state(self._pos, self._vel))
        self._steps = 0
        self._done = False
        return flatten_frames(self._frames), self._info(goal_distance(self._pos), False)

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply one of the nine forces for one time step.

        :param action: integer in ``0..8`` (see the module docstring).
        :return: ``(observation, reward, terminated, truncated, info)``.
        """
        if self._pos is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended; call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {N_ACTIONS - 1}], got {action!r}")
        d_before = goal_distance(self._pos)
        self._pos, self._vel = physics_step(self._pos, self._vel, int(action))
        d_after = goal_distance(self._pos)
        reached = bool(d_after < GOAL_RADIUS)
        left = bool(is_outside(self._pos)) and self.terminate_outside
        reward = float(step_reward(d_before, d_after, speed_of(self._vel), left))
        self._frames = push_frame(self._frames, frame_from_state(self._pos, self._vel))
        self._steps += 1
        terminated = reached or left
        truncated = (not terminated) and self._steps >= self.max_steps
        self._done = terminated or truncated
        return flatten_frames(self._frames), reward, terminated, truncated, self._info(d_after, reached)

    def render(self) -> None:
        """Not supported: the env has no render modes (draw roll-outs with :mod:`reliability_wrapper.pointmass.plots`).

        :raises NotImplementedError: always.
        """
        raise NotImplementedError(NO_RENDER.format(type(self).__name__))

    def _info(self, distance: np.ndarray, reached: bool) -> dict[str, Any]:
        assert self._pos is not None
        return {
            "position": self._pos.copy(),
            "velocity": self._vel.copy(),
            "distance": float(distance),
            "reached": reached,
            "is_success": reached,
            "outside": bool(is_outside(self._pos)),
        }
