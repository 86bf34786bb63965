"""Figures of the quadrant models and of switching (as the paper's Figs. 15-17), one PNG each.

- :func:`quadrant_trajectories`: each quadrant model alone from the grid starts, its training
  starts shaded (Fig. 15).
- :func:`reliability_maps`: reliability per model on the grid (Fig. 16).
- :func:`switch_trajectories`: trajectories of switched pools coloured by the acting model,
  beside the reliability of the acting model (Fig. 17).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import BoundaryNorm, ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle, Wedge

from reliability_wrapper.pointmass import ARENA_HALF, RING_INNER, RING_OUTER, RolloutResult, score_map
from reliability_wrapper.pointmass import plots

LIMIT = (-760.0, 760.0)
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:gray")


def _frame(ax, quadrant: int | None = None) -> None:
    if quadrant is not None:
        lo = 90.0 * (quadrant - 1)
        ax.add_patch(Wedge((0, 0), RING_OUTER, lo, lo + 90.0, width=RING_OUTER - RING_INNER, color="0.8", zorder=0))
    ax.add_patch(Rectangle((-ARENA_HALF, -ARENA_HALF), 2 * ARENA_HALF, 2 * ARENA_HALF, fill=False, ls="--", lw=0.8))
    ax.set_xlim(*LIMIT)
    ax.set_ylim(*LIMIT)
    ax.set_aspect("equal")


def _lines(ax, result: RolloutResult, values: np.ndarray, cmap, norm) -> LineCollection:
    pos = result.positions
    seg = np.stack([pos[:, :-1], pos[:, 1:]], axis=2)
    lc = LineCollection(seg[result.step_mask], array=values[result.step_mask], cmap=cmap, norm=norm, linewidths=0.6)
    ax.add_collection(lc)
    ax.scatter(result.starts[:, 0], result.starts[:, 1], s=6, facecolors="none", edgecolors="red", lw=0.5, zorder=3)
    return lc


def quadrant_trajectories(results: dict[str, RolloutResult], path: Path, title: str) -> Path:
    """A 2 x 2 panel of grid trajectories coloured by time, one per quadrant model (Fig. 15)."""
    fig = Figure(figsize=(10.5, 10.0))
    axes = fig.subplots(2, 2).flat
    lc = None
    for i, (ax, (name, res)) in enumerate(zip(axes, results.items())):
        t = np.broadcast_to(np.arange(res.max_steps, dtype=float), res.step_mask.shape)
        lc = _lines(ax, res, t, "viridis", None)
        lc.set_clim(0, res.max_steps)
        _frame(ax, i + 1)
        ax.set_title(f"{name}: goal from {res.goal_ratio:.0%} of the grid")
    if lc is not None:
        fig.colorbar(lc, ax=list(fig.axes), label="step", shrink=0.6)
    fig.suptitle(title)
    return plots._save(fig, path)


def reliability_maps(results: dict[str, RolloutResult], path: Path, title: str, key: str = "reliability/both") -> Path:
    """Mean reliability per cell of the states each model passed through (Fig. 16)."""
    maps = {name: score_map(res, key) for name, res in results.items() if key in res.scores}
    return plots.plot_score_maps(maps, path, ncols=2, title=title)


def switch_trajectories(results: dict[str, RolloutResult], members: dict[str, tuple[str, ...]], path: Path,
                        title: str) -> Path:
    """Per switched run: trajectories coloured by the acting member (Fig. 17, left of each pair)
    and the acting member's reliability per cell (right)."""
    n = len(results)
    fig = Figure(figsize=(9.0, 4.2 * n))
    axes = fig.subplots(n, 2, squeeze=False)
    for row, (name, res) in zip(axes, results.items()):
        names = members[name]
        cmap = ListedColormap(COLOURS[: len(names)])
        norm = BoundaryNorm(np.arange(len(names) + 1) - 0.5, len(names))
        lc = _lines(row[0], res, res.scores["switch/index"], cmap, norm)
        cb = fig.colorbar(lc, ax=row[0], ticks=range(len(names)), shrink=0.8)
        cb.ax.set_yticklabels(names, fontsize=7)
        _frame(row[0])
        row[0].set_title(f"{name}: goal from {res.goal_ratio:.0%} of the grid", fontsize=9)
        smap = score_map(res, "reliability/both")
        im = row[1].imshow(smap.values, origin="lower", extent=smap.extent, vmin=0.0, vmax=1.0, cmap="viridis")
        fig.colorbar(im, ax=row[1], shrink=0.8, label="reliability of the acting model")
        _frame(row[1])
        row[1].set_title(f"{name}: reliability", fontsize=9)
    fig.suptitle(title)
    return plots._save(fig, path)
