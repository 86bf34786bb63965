"""Markdown tables of ``reliability_quality.py``: AUROC, threshold transfer, the study, transfer detail.

Every function reads the aggregate of one setting (metric -> {mean, std, min, max, values}
over seeds), as ``quality_metrics.aggregate`` returns it.
"""

from __future__ import annotations

import numpy as np

TAPS = ("input", "features", "both")
KINDS = ("reliability", "rnd")
PAIRS = ("seed", "quadrant")
FACTOR_LEVELS = (1.0, 0.9, 0.5)
"""levels of the far-state factor counted on in-distribution states (share of states below each)"""


# -- tables -----------------------------------------------------------------------------
def _cell(agg: dict[str, dict[str, float]], key: str, pct: bool = False) -> str:
    v = agg[key]
    return f"{100 * v['mean']:.1f} ± {100 * v['std']:.1f}" if pct else f"{v['mean']:.3f} ± {v['std']:.3f}"


def auroc_table(agg: dict[str, dict[str, float]], n_seeds: int) -> str:
    """AUROC per tap, reliability vs RND, with per-seed values."""
    lines = [f"| tap | AUROC | reliability (mean ± std, {n_seeds} seeds) | RND | reliability per seed | RND per seed |",
             "|---|---|---|---|---|---|"]
    for tap in TAPS:
        for what in ("inside_vs_outside", "ring_vs_outside"):
            keys = [f"{k}/{tap}/auroc_{what}" for k in KINDS]
            per = ["[" + ", ".join(f"{x:.3f}" for x in agg[k]["values"]) + "]" for k in keys]
            lines.append(f"| {tap} | {what} | {_cell(agg, keys[0])} | {_cell(agg, keys[1])} | {per[0]} | {per[1]} |")
    return "\n".join(lines)


def transfer_table(agg: dict[str, dict[str, float]]) -> str:
    """False-accept / false-reject (%) of a threshold taken on model A and applied to model B."""
    lines = ["| tap | B | reliability false-accept % | reliability false-reject % | RND false-accept % | RND false-reject % "
             "| reliability threshold per seed | RND threshold per seed |", "|---|---|---|---|---|---|---|---|"]
    for tap in TAPS:
        for pair in PAIRS:
            cells = [_cell(agg, f"{k}/{tap}/transfer_{pair}/{e}", pct=True) for k in KINDS for e in ("false_accept", "false_reject")]
            cells += ["[" + ", ".join(f"{x:.3g}" for x in agg[f"{k}/{tap}/transfer_{pair}/threshold"]["values"]) + "]" for k in KINDS]
            lines.append(f"| {tap} | {pair} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def study_table(study: dict[str, dict[str, dict[str, float]]]) -> str:
    """One row per setting: AUROC inside-vs-outside per tap, transfer error (both tap, mean of both pairs), cost."""
    head = ["setting", "rel in", "rel feat", "rel both", "RND in", "RND feat", "RND both",
            "rel FA %", "rel FR %", "RND FA %", "RND FR %", "rel untrained max", "MACs/policy", "s/seed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, agg in study.items():
        auc = [f"{agg[f'{k}/{t}/auroc_inside_vs_outside']['mean']:.3f}" for k in KINDS for t in TAPS]
        tr = [f"{100 * agg[f'{k}/both/transfer/{e}']['mean']:.1f}" for k in KINDS for e in ("false_accept", "false_reject")]
        unt = max(agg[f"reliability/{t}/untrained_max"]["max"] for t in TAPS)
        lines.append(f"| {name} | " + " | ".join([*auc, *tr, f"{unt:g}", f"{agg['macs_vs_policy']['mean']:.2f}",
                                                   f"{agg['train/seconds']['mean']:.0f}"]) + " |")
    return "\n".join(lines)


def report(study: dict[str, dict[str, dict[str, float]]], n_seeds: int) -> str:
    """The three tables as markdown: AUROC and transfer for the reference setting, then the study."""
    ref = next(iter(study))
    return (f"## AUROC per tap, setting `{ref}`\n\n{auroc_table(study[ref], n_seeds)}\n\n"
            f"## Threshold transfer, setting `{ref}` (threshold accepts the share `accept` of A's in-distribution states)\n\n"
            f"{transfer_table(study[ref])}\n\n## Study (mean over {n_seeds} seeds; FA/FR: `both` tap, mean of seed and quadrant transfer)\n\n"
            f"{study_table(study)}\n\n## Transfer detail (`both` tap; s.e. over seeds of the mean of both pairs)\n\n"
            f"{detail_table(study)}\n")


def _per_seed_fr(agg: dict[str, dict[str, float]], pair: str) -> np.ndarray:
    return 100 * np.array(agg[f"reliability/both/transfer_{pair}/false_reject"]["values"])


def detail_table(study: dict[str, dict[str, dict[str, float]]]) -> str:
    """Per setting: the ``both`` tap's false rejects per transfer pair with their spread, the paired
    difference to the first setting (same seeds, so the same DQNs), and the share of in-distribution
    states (full and quadrant models) whose far-state factor is below 1, 0.9 and 0.5."""
    ref = next(iter(study))
    lines = ["| setting | FR % mean ± s.e. (seeds) | FR % per seed pair s -> s+1 | FR % per quadrant pair | "
             f"FR − `{ref}` (points, mean ± s.e.) | FA % | ID factor < 1 / < 0.9 / < 0.5 (%): input | features (gated) |",
             "|---|---|---|---|---|---|---|---|"]
    ref_fr = (_per_seed_fr(study[ref], "seed") + _per_seed_fr(study[ref], "quadrant")) / 2

    def mean_se(v: np.ndarray) -> str:
        se = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float("nan")
        return f"{v.mean():.2f} ± {se:.2f}"

    for name, agg in study.items():
        fr_s, fr_q = _per_seed_fr(agg, "seed"), _per_seed_fr(agg, "quadrant")
        fr = (fr_s + fr_q) / 2
        shares = []
        for tap in ("input", "features"):
            if f"reliability/{tap}/id_factor_below_1" not in agg:
                shares.append("no factor")
                continue
            shares.append(" / ".join(
                f"{100 * np.mean(agg[f'reliability/{tap}/id_factor_below_{lv:g}']['values'] + agg[f'quadrant/reliability/{tap}/id_factor_below_{lv:g}']['values']):.2f}"
                for lv in FACTOR_LEVELS))
        fa = 100 * agg["reliability/both/transfer/false_accept"]["mean"]
        lines.append(f"| {name} | {mean_se(fr)} | " + ", ".join(f"{x:.1f}" for x in fr_s) + " | "
                     + ", ".join(f"{x:.1f}" for x in fr_q) + f" | {mean_se(fr - ref_fr) if name != ref else '—'} | {fa:.2f} | "
                     + " | ".join(shares) + " |")
    return "\n".join(lines)
