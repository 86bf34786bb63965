"""TorchRL adapter: a policy module that writes reliability keys, a loss that trains the estimators, a switch.

Reliability is **higher = more trustworthy**, in ``[0, 1]``; RND uncertainty is **higher =
less known**. :class:`ReliabilityModule` runs any TorchRL policy (``QValueActor``,
``TensorDictModule``, ``TensorDictSequential``) and writes the nested keys
``("reliability", <tap>)`` (and ``("rnd", <tap>)``) per tap and ``"both"`` into the TensorDict, so it sits
inside a ``Collector`` and its keys land in the replay buffer. :class:`ReliabilityLoss`
trains the estimators from replay samples (never the policy). :class:`ReliabilitySwitchModule`
acts, per state, with the most reliable of several policies.

Typical use::

    actor = QValueActor(MLP(out_features=n, num_cells=[64]), in_keys=["observation"], spec=env.action_spec)
    scored = ReliabilityModule(actor, sampler)          # builds the monitor on the actor
    policy = TensorDictSequential(scored, EGreedyModule(env.action_spec))
    collector = Collector(env, policy, frames_per_batch=..., total_frames=...)
    rel_loss = ReliabilityLoss(scored)
    for data in collector:
        buffer.extend(data)                  # data["reliability", "both"] is there
        rel_loss.update(buffer.sample())     # one estimator step
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

try:
    from tensordict import TensorDict, TensorDictBase
    from tensordict.nn import InteractionType, TensorDictModuleBase, set_interaction_type
    from torchrl.objectives import LossModule
except ImportError as exc:  # pragma: no cover - exercised only without TorchRL
    raise ImportError(
        "reliability_wrapper.integrations.torchrl needs torchrl and tensordict: pip install 'reliability-wrapper[torchrl]'"
    ) from exc

from .._validation import ReliabilityInputError
from ..keys import BOTH, LOSS, RELIABILITY, RND, batch_scores, nested_key
from ..monitor import ReliabilityMonitor
from ..samplers import ShellSampler
from ..types import NestedKey, SamplerLike
from ..switch import Criterion, by_reliability, choose
from ..taps import TapSpec, as_spec, input_of

__all__ = ["ReliabilityLoss", "ReliabilityModule", "ReliabilitySwitchModule", "discover_taps", "make_monitor"]



def discover_taps(
    policy: nn.Module, features: nn.Module | TapSpec | None = None, input: nn.Module | TapSpec | None = None  # noqa: A002
) -> dict[str, TapSpec]:
    """Default taps of an MLP policy: ``"input"`` = input of its first ``Linear``, ``"features"`` = input of its last.

    :param policy: the TorchRL policy (for a ``QValueActor`` the Q-network inside it).
    :param features: override of the feature tap (a module means its output).
    :param input: override of the input tap (a module means its output), e.g. for a conv net.
    :return: ``{"input": TapSpec, "features": TapSpec}``.
    :raises ValueError: if the policy has no ``Linear`` layer and an override is missing.
    """
    linears = [m for m in policy.modules() if isinstance(m, nn.Linear)]
    if not linears and (input is None or features is None):
        raise ValueError(f"{type(policy).__name__} has no nn.Linear; pass input=<module> and features=<module>")
    return {
        "input": as_spec(input) if input is not None else input_of(linears[0]),
        "features": as_spec(features) if features is not None else input_of(linears[-1]),
    }


def make_monitor(
    policy: TensorDictModuleBase,
    sampler: SamplerLike | None = None,
    *,
    taps: Mapping[str, nn.Module | TapSpec] | None = None,
    observation_key: NestedKey = "observation",
    **monitor_kwargs: Any,
) -> ReliabilityMonitor:
    """A monitor whose forward runs a TorchRL policy on an observation tensor.

    The monitor's ``output`` is the policy's output TensorDict. Its passes (scoring, training,
    the guard's and the switch's) run the policy with the deterministic interaction type, so a
    stochastic actor (``ProbabilisticActor``) or an ``EGreedyModule`` in the policy draws nothing
    from torch's global random stream there: training the estimators never changes the
    agent's own draws. :class:`ReliabilityModule` acting in a collector runs the policy as it is.

    :param policy: the TorchRL policy module.
    :param sampler: irrelevant-state sampler ``(n, generator) -> observations``; default a
        :class:`~reliability_wrapper.samplers.ShellSampler` fitted to the trained observations,
        for observations of the width of the policy's first ``nn.Linear`` (or of ``example``'s rows).
    :param taps: replaces :func:`discover_taps`.
    :param observation_key: where the policy reads the observation.
    :param monitor_kwargs: more keyword arguments of :class:`ReliabilityMonitor` (``rnd``, ``seed``, ...).
    :return: the monitor (hooks attached to ``policy``).
    """

    def forward(obs: torch.Tensor) -> TensorDictBase:
        with set_interaction_type(InteractionType.DETERMINISTIC):
            return policy(TensorDict({observation_key: obs}, batch_size=obs.shape[:1], device=obs.device))

    taps = taps if taps is not None else discover_taps(policy)
    if "action" in getattr(policy, "out_keys", ()):
        monitor_kwargs.setdefault("act", lambda td: td.get("action"))  # what the guard and switch act with
    if sampler is None:
        sampler = ShellSampler(_observation_shape(policy, monitor_kwargs.get("example")))
    return ReliabilityMonitor(policy, sampler, taps, forward=forward, **monitor_kwargs)


def _observation_shape(policy: nn.Module, example: torch.Tensor | None) -> tuple[int, ...]:
    if example is not None:
        return tuple(example.shape[1:])
    linears = [m for m in policy.modules() if isinstance(m, nn.Linear)]
    if not linears or isinstance(linears[0], nn.LazyLinear) or linears[0].in_features <= 0:
        raise ValueError(f"cannot tell the observation width of {type(policy).__name__}; pass sampler= or example=")
    return (linears[0].in_features,)


def _scores_to(td: TensorDictBase, scores: Any, rnd: bool) -> None:
    shape = td.batch_size
    for name, value in scores.reliability.items():
        td.set(nested_key(RELIABILITY, name), value.reshape(shape))
    if rnd:
        for name, value in scores.rnd.items():
            td.set(nested_key(RND, name), value.reshape(shape))


class ReliabilityModule(TensorDictModuleBase):
    """Run a TorchRL policy and write its reliability into the TensorDict (one policy pass).

    Writes ``("reliability", <tap>)`` per tap and ``"both"`` and, with RND, ``("rnd", <tap>)``,
    each of the TensorDict's batch shape. The policy's own outputs are unchanged.

    :param policy: a ``TensorDictModuleBase`` (``QValueActor``, ``TensorDictSequential``, ...).
    :param sampler: irrelevant-state sampler; the module builds its monitor with
        :func:`make_monitor` (``monitor_kwargs`` go there). Or pass ``monitor=`` instead.
    :param monitor: a monitor already on ``policy`` (see :func:`make_monitor`).
    :param tap: the tap a switch ranks by; default ``"both"`` when there are several.
    :param rnd: also write the RND uncertainties.
    :param monitor_kwargs: more keyword arguments of :func:`make_monitor` (``taps``, ``seed``, ...).
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        sampler: SamplerLike | None = None,
        *,
        monitor: ReliabilityMonitor | None = None,
        tap: str | None = None,
        rnd: bool = True,
        **monitor_kwargs: Any,
    ) -> None:
        super().__init__()
        if not TensorDictModuleBase.is_tdmodule_compatible(policy):
            raise TypeError(f"policy must be a TensorDict module with in_keys/out_keys, got {type(policy).__name__}")
        if monitor is None:
            monitor = make_monitor(policy, sampler, **monitor_kwargs)
        elif sampler is not None or monitor_kwargs:
            raise TypeError("pass either monitor= or a sampler (and make_monitor's keyword arguments), not both")
        if monitor.policy is not policy:
            raise ValueError("monitor.policy is not this policy; build it with make_monitor(policy, sampler)")
        names = list(monitor.feature_sizes) + ([BOTH] if len(monitor.feature_sizes) > 1 else [])
        self.tap = tap if tap is not None else names[-1]
        if self.tap not in names:
            raise ValueError(f"tap must be one of {names}, got {self.tap!r}")
        self.policy = policy
        object.__setattr__(self, "monitor", monitor)  # kept beside, not inside: save it with save_checkpoint
        self.rnd = rnd and bool(len(monitor.rnd))
        self.in_keys = list(policy.in_keys)
        extra = [nested_key(RELIABILITY, n) for n in names] + ([nested_key(RND, n) for n in names] if self.rnd else [])
        self.out_keys = list(policy.out_keys) + extra

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Run the policy under the monitor's capture and write the scores.

        :param tensordict: input with the policy's ``in_keys``; any batch shape (also none).
        :return: the same TensorDict with the policy's outputs and the reliability keys.
        """
        shape = tensordict.batch_size
        flat = tensordict.reshape(-1)
        with self.monitor.capture() as feats:
            flat = self.policy(flat)
        scores = self.monitor.score_features(feats)
        _scores_to(flat, scores, self.rnd)
        tensordict.update(flat.reshape(shape) if len(shape) != 1 else flat)
        return tensordict


class ReliabilityLoss(LossModule):
    """Train a monitor's estimators (reliability and RND) from replay samples; the policy is untouched.

    ``forward`` returns the differentiable terms of :meth:`ReliabilityMonitor.loss`
    (``("loss", "reliability", <tap>)``, ``("loss", "rnd", <tap>)``, ...), which depend on the
    estimators' parameters only (the policy's features are computed without grad);
    :meth:`update` is :meth:`ReliabilityMonitor.update`, the one training step of every
    path. Irrelevant states come from the monitor's sampler and generator.

    :param scored: the :class:`ReliabilityModule` (or its monitor) to train; the monitor is registered
        as a submodule, so ``parameters()`` are the estimators'.
    :param observation_key: where replay samples hold the trained observation.
    """

    def __init__(self, scored: ReliabilityModule | ReliabilityMonitor, observation_key: NestedKey = "observation") -> None:
        super().__init__()
        monitor = scored.monitor if isinstance(scored, ReliabilityModule) else scored
        if not isinstance(monitor, ReliabilityMonitor):
            raise TypeError(f"expected a ReliabilityModule or ReliabilityMonitor, got {type(scored).__name__}")
        self.monitor = monitor
        self.observation_key = observation_key
        self.in_keys = [observation_key]
        taps = list(monitor.feature_sizes)
        self.out_keys = [(LOSS, RELIABILITY, n) for n in taps] + [(LOSS, RND, n) for n in monitor.rnd]

    def _observations(self, tensordict: TensorDictBase) -> torch.Tensor:
        obs = tensordict.get(self.observation_key, None)
        if obs is None:
            keys = list(tensordict.keys(True))
            raise KeyError(f"no {self.observation_key!r} in the sample (keys: {keys}); pass observation_key=")
        obs = obs.reshape(-1, *obs.shape[tensordict.batch_dims:])
        if obs.shape[0] == 0:
            raise ReliabilityInputError(f"{self.observation_key!r}: an update needs a non-empty replay sample, got an empty one")
        return obs

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Loss terms of one replay batch (:meth:`ReliabilityMonitor.loss`, packed when the monitor is fused).

        Also ``("reliability", <tap>)`` and ``("rnd", <tap>)``, the batch's mean scores (detached), the
        nested form of what :meth:`update` returns (:func:`~reliability_wrapper.keys.batch_scores`).

        :param tensordict: a replay sample with ``observation_key``.
        :return: a TensorDict of scalars under ``(term, kind, tap)``.
        """
        out: dict[Any, torch.Tensor] = dict(self.monitor.loss(self._observations(tensordict)))
        scores = batch_scores({"/".join(key): value.detach() for key, value in out.items()})
        out.update({tuple(key.split("/")): value for key, value in scores.items()})
        return TensorDict(out, batch_size=[])

    def update(self, tensordict: TensorDictBase) -> dict[str, float]:
        """One optimiser step of every estimator on a replay sample: :meth:`ReliabilityMonitor.update`.

        :return: the loss terms as floats, keyed ``"<term>/<kind>/<tap>"``, and
            ``"reliability/<tap>"``, ``"rnd/<tap>"``: the batch's mean scores (:func:`~reliability_wrapper.keys.batch_scores`).
        """
        logs = self.monitor.update(self._observations(tensordict))
        logs.update(batch_scores(logs))
        return logs


class ReliabilitySwitchModule(TensorDictModuleBase):
    """Per state, act with the most reliable of N scored policies (the paper's switching, Sec. 6).

    Each policy runs on its own copy of the input; the chosen policy's ``action_key`` (and
    any other of its ``copy_keys``) is written, with ``"policy_index"`` ``(batch,)`` and
    ``"switch_values"`` ``(batch, N)``. Ties go to the policy listed first; NaN ranks lowest.

    :param policies: :class:`ReliabilityModule` s, one per policy.
    :param criterion: ranks policies from their ``MonitorOutput`` s; default :func:`by_reliability`
        at each module's ``tap``.
    :param action_key: the key of the action each policy writes.
    :param copy_keys: more keys to take from the chosen policy (e.g. ``"action_value"``).
    """

    def __init__(
        self,
        policies: Sequence[ReliabilityModule],
        criterion: Criterion | None = None,
        *,
        action_key: NestedKey = "action",
        copy_keys: Sequence[NestedKey] = (),
    ) -> None:
        super().__init__()
        policies = list(policies)
        if not policies or not all(isinstance(p, ReliabilityModule) for p in policies):
            raise TypeError("policies must be a non-empty list of ReliabilityModule")
        taps = {p.tap for p in policies}
        if criterion is None and len(taps) != 1:
            raise ValueError(f"policies score different taps {sorted(taps)}; pass criterion=by_reliability(<tap>)")
        self.policies = nn.ModuleList(policies)
        self.criterion = criterion if criterion is not None else by_reliability(taps.pop())
        self.action_key = action_key
        self.copy_keys = [action_key, *copy_keys, nested_key(RELIABILITY, policies[0].tap)]
        self.in_keys = sorted({k for p in policies for k in p.in_keys}, key=str)
        self.out_keys = [*self.copy_keys, "policy_index", "switch_values"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Score with every policy and write the chosen policy's action.

        :param tensordict: input with every policy's ``in_keys``.
        :return: the same TensorDict with the chosen outputs.
        """
        shape = tensordict.batch_size
        flat = tensordict.reshape(-1)
        runs, outputs = [], []
        for module in self.policies:
            td = flat.select(*module.in_keys).clone(False)
            with module.monitor.capture() as feats:
                td = module.policy(td)
            scores = module.monitor.score_features(feats)
            _scores_to(td, scores, False)
            runs.append(td)
            outputs.append(scores)
        values = self.criterion(outputs)
        index = choose(values, (flat.shape[0], len(self.policies)))
        rows = torch.arange(flat.shape[0], device=index.device)
        for key in self.copy_keys:
            stacked = torch.stack([td.get(key) for td in runs])  # (N, batch, ...)
            flat.set(key, stacked[index, rows])
        flat.set("policy_index", index)
        flat.set("switch_values", values.to(torch.float32))
        tensordict.update(flat.reshape(shape) if len(shape) != 1 else flat)
        return tensordict


# -- run-time guard --------------------------------------------------------------------------
class ReliabilityGuardModule(TensorDictModuleBase):
    """Act with a scored policy where it was trained and with a fallback elsewhere (per row).

    Runs the :class:`ReliabilityModule` (its outputs and reliability keys), decides per row with a
    :class:`~reliability_wrapper.ReliabilityGuard` (threshold, tie and NaN rule, hysteresis) from
    ``(kind, scored.tap)``, replaces ``action_key`` by the fallback's on the rows that fall back and
    writes ``("guard", "fallback")`` (bool, the batch shape).

    :param scored: the :class:`ReliabilityModule` of the policy.
    :param fallback: a TensorDict module writing ``action_key`` from ``observation_key``, a callable
        ``fallback(obs) -> actions`` in the action key's format, or a fixed action.
    :param threshold: the guard's threshold; ``None`` until :meth:`calibrate`.
    :param kind: ``"reliability"`` (higher = more trustworthy) or ``"rnd"`` (higher = less known).
    :param action_key: where the policy writes its action.
    :param observation_key: what the fallback reads.
    :param is_init_key: where an episode's first step is marked (what torchrl's ``InitTracker``
        writes); rows marked there start from their own score, as after :meth:`reset`, so hysteresis
        never carries over from one episode to the next. Absent keys are ignored.
    :param guard_kwargs: ``hand_over_after``, ``hand_back_after`` of the guard.
    """

    def __init__(
        self,
        scored: ReliabilityModule,
        fallback: Any,
        threshold: float | None = None,
        *,
        kind: str = RELIABILITY,
        action_key: NestedKey = "action",
        observation_key: NestedKey = "observation",
        is_init_key: NestedKey = "is_init",
        **guard_kwargs: Any,
    ) -> None:
        from ..guard import ReliabilityGuard

        super().__init__()
        if not isinstance(scored, ReliabilityModule):
            raise TypeError(f"scored must be a ReliabilityModule, got {type(scored).__name__}")
        if kind == RND and not scored.rnd:
            raise ValueError("kind='rnd' needs a ReliabilityModule that writes RND scores (rnd=True)")
        if isinstance(fallback, TensorDictModuleBase):
            module = fallback

            def fallback(obs: torch.Tensor) -> torch.Tensor:  # noqa: F811 - the module, as a callable
                td = TensorDict({observation_key: obs}, batch_size=obs.shape[:1], device=obs.device)
                return module(td).get(action_key)

            self.fallback_module = module
        self.scored = scored
        self.guard = ReliabilityGuard(scored.monitor, fallback, threshold, tap=scored.tap, kind=kind, **guard_kwargs)
        self.action_key, self.observation_key, self.is_init_key = action_key, observation_key, is_init_key
        self.in_keys = list(scored.in_keys)
        self.out_keys = [*scored.out_keys, (GUARD, "fallback")]

    def calibrate(self, observations: torch.Tensor, accept: float = 0.95) -> float:
        """Set the threshold from trained observations (see :func:`reliability_wrapper.calibrate`)."""
        return self.guard.calibrate(observations, accept)

    def reset(self, rows: Any = None) -> None:
        """Forget the hysteresis state (all envs, or ``rows``)."""
        self.guard.reset(rows)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Score, decide and write the guarded action.

        :param tensordict: input with the policy's ``in_keys``; any batch shape.
        :return: the same TensorDict with the guarded action and ``("guard", "fallback")``.
        """
        shape = tensordict.batch_size
        flat = self.scored(tensordict.reshape(-1))
        values = flat.get(nested_key(self.guard.kind, self.guard.tap))
        is_init = flat.get(self.is_init_key, None)
        if is_init is not None and not self.guard.stateless:
            started = torch.as_tensor(is_init, dtype=torch.bool).reshape(flat.shape[0], -1).any(1)
            if bool(started.any()):
                self.guard.reset(started.nonzero().reshape(-1).cpu())
        action, fallback = self.guard.decide_and_apply(flat.get(self.observation_key), flat.get(self.action_key), values)
        flat.set(self.action_key, action)
        flat.set((GUARD, "fallback"), fallback)
        tensordict.update(flat.reshape(shape) if len(shape) != 1 else flat)
        return tensordict


GUARD = "guard"
__all__ += ["ReliabilityGuardModule"]
