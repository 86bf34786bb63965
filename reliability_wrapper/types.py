"""Type aliases shared across the package (one place, as SB3's ``type_aliases``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, Union, runtime_checkable

import torch


@runtime_checkable
class Sampler(Protocol):
    """``sampler(n, generator)`` returns ``n`` irrelevant observations, drawing only from ``generator``."""

    def __call__(self, n: int, generator: torch.Generator) -> torch.Tensor: ...


#: Anything usable as an irrelevant-state sampler: a :class:`Sampler` or a plain function.
SamplerLike = Union[Sampler, Callable[[int, torch.Generator], torch.Tensor]]

#: A TensorDict key: a string or a tuple of strings (nested).
NestedKey = Union[str, tuple[str, ...]]
