"""Regions of the point-mass plane: inside or outside the arena (Eq. 5), on the training ring (Eq. 4)."""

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
