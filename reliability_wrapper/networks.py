"""Small network builders and seeded construction shared by the estimators."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

import torch
from torch import nn

from ._validation import check_seed

T = TypeVar("T")

#: Default estimator sizes (ReliabilityEstimator and RNDEstimator): two hidden layers of 8, output 4.
#: ``benchmarks/reliability_quality.py`` (docs/reliability_quality.md): the only size measured at
#: which reliability ranks at least as well as an equal-size RND on both the input and the
#: feature tap of the point-mass DQN; ``benchmarks/overhead.py``: reliability on the input and
#: the 64-d features of a [64, 64] Q-network costs 1.29x the policy's multiply-adds (<= 1.5x).
DEFAULT_HIDDEN: tuple[int, ...] = (8, 8)
DEFAULT_OUT: int = 4

class GaussWave(nn.Module):
    """``x * exp(-x^2 / 2)`` elementwise: 0 at 0 and decaying to 0 for large ``|x|``.

    Peaks at ``x = +-1`` with value ``+-exp(-1/2)``. Followed by bias-free layers, a
    network built from it maps every input whose first-layer pre-activations are all
    large to exactly the same output (0), whatever its weights.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.exp(-0.5 * x * x)


#: Activations a default MLP may use, by name (names travel in checkpoint manifests).
ACTIVATIONS: dict[str, type[nn.Module]] = {
    "softsign": nn.Softsign,
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "elu": nn.ELU,
    "gausswave": GaussWave,
}


def mlp(
    in_features: int,
    hidden: Sequence[int],
    out_features: int,
    activation: str = "softsign",
    *,
    later_bias: bool = True,
) -> nn.Sequential:
    """Fully connected network: ``Linear -> activation`` per hidden size, then a linear output.

    The paper's estimators use softsign hidden layers and a linear output (Sec. 4.1).

    :param in_features: input width.
    :param hidden: hidden layer widths (may be empty: a single linear map).
    :param out_features: output width.
    :param activation: a key of :data:`ACTIVATIONS`.
    :param later_bias: give every layer after the first a bias (the first always has one).
    :return: the network.
    """
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    sizes = [int(in_features), *map(int, hidden)]
    if any(s <= 0 for s in [*sizes, int(out_features)]):
        raise ValueError(f"layer sizes must be positive, got in={in_features}, hidden={list(hidden)}, out={out_features}")
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers += [nn.Linear(a, b, bias=later_bias or i == 0), ACTIVATIONS[activation]()]
    layers.append(nn.Linear(sizes[-1], int(out_features), bias=later_bias or len(sizes) == 1))
    return nn.Sequential(*layers)


def resolve_seed(seed: int | None) -> int:
    """Return ``seed``, or draw one from torch's global generator when it is ``None``."""
    if seed is None:
        return int(torch.randint(0, 2**31 - 1, (1,)).item())
    return check_seed("seed", seed)


def seeded(seed: int, build: Callable[[], T]) -> T:
    """Run ``build()`` with torch's CPU generator seeded by ``seed``, then restore it.

    The global random stream is left exactly as it was, so constructing an estimator
    never changes what an agent created before or after it will sample.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


def first_parameter(module: nn.Module, what: str) -> torch.nn.Parameter:
    """The first parameter of ``module``; a network without any cannot be trained."""
    try:
        return next(module.parameters())
    except StopIteration:
        raise ValueError(f"{what} has no parameters; it cannot be trained") from None
