"""Safe checkpoints: one safetensors file whose header carries a JSON manifest.

Nothing is ever unpickled. The manifest records the format version, the kind and
configuration of what was saved, the library version, the SHA-256 of every tensor
and, separately, of the frozen reference (or RND target) weights, so a loaded
checkpoint proves that the reference never changed. A save writes a temporary
file in the target directory and moves it into place, so an interrupted save
leaves the previous checkpoint whole and no temporary file behind.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save as st_save
from torch import nn

from ._version import __version__
from .estimator import ReliabilityEstimator
from .monitor import ReliabilityMonitor
from .rnd import RNDEstimator

FORMAT = "reliability_wrapper.checkpoint"
FORMAT_VERSION = 1
_OPTIM = "optimizer."
_GENERATOR = "generator_state"


class CheckpointError(ValueError):
    """A checkpoint that is unreadable, tampered with, or does not fit the target."""


def _digest(tensors: dict[str, torch.Tensor], names: list[str] | None = None) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors if names is None else names):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _frozen_names(tensors: dict[str, torch.Tensor]) -> list[str]:
    """Names of the reference/target weights: the part that must never change."""
    return sorted(n for n in tensors if n.startswith(("reference.", "target.")) or ".reference." in n or ".target." in n)


def _kind(module: nn.Module) -> str:
    for cls in (ReliabilityEstimator, RNDEstimator, ReliabilityMonitor):
        if isinstance(module, cls):
            return cls.__name__
    raise TypeError(f"cannot checkpoint a {type(module).__name__}; expected an estimator or a ReliabilityMonitor")


def _config(module: nn.Module) -> dict[str, Any]:
    return module.config_dict() if isinstance(module, ReliabilityMonitor) else dict(module.config)


def _estimators(module: nn.Module) -> dict[str, ReliabilityEstimator | RNDEstimator]:
    return {n: m for n, m in module.named_modules() if isinstance(m, (ReliabilityEstimator, RNDEstimator))}


def _collect(module: nn.Module) -> dict[str, torch.Tensor]:
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in module.state_dict().items()}
    for prefix, est in _estimators(module).items():
        for idx, state in est.optimizer.state_dict()["state"].items():
            for key, value in state.items():
                tensors[f"{_OPTIM}{prefix}.{idx}.{key}"] = torch.as_tensor(value).detach().cpu().contiguous().clone()
    if isinstance(module, ReliabilityMonitor):
        tensors[_GENERATOR] = module.generator.get_state().clone()
    return tensors


def save_checkpoint(module: nn.Module, path: str | os.PathLike[str]) -> Path:
    """Write ``module`` (an estimator or a monitor, with optimiser state) to ``path``.

    :param module: a :class:`ReliabilityEstimator`, :class:`RNDEstimator` or :class:`ReliabilityMonitor`.
    :param path: the file to write (conventionally ``*.safetensors``); its directory must exist.
    :return: the path written.
    :raises OSError: if the directory is missing or not writable (the old file stays whole).
    """
    path = Path(path)
    tensors = _collect(module)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "library_version": __version__,
        "torch_version": torch.__version__,
        "kind": _kind(module),
        "config": _config(module),
        "tensors_sha256": _digest(tensors),
        "reference_sha256": _digest(tensors, _frozen_names(tensors)),
    }
    data = st_save(tensors, metadata={"manifest": json.dumps(manifest, sort_keys=True)})
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FileNotFoundError(f"checkpoint directory {directory} does not exist")
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def _read(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path} is empty")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:  # safetensors raises several types for bad bytes
        raise CheckpointError(f"{path} is not a readable safetensors checkpoint (truncated or corrupt?): {exc}") from exc
    try:
        manifest = json.loads(meta["manifest"])
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path} has no valid reliability_wrapper manifest") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a reliability_wrapper checkpoint")
    version = manifest.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has format version {version!r}, newer than this library's {FORMAT_VERSION} "
            f"(written by reliability-wrapper {manifest.get('library_version')}); upgrade to load it"
        )
    if _digest(tensors) != manifest.get("tensors_sha256"):
        raise CheckpointError(f"{path}: tensor data does not match the manifest's SHA-256 (corrupted or tampered with)")
    if _digest(tensors, _frozen_names(tensors)) != manifest.get("reference_sha256"):
        raise CheckpointError(f"{path}: the reference weights do not match the manifest's reference hash")
    return manifest, tensors


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The verified manifest of a checkpoint (hashes are checked)."""
    return _read(Path(path))[0]


def load_checkpoint(path: str | os.PathLike[str], into: nn.Module | None = None) -> nn.Module:
    """Load a checkpoint, verifying its hashes and that it fits.

    :param path: a file written by :func:`save_checkpoint`.
    :param into: the module to load into (required for monitors and user networks); when
        ``None`` an estimator with the default MLP is rebuilt from the manifest's config.
    :return: the loaded module.
    :raises CheckpointError: on any corruption, version or architecture mismatch.
    """
    path = Path(path)
    manifest, tensors = _read(path)
    kind, config = manifest["kind"], manifest["config"]
    if into is None:
        cls = {"ReliabilityEstimator": ReliabilityEstimator, "RNDEstimator": RNDEstimator}.get(kind)
        if cls is None or config.get("custom_network"):
            raise CheckpointError(f"{path} holds a {kind} that cannot be rebuilt alone; pass into=<the module>")
        kwargs = {k: v for k, v in config.items() if k not in ("in_features", "custom_network")}
        into = cls(config["in_features"], **kwargs)
    if _kind(into) != kind:
        raise CheckpointError(f"{path} holds a {kind}, not a {_kind(into)}")
    if isinstance(into, ReliabilityMonitor) and config.get("feature_sizes") != into.feature_sizes:
        raise CheckpointError(f"{path}: taps {config.get('feature_sizes')} differ from this monitor's {into.feature_sizes}")
    expected = into.state_dict()
    saved = {k: v for k, v in tensors.items() if not k.startswith(_OPTIM) and k != _GENERATOR}
    for name in sorted(set(expected) | set(saved)):
        if name not in saved or name not in expected or saved[name].shape != expected[name].shape:
            have = tuple(saved[name].shape) if name in saved else "missing"
            want = tuple(expected[name].shape) if name in expected else "absent"
            raise CheckpointError(f"{path}: different architecture at {name!r} (checkpoint {have}, module {want})")
    into.load_state_dict(saved, strict=True)
    for prefix, est in _estimators(into).items():
        state: dict[int, dict[str, torch.Tensor]] = {}
        head = f"{_OPTIM}{prefix}."
        for k, v in tensors.items():
            if k.startswith(head):
                idx, key = k[len(head):].split(".", 1)
                state.setdefault(int(idx), {})[key] = v.to(est.device) if key != "step" else v
        groups = est.optimizer.state_dict()["param_groups"]
        est.optimizer.load_state_dict({"state": state, "param_groups": groups})
    if isinstance(into, ReliabilityMonitor) and _GENERATOR in tensors:
        into.generator.set_state(tensors[_GENERATOR])
    return into
