"""The packed path: every estimator pair of a monitor scored, and trained, as block-structured networks.

Sign convention: reliability is **higher = more trustworthy**, in ``[0, 1]``; RND
uncertainty is **higher = less known**, unbounded. The unfused path
(:meth:`ReliabilityEstimator.reliability`, :meth:`RNDEstimator.uncertainty`,
:meth:`~ReliabilityEstimator.loss`) is the reference implementation; this module computes
the same numbers to float tolerance.

How. A reliability estimator and an RND estimator are each a *pair* of networks of one
shape reading one tap, and both scores are functions of the pair's difference only
(``softsign(mean |d|)``, ``mean d^2``). :mod:`~reliability_wrapper._packing` lays the
networks of all pairs of one architecture out as one block-structured network (layer 0
one ``addmm`` over every tap, later layers one ``baddbmm`` each), in batch-last layout
(activations ``(units, N)``, so bias adds and reductions run along long rows).

- Scoring runs both networks of every pair in one pass, and the output layers compute
  the difference directly: ``d = [-W_a, W_b] [h_a; h_b] + (b_b - b_a)``, the
  multiply-adds of the two output layers and no more; softsign and the reductions run
  in place on the packed block.
- Training (:meth:`PackedEstimators.loss`) runs the frozen networks of all pairs in one
  pass without grad and the trained networks in one pass with grad, laid out alike, so
  an untrained pair's difference is exactly 0 (as in the unfused loss, whose one-sided
  sub-gradient then starts the training), and one backward pass trains every estimator
  (:func:`~reliability_wrapper._pair.train_step`).

Small batches are bound by dispatch, so up to ``stack_rows`` (2048) rows all taps go
through one group (layer 0 block-diagonal over the concatenated taps: wasted
multiply-adds, fewer operations); larger batches use one group per tap.

Staying in sync. Scoring's packed weights, far-state factor matrices and layouts
(:class:`~reliability_wrapper._scoring.Layout`) are copies cached between calls and
rebuilt lazily when the estimators change (:mod:`~reliability_wrapper._staleness`): any
parameter's or buffer's version counter or storage moving (an optimiser step,
``load_state_dict``, an in-place change under ``torch.no_grad()``, ``.to()``,
``p.data = ...``, running statistics), or any module, parameter or buffer being assigned
(a replaced network, layer or buffer, ``load_state_dict(assign=True)``). Checking costs
two C-level passes over the version counters and storages per call. Training packs
afresh each step (differentiably, from the parameters themselves).

Exact zero. The scoring pass's concatenated products may round the two networks of a
pair differently, so while any reliability estimator has ``updates_ == 0`` the scorer
declines (returns ``None``) and the caller uses the unfused path, which is exactly 0 for
every finite input. Rows whose pass overflows (non-finite ``d``) get reliability 0 and
RND uncertainty saturates at float max, as unfused.

Only MLPs shaped like :func:`~reliability_wrapper.networks.mlp` with at least one hidden
layer are packed (user networks of that shape included); with any other network the
packed path declines and the unfused one runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from ._eval import training
from ._packing import Pair, Stats, distance, groups_of, mlp_layers, pack, pairs_of, run, softsign_, standardizer_of
from ._scoring import Layout, offsets_of
from ._staleness import TensorKey, generation
from ._validation import as_batch, as_rows
from .estimator import ReliabilityEstimator, one_sided_abs
from .keys import RELIABILITY, RND
from .rnd import RNDEstimator

__all__ = ["PackedEstimators", "all_finite", "fused_update", "mlp_layers"]

Terms = dict[tuple[str, str], dict[str, torch.Tensor]]


def _frozen_pack(pairs: list[Pair], offsets: Mapping[str, tuple[int, int]], total: int, stats: Mapping[str, Stats], cache: dict[Any, Any]) -> Any:
    """:func:`pack` of the frozen side, reused while its weights are unchanged (version and storage).

    Frozen networks never train, so their packed copy only goes stale when a user changes
    them (``load_state_dict``, ``.to()``, an in-place edit) or, on a tap whose statistics
    refold a frozen first layer, every update (then nothing is cached).
    """
    if any(pr.tap in stats and not pr.reads_z for pr in pairs):
        return pack(pairs, "frozen", offsets, total, stats)
    key = (tuple(id(pr.est) for pr in pairs), tuple(sorted(offsets.items())), total)
    hit = cache.get(key)
    if hit is not None and not hit[0].changed():
        return hit[1]
    watch = TensorKey([t for pr in pairs for m in pr.frozen for t in m.parameters()])
    watch.changed()
    fr = pack(pairs, "frozen", offsets, total, stats)
    cache[key] = (watch, fr)
    return fr


def _group_terms(
    pairs: list[Pair], taps: list[str], xs: Mapping[str, torch.Tensor], n: int, stats: Mapping[str, Stats], cache: dict[Any, Any]
) -> Terms:
    """Differentiable loss terms of one group's pairs on ``N`` rows, the first ``n`` trained."""
    offsets, total = offsets_of(taps, {t: xs[t].shape[1] for t in taps})
    x_t = (xs[taps[0]] if len(taps) == 1 else torch.cat([xs[t] for t in taps], 1)).t()
    act = pairs[0].act
    p, n_rel = len(pairs), sum(pr.kind == RELIABILITY for pr in pairs)
    with torch.no_grad():
        fr = _frozen_pack(pairs, offsets, total, stats, cache)
        frozen = run(fr, x_t, softsign_ if type(act) is nn.Softsign else act, p)
    tr = pack(pairs, "trained", offsets, total, stats)
    trained = run(tr, x_t, F.softsign if type(act) is nn.Softsign else act, p)
    d = frozen - trained  # (P, out, N): reference - evaluator, as the unfused loss
    out: Terms = {}
    if n_rel:
        rel_pairs = pairs[:n_rel]
        dist = one_sided_abs(d[:n_rel]).mean(1)
        rel = dist / (1.0 + dist)  # (R, N)
        if any(pr.factor_in_loss for pr in rel_pairs):
            ones = rel.new_ones(rel.shape[1])
            rel = rel * torch.stack([pr.standardizer.factor(x_t[slice(*offsets[pr.tap])].t()) if pr.factor_in_loss else ones for pr in rel_pairs])
        improve, forget = -rel[:, :n].mean(1), rel[:, n:].mean(1)
        cfg = [pr.est.config for pr in rel_pairs]
        powers = {c["p"] for c in cfg}
        power = powers.pop() if len(powers) == 1 else rel.new_tensor([c["p"] for c in cfg]).unsqueeze(1)
        if any(pr.tap in stats and not pr.reads_z for pr in rel_pairs):
            # first layers refolded onto z-scores (the factor in the loss, networks on raw rows): Eq. 18
            # is over the networks' own parameters, so it is taken from them as they are
            with torch.no_grad():
                fr = pack(rel_pairs, "frozen", offsets, total, {})
            tr = pack(rel_pairs, "trained", offsets, total, {})
        reg = rel.new_tensor([c["lam"] / c["p"] for c in cfg]) * distance(fr, tr, n_rel, power)
        loss = improve + rel.new_tensor([c["forget_weight"] for c in cfg]) * forget + reg
        for i, pr in enumerate(rel_pairs):
            out[(RELIABILITY, pr.tap)] = {"loss": loss[i], "improve": improve[i], "forget": forget[i], "regularizer": reg[i]}
    if p > n_rel:
        mse = d[n_rel:, :, :n].square().mean((1, 2))
        for i, pr in enumerate(pairs[n_rel:]):
            out[(RND, pr.tap)] = {"loss": mse[i]}
    return out


class PackedEstimators:
    """Every estimator pair of a monitor as block-structured networks: scores and the differentiable loss.

    :param reliability: tap name -> :class:`ReliabilityEstimator` (the monitor's ``.reliability``).
    :param rnd: tap name -> :class:`RNDEstimator` (the monitor's ``.rnd``); either may be empty, not both.
    :param stack_rows: batches of at most this many rows use one group for all taps.
    :param numpy_rows: CPU batches of at most this many rows are scored in numpy
        (:mod:`~reliability_wrapper._small_batch`: less dispatch per operation); 0: never.
    """

    def __init__(
        self,
        reliability: Mapping[str, ReliabilityEstimator],
        rnd: Mapping[str, RNDEstimator],
        stack_rows: int = 2048,
        numpy_rows: int = 64,
    ) -> None:
        if not (reliability or rnd):
            raise ValueError("PackedEstimators needs at least one estimator")
        self.reliability, self.rnd = reliability, rnd
        self.stack_rows = int(stack_rows)
        if isinstance(numpy_rows, bool) or not isinstance(numpy_rows, int) or numpy_rows < 0:
            raise ValueError(f"numpy_rows must be an int >= 0, got {numpy_rows!r}")
        self.numpy_rows = numpy_rows
        self._generation = -1  # structure: rebuilt when a module, parameter or buffer is assigned
        # the estimators' own dicts (a ModuleDict's ``_modules``): deleting an entry registers nothing,
        # so their lengths are watched too (an entry added or replaced bumps the generation)
        self._maps = [getattr(m, "_modules", m) for m in (reliability, rnd)]
        self._lens = (-1, -1)
        self._watch: TensorKey | None = None  # values: rebuilt when one changes in place or is replaced
        self._signature: list[Any] = []
        self._layouts: dict[tuple[bool, str | None], Layout] = {}
        self._pairs: list[Pair] | None = None
        self._frozen: dict[Any, Any] = {}  # the loss's packed frozen networks (:func:`_frozen_pack`)
        self._untrained = True
        self.refreshes = 0

    def _structure(self) -> None:
        """The pairs, taps and widths, re-read when anything was assigned since (:func:`generation`)."""
        gen = generation()
        maps = self._maps
        if gen == self._generation and len(maps[0]) == self._lens[0] and len(maps[1]) == self._lens[1]:
            return
        self._generation, self._lens = gen, (len(maps[0]), len(maps[1]))
        self.taps = list(dict.fromkeys([*self.reliability, *self.rnd]))
        self._modules = [*self.reliability.values(), *self.rnd.values()]
        self._pairs = pairs_of(self.reliability, self.rnd)
        self._sizes = {t: e.in_features for t, e in (*self.rnd.items(), *self.reliability.items())}
        self._tensors = [t for m in self._modules for t in (*m.parameters(), *m.buffers())]
        layers = [x for pr in self._pairs or () for x in (pr.est, pr.act, *pr.frozen, *pr.trained)]
        signature: list[Any] = [id(x) for x in (*self._tensors, *self._modules, *layers)]  # all held here: ids stay unique
        signature += [(k, getattr(m, k)) for m in (x for e in self._modules for x in (e, standardizer_of(e))) if m is not None for k in sorted(getattr(m, "scoring_settings", ()))]
        if signature != self._signature:
            self._signature, self._watch = signature, None  # other networks or tensors: scoring's copies are rebuilt
            self._frozen.clear()

    def _sync(self) -> None:
        """Scoring's copies, rebuilt when the structure changed or any parameter or buffer did (version or storage)."""
        self._structure()
        if self._watch is not None and not self._watch.changed():
            return
        self._generation = -1  # values moved: re-list the tensors too (``.to()`` replaces buffers unregistered)
        self._structure()
        if self._watch is None:
            self._watch = TensorKey(self._tensors)
            self._watch.changed()
        self._layouts = {}
        self._untrained = any(int(e.updates_) == 0 for e in self.reliability.values())
        est0 = self._modules[0]
        self._dtype, self._device = est0.dtype, est0.device
        self._stats = self._standardisation()
        self.refreshes += 1

    def _standardisation(self, taps: Any = None) -> dict[str, Stats]:
        """Tap -> ``(mean, std)`` of its reliability estimator's running standardisation, if it has one (of ``taps`` only, if given)."""
        with torch.no_grad():
            return {
                t: (s.mean.detach().clone(), s.std().detach())
                for t, e in self.reliability.items()
                if (taps is None or t in taps) and (s := standardizer_of(e)) is not None
            }

    def _inputs(self, features: Mapping[str, torch.Tensor], stats: Mapping[str, Stats]) -> dict[str, torch.Tensor]:
        """Validated ``(N, width)`` features per tap, standardised where the tap has a standardisation."""
        dtype, device = self._dtype, self._device
        out = {}
        for t in self.taps:
            x = features[t]
            if x.dim() != 2:
                x = as_rows(x)
            size = self._sizes[t]
            if not (x.dim() == 2 and x.shape[1] == size and x.dtype == dtype and x.device == device):
                x = as_batch(x, features=size, dtype=dtype, device=device, name=t)
            st = stats.get(t)
            out[t] = x if st is None else (x - st[0]) / st[1]
        return out

    def __call__(
        self, features: Mapping[str, torch.Tensor], gate: str | None = None
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]] | None:
        """Reliability and RND uncertainty per tap (plus ``"both"`` with several taps).

        :param features: tap name -> ``(batch, width)`` features (as captured by the taps).
        :param gate: a tap whose reliability estimator's far-state factor also multiplies
            every other tap's reliability; ``None``: none.
        :return: ``(reliability, uncertainty)`` dicts, or ``None`` when the scorer declines
            (an untrained reliability estimator or a network it cannot pack).
        """
        if torch.is_grad_enabled():
            with torch.no_grad():
                return self(features, gate)
        self._sync()
        if self._untrained or self._pairs is None:
            return None
        stacked = len(self.taps) > 1 and features[self.taps[0]].shape[0] <= self.stack_rows
        layout = self._layouts.get((stacked, gate))
        if layout is None:
            layout = self._layouts[(stacked, gate)] = Layout(self._pairs, self.taps, self._sizes, self._stats, stacked, gate, self._dtype, self._device)
        return layout(features, _check_finite, self.numpy_rows)

    def loss(self, features: Mapping[str, torch.Tensor], n: int) -> Terms | None:
        """Every estimator's differentiable loss terms, from one frozen and one trained pass per group.

        The terms are the unfused :meth:`ReliabilityEstimator.loss` (Eq. 15 + Eq. 16 + Eq. 18)
        and :meth:`RNDEstimator.loss`, to float tolerance.

        :param features: tap name -> ``(N, width)`` features; rows ``:n`` are trained states,
            rows ``n:`` irrelevant ones (RND trains on the first ``n`` only).
        :param n: how many leading rows are trained states.
        :return: ``(kind, tap) -> {"loss", ...}``, reliability first, taps in order, or
            ``None`` when a network cannot be packed.
        """
        self._structure()
        if self._pairs is None:
            return None
        est0 = self._modules[0]
        self._dtype, self._device = est0.dtype, est0.device
        # z-scores only where the loss needs them (networks reading z, or the factor in the loss):
        # the default trains the paper's networks on the raw rows, exactly as the unfused loss
        needs = {pr.tap for pr in self._pairs if pr.kind == RELIABILITY and (pr.reads_z or pr.factor_in_loss)}
        stats = self._standardisation(needs)
        xs = self._inputs({t: features[t] for t in self.taps}, stats)
        rows = next(iter(xs.values())).shape[0]
        out: Terms = {}
        for pairs, taps in groups_of(self._pairs, self.taps, rows <= self.stack_rows and len(self.taps) > 1):
            out.update(_group_terms(pairs, taps, xs, n, stats, self._frozen))
        order = [(k, t) for k, ests in ((RELIABILITY, self.reliability), (RND, self.rnd)) for t in ests]
        return {k: out[k] for k in order}


def all_finite(x: torch.Tensor) -> bool:
    """Whether every value of ``x`` is finite, by one reduction.

    A sum is finite only if every term is (NaN and inf propagate; +inf and -inf give
    NaN), so a finite sum proves the batch finite. A non-finite sum can also come from
    overflow of large finite values, hence the exact check then. ``torch.isfinite``
    allocates three temporaries of the input's size, which costs more than the
    estimators themselves on a large batch.
    """
    if x.requires_grad:  # an input that requires grad: read its values without a graph (and without a warning)
        x = x.detach()
    return math.isfinite(float(x.sum())) or bool(torch.isfinite(x).all())


def _check_finite(x: torch.Tensor, parts: Mapping[str, torch.Tensor]) -> None:
    if not all_finite(x):
        for name, part in parts.items():  # raises the unfused path's precise error
            part = as_rows(part)
            as_batch(part, features=part.shape[1], dtype=part.dtype, device=part.device, name=name)


@training  # an update trains, also under torch.no_grad() or torch.inference_mode()
def fused_update(est: ReliabilityEstimator, trained: Any, irrelevant: Any) -> dict[str, float]:
    """:meth:`ReliabilityEstimator.update` through the packed trainer (one estimator).

    :param est: the estimator to update.
    :param trained: states the policy was trained on.
    :param irrelevant: generated irrelevant states.
    :return: the loss terms as floats, as :meth:`ReliabilityEstimator.update`.
    """
    t = est._check_train(trained, "trained")
    i = est._check_train(irrelevant, "irrelevant")

    def terms() -> dict[str, torch.Tensor]:
        est.observe(t)  # inside the guard: a refused step restores the statistics too
        packed = PackedEstimators({"x": est}, {}).loss({"x": torch.cat([t, i])}, t.shape[0])
        return packed[(RELIABILITY, "x")] if packed is not None else est.loss(t, i)

    return est._update(terms)
