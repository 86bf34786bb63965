"""A policy plus its taps and estimators: score states, train the estimators.

Sign convention: ``reliability`` is larger = more trustworthy, in ``[0, 1]``;
``uncertainty`` (RND) is larger = less known, unbounded.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from ._validation import ReliabilityInputError
from .estimator import ReliabilityEstimator
from .keys import BOTH, INPUT, RELIABILITY, RND, flat_key, term_key
from ._pair import train_step
from .fused import PackedEstimators, all_finite
from .rnd import RNDEstimator
from .samplers import as_sampler, draw, observe
from .types import SamplerLike
from .taps import TapModifiedError, TapSet, TapSpec, input_of



@dataclass
class MonitorOutput:
    """What :meth:`ReliabilityMonitor.score` returns.

    :ivar output: the policy's own output for the batch, unchanged.
    :ivar reliability: tap name -> ``(batch,)`` reliability (higher = more trustworthy),
        plus ``"both"`` (the mean over taps) when there are several taps.
    :ivar rnd: the same for RND's uncertainty (higher = less known); empty without RND.
    """

    output: Any
    reliability: dict[str, torch.Tensor]
    rnd: dict[str, torch.Tensor] = field(default_factory=dict)

    def flat(self) -> dict[str, torch.Tensor]:
        """``{"reliability/<tap>": ..., "rnd/<tap>": ...}``, the keys of :mod:`reliability_wrapper.keys`."""
        out = {flat_key(RELIABILITY, k): v for k, v in self.reliability.items()}
        out.update({flat_key(RND, k): v for k, v in self.rnd.items()})
        return out


def _with_both(scores: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    if len(scores) > 1:
        scores[BOTH] = torch.stack(list(scores.values())).mean(0)
    return scores


def _flatten(x: torch.Tensor) -> torch.Tensor:
    return x.flatten(1) if x.dim() > 2 else x


class ReliabilityMonitor(nn.Module):
    """Watch one policy at named taps with one estimator per tap and kind.

    The policy is not registered as a submodule: the monitor's ``state_dict`` and
    ``.to()`` cover the estimators only (keep it beside the model, not inside it),
    and nothing here changes the policy's weights.

    :param policy: the policy module (its forward is what :meth:`score` runs).
    :param sampler: irrelevant-state sampler ``(n, generator) -> observations`` (or a Box-like space).
    :param taps: name -> module (its output) or :class:`~reliability_wrapper.taps.TapSpec`;
        default ``{"input": input_of(policy)}``. Name one ``"input"`` to get the paper's "both".
    :param forward: how to run the policy on an observation batch; default ``policy(obs)``.
    :param rnd: also train an RND baseline on every tap.
    :param estimator_kwargs: keyword arguments of every :class:`ReliabilityEstimator`.
    :param rnd_kwargs: keyword arguments of every :class:`RNDEstimator`.
    :param example: an observation batch used once to read the feature sizes; default two sampler draws.
    :param seed: seeds the estimators (``seed + i``) and the sampler's generator.
    :param fused: score and train all estimators as packed block-structured networks
        (:mod:`~reliability_wrapper.fused`: a few large matrix products for every pair and
        one backward pass); the unfused path is the reference implementation. A plain
        attribute: set it to switch.

    Every tap's reliability is also multiplied by the ``"input"`` tap's far-state factor
    (:mod:`~reliability_wrapper.standardizer`), when there is an ``"input"`` tap: a state
    far from every trained observation reads 0 on the feature taps too, even where the
    policy maps it onto familiar features. ``input_factor`` (a plain attribute, default
    True) turns that off.
    """

    def __init__(
        self,
        policy: nn.Module,
        sampler: SamplerLike | Any,
        taps: Mapping[str, nn.Module | TapSpec] | None = None,
        *,
        forward: Callable[[torch.Tensor], Any] | None = None,
        rnd: bool = True,
        estimator_kwargs: Mapping[str, Any] | None = None,
        rnd_kwargs: Mapping[str, Any] | None = None,
        example: torch.Tensor | None = None,
        seed: int = 0,
        fused: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(policy, nn.Module):
            raise TypeError(f"policy must be an nn.Module, got {type(policy).__name__}")
        if BOTH in (taps or {}):
            raise ValueError(f"{BOTH!r} is reserved for the mean over taps; name the tap otherwise")
        # Neither the policy nor its forward is a submodule, on purpose.
        object.__setattr__(self, "policy", policy)
        object.__setattr__(self, "_forward", forward if forward is not None else policy)
        self.sampler = as_sampler(sampler)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        object.__setattr__(self, "_first_param", next(policy.parameters(), None))
        self.taps = TapSet(taps if taps is not None else {"input": input_of(policy)}).attach()
        try:
            probe = example if example is not None else draw(self.sampler, 2, torch.Generator().manual_seed(self.seed))
            with torch.no_grad(), self._eval_mode():
                _, feats = self._run(self._to_policy(probe))
        except BaseException:
            self.taps.detach()
            raise
        self.feature_sizes = {name: int(_flatten(f).shape[-1]) for name, f in feats.items()}
        ekw, rkw = dict(estimator_kwargs or {}), dict(rnd_kwargs or {})
        self.reliability = nn.ModuleDict()
        self.rnd = nn.ModuleDict()
        for i, (name, size) in enumerate(self.feature_sizes.items()):
            self.reliability[name] = ReliabilityEstimator(size, **{"seed": self.seed + i, **ekw})
            if rnd:
                self.rnd[name] = RNDEstimator(size, **{"seed": self.seed + 1000 + i, **rkw})
        self.to(feats[next(iter(feats))].device)
        self.fused = bool(fused)
        self.input_factor = True
        self._scorer = PackedEstimators(self.reliability, self.rnd)

    # -- plumbing ----------------------------------------------------------------
    @contextlib.contextmanager
    def _eval_mode(self) -> Iterator[None]:
        training = [m for m in self.policy.modules() if m.training]  # usually none while an agent collects
        for m in training:
            m.__dict__["training"] = False  # what eval() sets, without nn.Module.__setattr__'s lookups
        try:
            yield
        finally:
            for m in training:
                m.__dict__["training"] = True

    def _to_policy(self, obs: torch.Tensor) -> torch.Tensor:
        p = self._first_param  # the Parameter object stays when the policy moves; its device follows
        return obs.to(p.device) if p is not None and isinstance(obs, torch.Tensor) and obs.device != p.device else obs

    def _run(self, obs: Any) -> tuple[Any, dict[str, torch.Tensor]]:
        if isinstance(obs, torch.Tensor) and obs.is_floating_point() and not all_finite(obs):
            raise ReliabilityInputError("observations contain NaN or inf; scores are undefined there")
        try:
            with self.taps.capture() as feats:
                out = self._forward(obs)
        except TapModifiedError:  # the policy changes a tapped tensor in place: the tap copies now
            with self.taps.capture() as feats:
                out = self._forward(obs)
        return out, feats

    def capture(self) -> Any:
        """Arm the taps around a forward pass run elsewhere (e.g. ``model.predict``): a context
        manager yielding ``{tap: features}``, filled when the block ends (:meth:`TapSet.capture`)."""
        return self.taps.capture()

    def detach(self) -> None:
        """Remove every hook from the policy."""
        self.taps.detach()

    # -- scoring -----------------------------------------------------------------
    def score_features(self, features: Mapping[str, torch.Tensor]) -> MonitorOutput:
        """Scores of captured features (see :meth:`capture`); ``output`` is ``None``."""
        if not torch.is_grad_enabled():
            return self._score_features(features)
        with torch.no_grad():
            return self._score_features(features)

    def _score_features(self, features: Mapping[str, torch.Tensor]) -> MonitorOutput:
        gate = INPUT if self.input_factor and INPUT in self.reliability else None
        if self.fused:
            scores = self._scorer(features, gate)
            if scores is not None:  # None: untrained (exact 0 needs the unfused path) or not fusable
                return MonitorOutput(None, *scores)
        rel = {n: self.reliability[n].reliability(_flatten(features[n])) for n in self.feature_sizes}
        if gate is not None and self.reliability[gate].far_decay is not None:
            est = self.reliability[gate]
            factor = est.prepare(est._check(_flatten(features[gate])))[1]
            rel = {n: v if n == gate else v * factor for n, v in rel.items()}
        unc = {n: self.rnd[n].uncertainty(_flatten(features[n])) for n in self.rnd}
        return MonitorOutput(None, _with_both(rel), _with_both(unc))

    def score(self, obs: Any) -> MonitorOutput:
        """Run the policy once on ``obs`` and score every tap from that one pass.

        :param obs: an observation batch as the policy takes it.
        :return: the policy output with reliability (and RND uncertainty) per tap and ``"both"``.
        """
        with torch.no_grad():
            out, feats = self._run(self._to_policy(torch.as_tensor(obs) if not isinstance(obs, torch.Tensor) else obs))
            scores = self._score_features(feats)
        scores.output = out
        return scores

    # -- training ----------------------------------------------------------------
    def features(self, obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Tap features of ``obs`` from the policy's current weights (eval mode, no grad)."""
        with torch.no_grad(), self._eval_mode():
            return {k: _flatten(v) for k, v in self._run(self._to_policy(obs))[1].items()}

    def _training_features(self, obs: Any, irrelevant: Any) -> tuple[dict[str, torch.Tensor], int]:
        """Tap features of ``[obs; irrelevant]`` in one policy pass, and ``len(obs)``.

        Like a BatchNorm layer in training mode, this folds the trained observations into
        what is fitted to them: the sampler (:func:`~reliability_wrapper.samplers.observe`)
        and each reliability estimator's running input statistics.
        """
        obs = torch.as_tensor(obs) if not isinstance(obs, torch.Tensor) else obs
        if obs.dim() == 0 or obs.shape[0] == 0:
            raise ReliabilityInputError(f"update needs a non-empty batch of observations, got shape {tuple(obs.shape)}")
        observe(self.sampler, obs)  # samplers fitted to the trained observations (ShellSampler)
        if irrelevant is None:
            irrelevant = draw(self.sampler, obs.shape[0], self.generator)
        irrelevant = irrelevant.to(device=obs.device, dtype=obs.dtype) if obs.is_floating_point() else irrelevant
        n = obs.shape[0]
        feats = self.features(torch.cat([obs, irrelevant]))
        for tap, est in self.reliability.items():
            est.observe(feats[tap][:n])  # running statistics of the trained features (no gradient)
        return feats, n

    def _terms(self, feats: Mapping[str, torch.Tensor], n: int) -> list[tuple[Any, str, str, dict[str, torch.Tensor]]]:
        """``(estimator, kind, tap, differentiable terms)`` of every estimator, packed when ``fused``."""
        packed = self._scorer.loss(feats, n) if self.fused else None
        out = []
        for kind, ests in ((RELIABILITY, self.reliability), (RND, self.rnd)):
            for tap, est in ests.items():
                f = feats[tap]
                if packed is not None:
                    terms = packed[(kind, tap)]
                else:
                    terms = est.loss(f[:n], f[n:]) if kind == RELIABILITY else est.loss(f[:n])
                out.append((est, kind, tap, terms))
        return out

    def loss(self, obs: torch.Tensor, irrelevant: torch.Tensor | None = None) -> dict[tuple[str, str, str], torch.Tensor]:
        """Every estimator's loss terms on one batch, differentiable in the estimators only.

        Folds ``obs`` into the sampler and the running input statistics first, as :meth:`update`.

        :param obs: trained observations; irrelevant ones as in :meth:`update`.
        :return: ``{(term, kind, tap): tensor}`` (:func:`~reliability_wrapper.keys.term_key`
            joins a key with ``"/"``); ``("loss", kind, tap)`` is what each estimator minimises.
        """
        feats, n = self._training_features(obs, irrelevant)
        return {(term, kind, tap): v for _, kind, tap, terms in self._terms(feats, n) for term, v in terms.items()}

    def update(self, obs: torch.Tensor, irrelevant: torch.Tensor | None = None) -> dict[str, float]:
        """One update of every estimator from a batch of trained observations.

        Trained features come from ``obs``, irrelevant ones from as many sampler draws
        (or ``irrelevant``) passed through the same policy, in one forward pass; every
        estimator then takes one optimiser step on its :meth:`loss`, all from one backward
        pass (:func:`~reliability_wrapper._pair.train_step`).

        :return: ``{"<term>/reliability/<tap>": float, "loss/rnd/<tap>": float}`` (:mod:`reliability_wrapper.keys`).
        """
        feats, n = self._training_features(obs, irrelevant)
        steps = self._terms(feats, n)
        values = train_step([(est, terms) for est, _, _, terms in steps])
        return {term_key(term, kind, tap): v for (_, kind, tap, _), vals in zip(steps, values) for term, v in vals.items()}

    def config_dict(self) -> dict[str, Any]:
        """What a checkpoint manifest records about this monitor."""
        return {
            "taps": {n: {"module": type(t.spec.module).__name__, "point": t.spec.point} for n, t in self.taps.taps.items()},
            "feature_sizes": dict(self.feature_sizes),
            "seed": self.seed,
            "reliability": {n: e.config for n, e in self.reliability.items()},
            "rnd": {n: e.config for n, e in self.rnd.items()},
        }
