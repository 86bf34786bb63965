"""stable-baselines3 adapter: taps per algorithm, a training callback, a predicting wrapper, save/load.

Reliability is **higher = more trustworthy**, in ``[0, 1]``; RND uncertainty is
**higher = less known**. Nothing here changes the agent: the estimators live in a
:class:`~reliability_wrapper.ReliabilityMonitor` beside the model (never inside
``model.policy``, which would break ``DQN.load``), the callback reads the agent's
buffer with its own ``numpy.random.Generator`` (never numpy's or torch's global
stream), and the taps capture only inside the monitor's own passes and
:meth:`ReliableModel.predict`, not on SB3's training mini-batches or target networks.

Typical use::

    model = DQN("MlpPolicy", env)
    reliable = ReliableModel(model, sampler)            # taps found for DQN
    model.learn(10_000, callback=reliable.callback())   # estimators train alongside
    action, _, info = reliable.predict(obs)             # info["reliability"]["both"]
    reliable.save("agent")                              # agent.zip + agent.reliability.safetensors
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

try:
    from stable_baselines3 import A2C, DQN, PPO, SAC, TD3
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.utils import is_vectorized_observation
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover - exercised only without SB3
    raise ImportError(
        "reliability_wrapper.integrations.sb3 needs stable-baselines3: pip install 'reliability-wrapper[sb3]'"
    ) from exc

from .._validation import ReliabilityInputError
from ._sb3_callback import ReliabilityCallback
from ._sb3_guard import GuardedModel
from ._sb3_rollout import collect_policy_states, policy_batch
from ..checkpoint import CheckpointError
from ._sb3_sidecar import SUFFIX, load_monitor, monitor_path, monitor_settings, save_monitor, zip_path_of
from ..monitor import ReliabilityMonitor
from ..samplers import Sampler, ShellSampler
from ..types import SamplerLike
from ..taps import TapSpec, as_spec, input_of, output_of

__all__ = [
    "GuardedModel",
    "IndexSampler",
    "ReliabilityCallback",
    "ReliableModel",
    "collect_policy_states",
    "default_sampler",
    "discover_taps",
    "load_monitor",
    "make_monitor",
    "monitor_path",
    "policy_actions",
    "policy_forward",
    "save_monitor",
]

def _last_linear(module: nn.Module, what: str) -> nn.Linear:
    linears = [m for m in module.modules() if isinstance(m, nn.Linear)]
    if not linears:
        raise ValueError(f"{what} has no nn.Linear layer; pass features=<module> to choose the feature tap")
    return linears[-1]


def discover_taps(
    model: BaseAlgorithm,
    features: nn.Module | TapSpec | None = None,
    input: nn.Module | TapSpec | None = None,  # noqa: A002 - mirrors the tap name
) -> dict[str, TapSpec]:
    """The ``"input"`` and ``"features"`` taps of an SB3 agent.

    ``"input"`` is the input of the (actor's) features extractor, i.e. the observation after
    SB3's ``preprocess_obs``, the same tensor in :meth:`ReliableModel.predict` and in training.
    ``"features"`` is, per algorithm: DQN the output of ``q_net``'s last hidden layer (the input
    of its last ``Linear``; never ``q_net_target``), PPO/A2C the policy latent
    (``mlp_extractor.policy_net``), SAC the actor latent (``actor.latent_pi``), TD3 the actor
    latent (the input of ``actor.mu``'s last ``Linear``).

    :param model: a DQN, PPO, A2C, SAC or TD3 agent (or subclass); other agents need both overrides.
    :param features: override of the feature tap (a module means its output).
    :param input: override of the input tap (a module means its output).
    :return: ``{"input": TapSpec, "features": TapSpec}``.
    :raises TypeError: for an algorithm without a default when an override is missing.
    """
    policy = model.policy
    default_in: nn.Module | None
    if isinstance(model, DQN):
        default_in, default_feat = policy.q_net.features_extractor, input_of(_last_linear(policy.q_net.q_net, "q_net"))
    elif isinstance(model, (PPO, A2C)):
        default_in, default_feat = policy.pi_features_extractor, output_of(policy.mlp_extractor.policy_net)
    elif isinstance(model, SAC):
        default_in, default_feat = policy.actor.features_extractor, output_of(policy.actor.latent_pi)
    elif isinstance(model, TD3):
        default_in, default_feat = policy.actor.features_extractor, input_of(_last_linear(policy.actor.mu, "actor.mu"))
    else:
        default_in = default_feat = None
        if input is None or features is None:
            raise TypeError(
                f"no default taps for {type(model).__name__}; pass input=<module> and features=<module> "
                "(e.g. input=input_of(model.policy.features_extractor))"
            )
    return {
        "input": as_spec(input) if input is not None else input_of(default_in),
        "features": as_spec(features) if features is not None else default_feat,
    }


def policy_forward(model: BaseAlgorithm) -> Callable[[torch.Tensor], torch.Tensor]:
    """How the monitor runs the agent on a tensor batch: DQN gives Q-values, others the deterministic action.

    :param model: the SB3 agent.
    :return: ``forward(obs_tensor) -> tensor``.
    """
    policy = model.policy
    if isinstance(model, DQN):
        return policy.q_net
    return lambda obs: policy._predict(obs, deterministic=True)


def policy_actions(model: BaseAlgorithm) -> Callable[[torch.Tensor], torch.Tensor]:
    """How the monitor's output (:func:`policy_forward`) becomes the action ``model.predict`` returns.

    DQN: the argmax of the Q-values. Others: the deterministic action, mapped into a ``Box``
    action space as SB3's ``predict`` maps it (unscaled from ``[-1, 1]`` for squashing
    policies such as SAC and TD3, clipped to the bounds otherwise); discrete actions as they are.
    The :class:`~reliability_wrapper.ReliabilityGuard` and
    :class:`~reliability_wrapper.ReliabilitySwitch` act with it (``monitor.act``).

    :param model: the SB3 agent.
    :return: ``act(output) -> (batch, *action_shape)`` actions.
    """
    if isinstance(model, DQN):
        return lambda q: q.argmax(dim=-1)
    space, policy = model.action_space, model.policy
    if not isinstance(space, spaces.Box):
        return lambda actions: actions
    low = torch.as_tensor(space.low, dtype=torch.float32)
    high = torch.as_tensor(space.high, dtype=torch.float32)

    def act(actions: torch.Tensor) -> torch.Tensor:
        lo, hi = low.to(actions.device, actions.dtype), high.to(actions.device, actions.dtype)
        actions = actions.reshape(-1, *space.shape)
        if policy.squash_output:
            return lo + 0.5 * (actions + 1.0) * (hi - lo)
        return torch.clamp(actions, lo, hi)

    return act


class IndexSampler:
    """Uniform draws of valid ``Discrete`` / ``MultiDiscrete`` observations, as floats.

    SB3 one-hot encodes such observations, so only the valid indices are observations at
    all; a continuous sampler would hand the policy negative or fractional "indices".

    :param nvec: the number of values per component (``()``-shaped for ``Discrete``).
    :param start: the first value per component.
    """

    def __init__(self, nvec: Any, start: Any = 0) -> None:
        self.nvec = torch.as_tensor(np.asarray(nvec), dtype=torch.float64)
        self.start = torch.as_tensor(np.asarray(start), dtype=torch.float64).expand_as(self.nvec)

    def __call__(self, n: int, generator: torch.Generator) -> torch.Tensor:
        u = torch.rand((n, *self.nvec.shape), generator=generator, dtype=torch.float64)
        return (self.start + torch.floor(u * self.nvec).clamp_max(self.nvec - 1)).to(torch.float32)

    def __repr__(self) -> str:
        return f"IndexSampler(nvec={self.nvec.tolist()})"


def _check_space(model: BaseAlgorithm) -> None:
    space = model.observation_space
    if isinstance(space, (spaces.Dict, spaces.Tuple)):
        raise TypeError(
            f"{type(space).__name__} observation spaces are not supported (the monitor scores one observation "
            "tensor per state); flatten them first, e.g. gymnasium.wrappers.FlattenObservation around the env, "
            "and train the agent with MlpPolicy"
        )


def default_sampler(model: BaseAlgorithm) -> Sampler:
    """Irrelevant states at every scale around the trained observations (:class:`ShellSampler`).

    Works on unbounded Boxes (CartPole, MuJoCo) and on boxes far wider than the data: the
    sampler follows the observations the monitor is trained on; the space's bounds only
    place its draws before the first update. ``Discrete`` and ``MultiDiscrete`` observations
    get uniform draws of valid values (:class:`IndexSampler`).

    :raises TypeError: for a ``Dict`` or ``Tuple`` observation space (flatten it first).
    :raises ValueError: for another space without a shape: pass ``sampler=``.
    """
    _check_space(model)
    space = model.observation_space
    if isinstance(space, spaces.Discrete):
        return IndexSampler(int(space.n), int(space.start))  # type: ignore[return-value]
    if isinstance(space, spaces.MultiDiscrete):
        return IndexSampler(space.nvec, getattr(space, "start", 0))  # type: ignore[return-value]
    try:
        return ShellSampler.from_space(space)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"cannot build a default sampler from {space}: {exc}; "
            "pass sampler=ShellSampler(shape) or another (n, generator) -> observations callable"
        ) from exc


def make_monitor(
    model: BaseAlgorithm,
    sampler: SamplerLike | None = None,
    *,
    taps: Mapping[str, nn.Module | TapSpec] | None = None,
    rnd: bool = True,
    estimator_kwargs: Mapping[str, Any] | None = None,
    rnd_kwargs: Mapping[str, Any] | None = None,
    seed: int = 0,
) -> ReliabilityMonitor:
    """A monitor on an SB3 agent, built without consuming numpy's or torch's global random stream.

    :param model: the SB3 agent.
    :param sampler: irrelevant-state sampler; default :func:`default_sampler`.
    :param taps: replaces :func:`discover_taps` entirely.
    :param rnd: also train the RND baseline on every tap.
    :param estimator_kwargs: keyword arguments of every ``ReliabilityEstimator``.
    :param rnd_kwargs: keyword arguments of every ``RNDEstimator``.
    :param seed: the monitor's seed (estimators, sampler and buffer-index generators).
    :return: the monitor (hooks attached to ``model.policy``).
    """
    if not isinstance(model, BaseAlgorithm):
        raise TypeError(f"expected a stable-baselines3 agent, got {type(model).__name__}")
    _check_space(model)
    return ReliabilityMonitor(
        model.policy,
        sampler if sampler is not None else default_sampler(model),
        taps if taps is not None else discover_taps(model),
        forward=policy_forward(model),
        act=policy_actions(model),
        rnd=rnd,
        estimator_kwargs=estimator_kwargs,
        rnd_kwargs=rnd_kwargs,
        seed=seed,
    )


class ReliableModel:
    """An SB3 agent plus its monitor: predict with reliability, train, save and load side by side.

    :param model: the SB3 agent (unchanged; ``model.save`` files stay loadable by ``DQN.load``).
    :param sampler: irrelevant-state sampler (default :func:`default_sampler`); ignored with ``monitor=``.
    :param monitor: an existing monitor on ``model.policy`` (default :func:`make_monitor`).
    :param monitor_kwargs: more keyword arguments of :func:`make_monitor`.
    """

    def __init__(
        self,
        model: BaseAlgorithm,
        sampler: SamplerLike | None = None,
        *,
        monitor: ReliabilityMonitor | None = None,
        **monitor_kwargs: Any,
    ) -> None:
        self.model = model
        self.monitor = monitor if monitor is not None else make_monitor(model, sampler, **monitor_kwargs)
        if self.monitor.policy is not model.policy:
            raise ValueError("monitor.policy is not model.policy; build the monitor on this model")

    def callback(self, **kwargs: Any) -> ReliabilityCallback:
        """A :class:`ReliabilityCallback` for ``model.learn(callback=...)``; kwargs as its own."""
        return ReliabilityCallback(self.monitor, **kwargs)

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None, dict[str, dict[str, np.ndarray]]]:
        """``model.predict`` plus scores, with SB3's signature and defaults.

        ``model.predict`` runs exactly once, with the same arguments, so the action is the
        one the unwrapped agent returns from the same random state (bit-identical when
        ``deterministic=True``; with ``False`` it draws from torch's and numpy's global
        streams exactly as SB3 does). The taps capture inside that forward pass. DQN with
        ``deterministic=False`` may act at random without running the network; it then gets
        one extra monitor pass, which draws nothing. Observations are checked before
        ``model.predict`` runs, so NaN or inf gets this library's error for every algorithm.

        :param observation: one observation or a VecEnv batch ``(n_envs, *obs_shape)``.
        :param state: recurrent state, passed through.
        :param episode_start: passed through.
        :param deterministic: passed through (SB3's default, ``False``).
        :return: ``(action, state, info)`` with ``info["reliability"][tap]`` (higher = more
            trustworthy) and ``info["rnd"][tap]`` (RND, higher = less known), each
            ``(n_envs,)`` for a batch and a 0-d array for a single observation.
        """
        space = self.model.observation_space
        if isinstance(observation, np.ndarray) and observation.dtype.kind == "f" and isinstance(space, spaces.Box) and space.dtype.kind == "f":
            # a float Box: what obs_to_tensor would tell, without converting twice (model.predict converts)
            obs_tensor, vectorized = None, is_vectorized_observation(observation, space)
            finite = bool(np.isfinite(observation).all())
        else:
            obs_tensor, vectorized = self.model.policy.obs_to_tensor(observation)
            finite = not (isinstance(obs_tensor, torch.Tensor) and obs_tensor.is_floating_point() and not bool(torch.isfinite(obs_tensor).all()))
        if not finite:
            obs_tensor = self.model.policy.obs_to_tensor(observation)[0]
            bad = int((~torch.isfinite(obs_tensor.reshape(len(obs_tensor), -1)).all(1)).sum())
            raise ReliabilityInputError(
                f"observation: {bad} of {len(obs_tensor)} rows contain NaN or inf; the agent's action and its "
                "reliability are undefined there"
            )
        if isinstance(self.model, DQN) and not deterministic:
            action, state = self.model.predict(observation, state, episode_start, deterministic)
            scores = self.monitor.score(policy_batch(self.model, observation))
        else:
            with self.monitor.capture() as feats:
                action, state = self.model.predict(observation, state, episode_start, deterministic)
            scores = self.monitor.score_features(feats)

        def out(values: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
            return {k: (v.cpu().numpy() if vectorized else v.cpu().numpy().reshape(())) for k, v in values.items()}

        return action, state, {"reliability": out(scores.reliability), "rnd": out(scores.rnd)}

    def save(self, path: str | os.PathLike[str]) -> tuple[Path, Path]:
        """Write ``<path>.zip`` (plain ``model.save``) and ``<path>.reliability.safetensors``.

        :return: the two paths.
        """
        zip_path = zip_path_of(path)
        self.model.save(zip_path)
        return zip_path, save_monitor(self.monitor, zip_path)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        algo: type[BaseAlgorithm],
        sampler: SamplerLike | None = None,
        *,
        taps: Callable[[BaseAlgorithm], Mapping[str, nn.Module | TapSpec]] | None = None,
        env: Any = None,
        **load_kwargs: Any,
    ) -> ReliableModel:
        """Load ``algo.load(path)`` and its estimators from the checkpoint beside it.

        The estimators' sizes and hyper-parameters come from the checkpoint's manifest.

        :param path: the path given to :meth:`save` (with or without ``.zip``).
        :param algo: the SB3 class, e.g. ``DQN``.
        :param sampler: irrelevant-state sampler for further training (not stored in the checkpoint).
        :param taps: ``taps(model) -> {name: module}`` if the monitor was built with custom taps.
        :param env: passed to ``algo.load``.
        :param load_kwargs: more keyword arguments of ``algo.load``.
        :return: the agent and its monitor, with the saved estimator weights and optimiser state.
        """
        zip_path = zip_path_of(path)
        if not zip_path.is_file():
            raise FileNotFoundError(f"{zip_path}: no such file (ReliableModel.save writes <path>.zip and <path>{SUFFIX})")
        model = algo.load(zip_path, env=env, **load_kwargs)
        settings = monitor_settings(zip_path, model.policy)
        monitor = make_monitor(model, sampler, taps=taps(model) if taps is not None else None, **settings)
        try:
            load_monitor(zip_path, monitor)
        except CheckpointError as exc:
            monitor.detach()
            if taps is None and "taps" in str(exc):
                raise CheckpointError(
                    f"{exc}; a monitor saved with custom taps loads with taps=lambda model: {{name: module, ...}}"
                ) from exc
            raise
        except BaseException:
            monitor.detach()
            raise
        return cls(model, monitor=monitor)
