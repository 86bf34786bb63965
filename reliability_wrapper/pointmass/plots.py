"""Figures of the paper as PNG files: trajectories, score maps, goal ratio vs reliability.

Built on :class:`matplotlib.figure.Figure` objects, never ``pyplot``: no global
figure state, no GUI backend needed (works under Agg or headless), nothing left
open. Reliability maps use a fixed colour scale ``[0, 1]`` by default so maps of
different models compare; pass ``vmin=None, vmax=None`` for unbounded scores such
as RND uncertainty.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.image import AxesImage
from matplotlib.patches import Circle, Rectangle

from .env import ARENA_HALF, GOAL_RADIUS, RING_INNER, RING_OUTER
from .rollout import GRID_EXTENT, RolloutResult, ScoreMap

PathLike = str | Path


def _arena(ax: Axes, show_ring: bool = False) -> None:
    ax.add_patch(Rectangle((-ARENA_HALF, -ARENA_HALF), 2 * ARENA_HALF, 2 * ARENA_HALF, fill=False, color="0.3", lw=1))
    ax.add_patch(Circle((0.0, 0.0), GOAL_RADIUS, color="k"))
    if show_ring:
        for r in (RING_INNER, RING_OUTER):
            ax.add_patch(Circle((0.0, 0.0), r, fill=False, ls="--", color="0.5", lw=0.8))


def _save(fig: Figure, path: PathLike) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=100, bbox_inches="tight")
    return out


def plot_trajectories(
    result: RolloutResult,
    path: PathLike,
    *,
    color_by: str = "time",
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = "viridis",
    title: str | None = None,
    extent: tuple[float, float, float, float] | None = None,
) -> Path:
    """Trajectories coloured by time (or by a per-step score), start and end markers (Figs. 3, 9, 13).

    Unfilled red circles mark starts, filled red circles the last positions.

    :param result: a roll-out recorded with ``record_trajectories=True``.
    :param path: PNG file to write.
    :param color_by: ``"time"`` or the name of a score in ``result.scores``.
    :param vmin: lower end of the colour scale (``None``: data minimum; time starts at 0).
    :param vmax: upper end of the colour scale (``None``: data maximum).
    :param cmap: matplotlib colour map name.
    :param title: figure title.
    :param extent: ``(xmin, xmax, ymin, ymax)`` of the axes; ``None`` fits the data.
    :return: the path written.
    """
    if result.positions is None:
        raise ValueError("plot_trajectories needs positions: roll out with record_trajectories=True")
    if color_by != "time" and color_by not in result.scores:
        raise KeyError(f"color_by must be 'time' or a score in {sorted(result.scores)}, got {color_by!r}")
    pos = result.positions
    seg = np.stack([pos[:, :-1], pos[:, 1:]], axis=2)  # (B, T, 2 points, 2)
    valid = result.step_mask
    if color_by == "time":
        values = np.broadcast_to(np.arange(result.max_steps, dtype=np.float64), valid.shape)
        label, lo, hi = "step", 0.0 if vmin is None else vmin, result.max_steps if vmax is None else vmax
    else:
        values = result.scores[color_by]
        label, lo, hi = color_by, vmin, vmax
    fig = Figure(figsize=(6.4, 5.6))
    ax = fig.add_subplot()
    lines = LineCollection(seg[valid], array=values[valid], cmap=cmap, linewidths=0.8)
    lines.set_clim(lo, hi)
    ax.add_collection(lines)
    fig.colorbar(lines, ax=ax, label=label)
    ends = pos[np.arange(result.num_episodes), result.lengths]
    ax.scatter(result.starts[:, 0], result.starts[:, 1], s=14, facecolors="none", edgecolors="red", lw=0.8, zorder=3)
    ax.scatter(ends[:, 0], ends[:, 1], s=10, color="red", zorder=3)
    _arena(ax)
    if extent is None:
        pts = pos[np.isfinite(pos[..., 0])]
        lo_xy, hi_xy = pts.min(axis=0) - 20.0, pts.max(axis=0) + 20.0
        extent = (lo_xy[0], hi_xy[0], lo_xy[1], hi_xy[1])
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if title:
        ax.set_title(title)
    return _save(fig, path)


def _draw_map(fig: Figure, ax: Axes, smap: ScoreMap | np.ndarray, vmin: float | None, vmax: float | None,
              cmap: str, title: str | None, colorbar: bool) -> AxesImage:
    values, extent = (smap.values, smap.extent) if isinstance(smap, ScoreMap) else (np.asarray(smap), GRID_EXTENT)
    if values.ndim != 2:
        raise ValueError(f"a score map must be 2-D, got shape {values.shape}")
    colours = matplotlib.colormaps[cmap].with_extremes(bad="0.85")
    image = ax.imshow(np.ma.masked_invalid(values), origin="lower", extent=extent, vmin=vmin, vmax=vmax, cmap=colours)
    _arena(ax, show_ring=True)
    ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    if colorbar:
        fig.colorbar(image, ax=ax)
    return image


def plot_score_map(
    smap: ScoreMap | np.ndarray,
    path: PathLike,
    *,
    vmin: float | None = 0.0,
    vmax: float | None = 1.0,
    cmap: str = "viridis",
    title: str | None = None,
) -> Path:
    """One map of per-cell mean scores (Figs. 4, 5, 10-12, 16, 17b); unvisited cells grey.

    :param smap: a :class:`ScoreMap`, or a ``(ny, nx)`` array on the Eq. 13 grid extent.
    :param path: PNG file to write.
    :param vmin: lower end of the colour scale (0 for reliability; ``None``: data minimum).
    :param vmax: upper end of the colour scale (1 for reliability; ``None``: data maximum).
    :param cmap: matplotlib colour map name.
    :param title: axes title (defaults to the map's key).
    :return: the path written.
    """
    fig = Figure(figsize=(5.6, 4.8))
    ax = fig.add_subplot()
    default = smap.key if isinstance(smap, ScoreMap) else None
    _draw_map(fig, ax, smap, vmin, vmax, cmap, title or default, colorbar=True)
    return _save(fig, path)


def plot_score_maps(
    maps: Mapping[str, ScoreMap | np.ndarray],
    path: PathLike,
    *,
    vmin: float | None = 0.0,
    vmax: float | None = 1.0,
    cmap: str = "viridis",
    ncols: int = 3,
    title: str | None = None,
) -> Path:
    """Several maps side by side on one colour scale (e.g. input / features / both, Fig. 4).

    :param maps: panel title -> map.
    :param path: PNG file to write.
    :param vmin: lower end of the shared colour scale (``None``: minimum over all maps).
    :param vmax: upper end of the shared colour scale (``None``: maximum over all maps).
    :param cmap: matplotlib colour map name.
    :param ncols: panels per row.
    :param title: figure title.
    :return: the path written.
    """
    if not maps:
        raise ValueError("plot_score_maps needs at least one map")
    arrays = [m.values if isinstance(m, ScoreMap) else np.asarray(m) for m in maps.values()]
    finite = np.concatenate([a[np.isfinite(a)] for a in arrays] + [np.zeros(0)])
    lo = vmin if vmin is not None else (float(finite.min()) if finite.size else 0.0)
    hi = vmax if vmax is not None else (float(finite.max()) if finite.size else 1.0)
    ncols = max(1, min(int(ncols), len(maps)))
    nrows = -(-len(maps) // ncols)
    fig = Figure(figsize=(4.2 * ncols + 1.0, 4.0 * nrows))
    axes = fig.subplots(nrows, ncols, squeeze=False)
    image = None
    for ax, (name, m) in zip(axes.flat, maps.items()):
        image = _draw_map(fig, ax, m, lo, hi, cmap, name, colorbar=False)
    for ax in list(axes.flat)[len(maps):]:
        ax.set_visible(False)
    fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_goal_ratio(
    edges: np.ndarray,
    ratios: np.ndarray,
    counts: np.ndarray,
    path: PathLike,
    *,
    title: str | None = None,
    xlabel: str = "reliability at the start",
) -> Path:
    """Goal ratio per bin of the start score, with the episode count on each bar (Fig. 14).

    :param edges: bin edges, ``(k + 1,)``.
    :param ratios: goal ratio per bin (NaN bins are drawn empty).
    :param counts: episodes per bin.
    :param path: PNG file to write.
    :param title: axes title.
    :param xlabel: x-axis label.
    :return: the path written.
    """
    edges, ratios, counts = np.asarray(edges, float), np.asarray(ratios, float), np.asarray(counts)
    if not (edges.size == ratios.size + 1 == counts.size + 1):
        raise ValueError(f"need k + 1 edges for k ratios and counts, got {edges.size}, {ratios.size}, {counts.size}")
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot()
    widths = np.diff(edges)
    ax.bar(edges[:-1], np.nan_to_num(ratios, nan=0.0), width=widths, align="edge", edgecolor="k", color="tab:blue")
    for left, w, n in zip(edges[:-1], widths, counts):
        ax.text(left + w / 2, 1.02, f"n={int(n)}", ha="center", va="bottom", fontsize=7)
    ax.set_xlim(edges[0], edges[-1])
    ax.set_ylim(0.0, 1.12)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("goal ratio")
    if title:
        ax.set_title(title)
    return _save(fig, path)
