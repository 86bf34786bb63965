"""The MLflow view of the main job: kind tag, side-by-side compare/ metrics, the parent's comparison.

A real ``benchmarks/pointmass_full.py --quick`` run (smaller budgets, no figures) into a sqlite
store under tmp_path, read back through MLflow's client; then log_comparison's own contract.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import mlflow
import pytest

import pointmass_full
from reliability_wrapper.integrations.mlflow import (
    COMPARE_GOAL_RATIO,
    COMPARE_RELIABILITY,
    EXPERIMENT_KIND_TAG,
    SHARED_VIEW_TAG,
    TRAINING_KIND,
    RunLogger,
    comparison_rows,
    comparison_view_key,
    comparison_view_path,
    log_comparison,
)

RUNS = ["full", "quadrant1", "quadrant2", "quadrant3", "quadrant4", *(f"switch_{r}" for r in pointmass_full.RULES)]


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mlflow_view")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    summary = pointmass_full.main(
        ["--quick", "--full-steps", "1500", "--quadrant-steps", "800", "--learning-starts", "300", "--ring-starts", "8",
         "--no-figures", "--samplers", "consistent", "--out", str(tmp / "out"), "--tracking-uri", uri, "--experiment", "view"]
    )
    client = mlflow.tracking.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("view")
    runs = client.search_runs([exp.experiment_id])
    parent = next(r for r in runs if r.info.run_id == summary["mlflow"]["parent_run_id"])
    children = {r.data.tags["mlflow.runName"]: r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id}
    return tmp, uri, client, exp, parent, children, summary


@pytest.mark.slow
def test_experiment_opens_as_model_training_with_a_stored_comparison_view(quick):
    tmp, uri, client, exp, parent, children, summary = quick
    assert exp.tags[EXPERIMENT_KIND_TAG] == TRAINING_KIND == "custom_model_development"
    view = json.loads(exp.tags[SHARED_VIEW_TAG + comparison_view_key(parent.info.run_id)])
    assert view["searchFilter"] == f"tags.mlflow.parentRunId = '{parent.info.run_id}'"
    assert view["selectedColumns"] == [f"metrics.`{COMPARE_RELIABILITY}`", f"metrics.`{COMPARE_GOAL_RATIO}`"]
    assert view["orderByKey"] == view["selectedColumns"][0] and view["orderByAsc"] is False
    path = comparison_view_path(exp.experiment_id, parent.info.run_id)
    assert path.startswith(f"/#/experiments/{exp.experiment_id}/runs?workflowType=machine_learning&viewStateShareKey=")
    assert path in parent.data.tags["mlflow.note.content"]


@pytest.mark.slow
def test_every_child_has_reliability_and_goal_ratio_side_by_side(quick):
    tmp, uri, client, exp, parent, children, summary = quick
    assert set(children) == {f"seed0/{r}" for r in RUNS}
    for name, run in children.items():
        m = run.data.metrics
        assert 0.0 <= m[COMPARE_RELIABILITY] <= 1.0 and 0.0 <= m[COMPARE_GOAL_RATIO] <= 1.0, name
        rule = name.split("switch_")[1] if "switch_" in name else None
        grid_ratio = m[f"switch/{rule}/grid/success_rate" if rule else "grid/success_rate"]
        assert m[COMPARE_GOAL_RATIO] == pytest.approx(grid_ratio, abs=5e-5), name  # the same roll-outs
    # the two names sort next to each other among every metric a child has
    keys = sorted(children["seed0/full"].data.metrics)
    i = keys.index(COMPARE_GOAL_RATIO)
    assert keys[i + 1] == COMPARE_RELIABILITY
    quadrant = children["seed0/quadrant1"].data.metrics
    assert quadrant[COMPARE_RELIABILITY] > 0.0  # trained estimators: reliability along roll-outs is not 0


@pytest.mark.slow
def test_parent_holds_the_comparison_chart_and_table(quick):
    tmp, uri, client, exp, parent, children, summary = quick
    arts = {a.path for a in client.list_artifacts(parent.info.run_id, "comparison")}
    assert arts == {"comparison/reliability_vs_goal_ratio.png", "comparison/reliability_vs_goal_ratio.md"}
    png = Path(client.download_artifacts(parent.info.run_id, "comparison/reliability_vs_goal_ratio.png", str(tmp)))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    md = Path(client.download_artifacts(parent.info.run_id, "comparison/reliability_vs_goal_ratio.md", str(tmp))).read_text()
    table = [line.split("|")[1:4] for line in md.splitlines() if line.startswith("| seed0/")]
    assert len(table) == len(RUNS)
    from_md = {name.strip(): (float(r), float(g)) for name, r, g in table}
    for name, run in children.items():
        assert from_md[name] == (pytest.approx(run.data.metrics[COMPARE_RELIABILITY], abs=1e-9),
                                 pytest.approx(run.data.metrics[COMPARE_GOAL_RATIO], abs=1e-9)), name
    rels = [r for r, _ in from_md.values()]
    assert [float(row[1]) for row in table] == sorted(rels, reverse=True)  # most reliable first
    rows = comparison_rows(uri, parent.info.run_id)
    assert [r["run"] for r in rows] == [row[0].strip() for row in table]
    rho = parent.data.metrics.get("compare/spearman")
    assert rho is None or -1.0 <= rho <= 1.0
    assert "Spearman rank correlation across the 9 runs" in md


def _logger(tmp_path, name="unit") -> RunLogger:
    return RunLogger(name, f"sqlite:///{tmp_path / 'mlflow.db'}", run_name="parent")


def test_log_comparison_refuses_bad_points_before_logging(tmp_path):
    logger = _logger(tmp_path)
    with pytest.raises(RuntimeError, match="open the parent run first"):
        log_comparison(logger, {"a": (0.5, 0.5)})
    with logger.parent():
        with logger.child("a"):
            pass
        with logger.child("b"):
            pass
        with pytest.raises(ValueError, match="'c' is not a child run of this parent; its children are \\['a', 'b'\\]"):
            log_comparison(logger, {"a": (0.5, 0.5), "c": (0.1, 0.1)})
        with pytest.raises(ValueError, match="'b': goal ratio must be a finite number in \\[0, 1\\], got 1.5"):
            log_comparison(logger, {"a": (0.5, 0.5), "b": (0.2, 1.5)})
        with pytest.raises(ValueError, match="'a': reliability must be a finite number in \\[0, 1\\], got nan"):
            log_comparison(logger, {"a": (math.nan, 0.5)})
        with pytest.raises(ValueError, match="points is empty"):
            log_comparison(logger, {})
        rows = log_comparison(logger, {"a": (0.25, 0.5), "b": (0.75, 1.0)})
    client = mlflow.tracking.MlflowClient(tracking_uri=logger.tracking_uri)
    assert [r["run"] for r in rows] == ["b", "a"]
    assert client.get_run(logger.children["a"]).data.metrics == {COMPARE_RELIABILITY: 0.25, COMPARE_GOAL_RATIO: 0.5}
    assert "compare/spearman" not in client.get_run(logger.parent_id).data.metrics  # two runs: no correlation
    md = Path(client.download_artifacts(logger.parent_id, "comparison/reliability_vs_goal_ratio.md", str(tmp_path)))
    assert "n/a (fewer than 3 runs" in md.read_text()


def test_kind_tag_is_added_to_an_existing_experiment_but_never_overwritten(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow.tracking.MlflowClient(tracking_uri=uri)
    bare = client.create_experiment("bare", artifact_location=(tmp_path / "a").as_uri())
    genai = client.create_experiment("genai", artifact_location=(tmp_path / "b").as_uri(), tags={EXPERIMENT_KIND_TAG: "genai_development"})
    for name in ("bare", "genai"):
        with RunLogger(name, uri).parent():
            pass
    assert client.get_experiment(bare).tags[EXPERIMENT_KIND_TAG] == TRAINING_KIND
    assert client.get_experiment(genai).tags[EXPERIMENT_KIND_TAG] == "genai_development"
