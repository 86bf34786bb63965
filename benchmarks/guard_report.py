"""The tables of ``benchmarks/guard.py`` across seeds: aggregates, threshold transfer, the two criteria, Markdown.

Sign: reliability higher = more trustworthy (accepted where ``>= threshold``); RND uncertainty higher
= less known (accepted where ``<= threshold``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

KINDS = ("reliability", "rnd")


# -- across seeds --------------------------------------------------------------------
def transfer(cfg: Any, seeds: list[dict[str, Any]]) -> dict[str, float]:
    """False rejects of seed i's threshold on seed j's fresh in-domain states, i != j, per kind and noise."""
    out: dict[str, float] = {}
    nominal = 1.0 - cfg.accept
    for tn in ("clean", "noisy"):
        for kind in KINDS:
            sign = 1.0 if kind == "reliability" else -1.0
            for level in cfg.noise:
                fr = [float(np.mean(sign * b["scores"][f"{tn}/{kind}/test/{level}"] < sign * a["thresholds"][tn][kind]))
                      for i, a in enumerate(seeds) for j, b in enumerate(seeds) if i != j]
                if fr:
                    p = f"transfer/{tn}/{kind}/noise{level}"
                    out[f"{p}/false_reject_mean"], out[f"{p}/false_reject_min"], out[f"{p}/false_reject_max"] = (
                        float(np.mean(fr)), float(np.min(fr)), float(np.max(fr)))
                    out[f"{p}/worst_gap_points"] = 100.0 * float(np.max(np.abs(np.array(fr) - nominal)))
                    out[f"{p}/within_2_points"] = float(out[f"{p}/worst_gap_points"] <= 2.0)
    return out


def aggregate(seeds: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """metric -> {mean, std, min, max, n} over seeds."""
    keys = sorted(set().union(*(s["metrics"] for s in seeds)))
    agg = {}
    for key in keys:
        v = np.array([s["metrics"][key] for s in seeds if key in s["metrics"]], dtype=float)
        v = v[np.isfinite(v)]
        if v.size:
            agg[key] = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()), "max": float(v.max()), "n": int(v.size)}
    return agg


def done_when(cfg: Any, seeds: list[dict[str, Any]], tr: dict[str, float]) -> dict[str, Any]:
    """The two criteria: guarded >= either member on the grid (clean), and transfer within 2 points."""
    lvl = f"noise{cfg.noise[0]}"
    per_seed = []
    for s in seeds:
        m = s["metrics"]
        best = max(m[f"narrow/{lvl}/grid/successes"], m[f"fallback/{lvl}/grid/successes"])
        per_seed.append({kind: m[f"guard/clean/{kind}/{lvl}/grid/successes"] >= best for kind in KINDS})
    return {
        "guard_at_least_either_member": {k: all(p[k] for p in per_seed) for k in KINDS},
        "transfer_within_2_points": {k: bool(tr.get(f"transfer/clean/{k}/{lvl}/within_2_points", float("nan")) == 1.0) for k in KINDS},
    }


def _cell(agg: dict[str, Any], key: str, scale: float = 1.0, digits: int = 3) -> str:
    v = agg.get(key)
    if v is None:
        return "-"
    return f"{scale * v['mean']:.{digits}g} ± {scale * v['std']:.2g}"


def markdown(cfg: Any, agg: dict[str, Any], tr: dict[str, float], done: dict[str, Any]) -> str:
    n = cfg.seeds
    methods = [("narrow", "narrow"), ("fallback", "fallback"), ("guard/clean/reliability", "guard: reliability"),
               ("guard/clean/rnd", "guard: RND"), (f"guard/clean/reliability_hysteresis{cfg.hysteresis[0]}-{cfg.hysteresis[1]}",
               f"guard: reliability, hysteresis {cfg.hysteresis}"), ("guard/noisy/reliability", "guard: reliability, noise-trained"),
               ("guard/noisy/rnd", "guard: RND, noise-trained")]
    lines = [f"#### Roll-outs (mean ± std over {n} seeds; grid = the 441 starts of Eq. 13, ring = {cfg.ring_starts} ring starts)", "",
             "| noise | controller | grid successes | ring success | steps to goal (grid) | fallback share (grid) | false alarms (grid) |",
             "|---|---|---|---|---|---|---|"]
    for level in cfg.noise:
        for key, label in methods:
            p = f"{key}/noise{level}"
            lines.append(f"| {level} | {label} | {_cell(agg, f'{p}/grid/successes')} | {_cell(agg, f'{p}/ring/success_rate')} | "
                         f"{_cell(agg, f'{p}/grid/steps_to_goal')} | {_cell(agg, f'{p}/grid/fallback_share')} | "
                         f"{_cell(agg, f'{p}/grid/false_alarm_share')} |")
    lines += ["", f"#### Calibration, noise and transfer (`{cfg.tap}` tap, accept = {cfg.accept}; FR/FA in %)", "",
              "| estimators | score | noise | AUROC in vs out | FR same model | FA same model | FR other seeds' models (mean, min-max) | worst gap (points) |",
              "|---|---|---|---|---|---|---|---|"]
    for tn in ("clean", "noisy"):
        for kind in KINDS:
            for level in cfg.noise:
                p, t = f"{tn}/{kind}/noise{level}", f"transfer/{tn}/{kind}/noise{level}"
                cross = (f"{100 * tr[f'{t}/false_reject_mean']:.1f} ({100 * tr[f'{t}/false_reject_min']:.1f}-"
                         f"{100 * tr[f'{t}/false_reject_max']:.1f})" if f"{t}/false_reject_mean" in tr else "-")
                gap = f"{tr[f'{t}/worst_gap_points']:.1f}" if f"{t}/worst_gap_points" in tr else "-"
                label = "clean" if tn == "clean" else f"noise {cfg.train_noise}"
                lines.append(f"| {label} | {kind} | {level} | {_cell(agg, f'{p}/auroc')} | {_cell(agg, f'{p}/false_reject', 100)} | "
                             f"{_cell(agg, f'{p}/false_accept', 100)} | {cross} | {gap} |")
    lines += ["", "#### Calibration set size (clean estimators, no noise; FR % over random subsets, pooled over seeds)", "",
              "| states | score | threshold std | FR 5th percentile | FR 95th percentile |", "|---|---|---|---|---|"]
    for size in cfg.calib_sizes:
        for kind in KINDS:
            p = f"clean/{kind}/calib_n{size}"
            lines.append(f"| {size} | {kind} | {_cell(agg, f'{p}/threshold_std', 1, 2)} | {_cell(agg, f'{p}/false_reject_p05', 100)} | "
                         f"{_cell(agg, f'{p}/false_reject_p95', 100)} |")
    lines += ["", "| threshold per seed | " + " | ".join(KINDS) + " |", "|---|---|---|",
              "| clean estimators | " + " | ".join(f"{_cell(agg, f'clean/{k}/threshold', 1, 3)} (min {agg[f'clean/{k}/threshold']['min']:.3g}, "
                                                 f"max {agg[f'clean/{k}/threshold']['max']:.3g})" for k in KINDS) + " |"]
    lines += ["", "#### Operational domain: accept rate per region (guard by reliability, clean)", "",
              f"| region | at rest (42 x 42 cells) | heading for the goal at speed {_cell(agg, 'odd/heading_speed', 1, 2)} (42 x 42 cells) "
              "| states visited from the grid starts |", "|---|---|---|---|"]
    for region in ("ring_q1", "ring_q2", "ring_q3", "ring_q4", "near_goal", "arena_other", "outside"):
        lines.append(f"| {region} | {_cell(agg, f'odd/at_rest/{region}/accept_rate')} | {_cell(agg, f'odd/heading/{region}/accept_rate')} | "
                     f"{_cell(agg, f'odd/visited/{region}/accept_rate')} |")
    lines += ["", "| criterion | reliability | RND |", "|---|---|---|"]
    for name, res in done.items():
        lines.append(f"| {name} | {'yes' if res['reliability'] else 'no'} | {'yes' if res['rnd'] else 'no'} |")
    return "\n".join(lines) + "\n"
