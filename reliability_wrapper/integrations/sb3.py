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
    from stable_baselines3.common.buffers import ReplayBuffer, RolloutBuffer
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError as exc:  # pragma: no cover - exercised only without SB3
    raise ImportError(
        "reliability_wrapper.integrations.sb3 needs stable-baselines3: pip install 'reliability-wrapper[sb3]'"
    ) from exc

from ..checkpoint import load_checkpoint, read_manifest, save_checkpoint
from ..monitor import ReliabilityMonitor
from ..samplers import Sampler, ShellSampler
from ..types import SamplerLike
from ..taps import TapSpec, as_spec, input_of, output_of

__all__ = [
    "ReliabilityCallback",
    "ReliableModel",
    "default_sampler",
    "discover_taps",
    "load_monitor",
    "make_monitor",
    "monitor_path",
    "policy_forward",
    "save_monitor",
]

SUFFIX = ".reliability.safetensors"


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

    :param monitor: the monitor built on this agent (see :func:`make_monitor`).
    :param train_freq: timesteps between updates. The defaults (64 and batch 256) train 781
        updates over a 50,000-step run and keep ``learn()`` within the overheads measured by
        ``benchmarks/sb3_callback_overhead.py`` (``docs/performance.md``).
    :param batch_size: observations per update (the paper: 1024; 256 by default, see above).
    :param gradient_steps: updates each time.
    :param learning_starts: no updates before this many timesteps.
    :param verbose: SB3 verbosity.
    """

    def __init__(
        self,
        monitor: ReliabilityMonitor,
        train_freq: int = 64,
        batch_size: int = 256,
        gradient_steps: int = 1,
        learning_starts: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        for name, value in (("train_freq", train_freq), ("batch_size", batch_size), ("gradient_steps", gradient_steps)):
            if not (isinstance(value, int) and value > 0):
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if learning_starts < 0:
            raise ValueError(f"learning_starts must be >= 0, got {learning_starts}")
        self.monitor = monitor
        self.train_freq, self.batch_size = train_freq, batch_size
        self.gradient_steps, self.learning_starts = gradient_steps, learning_starts
        self.rng = np.random.default_rng([monitor.seed, 0x5B3])
        self.updates = 0
        self.last_logs: dict[str, float] = {}
        self._pending = 0
        self._due = 0  # updates owed so far: (num_timesteps - learning_starts) // train_freq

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
        """``batch_size`` buffer observations as the policy's tensor, or ``None`` if the buffer is empty."""
        obs, filled = self._buffer()
        if filled == 0:
            return None
        rows = self.rng.integers(0, filled, size=self.batch_size)
        envs = self.rng.integers(0, obs.shape[1], size=self.batch_size)
        return self.model.policy.obs_to_tensor(obs[rows, envs])[0]

    def _on_step(self) -> bool:
        if self.num_timesteps < self.learning_starts:
            return True
        due = (self.num_timesteps - self.learning_starts) // self.train_freq
        if due > self._due:
            self._pending += (due - self._due) * self.gradient_steps
            self._due = due
        while self._pending > 0:
            batch = self.sample()
            if batch is None:
                break
            self.last_logs = self.monitor.update(batch)
            self.updates += 1
            self._pending -= 1
            for key, value in self.last_logs.items():
                self.logger.record_mean(key, value)
        return True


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
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None, dict[str, dict[str, np.ndarray]]]:
        """``model.predict`` plus scores: the action is bit-identical to the unwrapped agent's.

        The taps capture inside ``model.predict``'s own forward pass. DQN with
        ``deterministic=False`` may act at random without running the network; it then gets
        one extra monitor pass (SB3 draws its epsilon from numpy's global stream as usual).

        :param observation: one observation or a VecEnv batch ``(n_envs, *obs_shape)``.
        :param state: recurrent state, passed through.
        :param episode_start: passed through.
        :param deterministic: passed through.
        :return: ``(action, state, info)`` with ``info["reliability"][tap]`` (higher = more
            trustworthy) and ``info["rnd"][tap]`` (RND, higher = less known), each
            ``(n_envs,)`` for a batch and a 0-d array for a single observation.
        """
        obs_tensor, vectorized = self.model.policy.obs_to_tensor(observation)
        if isinstance(self.model, DQN) and not deterministic:
            action, state = self.model.predict(observation, state, episode_start, deterministic)
            scores = self.monitor.score(obs_tensor)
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
        zip_path = _zip(path)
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
        zip_path = _zip(path)
        model = algo.load(zip_path, env=env, **load_kwargs)
        side = monitor_path(zip_path)
        config = read_manifest(side)["config"]
        monitor = make_monitor(
            model,
            sampler,
            taps=taps(model) if taps is not None else None,
            rnd=bool(config["rnd"]),
            estimator_kwargs=_kwargs(config["reliability"]),
            rnd_kwargs=_kwargs(config["rnd"]) if config["rnd"] else None,
            seed=int(config["seed"]),
        )
        load_monitor(zip_path, monitor)
        return cls(model, monitor=monitor)


def _kwargs(per_tap: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    first = dict(next(iter(per_tap.values())))
    return {k: v for k, v in first.items() if k not in ("in_features", "seed", "custom_network")}


def _zip(path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    return path if path.suffix == ".zip" else path.with_name(path.name + ".zip")


def monitor_path(model_path: str | os.PathLike[str]) -> Path:
    """``agent.zip`` (or ``agent``) -> ``agent.reliability.safetensors``, beside the SB3 zip."""
    zip_path = _zip(model_path)
    return zip_path.with_name(zip_path.name[: -len(".zip")] + SUFFIX)


def save_monitor(monitor: ReliabilityMonitor, model_path: str | os.PathLike[str]) -> Path:
    """Save the monitor's estimators beside the SB3 zip ``model_path``.

    :return: the checkpoint path.
    """
    return save_checkpoint(monitor, monitor_path(model_path))


def load_monitor(model_path: str | os.PathLike[str], into: ReliabilityMonitor) -> ReliabilityMonitor:
    """Load the estimators saved beside the SB3 zip ``model_path`` into ``into`` (hashes verified)."""
    loaded = load_checkpoint(monitor_path(model_path), into=into)
    assert isinstance(loaded, ReliabilityMonitor)
    return loaded
