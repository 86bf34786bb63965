"""The whole paper on the point-mass task, end to end, logged to MLflow.

    python benchmarks/pointmass_full.py            # 3 seeds, about 10 minutes on 2 cores
    python benchmarks/pointmass_full.py --quick    # every phase, small budgets, 1 seed
    mlflow ui --backend-store-uri sqlite:///mlflow.db

Per seed: a DQN on the full ring with reliability and RND estimators on its input and
features (trained from the replay buffer, never touching the DQN), evaluated before and
after training on the 441 starts of Eq. 13; four quadrant models (Eq. 19); switching
among them by reliability, by lowest RND uncertainty, by highest max-Q and at random;
two irrelevant-state samplers compared on the same data. Then the paper's claims are
checked across seeds and everything lands in ``summary.json``, ``summary.md``, PNG
figures and one MLflow parent run with a child run per model and switching rule.
"""

from __future__ import annotations

import dataclasses
import json
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from reliability_wrapper import BoxSampler, ReliabilityMonitor, ReliabilitySwitch, by_reliability, by_rnd
from reliability_wrapper.pointmass import OBS_DIM, ConsistentStateSampler, grid_starts, ring_starts
from reliability_wrapper.pointmass import RolloutResult, rollout, score_map
from reliability_wrapper.integrations.mlflow import DEFAULT_TRACKING_URI, RunLogger, log_comparison
from reliability_wrapper.metrics import auroc, goal_ratio_by_bin, spearman
from reliability_wrapper.pointmass import inside_arena, on_ring, outside_arena

from common import TRAINERS, AgentConfig, cli, q_values, scored_policy

TAPS = ("input", "features", "both")
RULES = ("reliability", "rnd", "max_q", "random")


@dataclass
class Config(AgentConfig):
    """Benchmark settings; the agent's own (DQN, estimators) come from :class:`AgentConfig`."""

    seeds: int = 3
    """number of seeds, run as 0 .. seeds-1"""
    ring_starts: int = 256
    """random ring starts for the ring evaluations (the grid always has 441)"""
    samplers: tuple[str, ...] = ("consistent", "box")
    """irrelevant-state samplers compared on the full model (the first one is the main one)"""
    tracking_uri: str = DEFAULT_TRACKING_URI
    """MLflow tracking URI: the sqlite file in the working directory, or http://host:port"""
    experiment: str = "pointmass_full"
    """MLflow experiment name"""
    out: str = "runs/pointmass_full"
    """directory for figures, summary.json and summary.md"""
    figures: bool = True
    """write PNG figures (about 1 s each)"""
    quick: bool = False
    """every phase with small budgets and one seed (under 2 minutes)"""

    def quick_budget(self) -> Config:
        return dataclasses.replace(
            self, seeds=1, full_steps=6_000, quadrant_steps=3_000, learning_starts=1_000, ring_starts=32,
            estimator_every=2, estimator_batch=256, check_every=2_000, final_estimator_updates=50,
        )


def make_sampler(name: str) -> Callable[[int, torch.Generator], torch.Tensor]:
    """``consistent``: physically consistent states (docs/method.md); ``box``: uniform over [-1, 1]^20."""
    if name == "consistent":
        return ConsistentStateSampler()
    if name == "box":
        return BoxSampler([-1.0] * OBS_DIM, [1.0] * OBS_DIM)
    raise ValueError(f"unknown sampler {name!r}; choose consistent or box")


# -- policies for the roll-outs -------------------------------------------------------
def switch_policy(monitors: list[ReliabilityMonitor], rule: str, seed: int):
    """A :class:`ReliabilitySwitch` over the quadrant models with one of the four rules."""
    g = torch.Generator().manual_seed(seed)
    criteria = {
        "reliability": by_reliability("both"),
        "rnd": by_rnd("both"),
        "max_q": lambda outs: torch.stack([q_values(o.output).max(-1).values for o in outs], 1),
        "random": lambda outs: torch.rand((len(outs[0].output), len(outs)), generator=g),
    }
    switch = ReliabilitySwitch(monitors, criterion=criteria[rule], act=lambda out: q_values(out).argmax(-1))

    def act(obs: np.ndarray):
        out = switch(torch.as_tensor(obs))
        rel = torch.stack([o.reliability["both"] for o in out.outputs], 1)
        return out.action.numpy(), {"switch/index": out.index.double().numpy(), "reliability/both": rel.max(1).values.numpy()}

    return act


# -- metrics ---------------------------------------------------------------------------
def _direction(key: str) -> float:
    return -1.0 if "rnd/" in key else 1.0  # RND: higher = worse; flip so AUROC > 0.5 = separates


def score_metrics(grid: RolloutResult, untrained: RolloutResult | None) -> dict[str, float]:
    """AUROCs, ranges, rank correlation and goal ratio per reliability bin on the grid."""
    inside, outside, ring = inside_arena(grid.starts), outside_arena(grid.starts), on_ring(grid.starts)
    m: dict[str, float] = {}
    for key, start in grid.start_scores.items():
        if key.startswith("switch/"):
            continue
        s = _direction(key) * start
        m[f"{key}/auroc_inside_vs_outside"] = auroc(s[inside], s[outside])
        m[f"{key}/auroc_ring_vs_outside"] = auroc(s[ring], s[outside])
        if len(np.unique(grid.reached)) > 1:
            m[f"{key}/spearman_start_vs_goal"] = spearman(s, grid.reached.astype(float))
        visited = grid.scores[key][grid.step_mask]
        m[f"{key}/trained_min"], m[f"{key}/trained_max"] = float(np.nanmin(visited)), float(np.nanmax(visited))
        if untrained is not None and key in untrained.scores:
            before = untrained.scores[key][untrained.step_mask]
            m[f"{key}/untrained_min"], m[f"{key}/untrained_max"] = float(np.nanmin(before)), float(np.nanmax(before))
    if "reliability/both" in grid.start_scores:
        gr = goal_ratio_by_bin(grid.start_scores["reliability/both"], grid.reached)
        for lo, hi, ratio, n in zip(gr.edges[:-1], gr.edges[1:], gr.ratios, gr.counts):
            if n:
                m[f"goal_ratio/rel_bin_{lo:.1f}-{hi:.1f}"] = float(ratio)
    for kind in ("reliability", "rnd"):  # headline names: the "both" score
        for name in ("auroc_inside_vs_outside", "auroc_ring_vs_outside", "untrained_max", "untrained_min", "trained_max"):
            if f"{kind}/both/{name}" in m:
                m[f"{kind}/{name}"] = m[f"{kind}/both/{name}"]
    return m


def outcome_metrics(result: RolloutResult, prefix: str) -> dict[str, float]:
    reached = result.reached
    return {
        f"{prefix}/success_rate": float(reached.mean()),
        f"{prefix}/steps_to_goal": float(np.nanmean(result.steps_to_goal)) if reached.any() else float("nan"),
        f"{prefix}/return": float(result.returns.mean()),
    }


# -- one seed ---------------------------------------------------------------------------
@dataclass
class SeedResult:
    runs: dict[str, dict[str, float]] = field(default_factory=dict)
    figures: dict[str, list[Path]] = field(default_factory=dict)
    grids: dict[str, RolloutResult] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


def _progress(items, desc: str):
    from tqdm.auto import tqdm

    return tqdm(items, desc=desc, leave=False, disable=None)


def _phase(res: SeedResult, seed: int, name: str, t0: float) -> None:
    res.timings[name] = time.perf_counter() - t0
    print(f"[seed {seed}] {name}: {res.timings[name]:.1f} s", flush=True)


def figures_for(res: SeedResult, run: str, grid: RolloutResult, untrained: RolloutResult | None, out: Path) -> None:
    from reliability_wrapper.pointmass import plots

    out.mkdir(parents=True, exist_ok=True)
    figs = [plots.plot_trajectories(grid, out / "trajectories.png", title=f"{run}: trajectories")]
    for label, result in (("trained", grid), ("untrained", untrained)):
        if result is None or "reliability/both" not in result.scores:
            continue
        rel = {f"reliability {t}": score_map(result, f"reliability/{t}") for t in TAPS if f"reliability/{t}" in result.scores}
        figs.append(plots.plot_score_maps(rel, out / f"reliability_{label}.png", title=f"{run}: reliability ({label})"))
        rnd = {f"RND {t}": score_map(result, f"rnd/{t}") for t in TAPS if f"rnd/{t}" in result.scores}
        if rnd:
            figs.append(plots.plot_score_maps(rnd, out / f"rnd_{label}.png", vmin=None, vmax=None, title=f"{run}: RND uncertainty ({label})"))
    if "reliability/both" in grid.start_scores:
        gr = goal_ratio_by_bin(grid.start_scores["reliability/both"], grid.reached)
        figs.append(plots.plot_goal_ratio(gr.edges, gr.ratios, gr.counts, out / "goal_ratio.png", title=f"{run}: goal ratio"))
    res.figures[run] = figs


def run_seed(cfg: Config, seed: int, out: Path) -> SeedResult:
    train = TRAINERS[cfg.framework]
    res = SeedResult()
    ring = ring_starts(cfg.ring_starts, np.random.default_rng(10_000 + seed))
    grid = grid_starts()

    t0 = time.perf_counter()
    full = train(cfg, seed, None, {name: make_sampler(name) for name in cfg.samplers})
    _phase(res, seed, "train full ring model", t0)
    t0 = time.perf_counter()
    main, extra = full.monitors[cfg.samplers[0]], {n: full.monitors[n] for n in cfg.samplers[1:]}
    g = rollout(scored_policy(main, extra), grid)
    r = rollout(scored_policy(main), ring, record_trajectories=False)
    metrics = {**score_metrics(g, full.untrained), **outcome_metrics(g, "grid"), **outcome_metrics(r, "ring"), **full.stats}
    res.runs["full"], res.grids["full"] = metrics, g
    if cfg.figures:
        figures_for(res, "full", g, full.untrained, out / f"seed{seed}" / "full")
    _phase(res, seed, "evaluate full ring model", t0)

    t0 = time.perf_counter()
    quads = [train(cfg, seed, q, {cfg.samplers[0]: make_sampler(cfg.samplers[0])}) for q in (1, 2, 3, 4)]
    _phase(res, seed, "train quadrant models", t0)
    t0 = time.perf_counter()
    for q, agent in _progress(list(zip((1, 2, 3, 4), quads)), f"seed {seed}: evaluate quadrant models"):
        mon = agent.monitors[cfg.samplers[0]]
        gq = rollout(scored_policy(mon), grid)
        rq = rollout(scored_policy(mon), ring, record_trajectories=False)
        res.runs[f"quadrant{q}"] = {**score_metrics(gq, agent.untrained), **outcome_metrics(gq, "grid"), **outcome_metrics(rq, "ring"), **agent.stats}
        res.grids[f"quadrant{q}"] = gq
        if cfg.figures:
            figures_for(res, f"quadrant{q}", gq, None, out / f"seed{seed}" / f"quadrant{q}")
    _phase(res, seed, "evaluate quadrant models", t0)

    t0 = time.perf_counter()
    monitors = [a.monitors[cfg.samplers[0]] for a in quads]
    for rule in _progress(RULES, f"seed {seed}: switching rules"):
        gs = rollout(switch_policy(monitors, rule, seed), grid)
        rs = rollout(switch_policy(monitors, rule, seed), ring, record_trajectories=False)
        idx = gs.scores["switch/index"][gs.step_mask]
        m = {**outcome_metrics(gs, f"switch/{rule}/grid"), **outcome_metrics(rs, f"switch/{rule}/ring")}
        m[f"switch/{rule}/success_rate"] = m[f"switch/{rule}/ring/success_rate"]
        m.update({f"switch/{rule}/share_model{i + 1}": float(np.mean(idx == i)) for i in range(len(monitors))})
        res.runs[f"switch_{rule}"], res.grids[f"switch_{rule}"] = m, gs
        if cfg.figures:
            from reliability_wrapper.pointmass import plots

            d = out / f"seed{seed}" / f"switch_{rule}"
            d.mkdir(parents=True, exist_ok=True)
            res.figures[f"switch_{rule}"] = [
                plots.plot_trajectories(gs, d / "trajectories.png", title=f"switch by {rule}: trajectories"),
                plots.plot_score_map(score_map(gs, "reliability/both"), d / "reliability.png", title=f"switch by {rule}: max reliability"),
            ]
    _phase(res, seed, "switching", t0)
    return res


# -- across seeds -----------------------------------------------------------------------
def aggregate(seeds: dict[int, SeedResult]) -> dict[str, dict[str, dict[str, float]]]:
    """run -> metric -> {mean, std, min, max, n} over seeds."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for run in next(iter(seeds.values())).runs:
        keys = sorted(set().union(*(s.runs[run].keys() for s in seeds.values())))
        for key in keys:
            vals = np.array([s.runs[run][key] for s in seeds.values() if key in s.runs[run]], dtype=float)
            vals = vals[np.isfinite(vals)]
            if vals.size:
                out.setdefault(run, {})[key] = {
                    "mean": float(vals.mean()), "std": float(vals.std()), "min": float(vals.min()),
                    "max": float(vals.max()), "n": int(vals.size),
                }
    return out


def check_claims(agg: dict[str, Any], seeds: dict[int, SeedResult]) -> dict[str, dict[str, Any]]:
    """The paper's claims (a)-(e), each with the numbers that decide it."""
    full = agg["full"]
    rel_untrained = max(full[f"reliability/{t}/untrained_max"]["max"] for t in TAPS)
    rnd_untrained = min(full[f"rnd/{t}/untrained_min"]["min"] for t in TAPS)
    rnd_max = [s.runs["full"]["rnd/both/trained_max"] for s in seeds.values()]
    rel_ranges = [(s.runs["full"]["reliability/both/trained_min"], s.runs["full"]["reliability/both/trained_max"]) for s in seeds.values()]
    pooled_s, pooled_r = [], []
    for s in seeds.values():
        for q in (1, 2, 3, 4):
            gq = s.grids[f"quadrant{q}"]
            pooled_s.append(gq.start_scores["reliability/both"])
            pooled_r.append(gq.reached)
    ps, pr = np.concatenate(pooled_s), np.concatenate(pooled_r).astype(float)
    gr = goal_ratio_by_bin(ps, pr)
    filled = [(lo, ratio) for lo, ratio, n in zip(gr.edges[:-1], gr.ratios, gr.counts) if n]
    switching: dict[str, Any] = {}
    for where in ("ring", "grid"):
        best = max(agg[f"quadrant{q}"][f"{where}/success_rate"]["mean"] for q in (1, 2, 3, 4))
        sw = {rule: agg[f"switch_{rule}"][f"switch/{rule}/{where}/success_rate"]["mean"] for rule in RULES}
        switching[f"{where}_best_single_quadrant"] = best
        switching.update({f"{where}_switch_{rule}": v for rule, v in sw.items()})
        switching[f"{where}_reliability_at_least_best_single"] = sw["reliability"] >= best
        switching.update({f"{where}_reliability_beats_{r}": sw["reliability"] > sw[r] for r in RULES if r != "reliability"})
    rho = spearman(ps, pr) if len(np.unique(pr)) > 1 else float("nan")
    return {
        "a_untrained_zero": {
            "holds": rel_untrained == 0.0 and rnd_untrained > 0.0,
            "reliability_untrained_max": rel_untrained, "rnd_untrained_min": rnd_untrained,
        },
        "b_fixed_range": {  # needs two seeds at least to say anything about RND's range
            "holds": (all(0.0 <= lo and hi <= 1.0 for lo, hi in rel_ranges) and max(rnd_max) > min(rnd_max))
            if len(rnd_max) > 1 else None,
            "rnd_trained_max_per_seed": rnd_max, "rnd_max_ratio_across_seeds": max(rnd_max) / min(rnd_max),
            "reliability_range_per_seed": rel_ranges,
        },
        "c_separates": {
            "holds": full["reliability/auroc_inside_vs_outside"]["mean"] > 0.5,
            "reliability_auroc": full["reliability/auroc_inside_vs_outside"]["mean"],
            "rnd_auroc": full["rnd/auroc_inside_vs_outside"]["mean"],
        },
        "d_goal_ratio_rises": {
            "holds": bool(rho > 0 and filled[-1][1] >= filled[0][1]),
            "spearman_quadrant_models": rho, "lowest_bin": filled[0], "highest_bin": filled[-1],
        },
        "e_switching": {"holds": all(v for k, v in switching.items() if isinstance(v, bool)), **switching},
    }


def markdown(agg: dict[str, Any], claims: dict[str, Any], n_seeds: int) -> str:
    rows = [
        ("full", "ring/success_rate"), ("full", "grid/success_rate"),
        *[("full", f"{k}/{t}/auroc_inside_vs_outside") for k in ("reliability", "rnd") for t in TAPS],
        *[("full", f"sampler_box/reliability/{t}/auroc_inside_vs_outside") for t in TAPS],
        ("full", "reliability/untrained_max"), ("full", "rnd/untrained_min"), ("full", "rnd/trained_max"),
        *[(f"quadrant{q}", "ring/success_rate") for q in (1, 2, 3, 4)],
        *[(f"switch_{r}", f"switch/{r}/{w}/success_rate") for r in RULES for w in ("ring", "grid")],
        *[(f"switch_{r}", f"switch/{r}/ring/steps_to_goal") for r in RULES],
    ]
    lines = [f"| run | metric | mean ± std over {n_seeds} seed(s) | min | max |", "|---|---|---|---|---|"]
    for run, key in rows:
        v = agg.get(run, {}).get(key)
        if v:
            lines.append(f"| {run} | `{key}` | {v['mean']:.4g} ± {v['std']:.2g} | {v['min']:.4g} | {v['max']:.4g} |")
    lines += ["", "| claim | holds | evidence |", "|---|---|---|"]
    for name, c in claims.items():
        ev = ", ".join(f"{k}={_fmt(v)}" for k, v in c.items() if k != "holds")
        verdict = {True: "yes", False: "no", None: "n/a"}[c["holds"]]
        lines.append(f"| {name} | {verdict} | {ev} |")
    return "\n".join(lines) + "\n"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def log_to_mlflow(logger: RunLogger, cfg: Config, seeds: dict[int, SeedResult], agg: dict, out: Path) -> None:
    for seed, res in seeds.items():
        for run, metrics in res.runs.items():
            with logger.child(f"seed{seed}/{run}", {"seed": seed, "run": run}):
                logger.metrics(metrics)
                for fig in res.figures.get(run, []):
                    logger.artifact(fig, "figures")
    log_comparison(logger, {  # reliability ("both") over the states visited from the 441 grid starts vs their goal ratio
        f"seed{seed}/{run}": (float(np.nanmean(g.scores["reliability/both"][g.step_mask])), g.goal_ratio)
        for seed, res in seeds.items() for run, g in res.grids.items()
    }, labels=("mean reliability along the grid roll-outs", "goal ratio from the grid starts"))
    flat = {f"{key}": v["mean"] for run, metrics in agg.items() for key, v in metrics.items() if run in ("full",) or key.startswith("switch/")}
    flat.update({f"{run}/{key}/std": v["std"] for run, metrics in agg.items() for key, v in metrics.items()})
    logger.metrics(flat)
    for name in ("summary.json", "summary.md"):
        logger.artifact(out / name)


def parse_args(argv: list[str] | None = None) -> Config:
    """Flags from the dataclass fields; ``--quick`` sets small budgets, explicit flags still win."""
    cfg = cli(Config, argv, description=__doc__.split("\n\n")[0])
    if cfg.framework not in TRAINERS:
        raise SystemExit(f"--framework must be one of {sorted(TRAINERS)}, got {cfg.framework!r}")
    for name in cfg.samplers:
        make_sampler(name)
    return cfg


def main(argv: list[str] | None = None) -> dict[str, Any]:
    cfg = parse_args(argv)
    torch.set_num_threads(1)
    logger = RunLogger(cfg.experiment, cfg.tracking_uri, run_name=f"pointmass_full-{cfg.framework}-{time.strftime('%Y%m%d-%H%M%S')}")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    with logger.parent(params=dataclasses.asdict(cfg), tags={"benchmark": "pointmass_full"}):
        seeds = {seed: run_seed(cfg, seed, out) for seed in range(cfg.seeds)}
        agg = aggregate(seeds)
        claims = check_claims(agg, seeds)
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        summary = {
            "config": dataclasses.asdict(cfg),
            "seeds": {str(s): r.runs for s, r in seeds.items()},
            "aggregate": agg,
            "claims": claims,
            "timings_s": {str(s): r.timings for s, r in seeds.items()},
            "wall_time_s": time.perf_counter() - t_start,
            "peak_memory_mb": peak_mb,
            "mlflow": {"tracking_uri": cfg.tracking_uri, "parent_run_id": logger.parent_id},
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
        (out / "summary.md").write_text(markdown(agg, claims, cfg.seeds))
        log_to_mlflow(logger, cfg, seeds, agg, out)
        logger.metrics({"wall_time_s": summary["wall_time_s"], "peak_memory_mb": peak_mb})
    print(markdown(agg, claims, cfg.seeds))
    print(f"wall time {summary['wall_time_s']:.1f} s, peak memory (max RSS) {peak_mb:.0f} MiB; "
          f"MLflow parent run {logger.parent_id} in {cfg.tracking_uri}")
    return summary


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    main()
