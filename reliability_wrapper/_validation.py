"""Input checks shared by the estimators: one place decides what a valid batch is.

Rules (documented once, applied everywhere):

- A 2-d tensor ``(batch, features)`` is a batch. A 1-d tensor of ``features``
  values is accepted as a batch of one (the result then has shape ``(1,)``).
  Anything else is rejected.
- Floating dtypes (float16, bfloat16, float64, ...) are cast to the estimator's
  dtype. Integer and bool tensors are rejected: an integer observation is almost
  always a mistake (an action index, a pixel image not yet scaled), so the
  caller must cast it explicitly.
- NaN or inf anywhere is rejected with the number of offending rows.
- The tensor must already be on the estimator's device; nothing is moved
  silently.
- numpy arrays and Python sequences are converted with ``torch.as_tensor``.

Hyper-parameters (:func:`check_estimator_config`, called by both estimators before any
network is built): ``lr > 0``, ``lam >= 0``, ``p > 0``, ``forget_weight >= 0``, ``far_decay > 0`` (or
``None``) and ``0 < stats_momentum <= 1``, each a finite real number (NaN fails every comparison, so finiteness is tested first); layer
widths are positive ints, and ``hidden`` a sequence of them (a string such as ``"16"``
is refused, ``8.7`` is not rounded).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import torch


class ReliabilityInputError(ValueError):
    """An input batch that the estimators refuse to score or train on."""


def as_batch(
    x: Any,
    *,
    features: int,
    dtype: torch.dtype,
    device: torch.device,
    name: str = "input",
) -> torch.Tensor:
    """Validate ``x`` and return it as a ``(batch, features)`` tensor.

    :param x: a tensor, numpy array or nested sequence.
    :param features: the number of features the estimator was built for.
    :param dtype: the estimator's floating dtype; floating inputs are cast to it.
    :param device: the estimator's device; ``x`` must already be there.
    :param name: what to call ``x`` in error messages (e.g. the tap name).
    :return: a 2-d tensor of shape ``(batch, features)``.
    :raises ReliabilityInputError: on a wrong shape, dtype, device or non-finite value.
    """
    if not isinstance(x, torch.Tensor):
        try:
            x = torch.as_tensor(x)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ReliabilityInputError(f"{name}: cannot convert {type(x).__name__} to a tensor ({exc})") from exc
    if x.dtype == torch.bool or not (x.is_floating_point()):
        raise ReliabilityInputError(
            f"{name}: expected a floating-point tensor, got dtype {x.dtype}; "
            "cast it explicitly (e.g. x.float()) if the values are meant as features"
        )
    if x.device != device:
        raise ReliabilityInputError(
            f"{name}: tensor is on {x.device} but the estimator is on {device}; "
            f"move one of them (x.to({str(device)!r}) or estimator.to({str(x.device)!r}))"
        )
    if x.dim() == 1:
        if x.shape[0] != features:
            raise ReliabilityInputError(
                f"{name}: expected {features} features, got a 1-d tensor of {x.shape[0]} values"
            )
        x = x.unsqueeze(0)
    elif x.dim() != 2:
        raise ReliabilityInputError(
            f"{name}: expected a batch of shape (batch, {features}), got shape {tuple(x.shape)}; "
            "flatten extra dimensions first"
        )
    if x.shape[1] != features:
        raise ReliabilityInputError(
            f"{name}: expected {features} features per row, got {x.shape[1]} (shape {tuple(x.shape)})"
        )
    # a finite sum proves every value finite (NaN and inf propagate): one cheap reduction first
    if not (x.numel() and math.isfinite(float(x.sum()))):
        finite = torch.isfinite(x).all(dim=1)
        if not bool(finite.all()):
            bad = int((~finite).sum())
            raise ReliabilityInputError(
                f"{name}: {bad} of {x.shape[0]} rows contain NaN or inf (first bad row: "
                f"{int((~finite).nonzero()[0])}); scores are undefined there"
            )
    if x.dtype != dtype:
        # A finite float64 beyond float32's range would become inf: saturate instead.
        limit = torch.finfo(dtype).max
        if torch.finfo(x.dtype).max > limit:
            x = x.clamp(-limit, limit)
        x = x.to(dtype)
    return x


def as_rows(x: torch.Tensor) -> torch.Tensor:
    """A tap's capture as ``(batch, width)`` rows: later dimensions flattened, a 1-d capture one value per row.

    A policy always runs on a batch, so the first dimension of what a tap reads is the
    batch: a ``(batch,)`` capture (a value head's ``squeeze(-1)``) is ``batch`` rows of one
    feature, not one row of ``batch`` features.
    """
    return x.flatten(1) if x.dim() > 2 else x.unsqueeze(1) if x.dim() == 1 else x


def features_problem(features: Any, names: list[str]) -> str | None:
    """What is wrong with a ``{tap: features}`` mapping for the estimators of taps ``names``, if anything
    the estimators do not check themselves (a missing tap, a value that is no batch, ragged batches).
    """
    if not isinstance(features, Mapping):
        return f"features must be a mapping tap name -> tensor, got {type(features).__name__}"
    taps = list(dict.fromkeys(names))
    missing = [t for t in taps if t not in features]
    if missing:
        return f"features lack the taps {missing} (got {list(features)}; expected {taps})"
    odd = [t for t in taps if not isinstance(features[t], torch.Tensor) or features[t].dim() == 0]
    if odd:
        return f"features of taps {odd} are not batched tensors"
    rows = {t: int(features[t].shape[0]) for t in taps}
    if len(set(rows.values())) > 1:
        return f"the taps' features have different numbers of rows {rows}; score one batch at a time"
    return None


def cast_finite(x: torch.Tensor, dtype: torch.dtype, name: str) -> torch.Tensor:
    """Finite ``x`` cast to ``dtype``; values beyond its range are named, not silently made inf.

    :param x: a batch already checked finite.
    :param dtype: the dtype to cast to (e.g. the policy's).
    :param name: what to call ``x`` in the message.
    :raises ReliabilityInputError: if the cast would make some value inf.
    """
    if x.dtype == dtype:
        return x
    out = x.to(dtype)
    if x.is_floating_point() and torch.finfo(x.dtype).max > torch.finfo(dtype).max and not (
        out.numel() == 0 or math.isfinite(float(out.detach().sum())) or bool(torch.isfinite(out).all())
    ):
        rows = out.reshape(out.shape[0], -1) if out.dim() > 1 else out.reshape(1, -1)
        bad = int((~torch.isfinite(rows).all(1)).sum())
        raise ReliabilityInputError(
            f"{name}: {bad} of {len(rows)} rows hold values beyond {dtype}'s range (largest {torch.finfo(dtype).max:.3g}), "
            f"which the cast from {x.dtype} makes inf; scale the observations (e.g. VecNormalize)"
        )
    return out


class ReliabilityUpdateError(ReliabilityInputError):
    """A training batch that would leave an estimator's weights non-finite; nothing was changed."""


def _scalar(x: Any) -> Any:
    """A 0-d tensor (or one-element numpy array) as its Python number; anything else unchanged."""
    if isinstance(x, torch.Tensor) and x.dim() == 0 and x.dtype != torch.bool and not x.is_complex():
        return x.item()
    return x


def _is_bool(x: Any) -> bool:
    return isinstance(x, (bool, np.bool_)) or (isinstance(x, torch.Tensor) and x.dtype == torch.bool)  # numpy 2 names np.bool_ "bool"


def _is_real(x: Any) -> bool:
    """A real number of any library (Python, numpy scalar, 0-d tensor), not a bool or a string."""
    return isinstance(x, numbers.Real) and not _is_bool(x)


def check_number(name: str, value: Any, *, low: float = 0.0, inclusive: bool = True, high: float = math.inf) -> float:
    """A finite real hyper-parameter in ``[low, high]`` (``(low, high]`` when not ``inclusive``).

    Python numbers, numpy scalars and 0-d tensors are accepted; bools and strings are not.
    NaN fails every comparison, so ``value < 0`` alone would let it through: the
    finiteness test comes first.

    :param name: the argument's name, for the message.
    :param value: the value given.
    :param low: the lower bound.
    :param inclusive: whether ``low`` itself is allowed.
    :param high: the upper bound (always allowed).
    :return: ``value`` as a float.
    :raises ValueError: for a non-number, NaN, inf, or a value out of range.
    """
    value = _scalar(value)
    if not _is_real(value):
        raise ValueError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if value < low or (value == low and not inclusive) or value > high:
        bracket = "[" if inclusive else "("
        raise ValueError(f"{name} must be in {bracket}{low}, {high}], got {value}")
    return value


def check_int(name: str, value: Any, *, low: int = 1, high: int | None = None) -> int:
    """An int (Python, numpy or 0-d tensor) in ``[low, high]``; ``True``, ``8.7``, ``"8"`` are refused, not rounded."""
    v = _scalar(value)
    if _is_bool(v) or not isinstance(v, numbers.Integral) or v < low or (high is not None and v > high):
        bound = f"an int >= {low}" if high is None else f"an int in [{low}, {high}]"
        raise ValueError(f"{name} must be {bound}, got {value!r} ({type(value).__name__})")
    return int(v)


def check_size(name: str, value: Any) -> int:
    """A positive int layer width (``True``, ``8.7``, ``"8"`` are refused, not rounded)."""
    try:
        return check_int(name, value)
    except ValueError:
        raise ValueError(f"{name} must be a positive int, got {value!r} ({type(value).__name__})") from None


def check_sizes(name: str, value: Any) -> tuple[int, ...]:
    """A sequence of positive int layer widths, e.g. ``(8, 8)``, ``[]`` or a 1-d integer array.

    A string is refused although it is a sequence (``"16"`` would read as ``[1, 6]``).
    """
    if getattr(value, "ndim", None) == 1 and callable(getattr(value, "tolist", None)):  # a 1-d numpy array or tensor
        value = value.tolist()
    if isinstance(value, (str, bytes, Mapping, set, frozenset, torch.Tensor)) or not isinstance(value, Iterable):
        raise ValueError(f"{name} must be a sequence of positive ints such as (8, 8), got {value!r}")
    return tuple(check_size(f"{name}[{i}]", v) for i, v in enumerate(value))


def check_flag(name: str, value: Any) -> bool:
    """A bool (Python or numpy); a string such as ``"False"`` is refused, not read as true."""
    if _is_bool(value) and not isinstance(value, torch.Tensor):
        return bool(value)
    raise ValueError(f"{name} must be True or False, got {value!r} ({type(value).__name__})")


#: the largest seed accepted: torch's generators take 64-bit seeds, manifests store them as JSON ints
MAX_SEED = 2**63 - 1


def check_seed(name: str, value: Any) -> int:
    """A seed: an int in ``[0, 2**63 - 1]`` (numpy ints and 0-d tensors accepted)."""
    try:
        return check_int(name, value, low=0, high=MAX_SEED)
    except ValueError:
        raise ValueError(f"{name} must be a non-negative int below 2**63, got {value!r}") from None


def check_estimator_config(
    in_features: Any,
    hidden: Any,
    out_features: Any,
    lr: Any,
    *,
    lam: Any = 0.0,
    p: Any = 1.0,
    forget_weight: Any = 0.0,
    far_decay: Any = None,
    stats_momentum: Any = 0.5,
) -> tuple[int, tuple[int, ...], int]:
    """Every hyper-parameter of an estimator, checked before any network is built.

    :return: ``(in_features, hidden, out_features)`` as ints.
    :raises ValueError: naming the first bad argument.
    """
    in_features = check_size("in_features", in_features)
    sizes = check_sizes("hidden", hidden)
    out_features = check_size("out_features", out_features)
    check_number("lr", lr, inclusive=False)
    check_number("lam", lam)
    check_number("p", p, inclusive=False)
    check_number("forget_weight", forget_weight)
    if far_decay is not None:
        check_number("far_decay", far_decay, inclusive=False)
    check_number("stats_momentum", stats_momentum, inclusive=False, high=1.0)
    return in_features, sizes, out_features
