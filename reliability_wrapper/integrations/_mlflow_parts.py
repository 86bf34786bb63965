"""Private helpers of :mod:`reliability_wrapper.integrations.mlflow`: the comparison's checks,
table and chart, and SIGTERM inside an open run."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def _sigterm_exits() -> Iterator[None]:
    """Inside the block, SIGTERM raises ``SystemExit(143)`` (so ``with`` blocks close) where it would kill."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return

    def _exit(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _exit)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _check_points(points: Mapping[str, tuple[float, float]], children: Mapping[str, str]) -> None:
    if not points:
        raise ValueError("log_comparison needs at least one child run; points is empty")
    for name, pair in points.items():
        if name not in children:
            raise ValueError(f"{name!r} is not a child run of this parent; its children are {sorted(children)}")
        for what, v in zip(("reliability", "goal ratio"), pair):
            if not (math.isfinite(float(v)) and 0.0 <= float(v) <= 1.0):
                raise ValueError(f"{name!r}: {what} must be a finite number in [0, 1], got {v}")


def _rows(points: Mapping[str, tuple[float, float]]) -> list[dict[str, Any]]:
    rows = [{"run": n, "reliability": float(r), "goal_ratio": float(g)} for n, (r, g) in points.items()]
    return sorted(rows, key=lambda row: (-row["reliability"], row["run"]))


def _spearman(rows: list[dict[str, Any]]) -> float:
    from ..metrics import spearman

    if len(rows) < 3:
        return math.nan
    return spearman([r["reliability"] for r in rows], [r["goal_ratio"] for r in rows])


def _table(rows: list[dict[str, Any]], labels: tuple[str, str], rho: float) -> str:
    lines = [f"| run | {labels[0]} | {labels[1]} |", "|---|---|---|"]
    lines += [f"| {r['run']} | {r['reliability']:.4f} | {r['goal_ratio']:.4f} |" for r in rows]
    note = f"{rho:.3f}" if math.isfinite(rho) else "n/a (fewer than 3 runs, or a constant column)"
    return "\n".join(lines) + f"\n\nSpearman rank correlation across the {len(rows)} runs: {note}\n"


def _chart(rows: list[dict[str, Any]], labels: tuple[str, str], rho: float, title: str, path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 5.0))
    ax = fig.add_subplot()
    groups = sorted({r["run"].rsplit("/", 1)[-1] for r in rows})  # "seed0/full" and "seed1/full" share a colour
    for i, group in enumerate(groups):
        pts = [r for r in rows if r["run"].rsplit("/", 1)[-1] == group]
        ax.scatter([r["reliability"] for r in pts], [r["goal_ratio"] for r in pts], s=45, color=f"C{i % 10}",
                   marker="os^Dv<>ph*"[(i // 10) % 10], label=group, edgecolor="k", linewidth=0.5)
    ax.set(xlim=(-0.03, 1.03), ylim=(-0.03, 1.03), xlabel=labels[0], ylabel=labels[1])
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best", ncol=2 if len(groups) > 6 else 1)
    rho_text = f"Spearman {rho:.2f}" if math.isfinite(rho) else "Spearman n/a"
    ax.set_title(f"{title} ({len(rows)} runs, {rho_text})", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100, bbox_inches="tight")
    return path
