"""MLflow logging for reliability experiments: a parent run, child runs, stable metric names.

``mlflow`` is imported lazily; ``pip install 'reliability-wrapper[mlflow]'`` brings it.
The default store is the embedded sqlite file ``sqlite:///mlflow.db`` in the working
directory (MLflow 3 refuses the plain ``file:`` store), so ``mlflow ui`` run there
shows the runs, or ``$MLFLOW_TRACKING_URI`` when it is set; pass a server's
``http://host:port`` to log there instead (an explicit URI wins over both).

Experiments created here carry MLflow's experiment-kind tag
(:data:`EXPERIMENT_KIND_TAG` = :data:`TRAINING_KIND`), so the MLflow UI opens them on
their training runs rather than on its GenAI overview. :func:`log_comparison` puts
reliability and goal ratio side by side on every child run
(:data:`COMPARE_RELIABILITY`, :data:`COMPARE_GOAL_RATIO`) and a chart and a table of
the two across the child runs on the parent run.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import math
import os
import tempfile
import urllib.error
import urllib.request
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from ._mlflow_parts import _chart, _check_points, _rows, _sigterm_exits, _spearman, _table

__all__ = [
    "COMPARE_GOAL_RATIO",
    "COMPARE_RELIABILITY",
    "COMPARISON_ARTIFACTS",
    "DEFAULT_TRACKING_URI",
    "EXPERIMENT_KIND_TAG",
    "TRAINING_KIND",
    "RunLogger",
    "TrackingUnavailableError",
    "check_tracking_uri",
    "comparison_rows",
    "comparison_view_key",
    "comparison_view_path",
    "default_tracking_uri",
    "log_comparison",
    "require_mlflow",
]

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
TRACKING_URI_ENV = "MLFLOW_TRACKING_URI"
"""The environment variable MLflow reads for its tracking URI; when set, it replaces :data:`DEFAULT_TRACKING_URI`."""
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
"""The experiment tag MLflow 3's UI reads to choose an experiment's landing page."""
TRAINING_KIND = "custom_model_development"
"""Its value for model training: the UI opens the experiment on its runs table."""
COMPARE_RELIABILITY = "compare/reliability"
"""Child-run metric: the run's mean reliability; it sorts next to :data:`COMPARE_GOAL_RATIO`."""
COMPARE_GOAL_RATIO = "compare/goal_ratio"
"""Child-run metric: the run's goal-achievement ratio."""
COMPARISON_ARTIFACTS = ("comparison/reliability_vs_goal_ratio.png", "comparison/reliability_vs_goal_ratio.md")
"""What :func:`log_comparison` writes on the parent run."""
SHARED_VIEW_TAG = "mlflow.sharedViewState."
"""Prefix of the experiment tags that hold the MLflow UI's shared runs-table views."""


class TrackingUnavailableError(RuntimeError):
    """The tracking URI cannot be used: say so before any training starts."""


def default_tracking_uri() -> str:
    """The store used when none is given: ``$MLFLOW_TRACKING_URI`` when set (as MLflow itself does),
    else :data:`DEFAULT_TRACKING_URI`; an explicit URI (``--tracking-uri``) wins over both."""
    return os.environ.get(TRACKING_URI_ENV) or DEFAULT_TRACKING_URI


def require_mlflow() -> Any:
    """Import mlflow, or fail with the install hint."""
    if importlib.util.find_spec("mlflow") is None:
        raise ImportError("MLflow logging needs mlflow: pip install 'reliability-wrapper[mlflow]'")
    import mlflow

    return mlflow


def check_tracking_uri(uri: str, timeout: float = 5.0, *, must_exist: bool = False) -> str:
    """Check that ``uri`` can take runs (or, with ``must_exist``, holds a store to read); return it unchanged.

    ``http(s)://`` servers must answer ``/health``; ``sqlite:///`` files need a
    writable directory (and, with ``must_exist``, must exist: reading a missing file
    would create an empty store); the plain ``file:`` store is refused by MLflow 3.

    :param uri: the tracking URI.
    :param timeout: seconds to wait for a server's ``/health``.
    :param must_exist: the caller reads runs: a missing sqlite file is an error.
    :raises TrackingUnavailableError: naming the problem and the fix (and ``$MLFLOW_TRACKING_URI``
        when the URI came from it).
    """
    try:
        return _check_tracking_uri(uri, timeout, must_exist)
    except TrackingUnavailableError as exc:
        if os.environ.get(TRACKING_URI_ENV) == uri:
            raise TrackingUnavailableError(f"{exc} (the URI comes from ${TRACKING_URI_ENV})") from exc
        raise


def _check_tracking_uri(uri: str, timeout: float, must_exist: bool) -> str:
    if uri.startswith(("http://", "https://")):
        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout) as r:
                if r.status != 200:
                    raise TrackingUnavailableError(f"MLflow server at {uri} answered /health with HTTP {r.status}")
        except (urllib.error.URLError, OSError) as exc:
            raise TrackingUnavailableError(
                f"cannot reach the MLflow tracking server at {uri} ({exc}); start one with "
                f"'mlflow server --host 127.0.0.1 --port PORT' or omit --tracking-uri to use {DEFAULT_TRACKING_URI}"
            ) from exc
        return uri
    if uri.startswith("sqlite:///"):
        path = Path(uri[len("sqlite:///"):])
        directory = path.parent if str(path.parent) else Path(".")
        if not directory.is_dir():
            raise TrackingUnavailableError(f"the sqlite store's directory {directory} does not exist")
        if must_exist and not path.is_file():
            raise TrackingUnavailableError(
                f"no MLflow store at {path.resolve()}: run the benchmark in this directory first, or pass the "
                f"store's --tracking-uri (sqlite:///<path to mlflow.db> or http://host:port)"
            )
        if not os.access(directory, os.W_OK):
            raise TrackingUnavailableError(f"the sqlite store's directory {directory} is not writable")
        return uri
    if uri.startswith("file:") or "://" not in uri:
        raise TrackingUnavailableError(
            f"{uri!r}: MLflow 3 refuses the plain file store; use {DEFAULT_TRACKING_URI} or an http:// server"
        )
    return uri


def _clean(metrics: Mapping[str, Any]) -> dict[str, float]:
    """Finite floats only: MLflow stores NaN, but a missing value is clearer than a NaN row."""
    out = {}
    for k, v in metrics.items():
        try:
            f = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(f):
            out[k] = f
    return out


class RunLogger:
    """One parent run per experiment invocation, one child run per model or rule.

    :param experiment: MLflow experiment name.
    :param tracking_uri: where to log; checked before anything else happens; ``None``:
        :func:`default_tracking_uri` (``$MLFLOW_TRACKING_URI``, else :data:`DEFAULT_TRACKING_URI`).
    :param run_name: the parent run's name.
    """

    def __init__(self, experiment: str, tracking_uri: str | None = None, run_name: str | None = None) -> None:
        self.mlflow = require_mlflow()
        self.tracking_uri = check_tracking_uri(tracking_uri or default_tracking_uri())
        self.mlflow.set_tracking_uri(self.tracking_uri)
        self.experiment = experiment
        self.run_name = run_name
        self.parent_id: str | None = None
        self.experiment_id: str | None = None
        self.children: dict[str, str] = {}

    def _experiment_id(self) -> str:
        client = self.mlflow.tracking.MlflowClient()
        exp = client.get_experiment_by_name(self.experiment)
        if exp is not None and exp.lifecycle_stage == "deleted":  # MLflow keeps the name taken; a run there fails
            raise TrackingUnavailableError(
                f"experiment {self.experiment!r} (id {exp.experiment_id}) in {self.tracking_uri} was deleted: restore it "
                f"(mlflow experiments restore --experiment-id {exp.experiment_id}) or choose another experiment name"
            )
        if exp is not None:
            if EXPERIMENT_KIND_TAG not in exp.tags:  # made elsewhere: open it on its runs too
                client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, TRAINING_KIND)
            return exp.experiment_id
        location = None
        if self.tracking_uri.startswith("sqlite:///"):  # artifacts beside the database, not in the cwd
            db = Path(self.tracking_uri[len("sqlite:///"):]).resolve()
            location = (db.parent / "mlartifacts").as_uri()
        return client.create_experiment(self.experiment, artifact_location=location, tags={EXPERIMENT_KIND_TAG: TRAINING_KIND})

    @contextlib.contextmanager
    def parent(self, params: Mapping[str, Any] | None = None, tags: Mapping[str, str] | None = None) -> Iterator[RunLogger]:
        """Open the parent run; child runs opened inside nest under it.

        An exception or Ctrl-C inside ends the open runs as ``FAILED``; so does SIGTERM (``kill``,
        ``timeout``, a batch scheduler), which inside the block raises :class:`SystemExit` (143)
        instead of ending the process with the runs left ``RUNNING`` (main thread, default
        handler only; the previous handler is restored on exit).
        """
        self.experiment_id = self._experiment_id()
        with _sigterm_exits(), self.mlflow.start_run(experiment_id=self.experiment_id, run_name=self.run_name,
                                                     tags=dict(tags or {})) as run:
            self.parent_id = run.info.run_id
            if params:
                self.mlflow.log_params(_flat_params(params))
            yield self

    @contextlib.contextmanager
    def child(self, name: str, params: Mapping[str, Any] | None = None) -> Iterator[str]:
        """Open a child run named ``name``; yields its run id."""
        if self.parent_id is None:
            raise RuntimeError("open the parent run first: with logger.parent(): ...")
        with self.mlflow.start_run(experiment_id=self.experiment_id, run_name=name, nested=True) as run:
            self.children[name] = run.info.run_id
            if params:
                self.mlflow.log_params(_flat_params(params))
            yield run.info.run_id

    def metrics(self, metrics: Mapping[str, Any], step: int | None = None) -> None:
        """Log finite metrics to the active run."""
        clean = _clean(metrics)
        if clean:
            self.mlflow.log_metrics(clean, step=step)

    def artifact(self, path: str | os.PathLike[str], artifact_path: str | None = None) -> None:
        """Log a file (a figure, a table) to the active run."""
        self.mlflow.log_artifact(str(path), artifact_path=artifact_path)

    def json(self, obj: Any, name: str) -> None:
        """Log a JSON-serialisable object as an artifact file."""
        self.mlflow.log_text(json.dumps(obj, indent=2, sort_keys=True, default=float), name)


def log_comparison(
    logger: RunLogger,
    points: Mapping[str, tuple[float, float]],
    *,
    labels: tuple[str, str] = ("mean reliability", "goal ratio"),
    title: str = "reliability vs goal-achievement ratio",
) -> list[dict[str, Any]]:
    """Compare reliability with goal-achievement ratio across the parent run's child runs.

    Each child run named in ``points`` gets :data:`COMPARE_RELIABILITY` and
    :data:`COMPARE_GOAL_RATIO`, two columns side by side in the MLflow runs table;
    the parent run gets a scatter chart and a Markdown table
    (:data:`COMPARISON_ARTIFACTS`), the table again as its description and, from
    three runs on, the metric ``compare/spearman`` (rank correlation of the two across
    the runs); the experiment gets a stored runs-table view of these children, most
    reliable first with the two columns first (:func:`comparison_view_path`).

    :param logger: a :class:`RunLogger` whose parent run is open or was opened; the
        names are those given to :meth:`RunLogger.child`.
    :param points: child-run name -> ``(reliability, goal ratio)``, both in ``[0, 1]``;
        logged and tabulated to 4 decimals, so the runs table stays readable.
    :param labels: axis and column labels for the two numbers.
    :param title: the chart's title.
    :return: one row per run (``run``, ``reliability``, ``goal_ratio``), highest reliability first.
    :raises ValueError: a name that is no child run, or a value that is not a finite number in ``[0, 1]``.
    """
    if logger.parent_id is None:
        raise RuntimeError("open the parent run first: with logger.parent(): ...")
    _check_points(points, logger.children)
    client = logger.mlflow.tracking.MlflowClient(tracking_uri=logger.tracking_uri)
    rows = _rows({name: (round(float(r), 4), round(float(g), 4)) for name, (r, g) in points.items()})
    for row in rows:
        client.log_metric(logger.children[row["run"]], COMPARE_RELIABILITY, row["reliability"])
        client.log_metric(logger.children[row["run"]], COMPARE_GOAL_RATIO, row["goal_ratio"])
    rho = _spearman(rows)
    with tempfile.TemporaryDirectory() as tmp:
        png, md = (Path(tmp) / Path(a).name for a in COMPARISON_ARTIFACTS)
        _chart(rows, labels, rho, title, png)
        md.write_text(_table(rows, labels, rho))
        for f in (png, md):
            client.log_artifact(logger.parent_id, str(f), "comparison")
    if math.isfinite(rho):
        client.log_metric(logger.parent_id, "compare/spearman", rho)
    view = comparison_view_key(logger.parent_id)
    client.set_experiment_tag(logger.experiment_id, SHARED_VIEW_TAG + view, json.dumps(_view_state(logger.parent_id)))
    path = comparison_view_path(logger.experiment_id, logger.parent_id)
    note = f"Runs table of this comparison: open `{path}` on the MLflow UI's address.\n\n" + _table(rows, labels, rho)
    client.set_tag(logger.parent_id, "mlflow.note.content", note)
    return rows


def comparison_view_key(parent_run_id: str) -> str:
    """The share key of the runs-table view :func:`log_comparison` stores for ``parent_run_id``."""
    return f"reliability-vs-goal-{parent_run_id}"


def _view_state(parent_run_id: str) -> dict[str, Any]:
    """A shared view of the MLflow UI: the parent's children, most reliable first, the two columns shown."""
    columns = [f"metrics.`{COMPARE_RELIABILITY}`", f"metrics.`{COMPARE_GOAL_RATIO}`"]
    return {
        "searchFilter": f"tags.mlflow.parentRunId = '{parent_run_id}'",
        "orderByKey": columns[0],
        "orderByAsc": False,
        "startTime": "ALL",
        "lifecycleFilter": "Active",
        "modelVersionFilter": "All Runs",
        "datasetsFilter": [],
        "selectedColumns": columns,
        "columnOrder": columns,
        "columnWidths": {c: 170 for c in columns},
    }


def comparison_view_path(experiment_id: str, parent_run_id: str) -> str:
    """Where the MLflow UI shows the comparison's runs table; append it to the UI's address.

    ``workflowType=machine_learning`` makes MLflow 3.18's UI open on the training runs
    (its GenAI / Model training switch, remembered per browser, decides otherwise);
    ``viewStateShareKey`` selects the view :func:`log_comparison` stored on the experiment.

    :param experiment_id: the experiment.
    :param parent_run_id: the parent run whose children are compared.
    :return: e.g. ``/#/experiments/1/runs?workflowType=machine_learning&viewStateShareKey=...``.
    """
    return f"/#/experiments/{experiment_id}/runs?workflowType=machine_learning&viewStateShareKey={comparison_view_key(parent_run_id)}"


def comparison_rows(tracking_uri: str, parent_run_id: str) -> list[dict[str, Any]]:
    """Read back what :func:`log_comparison` logged: one row per child run that has both metrics.

    :param tracking_uri: the store.
    :param parent_run_id: the parent run.
    :return: rows (``run``, ``reliability``, ``goal_ratio``), highest reliability first.
    """
    client = require_mlflow().tracking.MlflowClient(tracking_uri=tracking_uri)
    parent = client.get_run(parent_run_id)
    children = client.search_runs([parent.info.experiment_id], f"tags.mlflow.parentRunId = '{parent_run_id}'")
    points = {
        c.data.tags.get("mlflow.runName", c.info.run_id): (c.data.metrics[COMPARE_RELIABILITY], c.data.metrics[COMPARE_GOAL_RATIO])
        for c in children
        if COMPARE_RELIABILITY in c.data.metrics and COMPARE_GOAL_RATIO in c.data.metrics
    }
    return _rows(points)


def _flat_params(params: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in params.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flat_params(v, key + "."))
        else:
            out[key] = str(v)[:6000]
    return out
