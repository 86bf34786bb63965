"""A hand-written goal-seeking controller for the point-mass task: a fallback and a data source."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .._validation import check_number
from .env import FORCES, OBS_DIM, decode_observation

Policy = Callable[[np.ndarray], np.ndarray]


def goal_seeking_policy(damping: float = 0.5) -> Policy:
    """A hand-written controller: the force best aligned with ``unit(goal - p) - damping v / 5``.

    :param damping: weight of the velocity damping term.
    :return: a batched policy (no scores).
    """
    damping = check_number("damping", damping, low=-math.inf)  # NaN would pick action 1 everywhere

    def policy(obs: np.ndarray) -> np.ndarray:
        if obs.ndim != 2 or obs.shape[1] != OBS_DIM:
            raise ValueError(f"expected observations of shape (n, {OBS_DIM}), got {obs.shape}")
        pos, vel = decode_observation(obs)
        to_goal = -pos
        norm = np.linalg.norm(to_goal, axis=1, keepdims=True)
        u = to_goal / np.maximum(norm, 1e-12) - damping * vel / 5.0
        return np.argmax(u @ FORCES[1:].T, axis=1) + 1

    return policy
