"""Packed scoring: the groups of one call layout and every far-state factor, in few operations.

:class:`Layout` is what :class:`~reliability_wrapper.fused.PackedEstimators` caches per
call layout (all taps stacked in one group, or one group per tap) and far-state gate:
the groups' packed weight copies, and the far-state factors of every reliability pair
(the gate's included) as two small products in log space. It is rebuilt whenever the
estimators change (the caller's staleness check).

Each group reads its taps *centred*, ``x - mean`` with the tap's running mean (0 where
the tap has no standardisation): one subtraction for all taps of a stacked group. The
packed first layers are refolded onto that (:func:`~reliability_wrapper._packing.pack`
with ``centred``), and the factor of tap ``t`` is, as
:meth:`~reliability_wrapper.standardizer.RunningStandardizer.factor`,
``exp(-decay relu(m / tail - 1))`` with ``m = mean_k ((x_k - mean_k) / std_k)^2``: its
logarithm ``min(0, decay - (x - mean)^2 @ S)``, ``S`` holding ``decay / (std^2 width tail)``
in the tap's columns, is one ``addmm`` for every tap of a group, and every reliability
row's product of factors (its own and the gate's) one ``mm`` with a 0/1 matrix, then one
``exp``. Standardisers of another class keep their own :meth:`factor`, row by row.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from ._packing import LOG_ZERO, Pair, Stats, groups_of, pack, softsign_
from ._small_batch import SmallBatch
from ._validation import as_batch, as_rows
from .keys import BOTH, RELIABILITY
from .standardizer import NeighbourStandardizer, RunningStandardizer

_INPLACE = {nn.Softsign: softsign_, nn.ReLU: torch.relu_, nn.Tanh: torch.tanh_}


def offsets_of(taps: list[str], widths: Mapping[str, int]) -> tuple[dict[str, tuple[int, int]], int]:
    """Tap -> its ``(lo, hi)`` columns of a group input holding ``taps`` side by side, and the total width."""
    offsets, total = {}, 0
    for t in taps:
        offsets[t], total = (total, total + widths[t]), total + widths[t]
    return offsets, total


class ScoreGroup:
    """Pairs of one architecture, both networks of each in one pass; weights are detached copies."""

    def __init__(self, pairs: list[Pair], taps: list[str], widths: Mapping[str, int], stats: Mapping[str, Stats]) -> None:
        self.pairs, self.taps = pairs, taps
        self.offsets, total = offsets_of(taps, widths)
        act = pairs[0].act
        self.act = _INPLACE.get(type(act), act)  # in place on fresh activations (packed networks are never in place)
        with torch.no_grad():
            layers = pack(pairs, "both", self.offsets, total, stats, centred=True)
            (self.w1, self.b1), self.hidden = layers[0], layers[1:-1]
            w, b = layers[-1]  # (2P, out, h): pair i's networks at 2i (frozen) and 2i + 1 (trained)
            self.wl, self.bl = torch.cat([-w[0::2], w[1::2]], 2), b[1::2] - b[0::2]
            zeros = self.w1.new_zeros
            self.mean = torch.cat([stats[t][0] if t in stats else zeros(widths[t]) for t in taps]) if any(t in stats for t in taps) else None
        self.n_rel = sum(pr.kind == RELIABILITY for pr in pairs)
        self.rel_taps = [pr.tap for pr in pairs if pr.kind == RELIABILITY]
        self.unc_taps = [pr.tap for pr in pairs if pr.kind != RELIABILITY]
        self.out = float(pairs[0].frozen[-1].out_features)

    def tensors(self) -> list[torch.Tensor]:
        return [self.w1, self.b1, self.wl, self.bl, *[t for wb in self.hidden for t in wb]]

    def centred(self, x: torch.Tensor) -> torch.Tensor:
        """The batch-last ``(total, N)`` group input from the ``(N, total)`` rows."""
        return (x if self.mean is None else x - self.mean).t()

    def diff(self, xt: torch.Tensor) -> torch.Tensor:
        """``(P, out, N)`` differences ``trained(x) - frozen(x)`` of every pair, from the centred input."""
        n, p = xt.shape[1], len(self.pairs)
        h = self.act(torch.addmm(self.b1, self.w1, xt))  # (2P h1, N)
        if self.hidden:
            h = h.view(2 * p, -1, n)
            for w, b in self.hidden:
                h = self.act(torch.baddbmm(b, w, h))  # (2P, h_k, N)
        h = h.view(p, -1, n)  # pair i's rows: [h_a; h_b]
        if p == 1:
            return torch.addmm(self.bl[0], self.wl[0], h[0]).unsqueeze(0)
        return torch.baddbmm(self.bl, self.wl, h)

    def scores(self, xt: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``(reliability (R, N) before factors, uncertainty (U, N))`` of the group's pairs."""
        d = self.diff(xt)
        r = u = None
        if self.n_rel:
            # softsign(mean_k |d|) = s / (k + s) with s = sum_k |d|; overflow (NaN) -> 0
            s = (d[: self.n_rel] if self.unc_taps else d).abs_().sum(1)
            r = torch.nan_to_num_(s.div_(s + self.out), nan=0.0)
        if self.unc_taps:
            big = torch.finfo(d.dtype).max
            u = torch.nan_to_num_((d[self.n_rel :] if self.n_rel else d).square_().mean(1), nan=big, posinf=big)
        return r, u


class Layout:
    """Every group of one call layout and the far-state factors of every reliability row.

    :param pairs: every pair of the monitor, reliability first.
    :param taps: the taps, in order.
    :param sizes: tap -> feature width.
    :param stats: tap -> ``(mean, std)`` of its running standardisation, where it has one.
    :param stacked: one group for all taps (small batches) or one per tap.
    :param gate: a tap whose factor also multiplies every other tap's reliability, or ``None``.
    :param dtype: the estimators' dtype.
    :param device: the estimators' device.
    """

    def __init__(
        self, pairs: list[Pair], taps: list[str], sizes: Mapping[str, int], stats: Mapping[str, Stats],
        stacked: bool, gate: str | None, dtype: torch.dtype, device: torch.device,
    ) -> None:
        self.taps, self.sizes, self.dtype, self.device = taps, sizes, dtype, device
        self.groups = [ScoreGroup(p, t, sizes, stats) for p, t in groups_of(pairs, taps, stacked)]
        self.rel_taps = [t for g in self.groups for t in g.rel_taps]
        self.unc_taps = [t for g in self.groups for t in g.unc_taps]
        # dict order as the unfused path: each kind's taps in its own dict's order, then "both"
        orders = [[pr.tap for pr in pairs if (pr.kind == RELIABILITY) == rel] for rel in (True, False)]
        self.reorder: list[list[str] | None] = [
            None if got == want else [*want, BOTH] for got, want in zip((self.rel_taps, self.unc_taps), orders)
        ]
        rel = {pr.tap: pr for g in self.groups for pr in g.pairs if pr.kind == RELIABILITY}
        factor_taps = [t for t in self.rel_taps if rel[t].has_factor]
        gate = gate if gate in factor_taps else None
        # reliability row i takes the factors of its own tap (if any) and of the gate (other taps)
        self.uses = [[f for f in (t if t in factor_taps else None, gate if t != gate else None) if f is not None] for t in self.rel_taps]
        self.planned = all(type(rel[t].standardizer) in (RunningStandardizer, NeighbourStandardizer) for t in factor_taps)
        self.factors: list[tuple[int, torch.Tensor, torch.Tensor]] = []  # (group, S^T (F_g, total), decay (F_g, 1))
        self.fallback: dict[str, tuple[int, tuple[int, int], Any, torch.Tensor]] = {}
        columns: list[str] = []
        for gi, g in enumerate(self.groups):
            mine = [t for t in g.rel_taps if t in factor_taps]
            for t in mine:
                self.fallback[t] = (gi, g.offsets[t], rel[t].standardizer, stats[t][1])
            if not mine or not self.planned:
                continue
            st = g.w1.new_zeros(len(mine), g.w1.shape[1])
            for j, t in enumerate(mine):
                (lo, hi), std = g.offsets[t], rel[t].standardizer
                st[j, lo:hi] = std.decay / (stats[t][1].square() * ((hi - lo) * float(std.tail)))
            self.factors.append((gi, st, g.w1.new_tensor([rel[t].standardizer.decay for t in mine]).unsqueeze(1)))
            columns += mine
        # nearest-row factors (NeighbourStandardizer): (column, group, offsets, std, scale, bank z-scores^T, their squared norms)
        self.near: list[tuple[int, int, tuple[int, int], Any, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        for j, t in enumerate(columns):
            std = rel[t].standardizer
            if isinstance(std, NeighbourStandardizer) and int(std.filled):
                zb = std.bank_z().to(self.dtype)
                gi = next(i for i, g in enumerate(self.groups) if t in g.rel_taps)
                self.near.append((j, gi, self.groups[gi].offsets[t], std, stats[t][1], zb.t().contiguous(), zb.square().sum(1)))
        self.small: SmallBatch | None | bool = False  # built on first use
        self.mix = None
        if self.planned and columns:
            self.mix = self.groups[0].w1.new_zeros(len(self.rel_taps), len(columns))  # (R, F): 1 where row i uses column c
            for i, use in enumerate(self.uses):
                for t in use:
                    self.mix[i, columns.index(t)] = 1.0

    def inputs(self, features: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Validated ``(N, width)`` features per tap."""
        out = {}
        for t in self.taps:
            x = features[t]
            if x.dim() != 2:
                x = as_rows(x)
            size = self.sizes[t]
            if not (x.dim() == 2 and x.shape[1] == size and x.dtype == self.dtype and x.device == self.device):
                x = as_batch(x, features=size, dtype=self.dtype, device=self.device, name=t)
            out[t] = x
        return out

    def __call__(self, features: Mapping[str, torch.Tensor], check: Any, numpy_rows: int = 0) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Reliability and uncertainty per tap (and ``"both"``); ``check(x, parts)`` raises on non-finite rows.

        Batches of at most ``numpy_rows`` rows run through :class:`~reliability_wrapper._small_batch.SmallBatch`
        where it applies.
        """
        xs = self.inputs(features)
        rows = xs[self.taps[0]].shape[0]
        if numpy_rows and rows <= numpy_rows:
            if self.small is False:
                self.small = SmallBatch.of(self)
            if self.small is not None and rows <= self.small.max_rows:
                return self.small(xs, features, check)
        rs, us, xts = [], [], []
        for g in self.groups:
            x = xs[g.taps[0]] if len(g.taps) == 1 else torch.cat([xs[t] for t in g.taps], 1)
            check(x, {t: features[t] for t in g.taps})
            xt = g.centred(x)
            r, u = g.scores(xt)
            xts.append(xt)
            if r is not None:
                rs.append(r)
            if u is not None:
                us.append(u)
        rel: dict[str, torch.Tensor] = {}
        unc: dict[str, torch.Tensor] = {}
        if rs:
            r = rs[0] if len(rs) == 1 else torch.cat(rs)
            self._factor(r, xts)
            rel = dict(zip(self.rel_taps, r.unbind(0)))
            if len(rel) > 1:
                rel[BOTH] = r.mean(0)
        if us:
            u = us[0] if len(us) == 1 else torch.cat(us)
            unc = dict(zip(self.unc_taps, u.unbind(0)))
            if len(unc) > 1:
                unc[BOTH] = u.mean(0)
        if self.reorder[0]:
            rel = {k: rel[k] for k in self.reorder[0] if k in rel}
        if self.reorder[1]:
            unc = {k: unc[k] for k in self.reorder[1] if k in unc}
        return rel, unc

    def _factor(self, r: torch.Tensor, xts: list[torch.Tensor]) -> None:
        """Multiply the ``(R, N)`` reliabilities by their far-state factors, in place."""
        if self.mix is not None:
            logs = []
            for gi, st, decay in self.factors:  # log factor = min(0, decay - (x - mean)^2 @ S), per tap
                logs.append(torch.addmm(decay, st, xts[gi].square(), alpha=-1.0))
            log = logs[0] if len(logs) == 1 else torch.cat(logs)
            if self.near:
                log.clamp_(max=0.0)  # the per-feature log factor is min(0, ...) on its own
            for j, gi, (lo, hi), std, scale, zbt, zbsq in self.near:  # nearest-row log factors
                z = xts[gi][lo:hi].t() / scale
                d2 = torch.addmm(zbsq, z, zbt, alpha=-2.0).add_(z.square().sum(1, keepdim=True)).amin(1).clamp_min_(0.0)
                log[j].add_(std.near_log(d2.div_(hi - lo)))
            log.nan_to_num_(nan=LOG_ZERO, neginf=LOG_ZERO).clamp_(LOG_ZERO, 0.0)  # an overflowing row is far: 0
            r.mul_(torch.mm(self.mix, log).exp_())
            return
        if not self.fallback:
            return
        cache: dict[str, torch.Tensor] = {}
        for t, (gi, (lo, hi), std, scale) in self.fallback.items():
            cache[t] = std.factor(xts[gi][lo:hi].t() / scale)  # the tap's z-scores
        for i, use in enumerate(self.uses):
            for t in use:
                r[i].mul_(cache[t])
