"""Regions of the point-mass plane: inside or outside the arena (Eq. 5), on the training ring (Eq. 4), quadrants (Eq. 19)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .env import RING_INNER, RING_OUTER, is_outside


def _points(starts: Any) -> np.ndarray:
    p = np.asarray(starts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"starts must have shape (B, 2), got {p.shape}")
    return p


def inside_arena(starts: Any) -> np.ndarray:
    """``|x| <= 400`` and ``|y| <= 400`` (Eq. 5).

    :param starts: positions, ``(B, 2)``.
    :return: boolean mask, ``(B,)``.
    """
    return ~is_outside(_points(starts))


def outside_arena(starts: Any) -> np.ndarray:
    """Complement of :func:`inside_arena`.

    :param starts: positions, ``(B, 2)``.
    :return: boolean mask, ``(B,)``.
    """
    return ~inside_arena(starts)


def on_ring(starts: Any, inner: float = RING_INNER, outer: float = RING_OUTER) -> np.ndarray:
    """``inner <= d <= outer``, the training starts of Eq. 4.

    :param starts: positions, ``(B, 2)``.
    :param inner: inner radius.
    :param outer: outer radius.
    :return: boolean mask, ``(B,)``.
    """
    d = np.hypot(*_points(starts).T)
    return (d >= inner) & (d <= outer)


def quadrant_of(positions: Any) -> np.ndarray:
    """Quadrant ``1..4`` of each position's angle, ``[pi/2 (i-1), pi/2 i)`` as in Eq. 19.

    A point on an axis belongs to the quadrant that starts there: ``(+x, 0)`` to 1, ``(0, +y)``
    to 2, ``(-x, 0)`` to 3, ``(0, -y)`` to 4; the origin (no angle) to 1.

    :param positions: positions, ``(B, 2)``.
    :return: int array, ``(B,)``.
    """
    p = _points(positions)
    angle = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2.0 * np.pi)
    return np.minimum((angle // (np.pi / 2.0)).astype(int), 3) + 1
