"""Forward hooks that read a module's input or output, only while asked to.

A tap never changes what the policy computes (its hooks return ``None``) and
captures nothing unless a :meth:`TapSet.capture` block is open, so an agent's
own training passes and target-network passes run through it untouched.
"""

from __future__ import annotations

import copy
import weakref
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import nn
from torch.utils.hooks import RemovableHandle

Point = Literal["input", "output"]


class TapError(RuntimeError):
    """A tap that captured nothing, captured twice, or captured something other than a tensor."""


class TapModifiedError(TapError):
    """The policy changed a captured tensor in place after the tap read it (the tap copies from now on)."""


@dataclass(frozen=True)
class TapSpec:
    """Where to read: the ``point`` ("input" or "output") of ``module``.

    :param module: the layer to watch, passed as the module object.
    :param point: read the module's first positional input or its output.
    :param select: optional function picking the tensor out of a tuple/dict input or output.
    """

    module: nn.Module
    point: Point = "output"
    select: Callable[[Any], torch.Tensor] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.module, nn.Module):
            raise TypeError(f"a tap needs an nn.Module, got {type(self.module).__name__}")
        if self.point not in ("input", "output"):
            raise ValueError(f"point must be 'input' or 'output', got {self.point!r}")


def input_of(module: nn.Module, select: Callable[[Any], torch.Tensor] | None = None) -> TapSpec:
    """Tap the first positional input of ``module``."""
    return TapSpec(module, "input", select)


def output_of(module: nn.Module, select: Callable[[Any], torch.Tensor] | None = None) -> TapSpec:
    """Tap the output of ``module``."""
    return TapSpec(module, "output", select)


def as_spec(where: nn.Module | TapSpec) -> TapSpec:
    """A bare module means its output."""
    return where if isinstance(where, TapSpec) else output_of(where)


class Tap:
    """One hook on one module. Counts ``calls`` (every forward) and ``captures`` (armed ones)."""

    def __init__(self, name: str, spec: TapSpec) -> None:
        self.name = name
        self.spec = spec
        self.calls = 0
        self.captures = 0
        self._handle: RemovableHandle | None = None
        self._armed = False
        self._value: torch.Tensor | None = None
        self._fired = 0
        #: copy what is read: ``None`` until the first capture tells (it copies and watches
        #: whether the policy then changes the tensor in place), then ``True`` or ``False``
        self.copy: bool | None = None
        self._watch: torch.Tensor | None = None
        self._version = 0

    @property
    def attached(self) -> bool:
        return self._handle is not None

    def attach(self) -> None:
        if self._handle is not None:
            return
        hook = _Hook(self)
        if self.spec.point == "input":
            self._handle = self.spec.module.register_forward_pre_hook(hook, with_kwargs=True)
        else:
            self._handle = self.spec.module.register_forward_hook(hook)
        # The module holds the hook, the hook only a weak reference to this tap: when the
        # tap (its monitor) is garbage-collected without detach(), the hook goes with it.
        self._finalizer = weakref.finalize(self, self._handle.remove)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_finalizer", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickled with its module: the hook is live again, and goes when this tap does."""
        self.__dict__.update(state)
        if self._handle is not None:
            self._finalizer = weakref.finalize(self, self._handle.remove)

    def __deepcopy__(self, memo: dict[int, Any]) -> Tap:
        """A copy on the copied module (a copied monitor watches its copied policy), attached if this one is."""
        new = Tap(self.name, copy.deepcopy(self.spec, memo))
        memo[id(self)] = new
        new.calls, new.captures = self.calls, self.captures
        if self._handle is not None:
            new.attach()
        return new

    def detach(self) -> None:
        if self._handle is not None:
            self._finalizer.detach()
            self._handle.remove()
            self._handle = None

    def _pre_hook(self, module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        self.calls += 1
        if self._armed:
            self._store(args[0] if args else next(iter(kwargs.values()), None))

    def _post_hook(self, module: nn.Module, args: tuple[Any, ...], output: Any) -> None:
        self.calls += 1
        if self._armed:
            self._store(output)

    def _store(self, value: Any) -> None:
        if self.spec.select is not None:
            value = self.spec.select(value)
        if not isinstance(value, torch.Tensor):
            raise TapError(
                f"tap {self.name!r} read a {type(value).__name__} at the {self.spec.point} of "
                f"{type(self.spec.module).__name__}, not a tensor; pass select= to pick the tensor"
            )
        self._fired += 1
        self.captures += 1
        if value.requires_grad:
            value = value.detach()
        if self.copy is False and not value.is_inference():
            # No copy: the version counter tells at the end of the capture whether a later
            # in-place op of the policy (ReLU(inplace=True)) changed what was read.
            self._value, self._watch, self._version = value, value, value._version
        else:
            self._value = value.clone()
            if self.copy is None and not value.is_inference():
                self._watch, self._version = value, value._version

    def _arm(self) -> None:
        self._armed, self._value, self._fired, self._watch = True, None, 0, None

    def _disarm(self) -> torch.Tensor | None:
        self._armed = False
        value, watch, self._value, self._watch = self._value, self._watch, None, None
        if watch is not None:
            changed = watch._version != self._version
            if self.copy is None:
                self.copy = changed  # the first capture was a copy either way
            elif changed:
                self.copy, value = True, None  # what was read is lost: the capture fails
        return value


class _Hook:
    """The callable registered on the module: forwards to its tap while the tap lives.

    It holds the tap weakly, so a dropped monitor's hooks cannot keep it alive, and it is
    inert (does nothing) once the tap is gone or detached. ``copy.deepcopy`` of the watched
    policy gives an inert hook that removes itself on its first call, and a policy pickled
    alone loses its hooks when unpickled: a copy never carries a live tap of the original.
    (A deep-copied or pickled *monitor* watches its copied policy: see :meth:`Tap.__deepcopy__`.)
    """

    __slots__ = ("__weakref__", "tap")

    def __init__(self, tap: Tap | None) -> None:
        self.tap = weakref.ref(tap) if tap is not None else None

    def __call__(self, module: nn.Module, *args: Any) -> None:
        tap = self.tap() if self.tap is not None else None
        if tap is None or tap._handle is None:
            _remove_hook(module, self)
            return
        if tap.spec.point == "input":
            tap._pre_hook(module, *args)
        else:
            tap._post_hook(module, *args)

    def __deepcopy__(self, memo: dict[int, Any]) -> _Hook:
        return _Hook(None)

    def __reduce__(self) -> tuple[Any, ...]:
        # Pickled with its tap (as a bound method would be): live again if the tap is unpickled
        # into something that keeps it (a pickled monitor); otherwise the tap is collected and
        # the hook removed, so a policy pickled alone carries no live hook.
        tap = self.tap() if self.tap is not None else None
        return (_Hook, (tap if tap is not None and tap._handle is not None else None,))


def _remove_hook(module: nn.Module, hook: _Hook) -> None:
    """Drop an inert hook from ``module``'s hook tables (torch iterates over a copy of them)."""
    for table in ("_forward_pre_hooks", "_forward_hooks"):
        hooks = getattr(module, table, {})
        for key in [k for k, h in hooks.items() if h is hook]:
            del hooks[key]
            for extra in ("_forward_pre_hooks_with_kwargs", "_forward_hooks_with_kwargs", "_forward_hooks_always_called"):
                getattr(module, extra, {}).pop(key, None)


def check_rows(captures: Mapping[str, torch.Tensor], rows: int) -> None:
    """Every capture's first dimension is the batch of ``rows`` observations, else :class:`TapError`.

    What a tap reads is scored row by row (a 1-d capture as one feature per row), so a
    tap inside a policy that reshapes its batch would score other rows than the observations.
    """
    for name, f in captures.items():
        if f.dim() == 0 or f.shape[0] != rows:
            raise TapError(
                f"tap {name!r} read shape {tuple(f.shape)} for a batch of {rows} observations; "
                "a tap must read a tensor whose first dimension is the batch (pass select= to pick one)"
            )


class TapSet:
    """Named taps attached together; usable as a context manager (detached on exit, also on error).

    :param taps: name -> module (its output) or :class:`TapSpec`.
    """

    def __init__(self, taps: Mapping[str, nn.Module | TapSpec]) -> None:
        if not taps:
            raise ValueError("at least one tap is needed")
        self.taps = {str(name): Tap(str(name), as_spec(where)) for name, where in taps.items()}
        self._capturing = False

    def __iter__(self) -> Iterator[str]:
        return iter(self.taps)

    def __len__(self) -> int:
        return len(self.taps)

    def __getitem__(self, name: str) -> Tap:
        return self.taps[name]

    @property
    def attached(self) -> bool:
        return all(t.attached for t in self.taps.values())

    def attach(self) -> TapSet:
        try:
            for tap in self.taps.values():
                tap.attach()
        except BaseException:
            self.detach()
            raise
        return self

    def detach(self) -> None:
        for tap in self.taps.values():
            tap.detach()

    def __enter__(self) -> TapSet:
        return self.attach()

    def __exit__(self, *exc: object) -> None:
        self.detach()

    def capture(self) -> _Capture:
        """Arm every tap for one forward pass; the dict is filled when the block ends.

        :return: a context manager yielding the dict (tap name -> captured tensor).
        :raises TapError: if a tap did not fire, or fired more than once, inside the block.
        """
        return _Capture(self)


class _Capture:
    """The context manager of :meth:`TapSet.capture` (a class: cheaper than a generator at batch 1)."""

    __slots__ = ("out", "taps")

    def __init__(self, taps: TapSet) -> None:
        self.taps = taps
        self.out: dict[str, torch.Tensor] = {}

    def __enter__(self) -> dict[str, torch.Tensor]:
        ts = self.taps
        if not ts.attached:
            raise TapError("taps are not attached; call attach() or use the TapSet as a context manager")
        if ts._capturing:
            raise TapError("a capture is already open on these taps; captures do not nest")
        ts._capturing = True
        for tap in ts.taps.values():
            tap._arm()
        return self.out

    def __exit__(self, exc_type: Any, *exc: object) -> None:
        ts = self.taps
        ts._capturing = False
        taps = ts.taps.values()
        fired = [tap._fired for tap in taps]
        if exc_type is not None:
            for tap in taps:
                tap._armed, tap._value, tap._watch = False, None, None
            return
        values = [tap._disarm() for tap in taps]
        for tap, n, value in zip(taps, fired, values):
            if n == 1 and value is None:
                raise TapModifiedError(
                    f"tap {tap.name!r}: the policy changed the tensor read at the {tap.spec.point} of "
                    f"{type(tap.spec.module).__name__} in place after the tap read it; the tap copies it "
                    "from now on: run the forward pass again"
                )
            if n == 0:
                raise TapError(
                    f"tap {tap.name!r} did not fire: is {type(tap.spec.module).__name__} "
                    "called by the forward pass inside the capture block?"
                )
            if n > 1:
                raise TapError(f"tap {tap.name!r} fired {n} times in one capture; capture one forward pass at a time")
        self.out.update(zip(ts.taps, values))
