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
"""

from __future__ import annotations

from typing import Any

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
