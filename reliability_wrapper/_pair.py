"""Plumbing shared by the two-network estimators: checks, device, and the one optimiser step.

Every training path (:meth:`ReliabilityEstimator.update`, :meth:`RNDEstimator.update`,
:meth:`ReliabilityMonitor.update` fused or not, the SB3 callback and the TorchRL loss,
which go through the monitor) ends in :func:`train_step`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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
        self.optimizer = torch.optim.Adam(trained.parameters(), lr=lr, fused=True)  # one kernel per step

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
        return train_step([(self, terms)])[0]


def train_step(steps: Sequence[tuple[PairEstimator, Mapping[str, torch.Tensor]]]) -> list[dict[str, float]]:
    """One optimiser step of several estimators on their own losses, in one backward pass.

    Each estimator's ``terms["loss"]`` depends on its own trained network only, so the
    gradient of their sum is every estimator's own gradient; then each estimator's own
    optimiser steps and its ``updates_`` grows by one. The frozen networks never move.

    :param steps: ``(estimator, terms)`` pairs; ``terms`` holds a differentiable ``"loss"``
        and any other scalars to report.
    :return: per estimator, its terms as floats (read with one device synchronisation).
    """
    ests = [est for est, _ in steps]
    for est in ests:
        est.optimizer.zero_grad(set_to_none=True)
    losses = [terms["loss"] for _, terms in steps]
    (losses[0] if len(losses) == 1 else torch.stack(losses).sum()).backward()
    for est in ests:
        est.optimizer.step()
        est.updates_ += 1
    values = torch.stack([v.detach().reshape(()) for _, terms in steps for v in terms.values()]).tolist()
    out, i = [], 0
    for _, terms in steps:
        out.append(dict(zip(terms, values[i : i + len(terms)])))
        i += len(terms)
    return out
