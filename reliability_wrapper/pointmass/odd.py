"""The operational domain of a guarded point-mass policy: where its guard hands it the controls.

Two views of the same decision:

- :func:`odd_map`: the guard's accept decision for the point mass at rest (or heading for the
  goal at a given speed) at every cell centre of a fine grid over the Eq. 13 extent (a :class:`~reliability_wrapper.pointmass.ScoreMap`
  of 1 = accepted, 0 = fallback), ready for :func:`~reliability_wrapper.pointmass.plots.plot_score_map`;
- :func:`regions`: named masks of the plane (each quadrant's ring, the rest of the arena, outside
  it, near the goal), for :func:`reliability_wrapper.guard.accept_rates`, the same table any
  env can build from its own regions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ..guard import accept_rates
from .env import RING_INNER, RING_OUTER
from .regions import inside_arena, on_ring, quadrant_of
from .rollout import GRID_EXTENT, RolloutResult, ScoreMap
from .sampler import consistent_frames

#: ``accept(obs) -> (n,)`` booleans, True where the policy may act (e.g. ``~guard.decide(...)``).
AcceptFn = Callable[[np.ndarray], Any]

NEAR_GOAL = 100.0


def regions(positions: Any) -> dict[str, np.ndarray]:
    """Named regions of the point-mass plane (they may overlap).

    ``ring_q1`` .. ``ring_q4``: the training ring (Eq. 4) in quadrant ``i`` (Eq. 19);
    ``near_goal``: within 100 of the goal; ``arena_other``: inside the arena, neither on the
    ring nor near the goal; ``outside``: outside the arena (Eq. 5).

    :param positions: ``(n, 2)`` positions.
    :return: region name -> ``(n,)`` boolean mask.
    """
    p = np.asarray(positions, dtype=np.float64)
    quadrant = quadrant_of(p)
    ring = on_ring(p, RING_INNER, RING_OUTER)
    inside = inside_arena(p)
    near = np.hypot(p[:, 0], p[:, 1]) < NEAR_GOAL
    out = {f"ring_q{q}": ring & (quadrant == q) for q in (1, 2, 3, 4)}
    out.update({"near_goal": near, "arena_other": inside & ~ring & ~near, "outside": ~inside})
    return out


def odd_map(
    accept: AcceptFn,
    bins: int = 42,
    extent: tuple[float, float, float, float] = GRID_EXTENT,
    speed: float = 0.0,
    batch_size: int = 4096,
) -> ScoreMap:
    """The guard's decision for the point mass at each cell centre (1 accepted, 0 fallback).

    The state at each centre is at rest (``speed=0``, the frame stack right after a reset) or
    heading straight for the goal at ``speed`` with its past frames rolled back at that velocity
    (:func:`~reliability_wrapper.pointmass.consistent_frames`).

    :param accept: ``accept(obs) -> (n,)`` booleans for ``(n, 20)`` float32 observations.
    :param bins: cells per axis.
    :param extent: ``(xmin, xmax, ymin, ymax)``.
    :param speed: speed toward the goal (the task's terminal speed is 5).
    :param batch_size: observations per call of ``accept``.
    :return: the map (``values[j, i]``: row = y bin, column = x bin), counts 1 per cell.
    """
    x_edges, y_edges = np.linspace(extent[0], extent[1], bins + 1), np.linspace(extent[2], extent[3], bins + 1)
    xc, yc = (x_edges[:-1] + x_edges[1:]) / 2, (y_edges[:-1] + y_edges[1:]) / 2
    ys, xs = np.meshgrid(yc, xc, indexing="ij")
    pos = np.stack([xs.ravel(), ys.ravel()], axis=1)
    heading = -pos / np.maximum(np.hypot(pos[:, :1], pos[:, 1:]), 1e-9)
    obs = consistent_frames(torch.as_tensor(pos), torch.as_tensor(speed * heading)).to(torch.float32).numpy()
    acc = np.concatenate([_bools(accept(obs[i : i + batch_size])) for i in range(0, len(obs), batch_size)])
    return ScoreMap(acc.reshape(bins, bins).astype(np.float64), np.ones((bins, bins), dtype=np.int64), x_edges, y_edges, "guard/accept")


def map_accept_rates(smap: ScoreMap) -> dict[str, dict[str, float]]:
    """Accept rate per :func:`regions` of an :func:`odd_map` (cells weighed equally).

    :param smap: a map of 1 = accepted, 0 = fallback per cell.
    :return: as :func:`reliability_wrapper.guard.accept_rates`.
    """
    xc, yc = (smap.x_edges[:-1] + smap.x_edges[1:]) / 2, (smap.y_edges[:-1] + smap.y_edges[1:]) / 2
    centres = np.stack(np.meshgrid(xc, yc), -1).reshape(-1, 2)  # row-major (y, x), as values
    return accept_rates(smap.values.reshape(-1) > 0.5, regions(centres))


def visited_regions(result: RolloutResult) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Positions of every scored state of a roll-out and their :func:`regions` (for per-step accept rates).

    :param result: a roll-out recorded with ``record_trajectories=True``.
    :return: ``(positions (n, 2), regions)`` in the order of ``result.scores[key][result.step_mask]``.
    """
    if result.positions is None:
        raise ValueError("visited_regions needs positions: roll out with record_trajectories=True")
    pos = result.positions[:, :-1][result.step_mask]
    return pos, regions(pos)


def _bools(x: Any) -> np.ndarray:
    a = np.asarray(x.detach().cpu() if hasattr(x, "detach") else x)
    if a.dtype != bool:
        raise TypeError(f"accept must return booleans, got dtype {a.dtype}")
    return a.reshape(-1)


__all__ = ["NEAR_GOAL", "map_accept_rates", "odd_map", "regions", "visited_regions"]
