"""Cheap staleness checks for what is cached between scoring calls.

Two things can make a cache stale:

- the *structure*: a module, parameter or buffer assigned anywhere (``est.evaluator =
  ...``, ``seq[0] = nn.Linear(...)``, ``load_state_dict(assign=True)``, a buffer
  replaced). :func:`generation` is a process-wide counter that torch's module,
  parameter and buffer registration hooks bump (one integer increment per registration,
  installed once, returning nothing, so no registration is changed; re-assigning the
  object already there, as ``self.count += 1`` on a buffer does, is no change);
- the *values*: an in-place change (an optimiser step, ``load_state_dict``, ``copy_``
  under ``torch.no_grad()``, running statistics) bumps a tensor's version counter, and
  ``p.data = ...`` (also what ``.to()`` does) changes its storage. :class:`TensorKey`
  reads both for a fixed list of tensors in two C-level ``map`` calls.
"""

from __future__ import annotations

import operator
from collections.abc import Iterable
from typing import Any

import torch
from torch.nn.modules import module as _module

_GENERATION = [0]
_MISSING = object()
_HANDLES: list[Any] = []
_version = operator.attrgetter("_version")
_data_ptr = torch.Tensor.data_ptr


def _bump_module(module: Any, name: str, value: Any) -> None:
    if module.__dict__.get("_modules", {}).get(name, _MISSING) is not value:
        _GENERATION[0] += 1


def _bump_parameter(module: Any, name: str, value: Any) -> None:
    if module.__dict__.get("_parameters", {}).get(name, _MISSING) is not value:
        _GENERATION[0] += 1


def _bump_buffer(module: Any, name: str, value: Any) -> None:
    # ``self.count += 1`` on a buffer re-assigns the same tensor: not a change of structure
    if module.__dict__.get("_buffers", {}).get(name, _MISSING) is not value:
        _GENERATION[0] += 1


class Settings:
    """Mixin: assigning one of ``scoring_settings`` (plain attributes that scoring reads) bumps :func:`generation`.

    Caches keyed on the generation then re-read them (:meth:`PackedEstimators._structure
    <reliability_wrapper.fused.PackedEstimators._structure>` compares their values), and a
    ``config`` dict holding the setting records the new value (what a checkpoint saves).
    """

    scoring_settings: frozenset[str] = frozenset()

    def __setattr__(self, name: str, value: Any) -> None:
        super().__setattr__(name, value)  # type: ignore[misc]
        if name in self.scoring_settings:
            _GENERATION[0] += 1
            config = self.__dict__.get("config")
            if isinstance(config, dict) and name in config:
                config[name] = value  # what a checkpoint records is what scoring reads


def generation() -> int:
    """A counter that grows whenever any module, parameter or buffer is assigned (process-wide)."""
    if not _HANDLES:
        _HANDLES.extend((
            _module.register_module_module_registration_hook(_bump_module),
            _module.register_module_parameter_registration_hook(_bump_parameter),
            _module.register_module_buffer_registration_hook(_bump_buffer),
        ))
    return _GENERATION[0]


class TensorKey:
    """Whether any of a fixed list of tensors changed in place or got new storage since the last call.

    :param tensors: the tensors to watch (e.g. every parameter and buffer of some modules).
    """

    __slots__ = ("_key", "tensors")

    def __init__(self, tensors: Iterable[torch.Tensor]) -> None:
        self.tensors = list(tensors)
        self._key: tuple[Any, ...] | None = None

    def current(self) -> tuple[Any, ...]:
        return (*map(_version, self.tensors), *map(_data_ptr, self.tensors))

    def changed(self) -> bool:
        """True on the first call and whenever a version counter or storage moved; remembers the new state."""
        key = self.current()
        if key == self._key:
            return False
        self._key = key
        return True
