"""How every benchmark runs: its config from the command line, its independent jobs serially,
on worker processes or as Ray tasks."""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import torch

C = TypeVar("C")
R = TypeVar("R")


def cli(cls: type[C], argv: Sequence[str] | None = None, description: str | None = None) -> C:
    """The one config-to-CLI path of every benchmark: a dataclass parsed by tyro.

    Every field is a ``--flag`` (its docstring is the help); ``--quick`` first switches to the
    class's ``quick_budget()`` (when it has one) and explicitly given flags still win.

    :param cls: the config dataclass.
    :param argv: arguments; ``None`` means ``sys.argv[1:]``.
    :param description: the ``--help`` text; default the class docstring.
    :return: the parsed config.
    """
    import tyro

    args = list(sys.argv[1:] if argv is None else argv)
    default = cls()
    if "--quick" in args and hasattr(default, "quick_budget"):
        default = dataclasses.replace(default, quick=True).quick_budget()
    return tyro.cli(cls, args=args, default=default, description=description)


def check_ranges(cfg: Any, ranges: dict[str, tuple[float | None, float | None]]) -> None:
    """Refuse a config field outside its inclusive range, naming its flag (before anything trains).

    :param cfg: a config dataclass.
    :param ranges: field name -> ``(low, high)``, ``None`` for an open end.
    :raises ValueError: ``--flag-name must be ..., got ...``.
    """
    for name, (lo, hi) in ranges.items():
        v = getattr(cfg, name)
        if (lo is not None and not v >= lo) or (hi is not None and not v <= hi):
            want = f"in [{lo}, {hi}]" if lo is not None and hi is not None else f">= {lo}" if lo is not None else f"<= {hi}"
            raise ValueError(f"--{name.replace('_', '-')} must be {want}, got {v}")


def check_items(cfg: Any, fields: dict[str, tuple[float | None, Sequence[str] | None]]) -> None:
    """Refuse an empty tuple field, or an item below its minimum or outside its known names, naming the flag.

    :param cfg: a config dataclass.
    :param fields: field name -> ``(low, names)``: each item ``>= low`` (numbers) or one of ``names``.
    :raises ValueError: ``--flag-name ...``.
    """
    for name, (lo, names) in fields.items():
        items, flag = tuple(getattr(cfg, name)), f"--{name.replace('_', '-')}"
        if not items:
            raise ValueError(f"{flag} needs at least one value")
        if names is not None and (bad := [x for x in items if x not in names]):
            raise ValueError(f"{flag}: unknown {bad}; choose among {list(names)}")
        if lo is not None and (bad := [x for x in items if not x >= lo]):
            raise ValueError(f"{flag} values must be >= {lo}, got {bad}")


def writable_dir(path: str | os.PathLike[str]) -> Path:
    """Make the ``--out`` folder (parents too) and prove it takes a file, before anything trains.

    :param path: the folder.
    :return: it, as a :class:`~pathlib.Path`.
    :raises SystemExit: naming the folder and why it cannot be written (a file in the way, no
        permission, a read-only or immutable folder; root passes mode bits, so a file is written).
    """
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise SystemExit(f"--out {str(out)!r} cannot be written: {exc.strerror or exc}") from exc
    return out


class JobError(RuntimeError):
    """A job of :func:`run_jobs` raised: the message names the job; the job's own error is the cause."""


def run_jobs(fn: Callable[..., R], jobs: Sequence[tuple], workers: int = 1, ray_address: str | None = None) -> list[R]:
    """Run independent jobs ``fn(*job)`` serially, in worker processes, or as Ray tasks; results in job order.

    Each worker is a fresh process (``spawn``, or a Ray worker) with one torch thread, so a
    job's result depends only on its arguments: the same seeds give the same numbers
    serially, in parallel or on a cluster. Jobs must not log to MLflow themselves: the
    caller logs their results, so every run lands in the caller's store.

    The first job to raise stops the others: jobs not started are cancelled, running
    worker processes are ended, and :class:`JobError` names the job (the job's own
    exception is its ``__cause__``). An interrupt (Ctrl-C) stops the workers the same way.

    :param fn: a module-level function (picklable).
    :param jobs: one argument tuple per job.
    :param workers: processes to use; ``0`` means the machine's cores (ignored with Ray).
    :param ray_address: run the jobs as Ray tasks (one CPU each) on the cluster at this
        address (``"127.0.0.1:6379"``, ``"auto"``, ``"ray://host:10001"``); needs the ``ray``
        extra. The cluster's workers must be able to import this repository (its root and
        ``benchmarks/`` are put on their ``PYTHONPATH``).
    :return: ``[fn(*job) for job in jobs]``.
    :raises JobError: a job raised.
    """
    if ray_address:
        return _ray_jobs(fn, jobs, ray_address)
    workers = (os.cpu_count() or 1) if workers == 0 else workers
    if workers < 1:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if workers == 1 or len(jobs) <= 1:
        results = []
        for i, job in enumerate(jobs):
            try:
                results.append(fn(*job))
            except Exception as exc:
                raise _job_error(fn, jobs, i, exc) from exc
        return results
    import multiprocessing as mp
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn"), initializer=_one_thread)
    try:
        futures = [pool.submit(fn, *job) for job in jobs]
        wait(futures, return_when=FIRST_EXCEPTION)
        for i, f in enumerate(futures):
            exc = f.exception() if f.done() and not f.cancelled() else None
            if exc is not None and not isinstance(exc, Exception):
                raise exc  # a worker's KeyboardInterrupt (Ctrl-C reaches the whole process group)
            if exc is not None:
                raise _job_error(fn, jobs, i, exc) from exc
        results = [f.result() for f in futures]
    except BaseException:
        _stop(pool)
        raise
    pool.shutdown()
    return results


def _job_error(fn: Callable[..., Any], jobs: Sequence[tuple], i: int, exc: BaseException) -> JobError:
    args = ", ".join(_short(a) for a in jobs[i])
    name = getattr(fn, "__name__", repr(fn))
    return JobError(f"job {i + 1} of {len(jobs)}, {name}({args}), raised {type(exc).__name__}: {exc}")


def _short(arg: Any) -> str:
    """A job argument for an error message: a config dataclass by its class name only."""
    if dataclasses.is_dataclass(arg) and not isinstance(arg, type):
        return f"{type(arg).__name__}(...)"
    text = repr(arg)
    return text if len(text) <= 80 else text[:77] + "..."


def _stop(pool: Any) -> None:
    """Cancel the jobs not started and end the running workers (a failed job or an interrupt)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=10)
    for p in processes:  # still there (e.g. blocked reading torch's libraries from a cold disk): SIGKILL
        if p.is_alive():
            p.kill()
            p.join(timeout=60)


def _one_thread() -> None:
    torch.set_num_threads(1)


def _one_thread_call(fn: Callable[..., R], *args: Any) -> R:
    _one_thread()
    return fn(*args)


def _ray_jobs(fn: Callable[..., R], jobs: Sequence[tuple], address: str) -> list[R]:
    try:
        import ray
    except ImportError as exc:
        raise SystemExit("--ray needs Ray: pip install 'reliability-wrapper[ray]'") from exc
    if not ray.is_initialized():
        here = os.path.dirname(os.path.abspath(__file__))
        path = os.pathsep.join([os.path.dirname(here), here, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        ray.init(address=address, runtime_env={"env_vars": {"PYTHONPATH": path}}, log_to_driver=False)
    task = ray.remote(num_cpus=1)(_one_thread_call)
    refs = [task.remote(fn, *job) for job in jobs]
    index = {ref: i for i, ref in enumerate(refs)}
    results: dict[int, R] = {}
    pending = list(refs)
    while pending:  # as they finish: the first failure stops the rest at once, named as run_jobs names it
        done, pending = ray.wait(pending, num_returns=1)
        for ref in done:
            try:
                results[index[ref]] = ray.get(ref)
            except Exception as exc:
                for other in pending:
                    ray.cancel(other, force=True)
                cause = getattr(exc, "cause", None) or exc  # a RayTaskError carries the job's own exception
                raise _job_error(fn, jobs, index[ref], cause) from cause
    return [results[i] for i in range(len(jobs))]
