"""Numbers where the paper has pictures: AUROC, rank correlation, goal ratio per bin (numpy only).

Scores keep their own direction: reliability is higher = more trustworthy, RND
uncertainty higher = less known; :func:`auroc` asks "does the positive set score
higher?", so pass RND's uncertainty negated (or swap the sets) to compare it
with reliability.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


class GoalRatio(NamedTuple):
    """Goal ratio per bin of the start score (Fig. 14).

    :ivar edges: bin edges, ``(k + 1,)``.
    :ivar ratios: fraction of episodes that reached the goal per bin, NaN for empty bins.
    :ivar counts: episodes per bin.
    """

    edges: np.ndarray
    ratios: np.ndarray
    counts: np.ndarray


def _finite_1d(x: Any, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite; it has {int(np.sum(~np.isfinite(a)))} NaN/inf values")
    return a


def rankdata(x: Any) -> np.ndarray:
    """Ranks from 1, ties given the mean of the ranks they span (scipy's ``"average"``).

    :param x: values, ``(n,)``.
    :return: float ranks, ``(n,)``.
    """
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    order = np.argsort(a, kind="mergesort")
    sorted_a = a[order]
    starts = np.flatnonzero(np.r_[True, sorted_a[1:] != sorted_a[:-1]])
    ends = np.r_[starts[1:], a.size]
    mean_rank = (starts + ends + 1) / 2.0
    ranks = np.empty(a.size)
    ranks[order] = np.repeat(mean_rank, ends - starts)
    return ranks


def auroc(positive_scores: Any, negative_scores: Any) -> float:
    """Probability that a positive scores higher than a negative; ties count half.

    Computed as the Mann-Whitney ``U`` of the positives over ``n_pos * n_neg``.

    :param positive_scores: scores of the positive set (e.g. starts on the ring).
    :param negative_scores: scores of the negative set (e.g. starts outside the arena).
    :return: AUROC in ``[0, 1]``; 0.5 is chance.
    """
    pos = _finite_1d(positive_scores, "positive_scores")
    neg = _finite_1d(negative_scores, "negative_scores")
    if pos.size == 0 or neg.size == 0:
        raise ValueError(f"auroc needs both sets non-empty, got {pos.size} positives and {neg.size} negatives")
    ranks = rankdata(np.concatenate([pos, neg]))
    u = ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u) / (pos.size * neg.size)


def spearman(x: Any, y: Any) -> float:
    """Spearman rank correlation of ``x`` and ``y`` (e.g. start reliability vs success).

    :param x: first variable.
    :param y: second variable (booleans are fine).
    :return: the correlation, NaN when either variable is constant.
    """
    a, b = _finite_1d(x, "x"), _finite_1d(y, "y")
    if a.shape != b.shape:
        raise ValueError(f"x and y must have the same length, got {a.size} and {b.size}")
    if a.size < 2 or np.all(a == a[0]) or np.all(b == b[0]):
        return float("nan")
    return float(np.corrcoef(rankdata(a), rankdata(b))[0, 1])


def goal_ratio_by_bin(start_scores: Any, reached: Any, bins: Any = None) -> GoalRatio:
    """Fraction of episodes reaching the goal per bin of the score at their start (Fig. 14).

    Bins are half-open ``[e_k, e_{k+1})`` except the last, which includes its right
    edge; scores outside the edges are left out.

    :param start_scores: score at each episode's start, ``(B,)``.
    :param reached: whether each episode reached the goal, ``(B,)``.
    :param bins: bin edges; ``None`` means ``np.linspace(0, 1, 11)``.
    :return: ``GoalRatio(edges, ratios, counts)``.
    """
    s = _finite_1d(start_scores, "start_scores")
    r = np.asarray(reached, dtype=bool).reshape(-1)
    if s.shape != r.shape:
        raise ValueError(f"start_scores and reached must have the same length, got {s.size} and {r.size}")
    edges = np.linspace(0.0, 1.0, 11) if bins is None else np.asarray(bins, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"bins must be increasing edges, got {edges}")
    keep = (s >= edges[0]) & (s <= edges[-1])
    idx = np.clip(np.searchsorted(edges, s[keep], side="right") - 1, 0, edges.size - 2)
    counts = np.bincount(idx, minlength=edges.size - 1).astype(np.float64)
    sums = np.bincount(idx, weights=r[keep].astype(np.float64), minlength=edges.size - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratios = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return GoalRatio(edges, ratios, counts.astype(np.int64))
