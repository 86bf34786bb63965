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
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

try:
    from stable_baselines3 import A2C, DQN, PPO, SAC, TD3
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.buffers import ReplayBuffer, RolloutBuffer
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import is_vectorized_observation
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover - exercised only without SB3
    raise ImportError(
        "reliability_wrapper.integrations.sb3 needs stable-baselines3: pip install 'reliability-wrapper[sb3]'"
    ) from exc

from .._validation import ReliabilityInputError, ReliabilityUpdateError
from ._sb3_guard import GuardedModel
from ._sb3_rollout import collect_policy_states, states_tensor
from ._sb3_sidecar import load_monitor, monitor_path, monitor_settings, save_monitor, zip_path_of
from ..monitor import ReliabilityMonitor
from ..samplers import Sampler, ShellSampler
from ..types import SamplerLike
from ..taps import TapSpec, as_spec, input_of, output_of

__all__ = [
    "GuardedModel",
    "ReliabilityCallback",
    "ReliableModel",
    "collect_policy_states",
    "default_sampler",
    "discover_taps",
    "load_monitor",
    "make_monitor",
    "monitor_path",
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


def default_sampler(model: BaseAlgorithm) -> Sampler:
    """Irrelevant states at every scale around the trained observations (:class:`ShellSampler`).

    Works on unbounded Boxes (CartPole, MuJoCo) and on boxes far wider than the data: the
    sampler follows the observations the monitor is trained on; the space's bounds only
    place its draws before the first update.

    :raises ValueError: for a space without a shape (``Dict``, say): pass ``sampler=``.
    """
    try:
        return ShellSampler.from_space(model.observation_space)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"cannot build a default sampler from {model.observation_space}: {exc}; "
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
    return ReliabilityMonitor(
        model.policy,
        sampler if sampler is not None else default_sampler(model),
        taps if taps is not None else discover_taps(model),
        forward=policy_forward(model),
        rnd=rnd,
        estimator_kwargs=estimator_kwargs,
        rnd_kwargs=rnd_kwargs,
        seed=seed,
    )


class ReliabilityCallback(BaseCallback):
    """Train a monitor's estimators from the agent's own buffer while ``model.learn()`` runs.

    Every ``train_freq`` timesteps (counted over all envs, as ``model.num_timesteps``, so
    a run trains as often whatever its number of envs) it takes ``gradient_steps`` updates
    on ``batch_size`` observations drawn, with replacement, from the replay buffer
    (off-policy) or the current rollout buffer (on-policy). Indices come from a dedicated
    ``numpy.random.Generator`` seeded from the monitor's seed, so the agent's learning is
    unchanged. Logs ``<term>/reliability/<tap>`` and ``loss/rnd/<tap>`` (:mod:`reliability_wrapper.keys`) through SB3's logger.
    Observations are taken as the agent sees them (normalised under ``VecNormalize``). An
    update the estimators refuse (:class:`~reliability_wrapper.ReliabilityUpdateError`: the
    batch would make their weights non-finite; they are left exactly as before) is skipped,
    so the agent's ``learn()`` goes on: it is counted in ``skipped``, logged as
    ``skipped_updates``, and the first one raises a ``RuntimeWarning``.

    :param monitor: the monitor built on this agent (see :func:`make_monitor`).
    :param train_freq: timesteps between updates. The defaults (80 and batch 256) train 625
        updates over a 50,000-step run (600 or more matter for quality,
        ``docs/reliability_quality.md``) and keep ``learn()`` within the overheads measured by
        ``benchmarks/sb3_callback_overhead.py`` (``docs/performance.md``).
    :param batch_size: observations per update (the paper: 1024; 256 by default, see above).
    :param gradient_steps: updates each time.
    :param learning_starts: no updates before this many timesteps.
    :param refit_updates: at the end of ``learn()``, :meth:`refit` the estimators with this
        many updates on the final buffer (0: keep what training beside the agent gave).
    :param verbose: SB3 verbosity.
    """

    def __init__(
        self,
        monitor: ReliabilityMonitor,
        train_freq: int = 80,
        batch_size: int = 256,
        gradient_steps: int = 1,
        learning_starts: int = 0,
        refit_updates: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        for name, value in (("train_freq", train_freq), ("batch_size", batch_size), ("gradient_steps", gradient_steps)):
            if not (isinstance(value, int) and value > 0):
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if learning_starts < 0:
            raise ValueError(f"learning_starts must be >= 0, got {learning_starts}")
        if not (isinstance(refit_updates, int) and refit_updates >= 0):
            raise ValueError(f"refit_updates must be an int >= 0, got {refit_updates!r}")
        self.refit_updates = refit_updates
        self.monitor = monitor
        self.train_freq, self.batch_size = train_freq, batch_size
        self.gradient_steps, self.learning_starts = gradient_steps, learning_starts
        self.rng = np.random.default_rng([monitor.seed, 0x5B3])
        self.updates = 0
        self.skipped = 0
        self.last_logs: dict[str, float] = {}
        self._pending = 0
        self._due = 0  # updates owed so far: (num_timesteps - learning_starts) // train_freq
        self._states: torch.Tensor | None = None  # what refit(states=...) draws from instead of the buffer

    def _init_callback(self) -> None:
        if self.model.policy is not self.monitor.policy:
            raise ValueError("the monitor watches another policy; build it with make_monitor(model) on this model")

    def _buffer(self) -> tuple[np.ndarray, int]:
        """The raw ``(size, n_envs, *obs_shape)`` observation array and how many rows are filled."""
        if isinstance(getattr(self.model, "replay_buffer", None), ReplayBuffer):
            buf = self.model.replay_buffer
        elif isinstance(getattr(self.model, "rollout_buffer", None), RolloutBuffer):
            buf = self.model.rollout_buffer
            if buf.generator_ready:  # flattened by rollout_buffer.get(); refilled after reset()
                return buf.observations, 0
        else:
            raise TypeError(f"{type(self.model).__name__} has no ReplayBuffer or RolloutBuffer to learn from")
        if isinstance(buf.observations, dict):
            raise TypeError("Dict observation spaces are not supported by ReliabilityCallback; flatten them first")
        return buf.observations, buf.buffer_size if buf.full else buf.pos

    def sample(self) -> torch.Tensor | None:
        """``batch_size`` buffer observations as the policy sees them, or ``None`` if the buffer is empty.

        With ``VecNormalize`` the policy sees normalised observations: a replay buffer holds
        the raw ones (SB3 normalises them when it samples), so they are normalised here with
        the agent's current statistics (``model.get_vec_normalize_env()``); a rollout buffer
        already holds what the policy saw.
        """
        if self._states is not None:
            return self._states[torch.as_tensor(self.rng.integers(0, len(self._states), size=self.batch_size))]
        obs, filled = self._buffer()
        if filled == 0:
            return None
        rows = self.rng.integers(0, filled, size=self.batch_size)
        envs = self.rng.integers(0, obs.shape[1], size=self.batch_size)
        batch = obs[rows, envs]
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is not None and isinstance(getattr(self.model, "replay_buffer", None), ReplayBuffer):
            batch = vec_normalize.normalize_obs(batch)
        return self.model.policy.obs_to_tensor(batch)[0]

    def _on_step(self) -> bool:
        if self.num_timesteps < self.learning_starts:
            return True
        due = (self.num_timesteps - self.learning_starts) // self.train_freq
        if due > self._due:
            self._pending += (due - self._due) * self.gradient_steps
            self._due = due
        while self._pending > 0 and self._train_once():
            self._pending -= 1
        return True

    def _on_training_end(self) -> None:
        if self.refit_updates:
            self.refit(self.refit_updates)

    def _train_once(self) -> bool:
        """One update from a buffer batch; ``False`` when the buffer is empty."""
        batch = self.sample()
        if batch is None:
            return False
        logger = getattr(self.model, "_logger", None)  # an agent loaded from a zip has none until learn()
        try:
            self.last_logs = self.monitor.update(batch)
        except ReliabilityUpdateError as exc:  # refused: the estimators are exactly as before
            self.skipped += 1
            if logger is not None:
                logger.record("skipped_updates", self.skipped)
            if self.skipped == 1:
                warnings.warn(f"ReliabilityCallback skipped an update (counted in .skipped): {exc}", RuntimeWarning, stacklevel=3)
            return True
        self.updates += 1
        for key, value in self.last_logs.items() if logger is not None else ():
            logger.record_mean(key, value)
        return True

    def train(self, updates: int) -> int:
        """Take ``updates`` updates now on batches from the agent's current buffer, as during training.

        :param updates: updates to take, > 0.
        :return: the updates taken (fewer if the buffer is empty or some were refused).
        """
        if not (isinstance(updates, int) and updates > 0):
            raise ValueError(f"updates must be a positive int, got {updates!r}")
        before = self.updates
        for _ in range(updates):
            if not self._train_once():
                break
        return self.updates - before

    def refit(self, updates: int, states: Any = None) -> int:
        """Fit the estimators afresh to the policy as it is now, from the agent's buffer or from ``states``.

        Every estimator is reset to untrained
        (:meth:`~reliability_wrapper.ReliabilityMonitor.reset_estimators`), then takes
        ``updates`` updates on batches drawn as during training (:meth:`train`), from the
        agent's current buffer or, given ``states``, from those (uniformly, with replacement).
        Use it after ``learn()`` (or after restoring a best checkpoint): estimators trained
        beside a learning agent followed features that kept moving, and more updates on the
        final buffer do not always undo that (``docs/switching.md``). ``states`` fits them on
        other observations instead, e.g. the final policy's own roll-outs
        (:func:`~reliability_wrapper.integrations.sb3.collect_policy_states`), without the early
        exploration a buffer still holds (on the point-mass quadrant models that switched no
        better than the buffer: ``docs/switching.md``).

        :param updates: updates to take, > 0.
        :param states: ``(n, *obs_shape)`` observations as the policy sees them (``None``: the buffer).
        :return: the updates taken (fewer if the buffer is empty or some were refused).
        :raises ReliabilityInputError: for empty, misshapen or non-finite ``states`` (nothing is reset).
        """
        if not (isinstance(updates, int) and updates > 0):
            raise ValueError(f"updates must be a positive int, got {updates!r}")
        if states is None:
            self.monitor.reset_estimators()
            return self.train(updates)
        if getattr(self, "model", None) is None:
            raise RuntimeError("refit(states=...) needs the agent: call it after learn() or init_callback(model)")
        self._states = states_tensor(self.model, states)
        try:
            self.monitor.reset_estimators()
            return self.train(updates)
        finally:
            self._states = None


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
            scores = self.monitor.score(obs_tensor if obs_tensor is not None else self.model.policy.obs_to_tensor(observation)[0])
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
        model = algo.load(zip_path, env=env, **load_kwargs)
        settings = monitor_settings(zip_path, model.policy)
        monitor = make_monitor(model, sampler, taps=taps(model) if taps is not None else None, **settings)
        try:
            load_monitor(zip_path, monitor)
        except BaseException:
            monitor.detach()
            raise
        return cls(model, monitor=monitor)
