"""Plumbing shared by the two-network estimators: checks, device, one optimiser step."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ._validation import as_batch
from .networks import first_parameter


def check_common(in_features: Any, lr: float) -> None:
    """Reject a bad input width or learning rate before any network is built."""
    if not (isinstance(in_features, int) and not isinstance(in_features, bool) and in_features > 0):
        raise ValueError(f"in_features must be a positive int, got {in_features!r}")
    if lr <= 0:
        raise ValueError(f"lr must be > 0, got {lr}")


class PairEstimator(nn.Module):
    """A frozen network and a trained one reading the same input.

    Subclasses set ``trained_name`` (the attribute of the trained network), build both
    networks, then call :meth:`_finish`.
    """

    trained_name: str = ""

    def _finish(self, in_features: int, lr: float) -> None:
        trained = getattr(self, self.trained_name)
        first_parameter(trained, self.trained_name)
        self.in_features = in_features
        self.register_buffer("updates_", torch.zeros((), dtype=torch.int64))
        self.optimizer = torch.optim.Adam(trained.parameters(), lr=lr)

    @property
    def device(self) -> torch.device:
        return first_parameter(getattr(self, self.trained_name), self.trained_name).device

    @property
    def dtype(self) -> torch.dtype:
        return first_parameter(getattr(self, self.trained_name), self.trained_name).dtype

    def _check(self, x: Any, name: str = "input") -> torch.Tensor:
        return as_batch(x, features=self.in_features, dtype=self.dtype, device=self.device, name=name)

    def _step(self, terms: dict[str, torch.Tensor]) -> dict[str, float]:
        """One optimiser step on ``terms["loss"]``; the frozen network never moves."""
        self.optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        self.optimizer.step()
        self.updates_ += 1
        return {k: float(v.detach()) for k, v in terms.items()}
