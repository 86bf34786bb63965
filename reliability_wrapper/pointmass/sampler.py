"""Physically consistent irrelevant states of the point-mass task (forget loss, Eq. 16).

Uniform noise over the 20-d observation box gives frame stacks no trajectory
produces, and an evaluator trained against it learns "coherent vs incoherent"
instead of "visited vs not visited" (see docs/method.md). :class:`ConsistentStateSampler`
draws states the point mass could be in: a position uniform on a square wider
than the arena, a velocity uniform on the disc up to terminal speed, and the four
past frames rolled back at that constant velocity.

Constant velocity is exact under the task's dynamics for terminal-speed motion
along one of the eight force directions (``v = f / kappa`` is a fixed point of
``v <- v + (f - kappa v) / m``); for other velocities it is the first-order
approximation over four steps, which keeps every frame's position and velocity
coherent with its neighbours.
"""

from __future__ import annotations

import torch

from .._validation import check_number
from .env import FRAME_DIM, GOAL, N_FRAMES, OBS_DIM, POS_SCALE, TERMINAL_SPEED, VEL_SCALE


def consistent_frames(pos: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
    """Observations of states moving at constant velocity, laid out like the env's.

    Frame ``k`` (``k = 0`` oldest, ``4`` newest) shows position ``pos - (4 - k) vel``
    and velocity ``vel``.

    :param pos: current positions, ``(n, 2)``.
    :param vel: velocities, ``(n, 2)``.
    :return: observations, ``(n, 20)``, in the dtype of ``pos``.
    """
    if pos.shape != vel.shape or pos.dim() != 2 or pos.shape[1] != 2:
        raise ValueError(f"pos and vel must both have shape (n, 2), got {tuple(pos.shape)} and {tuple(vel.shape)}")
    back = torch.arange(N_FRAMES - 1, -1, -1, dtype=pos.dtype, device=pos.device)  # 4, 3, 2, 1, 0
    past_pos = pos[:, None, :] - back[None, :, None] * vel[:, None, :]
    goal = torch.tensor(GOAL, dtype=pos.dtype, device=pos.device)
    frames = torch.cat(
        [(vel / VEL_SCALE)[:, None, :].expand(-1, N_FRAMES, -1), (goal - past_pos) / POS_SCALE], dim=-1
    )
    return frames.reshape(pos.shape[0], N_FRAMES * FRAME_DIM)


class ConsistentStateSampler:
    """Irrelevant point-mass states: ``sampler(n, generator) -> (n, 20)`` float32.

    Draws only from ``generator`` (never a global RNG); the result lives on the
    generator's device. Positions are uniform on ``[-half_width, half_width]^2``,
    velocities uniform on the disc of radius ``max_speed``, past frames rolled back
    at constant velocity (see :func:`consistent_frames`).

    :param half_width: half side of the position square (the arena's is 400).
    :param max_speed: largest speed (the task's terminal speed is 5).
    """

    def __init__(self, half_width: float = 800.0, max_speed: float = TERMINAL_SPEED) -> None:
        self.half_width = check_number("half_width", half_width, inclusive=False)  # finite: inf draws inf/NaN states
        self.max_speed = check_number("max_speed", max_speed)
        self.obs_dim = OBS_DIM

    def sample_states(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions and velocities of ``n`` random states.

        :param n: number of states.
        :param generator: the only source of randomness.
        :return: ``(pos, vel)``, each ``(n, 2)``.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        device = generator.device
        dtype = torch.float32 if device.type == "mps" else torch.float64
        u = torch.rand((n, 4), generator=generator, dtype=dtype, device=device)
        pos = (2.0 * u[:, :2] - 1.0) * self.half_width
        speed = self.max_speed * torch.sqrt(u[:, 2])
        angle = 2.0 * torch.pi * u[:, 3]
        vel = torch.stack([speed * torch.cos(angle), speed * torch.sin(angle)], dim=1)
        return pos, vel

    def __call__(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """Draw ``n`` observations.

        :param n: number of states.
        :param generator: the only source of randomness.
        :return: float32 observations, ``(n, 20)``.
        """
        pos, vel = self.sample_states(n, generator)
        return consistent_frames(pos, vel).to(torch.float32)

    def __repr__(self) -> str:
        return f"ConsistentStateSampler(half_width={self.half_width}, max_speed={self.max_speed})"
