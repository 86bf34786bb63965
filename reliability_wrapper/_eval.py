"""Eval mode around the monitor's own policy passes, at little cost per call; grad mode for training."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable
from typing import Any, TypeVar

import torch
from torch import nn

F = TypeVar("F", bound=Callable[..., Any])


def no_autocast() -> contextlib.AbstractContextManager[Any]:
    """A context outside every active ``torch.autocast`` region (a no-op when none is active)."""
    devices = [d for d in ("cpu", "cuda") if torch.is_autocast_enabled(d)]
    if not devices:
        return contextlib.nullcontext()
    stack = contextlib.ExitStack()
    for d in devices:
        stack.enter_context(torch.autocast(d, enabled=False))
    return stack


def full_precision(fn: F) -> F:
    """Run ``fn`` (an estimator's scoring) outside any ``torch.autocast`` region.

    Under autocast the estimators' matrix products would run in bfloat16 or float16: the
    scores would come back in that dtype and off by about 1e-3, and training would follow
    other gradients. The policy itself still runs as its caller runs it.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with no_autocast():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def training(fn: F) -> F:
    """Run ``fn`` with gradients on, also when called under ``torch.no_grad()`` or ``torch.inference_mode()``,
    and outside ``torch.autocast`` (:func:`full_precision`): an update trains as it would anywhere.

    ``torch.enable_grad()`` alone does not leave inference mode, where no tensor records a graph.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with torch.inference_mode(False), torch.enable_grad(), no_autocast():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


class ModuleList:
    """Every module of a policy, cached; re-listed when any module's children changed (one flat identity check).

    :param policy: the policy.
    """

    __slots__ = ("children", "modules", "policy")

    def __init__(self, policy: nn.Module) -> None:
        self.policy = policy
        self.modules: list[nn.Module] = []
        self.children: list[nn.Module | None] = [None]  # never equal to a real listing: the first call lists

    def __call__(self) -> list[nn.Module]:
        if [c for m in self.modules for c in m._modules.values()] != self.children:
            self.modules = list(self.policy.modules())
            self.children = [c for m in self.modules for c in m._modules.values()]
        return self.modules


class EvalMode:
    """Eval mode for a block, each module's training flag restored after (a class: cheaper than a generator).

    :param modules: returns the modules to switch (:class:`ModuleList`).
    """

    __slots__ = ("modules", "training")

    def __init__(self, modules: ModuleList) -> None:
        self.modules = modules

    def __enter__(self) -> None:
        self.training = [m for m in self.modules() if m.training]  # usually none while an agent collects
        for m in self.training:
            m.__dict__["training"] = False  # what eval() sets, without nn.Module.__setattr__'s lookups

    def __exit__(self, *exc: object) -> None:
        for m in self.training:
            m.__dict__["training"] = True
