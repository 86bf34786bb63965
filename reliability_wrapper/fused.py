"""Fused scoring: every estimator pair of a monitor evaluated in one or a few stacked passes.

Sign convention: reliability is **higher = more trustworthy**, in ``[0, 1]``; RND
uncertainty is **higher = less known**, unbounded. The unfused path
(:meth:`ReliabilityEstimator.reliability`, :meth:`RNDEstimator.uncertainty`) is the
reference implementation; this module computes the same numbers to float tolerance.

How. A reliability estimator and an RND estimator are each a *pair* of networks
``(a, b)`` of one shape reading the same input, and both scores are functions of the
difference ``d = b(x) - a(x)`` only (``softsign(mean |d|)`` and ``mean d^2``). For
default MLPs (:func:`~reliability_wrapper.networks.mlp`) the pairs of a group are
stacked so that

- the first layers of every network become one ``addmm`` (their weights concatenated
  row-wise; for inputs of several taps, block-diagonally over the concatenated input),
- hidden layers become one ``baddbmm`` over the stacked networks,
- the output layers of a pair compute ``d`` directly: ``[h_a, h_b] @ [-W_a, W_b]^T +
  (bias_b - bias_a)``, one ``baddbmm`` for all pairs (``addmm`` for one), with the multiply-adds of the
  two separate output layers and no more.

Small batches are bound by dispatch, so up to ``stack_rows`` (512) rows all taps go
through a single group (block-diagonal first layer: some wasted multiply-adds, half the
ops; measured faster up to 256 rows on a 2-core CPU); larger batches use one group per
tap (no wasted multiply-adds).

Staying in sync. The stacked weights are copies, rebuilt lazily whenever any
parameter's version counter or storage changes (an optimiser step, ``load_state_dict``,
``.to()``, ``p.data = ...``) or an estimator's ``updates_`` buffer changes, so the
fused path sees every update and checkpoints need nothing new.

Exact zero. Concatenated GEMMs may round the reference and evaluator rows differently,
so ``d`` is not guaranteed to be exactly 0 when the two networks are equal. While any
reliability estimator has ``updates_ == 0`` the scorer therefore declines (returns
``None``) and the caller uses the unfused path, which is exactly 0 for every finite
input. Rows whose stacked pass overflows (non-finite ``d``) get reliability 0 (the
unfused path may give 1 where only the difference overflows) and RND uncertainty
saturates at float max, as unfused.

Training (:func:`fused_update`). The reference needs no gradient, so stacking it with
the evaluator would only add backward work; a fused update instead runs each network
once over the trained and irrelevant rows together (two passes instead of four).

Only MLPs shaped like :func:`~reliability_wrapper.networks.mlp` with at least one hidden
layer (``Linear`` layers alternating with one elementwise activation of
:data:`~reliability_wrapper.networks.ACTIVATIONS`, user networks of that shape included)
are fused; with any other network the scorer declines and the unfused path runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from ._pair import guarded_update
from ._validation import as_batch
from .keys import BOTH
from .estimator import ReliabilityEstimator, softsign_distance
from .networks import ACTIVATIONS
from .rnd import RNDEstimator

_ACTS = tuple(ACTIVATIONS.values())


def mlp_layers(net: nn.Module) -> tuple[list[nn.Linear], nn.Module] | None:
    """The ``Linear`` layers and the activation of a default-shaped MLP, else ``None``.

    :param net: a network, e.g. an estimator's reference.
    :return: ``(linears, activation)`` for ``Sequential(Linear, act, ..., Linear)`` whose
        activations are all alike (same type and settings, not in-place).
    """
    if not isinstance(net, nn.Sequential) or len(net) % 2 == 0:
        return None
    mods = list(net)
    linears, acts = mods[0::2], mods[1::2]
    if not all(type(m) is nn.Linear for m in linears):
        return None
    if not all(isinstance(a, _ACTS) and not getattr(a, "inplace", False) for a in acts):
        return None
    if len({repr(a) for a in acts}) > 1:
        return None
    return linears, (acts[0] if acts else nn.Identity())


@dataclass(frozen=True)
class _Pair:
    """Networks ``a`` and ``b`` whose difference ``b(x) - a(x)`` a score needs."""

    kind: str  # "reliability" or "rnd"
    tap: str
    a: list[nn.Linear]
    b: list[nn.Linear]
    act: nn.Module
    est: nn.Module  # the estimator (its standardizer and far-state factor, if any)

    @property
    def arch(self) -> tuple[Any, ...]:
        return (tuple(m.out_features for m in self.a), repr(self.act))


def _softsign_(h: torch.Tensor) -> torch.Tensor:
    return h.div_(h.abs().add_(1.0))


def _bias(layer: nn.Linear) -> torch.Tensor:
    return layer.bias.detach() if layer.bias is not None else layer.weight.new_zeros(layer.out_features)


def standardizer_of(est: nn.Module) -> nn.Module | None:
    """The running standardizer of a reliability estimator, if it has one."""
    return getattr(est, "standardizer", None)


def _first_layer(pair: _Pair, net: list[nn.Linear], centre: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """First-layer weight and bias on the tap's centred input ``x - centre``.

    The centre is the tap's reliability standardizer mean: a reliability network reads
    ``(x - mean) / std``, so its weights are divided by ``std``; any other network reads
    ``x``, so ``W @ centre`` moves into its bias (centring first keeps the rounding of
    ``x - mean`` as in the unfused path, even where ``|mean| >> std``).
    """
    w, b = net[0].weight.detach(), _bias(net[0])
    std = standardizer_of(pair.est) if pair.kind == "reliability" else None
    if std is not None:
        return w / std.std(), b
    return w, (b if centre is None else b + w @ centre)


class _Group:
    """Pairs of one architecture, evaluated together; weights are detached copies.

    :param pairs: the pairs, reliability ones first.
    :param taps: the taps whose concatenated features form the group's input, in order.
    :param widths: feature width per tap.
    :param centres: tap -> the vector subtracted from its features before the group runs
        (the tap's reliability standardizer mean); taps without one are read as they are.
    """

    def __init__(self, pairs: list[_Pair], taps: list[str], widths: Mapping[str, int], centres: Mapping[str, torch.Tensor]) -> None:
        self.pairs, self.taps = pairs, taps
        act = pairs[0].act
        self.act = _softsign_ if isinstance(act, nn.Softsign) else act
        first = pairs[0].a
        p, h1 = len(pairs), first[0].out_features
        offsets, total = {}, 0
        for t in taps:
            offsets[t], total = total, total + widths[t]
        ref = first[0].weight
        # batch-last layout throughout, h^T = W h^T + b: every activation is (units, N) with N
        # contiguous, so bias adds and reductions run along long rows and no reshape copies
        w1 = torch.zeros(2 * p * h1, total, dtype=ref.dtype, device=ref.device)
        b1 = torch.empty(2 * p * h1, 1, dtype=ref.dtype, device=ref.device)
        # far-state factors: (reliability row, input columns, standardizer) per pair that has one
        self.factors: list[tuple[int, int, int, nn.Module]] = []
        for i, pair in enumerate(pairs):
            lo, hi = offsets[pair.tap], offsets[pair.tap] + widths[pair.tap]
            for j, net in enumerate((pair.a, pair.b)):
                rows = slice((2 * i + j) * h1, (2 * i + j + 1) * h1)
                w1[rows, lo:hi], b1[rows, 0] = _first_layer(pair, net, centres.get(pair.tap))
            if pair.kind == "reliability" and getattr(pair.est, "far_decay", None) is not None:
                self.factors.append((i, lo, hi, pair.est.standardizer))
        self.w1, self.b1 = w1, b1
        self.hidden: list[tuple[torch.Tensor, torch.Tensor]] = []
        nets = [n for pair in pairs for n in (pair.a, pair.b)]
        for k in range(1, len(first) - 1):
            w = torch.stack([n[k].weight.detach() for n in nets])  # (2P, h_out, h_in)
            b = torch.stack([_bias(n[k]) for n in nets]).unsqueeze(2)  # (2P, h_out, 1)
            self.hidden.append((w, b))
        # output layers compute the difference: d^T = [-W_a, W_b] @ [h_a; h_b]^T + (bias_b - bias_a)
        self.wl = torch.stack([torch.cat([-pr.a[-1].weight.detach(), pr.b[-1].weight.detach()], 1) for pr in pairs])
        self.bl = torch.stack([_bias(pr.b[-1]) - _bias(pr.a[-1]) for pr in pairs]).unsqueeze(2)
        self.n_rel = sum(pr.kind == "reliability" for pr in pairs)
        self.rel_taps = [pr.tap for pr in pairs if pr.kind == "reliability"]
        self.unc_taps = [pr.tap for pr in pairs if pr.kind != "reliability"]
        self.out = float(first[-1].out_features)

    def scores(self, x: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """``(reliability (R, N), uncertainty (U, N))`` of the group's pairs, reliability first."""
        d = self.diff(x)
        r = u = None
        if self.n_rel:
            # softsign(mean_k |d|) = s / (k + s) with s = sum_k |d|; overflow (NaN) -> 0
            s = (d[: self.n_rel] if self.unc_taps else d).abs().sum(1)
            r = torch.nan_to_num_(s.div_(s + self.out), nan=0.0)
            for i, lo, hi, std in self.factors:
                r[i].mul_(std.factor(x[:, lo:hi] / std.std()))  # x is centred already
        if self.unc_taps:
            big = torch.finfo(d.dtype).max
            u = torch.nan_to_num_((d[self.n_rel :] if self.n_rel else d).square().mean(1), nan=big, posinf=big)
        return r, u

    def diff(self, x: torch.Tensor) -> torch.Tensor:
        """``(P, out, N)`` differences ``b(x) - a(x)`` of every pair, from ``(N, in_total)`` inputs."""
        n, p = x.shape[0], len(self.pairs)
        h = self.act(torch.addmm(self.b1, self.w1, x.t()))  # (2P h1, N)
        if self.hidden:
            h = h.view(2 * p, -1, n)
            for w, b in self.hidden:
                h = self.act(torch.baddbmm(b, w, h))  # (2P, h_k, N)
        h = h.view(p, -1, n)  # pair i's rows: [h_a; h_b]
        if p == 1:
            return torch.addmm(self.bl[0], self.wl[0], h[0]).unsqueeze(0)
        return torch.baddbmm(self.bl, self.wl, h)


def _pairs_of(reliability: Mapping[str, nn.Module], rnd: Mapping[str, nn.Module]) -> list[_Pair] | None:
    pairs: list[_Pair] = []
    for kind, ests, names in (("reliability", reliability, ("reference", "evaluator")), ("rnd", rnd, ("target", "predictor"))):
        for tap, est in ests.items():
            la, lb = mlp_layers(getattr(est, names[0])), mlp_layers(getattr(est, names[1]))
            if la is None or lb is None or repr(la[1]) != repr(lb[1]) or len(la[0]) < 2:
                return None
            if [(m.in_features, m.out_features) for m in la[0]] != [(m.in_features, m.out_features) for m in lb[0]]:
                return None
            pairs.append(_Pair(kind, tap, la[0], lb[0], la[1], est))
    return pairs


class FusedScorer:
    """Scores every tap of a monitor's estimators from stacked weights.

    :param reliability: tap name -> :class:`ReliabilityEstimator` (the monitor's ``.reliability``).
    :param rnd: tap name -> :class:`RNDEstimator` (the monitor's ``.rnd``); either may be empty, not both.
    :param stack_rows: batches of at most this many rows use one group for all taps.
    """

    def __init__(
        self,
        reliability: Mapping[str, ReliabilityEstimator],
        rnd: Mapping[str, RNDEstimator],
        stack_rows: int = 512,
    ) -> None:
        self.reliability, self.rnd = reliability, rnd
        self.stack_rows = int(stack_rows)
        if not (reliability or rnd):
            raise ValueError("FusedScorer needs at least one estimator")
        self.taps = list(reliability or rnd)
        self._modules = [*reliability.values(), *rnd.values()]
        self._tensors = [t for m in self._modules for t in (*m.parameters(), *m.buffers())]
        self._key: tuple[Any, ...] | None = None
        self._groups: dict[bool, list[_Group]] = {}
        self._pairs: list[_Pair] | None = None
        self._untrained = True
        self.refreshes = 0

    def _version(self) -> tuple[Any, ...]:
        return tuple([t._version for t in self._tensors] + [t.data_ptr() for t in self._tensors])

    def _sync(self) -> None:
        modules = [*self.reliability.values(), *self.rnd.values()]
        if len(modules) != len(self._modules) or any(m is not o for m, o in zip(modules, self._modules)):
            self.taps, self._modules, self._key = list(self.reliability or self.rnd), modules, None
            self._tensors = [t for m in modules for t in (*m.parameters(), *m.buffers())]
        key = self._version()
        if key == self._key:
            return
        self._groups = {}
        self._pairs = _pairs_of(self.reliability, self.rnd)
        self._untrained = any(int(e.updates_) == 0 for e in self.reliability.values())
        est0 = self._modules[0]
        self._dtype, self._device = est0.dtype, est0.device
        self._sizes = {t: e.in_features for t, e in (self.reliability or self.rnd).items()}
        self._centres = {t: std.mean.detach() for t, e in self.reliability.items() if (std := standardizer_of(e)) is not None}
        self._key = key
        self.refreshes += 1

    def _build(self, stacked: bool, widths: Mapping[str, int]) -> list[_Group]:
        assert self._pairs is not None
        by_arch: dict[tuple[Any, ...], list[_Pair]] = {}
        for pr in self._pairs:
            by_arch.setdefault(pr.arch if stacked else (pr.tap, *pr.arch), []).append(pr)
        groups = []
        for prs in by_arch.values():
            prs.sort(key=lambda q: q.kind != "reliability")  # stable: reliability first, taps in order
            taps = [t for t in self.taps if any(q.tap == t for q in prs)]
            groups.append(_Group(prs, taps, widths, self._centres))
        return groups

    def _inputs(self, features: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        dtype, device = self._dtype, self._device
        out = {}
        for t in self.taps:
            x = features[t]
            if x.dim() > 2:
                x = x.flatten(1)
            size = self._sizes[t]
            if not (x.dim() == 2 and x.shape[1] == size and x.dtype == dtype and x.device == device):
                x = as_batch(x, features=size, dtype=dtype, device=device, name=t)
            centre = self._centres.get(t)
            out[t] = x if centre is None else x - centre
        return out

    @torch.no_grad()
    def __call__(
        self, features: Mapping[str, torch.Tensor], gate: str | None = None
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]] | None:
        """Reliability and RND uncertainty per tap (plus ``"both"`` with several taps).

        :param features: tap name -> ``(batch, width)`` features (as captured by the taps).
        :param gate: a tap whose reliability estimator's far-state factor also multiplies
            every other tap's reliability (the monitor passes ``"input"``); ``None``: none.
        :return: ``(reliability, uncertainty)`` dicts, or ``None`` when the scorer declines
            (an untrained reliability estimator or a network it cannot fuse).
        """
        self._sync()
        if self._untrained or self._pairs is None:
            return None
        xs = self._inputs(features)
        n = xs[self.taps[0]].shape[0]
        stacked = n <= self.stack_rows and len(self.taps) > 1
        if stacked:
            xcat = torch.cat(list(xs.values()), 1)
            _check_finite(xcat, xs)
        else:
            for t, x in xs.items():
                _check_finite(x, {t: x})
        groups = self._groups.get(stacked)
        if groups is None:
            groups = self._groups[stacked] = self._build(stacked, {t: x.shape[1] for t, x in xs.items()})
        rel: dict[str, torch.Tensor] = {}
        unc: dict[str, torch.Tensor] = {}
        whole: list[torch.Tensor | None] = [None, None]  # a (T, N) block holding every tap, if one does
        for g in groups:
            x = xcat if stacked else (xs[g.taps[0]] if len(g.taps) == 1 else torch.cat([xs[t] for t in g.taps], 1))
            r, u = g.scores(x)
            for i, (block, taps, dest) in enumerate(((r, g.rel_taps, rel), (u, g.unc_taps, unc))):
                if block is not None:
                    dest.update(zip(taps, block.unbind(0)))
                    if len(taps) == len(self.taps):
                        whole[i] = block
        std = standardizer_of(self.reliability[gate]) if gate in self.reliability else None
        if std is not None and self.reliability[gate].far_decay is not None:
            factor = std.factor(xs[gate] / std.std())  # xs[gate] is centred already
            for t in rel:
                if t != gate:
                    rel[t].mul_(factor)  # in place: a view of its group's block, which stays consistent
        for block, dest in zip(whole, (rel, unc)):
            if len(dest) > 1:
                dest[BOTH] = block.mean(0) if block is not None else torch.stack([dest[t] for t in self.taps if t in dest]).mean(0)
        if not stacked:  # dict order as the unfused path: taps in order, then "both"
            order = [*self.taps, BOTH]
            rel, unc = {k: rel[k] for k in order if k in rel}, {k: unc[k] for k in order if k in unc}
        return rel, unc


def all_finite(x: torch.Tensor) -> bool:
    """Whether every value of ``x`` is finite, by one reduction.

    A sum is finite only if every term is (NaN and inf propagate; +inf and -inf give
    NaN), so a finite sum proves the batch finite. A non-finite sum can also come from
    overflow of large finite values, hence the exact check then. ``torch.isfinite``
    allocates three temporaries of the input's size, which costs more than the
    estimators themselves on a large batch.
    """
    return math.isfinite(float(x.sum())) or bool(torch.isfinite(x).all())


def _check_finite(x: torch.Tensor, parts: Mapping[str, torch.Tensor]) -> None:
    if not all_finite(x):
        for name, part in parts.items():  # raises the unfused path's precise error
            as_batch(part, features=part.shape[1], dtype=part.dtype, device=part.device, name=name)


def fused_update(est: ReliabilityEstimator, trained: Any, irrelevant: Any) -> dict[str, float]:
    """:meth:`ReliabilityEstimator.update` with one pass per network over trained + irrelevant rows.

    The same loss (Eq. 15 + Eq. 16 + Eq. 18), the same Adam step and ``updates_ += 1``;
    the reference runs once under ``no_grad`` and the evaluator once on the
    concatenated batch, instead of twice each.

    :param est: the estimator to update.
    :param trained: states the policy was trained on.
    :param irrelevant: generated irrelevant states.
    :return: the loss terms as floats, as :meth:`ReliabilityEstimator.update`.
    """
    t = est._check_train(trained, "trained")
    i = est._check_train(irrelevant, "irrelevant")

    def terms() -> dict[str, torch.Tensor]:
        est.observe(t)  # inside the guard: a refused step restores the statistics too
        z, factor = est.prepare(torch.cat([t, i]))
        with torch.no_grad():
            ref = est.reference(z)
        rel = softsign_distance(ref, est.evaluator(z), train=True)
        if factor is not None:
            rel = rel * factor
        n = t.shape[0]
        improve = -rel[:n].mean()
        forget = rel[n:].mean()
        reg = est.regularizer()
        loss = improve + est.config["forget_weight"] * forget + reg
        return {"loss": loss, "improve": improve, "forget": forget, "regularizer": reg}

    return guarded_update(est, terms)
