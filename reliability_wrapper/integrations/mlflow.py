"""MLflow logging for reliability experiments: a parent run, child runs, stable metric names.

``mlflow`` is imported lazily; ``pip install 'reliability-wrapper[mlflow]'`` brings it.
The default store is the embedded sqlite file ``sqlite:///mlflow.db`` in the working
directory (MLflow 3 refuses the plain ``file:`` store), so ``mlflow ui`` run there
shows the runs; pass a server's ``http://host:port`` to log there instead.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import math
import os
import urllib.error
import urllib.request
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_TRACKING_URI", "TrackingUnavailableError", "RunLogger", "check_tracking_uri", "require_mlflow"]

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"


class TrackingUnavailableError(RuntimeError):
    """The tracking URI cannot be used: say so before any training starts."""


def require_mlflow() -> Any:
    """Import mlflow, or fail with the install hint."""
    if importlib.util.find_spec("mlflow") is None:
        raise ImportError("MLflow logging needs mlflow: pip install 'reliability-wrapper[mlflow]'")
    import mlflow

    return mlflow


def check_tracking_uri(uri: str, timeout: float = 5.0) -> str:
    """Check that ``uri`` can take runs; return it unchanged.

    ``http(s)://`` servers must answer ``/health``; ``sqlite:///`` files need a
    writable directory; the plain ``file:`` store is refused by MLflow 3.

    :raises TrackingUnavailableError: naming the problem and the fix.
    """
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
    :param tracking_uri: where to log; checked before anything else happens.
    :param run_name: the parent run's name.
    """

    def __init__(self, experiment: str, tracking_uri: str = DEFAULT_TRACKING_URI, run_name: str | None = None) -> None:
        self.mlflow = require_mlflow()
        self.tracking_uri = check_tracking_uri(tracking_uri)
        self.mlflow.set_tracking_uri(self.tracking_uri)
        self.experiment = experiment
        self.run_name = run_name
        self.parent_id: str | None = None
        self.experiment_id: str | None = None
        self.children: dict[str, str] = {}

    def _experiment_id(self) -> str:
        client = self.mlflow.tracking.MlflowClient()
        exp = client.get_experiment_by_name(self.experiment)
        if exp is not None:
            return exp.experiment_id
        location = None
        if self.tracking_uri.startswith("sqlite:///"):  # artifacts beside the database, not in the cwd
            db = Path(self.tracking_uri[len("sqlite:///"):]).resolve()
            location = (db.parent / "mlartifacts").as_uri()
        return client.create_experiment(self.experiment, artifact_location=location)

    @contextlib.contextmanager
    def parent(self, params: Mapping[str, Any] | None = None, tags: Mapping[str, str] | None = None) -> Iterator[RunLogger]:
        """Open the parent run; child runs opened inside nest under it."""
        self.experiment_id = self._experiment_id()
        with self.mlflow.start_run(experiment_id=self.experiment_id, run_name=self.run_name, tags=dict(tags or {})) as run:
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


def _flat_params(params: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in params.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flat_params(v, key + "."))
        else:
            out[key] = str(v)[:6000]
    return out
