"""Small CPU batches scored in numpy: a packed layout as a few dense 2D products, batch first.

A handful of rows through the packed torch path costs a few microseconds of dispatch per
operation and almost no arithmetic; a numpy call costs a fraction of that. So on CPU, up
to :attr:`~reliability_wrapper.fused.PackedEstimators.numpy_rows` rows, a
:class:`~reliability_wrapper._scoring.Layout` is evaluated by :class:`SmallBatch`: the same
packed weights (copies taken when the layout is built) with every later layer turned into
one block-diagonal matrix, so each layer of every network of every pair is one 2D product
on contiguous arrays (the blocks' zeros cost multiply-adds that small batches do not
notice). The output layer computes each pair's difference directly, as the torch path:
``d = h [-W_a; W_b] + (b_b - b_a)``, then the same reductions and far-state factors.
The numbers agree with the torch path to float tolerance (both are float products of the
same weights); the exact 0 of untrained estimators is the unfused path's in both cases.

A layout is taken only when its activation has a numpy form here (softsign, ReLU, tanh,
ELU), its factors are the planned ones (:class:`~reliability_wrapper.standardizer.RunningStandardizer`),
its tensors are float32 or float64 on CPU and the dense blocks stay small; otherwise
:meth:`SmallBatch.of` gives ``None`` and the torch path runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from ._packing import LOG_ZERO
from .keys import BOTH

#: widest dense block (units of all networks of a group side by side) the numpy path builds
MAX_DENSE = 512
#: most multiply-adds of one product (rows x in x out) the numpy path runs: OpenBLAS runs products
#: below 2^18 on the calling thread and splits larger ones over threads, which on a busy machine costs
#: far more than it saves at these sizes (torch keeps its own thread setting for the larger batches)
MAX_PRODUCT = 1 << 18


def _softsign(h: np.ndarray) -> np.ndarray:
    a = np.abs(h)
    a += 1.0
    h /= a
    return h


def _relu(h: np.ndarray) -> np.ndarray:
    return np.maximum(h, 0.0, out=h)


def _tanh(h: np.ndarray) -> np.ndarray:
    return np.tanh(h, out=h)


def _elu(alpha: float) -> Callable[[np.ndarray], np.ndarray]:
    def act(h: np.ndarray) -> np.ndarray:
        return np.where(h > 0.0, h, alpha * np.expm1(np.minimum(h, 0.0)))

    return act


def _act(module: nn.Module) -> Callable[[np.ndarray], np.ndarray] | None:
    kind = type(module)
    if kind is nn.Softsign:
        return _softsign
    if kind is nn.ReLU:
        return _relu
    if kind is nn.Tanh:
        return _tanh
    if kind is nn.ELU:
        return _elu(float(module.alpha))
    return None


def _array(x: torch.Tensor) -> np.ndarray:
    """The tensor's values as an array sharing its memory."""
    return (x.detach() if x.requires_grad else x).numpy()


def _block_diagonal(w: torch.Tensor) -> np.ndarray:
    """``(nets, out, in)`` weights -> ``(nets in, nets out)``: batch-first ``h @ D`` applies network i to its columns."""
    nets, out, inp = w.shape
    d = np.zeros((nets * inp, nets * out), dtype=w.numpy().dtype)
    for i in range(nets):
        d[i * inp : (i + 1) * inp, i * out : (i + 1) * out] = w[i].numpy().T
    return d


class _Group:
    """One :class:`~reliability_wrapper._scoring.ScoreGroup` as dense batch-first numpy arrays."""

    def __init__(self, g: Any, act: Callable[[np.ndarray], np.ndarray]) -> None:
        self.taps, self.act = g.taps, act
        self.mean = None if g.mean is None else g.mean.numpy()
        self.w1 = np.ascontiguousarray(g.w1.numpy().T)  # (total, nets h1)
        self.b1 = g.b1.numpy().reshape(-1).copy()
        self.hidden = [(_block_diagonal(w), b.numpy().reshape(-1).copy()) for w, b in g.hidden]
        self.wl, self.bl = _block_diagonal(g.wl), g.bl.numpy().reshape(-1).copy()  # pair i reads its [h_a; h_b]
        self.pairs, self.out, self.n_rel = g.wl.shape[0], int(g.wl.shape[1]), g.n_rel

    def scores(self, xc: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``(reliability (N, R) before factors, uncertainty (N, U))`` from the centred ``(N, total)`` rows."""
        h = xc @ self.w1
        h += self.b1
        h = self.act(h)
        for w, b in self.hidden:
            h = h @ w
            h += b
            h = self.act(h)
        d = h @ self.wl
        d += self.bl
        d = d.reshape(d.shape[0], self.pairs, self.out)
        r = u = None
        if self.n_rel:
            s = np.add.reduce(np.abs(d[:, : self.n_rel]), axis=2)  # softsign(mean_k |d|) = s / (k + s)
            r = s / (s + self.out)
            if not math.isfinite(r.sum()):
                r = np.nan_to_num(r, copy=False, nan=0.0)  # overflow (NaN) -> 0
        if self.pairs > self.n_rel:
            e = d[:, self.n_rel :]
            u = np.add.reduce(e * e, axis=2) * (1.0 / self.out)
            if not math.isfinite(u.sum()):
                big = float(np.finfo(d.dtype).max)
                u = np.nan_to_num(u, copy=False, nan=big, posinf=big)
        return r, u


class SmallBatch:
    """A :class:`~reliability_wrapper._scoring.Layout` evaluated in numpy (build with :meth:`of`)."""

    def __init__(self, layout: Any, groups: list[_Group]) -> None:
        self.layout, self.groups = layout, groups
        widest = max(w.shape[0] * w.shape[1] for g in groups for w in (g.w1, *(h for h, _ in g.hidden), g.wl))
        self.max_rows = MAX_PRODUCT // widest  #: the most rows it takes (single-threaded products)
        self.factors = [(gi, np.ascontiguousarray(st.numpy().T), decay.numpy().reshape(-1).copy()) for gi, st, decay in layout.factors]
        self.mix = None if layout.mix is None else np.ascontiguousarray(layout.mix.numpy().T)  # (F, R)
        self.near = [(j, gi, lo, hi, std, scale.numpy(), zbt.numpy(), zbsq.numpy()) for j, gi, (lo, hi), std, scale, zbt, zbsq in layout.near]
        self.rel_names = [*layout.rel_taps, BOTH] if len(layout.rel_taps) > 1 else layout.rel_taps
        self.unc_names = [*layout.unc_taps, BOTH] if len(layout.unc_taps) > 1 else layout.unc_taps

    @classmethod
    def of(cls, layout: Any) -> SmallBatch | None:
        """The numpy form of ``layout``, or ``None`` where it does not apply (see the module docstring)."""
        if layout.device.type != "cpu" or layout.dtype not in (torch.float32, torch.float64):
            return None
        if layout.fallback and layout.mix is None:  # factors of a standardiser of another class
            return None
        groups = []
        for g in layout.groups:
            act = _act(g.pairs[0].act)
            widths = [g.w1.shape[0], *(w.shape[0] * w.shape[1] for w, _ in g.hidden)]
            if act is None or max(widths) > MAX_DENSE:
                return None
            groups.append(_Group(g, act))
        return cls(layout, groups)

    def __call__(self, xs: Mapping[str, torch.Tensor], features: Mapping[str, torch.Tensor], check: Any) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """As :meth:`Layout.__call__ <reliability_wrapper._scoring.Layout.__call__>`, on the validated ``xs``."""
        rs, us, xcs = [], [], []
        with np.errstate(all="ignore"):  # overflow is handled as the torch path does: reliability 0, uncertainty saturated
            for g in self.groups:
                x = np.concatenate([_array(xs[t]) for t in g.taps], 1) if len(g.taps) > 1 else _array(xs[g.taps[0]])
                if not math.isfinite(x.sum()):
                    check(torch.from_numpy(x), {t: features[t] for t in g.taps})
                xc = x if g.mean is None else x - g.mean
                r, u = g.scores(xc)
                xcs.append(xc)
                if r is not None:
                    rs.append(r)
                if u is not None:
                    us.append(u)
            rel = self._rows(rs, self.rel_names, self.layout.reorder[0], xcs)
            unc = self._rows(us, self.unc_names, self.layout.reorder[1])
        return rel, unc

    def _rows(self, parts: list[np.ndarray], names: list[str], reorder: list[str] | None, xcs: list[np.ndarray] | None = None) -> dict[str, torch.Tensor]:
        """``(N, K)`` scores -> name -> ``(N,)`` tensor (with ``"both"``, their mean, for several taps).

        With ``xcs`` (the groups' centred rows) the scores are reliabilities and take their far-state factors.
        """
        if not parts:
            return {}
        s = parts[0] if len(parts) == 1 else np.concatenate(parts, 1)
        if xcs is not None and self.mix is not None:
            logs = [decay - np.square(xcs[gi]) @ st for gi, st, decay in self.factors]  # log factor per tap
            log = logs[0] if len(logs) == 1 else np.concatenate(logs, 1)
            if self.near:
                np.minimum(log, 0.0, out=log)  # the per-feature log factor is min(0, ...) on its own
            for j, gi, lo, hi, std, scale, zbt, zbsq in self.near:  # nearest-row log factors (NeighbourStandardizer)
                z = xcs[gi][:, lo:hi] / scale
                d2 = np.maximum((zbsq - 2.0 * (z @ zbt)).min(1) + np.square(z).sum(1), 0.0) / (hi - lo)
                log[:, j] -= std.decay * np.maximum(d2 / float(std.near_tail) - 1.0, 0.0)
            if not math.isfinite(log.sum()):
                log = np.nan_to_num(log, copy=False, nan=LOG_ZERO, neginf=LOG_ZERO)  # an overflowing row is far: 0
            np.maximum(np.minimum(log, 0.0, out=log), LOG_ZERO, out=log)
            s = s * np.exp(log @ self.mix)
        rows = np.empty((len(names), s.shape[0]), dtype=s.dtype)
        rows[: s.shape[1]] = s.T
        if len(names) > s.shape[1]:
            np.multiply(np.add.reduce(s, axis=1), 1.0 / s.shape[1], out=rows[-1])
        out = {name: torch.from_numpy(row) for name, row in zip(names, rows)}
        if reorder:
            out = {k: out[k] for k in reorder if k in out}
        return out

