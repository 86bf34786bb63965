"""The metrics of ``reliability_quality.py``: ranking (AUROC inside vs outside the arena),
thresholds accepting a share of in-distribution states and their transfer to another
model, and the aggregate over seeds. RND's uncertainty is flipped so that higher means
more trusted for every score.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from reliability_wrapper.metrics import auroc
from reliability_wrapper.pointmass import grid_starts, inside_arena, on_ring, outside_arena

from quality_tables import FACTOR_LEVELS


def _sign(key: str) -> float:
    return -1.0 if key.startswith("rnd/") else 1.0  # flip RND so that higher = more trusted everywhere


def ranking_metrics(res: dict[str, Any]) -> dict[str, float]:
    """AUROC inside-vs-outside and ring-vs-outside per score; untrained and trained ranges."""
    starts = grid_starts()
    inside, outside, ring = inside_arena(starts), outside_arena(starts), on_ring(starts)
    m: dict[str, float] = {}
    for key, s in res["grid"].items():
        s = _sign(key) * s
        m[f"{key}/auroc_inside_vs_outside"] = auroc(s[inside], s[outside])
        m[f"{key}/auroc_ring_vs_outside"] = auroc(s[ring], s[outside])
        both = np.concatenate([res["grid"][key], res["id"][key]])
        m[f"{key}/trained_min"], m[f"{key}/trained_max"] = float(both.min()), float(both.max())
        m[f"{key}/untrained_min"], m[f"{key}/untrained_max"] = float(res["untrained"][key].min()), float(res["untrained"][key].max())
    for tap, f in res.get("id_factor", {}).items():
        for level in FACTOR_LEVELS:
            m[f"reliability/{tap}/id_factor_below_{level:g}"] = float(np.mean(f < level))
    m["train/seconds"] = res["seconds"]
    return m


def threshold(key: str, id_scores: np.ndarray, accept: float) -> float:
    """The score that accepts ``accept`` of ``id_scores``: reliability >= t, RND uncertainty <= t."""
    q = accept if key.startswith("rnd/") else 1.0 - accept
    return float(np.quantile(id_scores, q))


def transfer(key: str, t: float, id_b: np.ndarray, ood_b: np.ndarray) -> tuple[float, float]:
    """False-accept (share of ``ood_b`` accepted) and false-reject (share of ``id_b`` rejected) at ``t``."""
    accept = (lambda s: s <= t) if key.startswith("rnd/") else (lambda s: s >= t)
    return float(np.mean(accept(ood_b))), float(np.mean(~accept(id_b)))


def transfer_metrics(a: dict[str, Any], b: dict[str, Any], accept: float, pair: str) -> dict[str, float]:
    """Threshold from A's in-distribution states, applied unchanged to B."""
    outside = outside_arena(grid_starts())
    m: dict[str, float] = {}
    for key in a["id"]:
        t = threshold(key, a["id"][key], accept)
        fa, fr = transfer(key, t, b["id"][key], b["grid"][key][outside])
        m[f"{key}/transfer_{pair}/threshold"] = t
        m[f"{key}/transfer_{pair}/false_accept"], m[f"{key}/transfer_{pair}/false_reject"] = fa, fr
    return m


def aggregate(per_seed: dict[int, dict[str, float]]) -> dict[str, dict[str, float]]:
    """metric -> {mean, std, min, max, values} over seeds."""
    out = {}
    for key in per_seed[next(iter(per_seed))]:
        v = np.array([m[key] for m in per_seed.values()], dtype=float)
        out[key] = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()), "max": float(v.max()),
                    "values": [float(x) for x in v]}
    return out
