"""Eval mode around the monitor's own policy passes, at little cost per call; grad mode for training."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import torch
from torch import nn

F = TypeVar("F", bound=Callable[..., Any])


def training(fn: F) -> F:
    """Run ``fn`` with gradients on, also when called under ``torch.no_grad()`` or ``torch.inference_mode()``.

    ``torch.enable_grad()`` alone does not leave inference mode, where no tensor records a graph.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with torch.inference_mode(False), torch.enable_grad():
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
