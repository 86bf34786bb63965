"""Generators of irrelevant states for the forget loss (Eq. 16).

A sampler is any callable ``sampler(n, generator) -> Tensor`` of shape
``(n, *obs_shape)`` that draws only from the given ``torch.Generator``. The choice
decides the estimator's quality (``docs/method.md``): prefer states the system could
physically be in over uniform noise in the observation box; the point-mass task
ships one in ``reliability_wrapper.pointmass``.
"""

from __future__ import annotations

import contextlib
import copy
import math
import numbers
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch

from ._validation import ReliabilityInputError, check_int, check_number, check_sizes
from .types import Sampler, SamplerLike


def _as_float_tensor(x: Any, what: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x, dtype=np.float64) if not isinstance(x, torch.Tensor) else x)
    t = t.to(torch.float64)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{what} must be finite, got {t.tolist() if t.numel() <= 8 else 'non-finite values'}")
    return t


def _shape(shape: Any) -> tuple[int, ...]:
    """An observation shape: an int (one dimension) or a sequence of positive ints."""
    return (check_int("shape", shape),) if isinstance(shape, numbers.Integral) else tuple(check_sizes("shape", shape))


class BoxSampler:
    """Uniform states in the box ``[low, high]`` (element-wise).

    :param low: lower bounds, broadcastable to ``shape``.
    :param high: upper bounds, broadcastable to ``shape``.
    :param shape: observation shape; defaults to the broadcast shape of ``low`` and ``high``.
    :param dtype: dtype of the samples.
    """

    def __init__(self, low: Any, high: Any, shape: Sequence[int] | None = None, dtype: torch.dtype = torch.float32) -> None:
        lo, hi = _as_float_tensor(low, "low"), _as_float_tensor(high, "high")
        shape = _shape(shape) if shape is not None else torch.broadcast_shapes(lo.shape, hi.shape)
        self.low = lo.expand(shape).clone()
        self.high = hi.expand(shape).clone()
        if bool((self.high < self.low).any()):
            raise ValueError("high must be >= low everywhere")
        self.shape = tuple(shape)
        self.dtype = dtype

    @classmethod
    def from_space(cls, space: Any, dtype: torch.dtype = torch.float32) -> BoxSampler:
        """Read bounds from a gymnasium ``Box`` (duck-typed: ``low``, ``high``, ``shape``).

        :raises ValueError: if a bound is infinite (a uniform sampler needs a finite box).
        """
        try:
            low, high, shape = np.asarray(space.low), np.asarray(space.high), tuple(space.shape)
        except AttributeError as exc:
            raise TypeError(f"expected a Box-like space with low, high and shape, got {type(space).__name__}") from exc
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(
                "the space has infinite bounds; give finite low/high to BoxSampler, or use GaussianSampler.fit(data)"
            )
        return cls(low, high, shape, dtype)

    def __call__(self, n: int, generator: torch.Generator) -> torch.Tensor:
        u = torch.rand((n, *self.shape), generator=generator, dtype=torch.float64)
        return (self.low + u * (self.high - self.low)).to(self.dtype)

    def __repr__(self) -> str:
        return f"BoxSampler(shape={self.shape})"


class GaussianSampler:
    """Gaussian states around data statistics, widened: ``mean + widen * std * N(0, 1)``.

    :param mean: per-feature mean.
    :param std: per-feature standard deviation (>= 0).
    :param widen: factor on the standard deviation (> 1 reaches beyond the data).
    """

    def __init__(self, mean: Any, std: Any, widen: float = 3.0, dtype: torch.dtype = torch.float32) -> None:
        self.mean = _as_float_tensor(mean, "mean")
        self.std = _as_float_tensor(std, "std").expand(self.mean.shape).clone()
        if bool((self.std < 0).any()):
            raise ValueError("std must be >= 0")
        self.widen = check_number("widen", widen, inclusive=False)
        self.dtype = dtype

    @classmethod
    def fit(cls, data: Any, widen: float = 3.0, min_std: float = 1e-3) -> GaussianSampler:
        """Statistics from a ``(n, *obs_shape)`` batch of trained observations."""
        x = _as_float_tensor(data, "data")
        if x.dim() < 2 or x.shape[0] < 2:
            raise ValueError(f"fit needs a batch of at least 2 observations, got shape {tuple(x.shape)}")
        return cls(x.mean(0), x.std(0).clamp_min(min_std), widen)

    def __call__(self, n: int, generator: torch.Generator) -> torch.Tensor:
        z = torch.randn((n, *self.mean.shape), generator=generator, dtype=torch.float64)
        return (self.mean + self.widen * self.std * z).to(self.dtype)

    def __repr__(self) -> str:
        return f"GaussianSampler(shape={tuple(self.mean.shape)}, widen={self.widen})"


class ShellSampler:
    """Irrelevant states around the trained observations at every scale: the default sampler.

    A draw is ``mean + r * std * u`` with ``u`` standard normal per feature (root mean
    square about 1) and a radius ``r`` log-uniform on ``[min_radius, max_radius]``, so
    equal shares of the draws land in every octave of distance, from just beyond the
    trained states (``r = 2``: twice their spread) to ``max_radius`` times it. ``mean``
    and ``std`` are running statistics of the observations passed to :meth:`observe`
    (:meth:`ReliabilityMonitor.update` passes every trained batch), so the sampler needs
    no bounds and works on unbounded spaces and on boxes far wider than the data.

    Before the first :meth:`observe` it draws around the centre of the space's finite
    bounds (``std`` = half the width), or around 0 with ``std`` 1 where unbounded.

    :param shape: observation shape.
    :param low: lower bounds before any data (``-inf`` allowed), broadcastable to ``shape``.
    :param high: upper bounds before any data.
    :param min_radius: smallest radius, in trained standard deviations (> 0).
    :param max_radius: largest radius (>= ``min_radius``).
    :param momentum: update rate of the running statistics once warmed up, in ``(0, 1]``.
    :param dtype: dtype of the samples.
    """

    def __init__(
        self,
        shape: Sequence[int],
        low: Any = -np.inf,
        high: Any = np.inf,
        *,
        min_radius: float = 2.0,
        max_radius: float = 1e4,
        momentum: float = 0.01,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if not 0 < min_radius <= max_radius or not np.isfinite(max_radius):
            raise ValueError(f"need 0 < min_radius <= max_radius < inf, got {min_radius}, {max_radius}")
        if not 0 < momentum <= 1:
            raise ValueError(f"momentum must be in (0, 1], got {momentum}")
        self.shape = _shape(shape)
        lo = torch.as_tensor(np.broadcast_to(np.asarray(low, dtype=np.float64), self.shape).copy())
        hi = torch.as_tensor(np.broadcast_to(np.asarray(high, dtype=np.float64), self.shape).copy())
        if bool(torch.isnan(lo).any() | torch.isnan(hi).any()) or bool((hi < lo).any()):
            raise ValueError("low and high must not be NaN, and high must be >= low")
        bounded = torch.isfinite(lo) & torch.isfinite(hi)
        self.mean = torch.where(bounded, (lo + hi) / 2, torch.zeros_like(lo)).flatten()
        half = torch.where(bounded, (hi - lo) / 2, torch.ones_like(lo)).flatten()
        self.var = torch.where(half > 0, half, torch.ones_like(half)).square()
        self.min_radius, self.max_radius, self.momentum = float(min_radius), float(max_radius), float(momentum)
        self.count = 0
        self.dtype = dtype

    @classmethod
    def from_space(cls, space: Any, **kwargs: Any) -> ShellSampler:
        """A sampler for a gymnasium ``Box`` (duck-typed: ``shape``, and ``low``/``high`` if present)."""
        try:
            shape = tuple(space.shape)
        except (AttributeError, TypeError) as exc:
            raise TypeError(f"expected a Box-like space with a shape, got {type(space).__name__}") from exc
        return cls(shape, getattr(space, "low", -np.inf), getattr(space, "high", np.inf), **kwargs)

    @torch.no_grad()
    def observe(self, obs: Any) -> None:
        """Fold a batch of trained observations ``(n, *shape)`` into the running statistics."""
        x = torch.as_tensor(obs).detach().to("cpu", torch.float64)
        if tuple(x.shape) != self.shape and (x.dim() == 0 or math.prod(x.shape[1:]) != self.mean.numel()):  # rows, or one observation
            raise ReliabilityInputError(f"ShellSampler.observe: expected observations of shape (n, {', '.join(map(str, self.shape))}), got {tuple(x.shape)}")
        x = x.reshape(-1, self.mean.numel())
        if x.shape[0] == 0:
            return
        rate = max(1.0 / (self.count + 1), self.momentum)
        delta = x.mean(0) - self.mean
        mean = self.mean + rate * delta
        var = (1 - rate) * self.var + rate * x.var(0, unbiased=False) + rate * (1 - rate) * delta.square()
        if not bool(torch.isfinite(mean).all() & torch.isfinite(var).all()):
            raise ReliabilityInputError(
                "ShellSampler.observe: the observations are non-finite or too large for running statistics "
                "(their variance overflows); the statistics are unchanged"
            )
        self.mean, self.var = mean, var
        self.count += 1

    def std(self) -> torch.Tensor:
        """Per-feature spread the radii are measured in (floored, never 0)."""
        rms = float(self.var.mean().sqrt())
        return self.var.sqrt().clamp_min(1e-3 * rms if rms > 0 else 1.0)

    def __call__(self, n: int, generator: torch.Generator) -> torch.Tensor:
        device = generator.device
        u = torch.randn((n, self.mean.numel()), generator=generator, dtype=torch.float64, device=device)
        lo, hi = np.log(self.min_radius), np.log(self.max_radius)
        r = torch.exp(lo + (hi - lo) * torch.rand((n, 1), generator=generator, dtype=torch.float64, device=device))
        x = self.mean.to(device) + r * self.std().to(device) * u
        return x.reshape(n, *self.shape).to(self.dtype)

    def __repr__(self) -> str:
        return f"ShellSampler(shape={self.shape}, radii=[{self.min_radius}, {self.max_radius}], observed={self.count})"


class MixtureSampler:
    """Draw each row from one of several samplers, with the given weights."""

    def __init__(self, samplers: Sequence[Sampler], weights: Sequence[float] | None = None) -> None:
        if not samplers:
            raise ValueError("MixtureSampler needs at least one sampler")
        w = torch.tensor(weights if weights is not None else [1.0] * len(samplers), dtype=torch.float64)
        if w.shape != (len(samplers),) or not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or float(w.sum()) <= 0:
            raise ValueError(f"weights must be {len(samplers)} non-negative numbers with a positive sum, got {weights}")
        self.samplers = list(samplers)
        self.weights = w / w.sum()

    def __call__(self, n: int, generator: torch.Generator) -> torch.Tensor:
        which = torch.multinomial(self.weights, n, replacement=True, generator=generator)
        parts = [s(n, generator) for s in self.samplers]
        out = parts[0].clone()
        for i, part in enumerate(parts[1:], start=1):
            out[which == i] = part[which == i].to(out.dtype)
        return out


def as_sampler(sampler: SamplerLike | Any) -> Sampler:
    """Accept a sampler, any ``(n, generator) -> Tensor`` callable, or a Box-like space."""
    if hasattr(sampler, "low") and hasattr(sampler, "high") and not callable(sampler):
        return BoxSampler.from_space(sampler)
    if not callable(sampler):
        raise TypeError(f"sampler must be callable as sampler(n, generator), got {type(sampler).__name__}")
    return sampler


def observe(sampler: Any, obs: Any) -> None:
    """Pass trained observations to a sampler fitted to them (one with ``observe``, e.g. :class:`ShellSampler`)."""
    fold = getattr(sampler, "observe", None)
    if callable(fold):
        fold(obs)


@contextlib.contextmanager
def restored_on_error(sampler: Any, generator: torch.Generator) -> Iterator[None]:
    """Put back what the block changed in ``sampler``'s fitted statistics and ``generator`` if it raises.

    A sampler with an ``observe`` method (e.g. :class:`ShellSampler`) has its attributes
    deep-copied on entry; the generator's state is saved.

    :param sampler: the sampler (or ``None``).
    :param generator: the generator of its draws.
    """
    fitted = callable(getattr(sampler, "observe", None)) and hasattr(sampler, "__dict__")
    state = copy.deepcopy(vars(sampler)) if fitted else None
    generator_state = generator.get_state()
    try:
        yield
    except BaseException:
        if state is not None:
            vars(sampler).clear()
            vars(sampler).update(state)
        generator.set_state(generator_state)
        raise


def draw(sampler: Sampler, n: int, generator: torch.Generator, shape: Sequence[int] | None = None) -> torch.Tensor:
    """Call ``sampler`` and check what it returned: a sampler's fault is named as the sampler's, not the caller's.

    :param sampler: the sampler.
    :param n: how many states to draw.
    :param generator: the generator it must draw from.
    :param shape: the observation shape each row must have (``None``: any).
    :return: ``(n, *shape)`` floating, finite states.
    :raises ReliabilityInputError: for something that is not a tensor of ``n`` finite floating rows of ``shape``.
    """
    x = sampler(n, generator)
    if not isinstance(x, torch.Tensor):
        try:
            x = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ReliabilityInputError(f"sampler {sampler!r} returned a {type(x).__name__}, not states ({exc})") from exc
    if x.dim() == 0 or x.shape[0] != n or (shape is not None and tuple(x.shape[1:]) != tuple(shape)):
        want = f"({n}, {', '.join(map(str, shape))})" if shape is not None else f"({n}, ...)"
        raise ReliabilityInputError(f"sampler {sampler!r} returned shape {tuple(x.shape)}, expected {want}")
    if x.device.type == "meta":
        raise ReliabilityInputError(f"sampler {sampler!r} returned a tensor on the meta device, which holds no values")
    if not x.is_floating_point():
        raise ReliabilityInputError(f"sampler {sampler!r} returned dtype {x.dtype}; it must return floating-point states")
    if not (n == 0 or math.isfinite(float(x.detach().sum())) or bool(torch.isfinite(x).all())):
        bad = int((~torch.isfinite(x.reshape(n, -1)).all(1)).sum())
        why = " (it is fitted to the trained observations: are they of a sane scale?)" if callable(getattr(sampler, "observe", None)) else ""
        raise ReliabilityInputError(f"sampler {sampler!r} returned NaN or inf in {bad} of {n} rows{why}; fix the sampler")
    return x
