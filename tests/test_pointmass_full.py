"""The main benchmark: --quick into tmp_path with a sqlite store, read back through MLflow."""

import json
import socket
from pathlib import Path

import mlflow
import pytest

ROOT = Path(__file__).resolve().parents[1]

import pointmass_full  # noqa: E402

from reliability_wrapper.integrations.mlflow import TrackingUnavailableError  # noqa: E402

RUNS = ["full", "quadrant1", "quadrant2", "quadrant3", "quadrant4", *(f"switch_{r}" for r in pointmass_full.RULES)]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pointmass_full")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    summary = pointmass_full.main(
        ["--quick", "--full-steps", "3000", "--quadrant-steps", "1500", "--learning-starts", "500",
         "--ring-starts", "16", "--out", str(tmp / "out"), "--tracking-uri", uri, "--experiment", "test_quick"]
    )
    return tmp, uri, summary


def test_parent_and_child_runs_with_named_metrics(quick_run):
    tmp, uri, summary = quick_run
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(experiment_names=["test_quick"], output_format="list")
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = {r.data.tags["mlflow.runName"]: r for r in runs if r.data.tags.get("mlflow.parentRunId")}
    assert len(parents) == 1 and parents[0].info.run_id == summary["mlflow"]["parent_run_id"]
    assert set(children) == {f"seed0/{r}" for r in RUNS}
    assert all(c.data.tags["mlflow.parentRunId"] == parents[0].info.run_id for c in children.values())
    full = children["seed0/full"].data.metrics
    for key in ("reliability/auroc_inside_vs_outside", "reliability/untrained_max", "rnd/untrained_min",
                "rnd/auroc_inside_vs_outside", "reliability/features/auroc_inside_vs_outside", "ring/success_rate",
                "sampler_box/reliability/both/auroc_inside_vs_outside", "train/estimator_updates"):
        assert key in full, key
    assert full["reliability/untrained_max"] == 0.0 and full["rnd/untrained_min"] > 0.0
    assert any(k.startswith("goal_ratio/rel_bin_") for k in full)
    assert "switch/reliability/success_rate" in children["seed0/switch_reliability"].data.metrics
    parent = parents[0].data
    assert "reliability/auroc_inside_vs_outside" in parent.metrics and "peak_memory_mb" in parent.metrics
    assert parent.params["quick"] == "True" and parent.params["full_steps"] == "3000"


def test_summary_json_matches_what_mlflow_holds(quick_run):
    tmp, uri, summary = quick_run
    on_disk = json.loads((tmp / "out" / "summary.json").read_text())
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(experiment_names=["test_quick"], output_format="list")
    children = {r.data.tags["mlflow.runName"]: r for r in runs if r.data.tags.get("mlflow.parentRunId")}
    for run in RUNS:
        logged = children[f"seed0/{run}"].data.metrics
        for key, value in on_disk["seeds"]["0"][run].items():
            if value == value:  # NaN is not logged
                assert logged[key] == pytest.approx(value, rel=1e-9, abs=1e-12), (run, key)
    assert set(on_disk["claims"]) == {"a_untrained_zero", "b_fixed_range", "c_separates", "d_goal_ratio_rises", "e_switching"}
    assert on_disk["claims"]["a_untrained_zero"]["reliability_untrained_max"] == 0.0
    assert (tmp / "out" / "summary.md").read_text().count("|") > 50


def test_figures_and_tables_are_artifacts(quick_run):
    tmp, uri, summary = quick_run
    client = mlflow.tracking.MlflowClient(tracking_uri=uri)
    runs = mlflow.search_runs(experiment_names=["test_quick"], output_format="list")
    by_name = {r.data.tags.get("mlflow.runName"): r for r in runs}
    parent = next(r for r in runs if "mlflow.parentRunId" not in r.data.tags)
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {"summary.json", "summary.md"}
    figs = {a.path for a in client.list_artifacts(by_name["seed0/full"].info.run_id, "figures")}
    assert {"figures/trajectories.png", "figures/reliability_trained.png", "figures/reliability_untrained.png",
            "figures/rnd_untrained.png", "figures/goal_ratio.png"} <= figs
    local = Path(client.download_artifacts(by_name["seed0/full"].info.run_id, "figures/reliability_trained.png", str(tmp)))
    assert local.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unreachable_tracking_server_fails_before_training(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    with pytest.raises(TrackingUnavailableError, match=f"cannot reach the MLflow tracking server at http://127.0.0.1:{port}"):
        pointmass_full.main(["--quick", "--out", str(tmp_path / "out"), "--tracking-uri", f"http://127.0.0.1:{port}"])
    assert not (tmp_path / "out").exists()


def test_bad_flags_are_named(tmp_path):
    with pytest.raises(SystemExit):
        pointmass_full.parse_args(["--framework", "jax"])
    with pytest.raises(ValueError, match="unknown sampler 'noise'"):
        pointmass_full.parse_args(["--samplers", "consistent", "noise"])
    with pytest.raises(TrackingUnavailableError, match="plain file store"):
        pointmass_full.main(["--quick", "--tracking-uri", f"file://{tmp_path}", "--out", str(tmp_path / "o")])


def test_compare_runs_tabulates_reliability_against_goal_ratio(quick_run):
    import compare_runs

    tmp, uri, summary = quick_run
    rows = compare_runs.table(uri, "test_quick")
    assert {r["run"] for r in rows} == {f"seed0/{r}" for r in RUNS}
    full = next(r for r in rows if r["run"] == "seed0/full")
    assert full["reliability AUROC"] == pytest.approx(summary["seeds"]["0"]["full"]["reliability/auroc_inside_vs_outside"])
    assert full["goal ratio (ring)"] == pytest.approx(summary["seeds"]["0"]["full"]["ring/success_rate"])
    sw = next(r for r in rows if r["run"] == "seed0/switch_reliability")
    assert sw["goal ratio (ring)"] == pytest.approx(summary["seeds"]["0"]["switch_reliability"]["switch/reliability/ring/success_rate"])
    text = compare_runs.markdown(rows)
    assert text.count("\n") == len(rows) + 2 and "goal ratio by start reliability" in text
