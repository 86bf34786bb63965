"""The agents of ``far_ood.py``, each trained once per seed with its estimators off.

Each trainer returns a :class:`Trained`: the frozen agent, the observations it learnt from
(its trained states), and how to build a monitor on it. Budgets are small on purpose
(the point is where reliability is trained, not how well the agents act), scaled by
``steps_scale``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from common import AgentConfig
from dqn_trainers import train_sb3, train_torchrl
from reliability_wrapper import ReliabilityMonitor
from reliability_wrapper.pointmass import OBS_DIM, ConsistentStateSampler, ring_starts, rollout

#: The point-mass DQN's budget: at most this many steps, stopping once the training starts are solved.
DQN_STEPS = 30_000
STEPS = {"ppo_cartpole": 30_000, "ppo_pendulum": 30_000, "sac_pendulum": 4_000}


@dataclass
class Trained:
    """A trained agent: its trained states and a monitor factory.

    :ivar obs: trained observations, ``(N, d)`` float32.
    :ivar build: ``build(sampler, estimator_kwargs, seed) -> ReliabilityMonitor`` on the frozen policy.
    :ivar default_sampler: ``() -> sampler``, a fresh default irrelevant sampler for this agent.
    :ivar pointmass: whether the agent acts on the point-mass task (adds its far kinds).
    :ivar observation_space: the gymnasium space, if any (for a box sampler).
    """

    obs: np.ndarray
    build: Callable[[Any, dict[str, Any], int], ReliabilityMonitor]
    default_sampler: Callable[[], Any]
    pointmass: bool
    observation_space: Any = None
    stats: dict[str, float] = field(default_factory=dict)

    def monitor(self, sampler: Any, estimator_kwargs: dict[str, Any], seed: int) -> ReliabilityMonitor:
        return self.build(sampler, estimator_kwargs, seed)

    def sampler(self) -> Any:
        return self.default_sampler()


_OFF = {"estimator_every": 10**9, "final_estimator_updates": 0}  # the DQN only; its estimators are not used


def _pointmass_config(steps_scale: float) -> AgentConfig:
    steps = max(500, int(DQN_STEPS * steps_scale))
    return dataclasses.replace(AgentConfig(), full_steps=steps, learning_starts=min(2_000, steps // 2), **_OFF)


def dqn_pointmass(steps_scale: float, seed: int) -> Trained:
    """SB3 DQN on the point mass (``dqn_trainers.train_sb3``); trained states: its replay buffer."""
    from reliability_wrapper.integrations.sb3 import make_monitor

    agent = train_sb3(_pointmass_config(steps_scale), seed, None, {"consistent": ConsistentStateSampler()})
    for mon in agent.monitors.values():
        mon.detach()
    buf = agent.model.replay_buffer
    obs = buf.observations[: buf.buffer_size if buf.full else buf.pos].reshape(-1, OBS_DIM).astype(np.float32)
    model = agent.model
    return Trained(
        obs,
        lambda sampler, kw, s: make_monitor(model, sampler, estimator_kwargs=kw, seed=s),
        ConsistentStateSampler,
        True,
        model.observation_space,
        agent.stats,
    )


def torchrl_dqn_pointmass(steps_scale: float, seed: int) -> Trained:
    """TorchRL DQN on the point mass (``dqn_trainers.train_torchrl``).

    Trained states: 10%-greedy roll-outs of the trained Q-network from 256 training starts
    (the trainer keeps its replay buffer to itself).
    """
    from tensordict import TensorDict

    from reliability_wrapper.integrations.torchrl import make_monitor

    agent = train_torchrl(_pointmass_config(steps_scale), seed, None, {"consistent": ConsistentStateSampler()})
    for mon in agent.monitors.values():
        mon.detach()
    actor = agent.model
    rng = np.random.default_rng([seed, 3])
    seen: list[np.ndarray] = []

    def act(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        seen.append(np.asarray(obs, dtype=np.float32))
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32)
            q = actor(TensorDict({"observation": x}, batch_size=[len(x)]))["action_value"]
        greedy = q.argmax(-1).numpy()
        explore = rng.random(len(greedy)) < 0.1
        return np.where(explore, rng.integers(0, q.shape[-1], len(greedy)), greedy), {}

    rollout(act, ring_starts(256, rng), terminate_outside=True, record_trajectories=False)
    return Trained(
        np.concatenate(seen),
        lambda sampler, kw, s: make_monitor(actor, sampler, estimator_kwargs=kw, seed=s),
        ConsistentStateSampler,
        True,
        None,
        agent.stats,
    )


class _Observations:
    """SB3 callback keeping every observation the agent learns from (rollout buffers, or the replay buffer)."""

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        from stable_baselines3.common.callbacks import BaseCallback

        class Keep(BaseCallback):
            def __init__(self) -> None:
                super().__init__()
                self.chunks: list[np.ndarray] = []

            def _on_step(self) -> bool:
                return True

            def _on_rollout_end(self) -> None:
                buf = getattr(self.model, "rollout_buffer", None)
                if buf is not None:
                    self.chunks.append(buf.observations.reshape(-1, buf.observations.shape[-1]).copy())

            def observations(self) -> np.ndarray:
                buf = getattr(self.model, "replay_buffer", None)
                if buf is not None:
                    obs = buf.observations[: buf.buffer_size if buf.full else buf.pos]
                    return obs.reshape(-1, obs.shape[-1]).astype(np.float32)
                return np.concatenate(self.chunks).astype(np.float32)

        return Keep()


def _sb3(algo: str, env_id: str, steps: int, seed: int, **kwargs: Any) -> Trained:
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env

    from reliability_wrapper.integrations.sb3 import default_sampler, make_monitor

    cls = {"ppo": PPO, "sac": SAC}[algo]
    env = make_vec_env(env_id, n_envs=4 if algo == "ppo" else 1, seed=seed)
    model = cls("MlpPolicy", env, seed=seed, device="cpu", **kwargs)
    keep = _Observations()
    model.learn(steps, callback=keep)
    return Trained(
        keep.observations(),
        lambda sampler, kw, s: make_monitor(model, sampler, estimator_kwargs=kw, seed=s),
        lambda: default_sampler(model),
        False,
        model.observation_space,
        {"train/env_steps": float(model.num_timesteps)},
    )


def ppo_cartpole(steps_scale: float, seed: int) -> Trained:
    """SB3 PPO on CartPole-v1 (unbounded velocities); trained states: every rollout buffer."""
    return _sb3("ppo", "CartPole-v1", max(512, int(STEPS["ppo_cartpole"] * steps_scale)), seed, n_steps=256)


def ppo_pendulum(steps_scale: float, seed: int) -> Trained:
    """SB3 PPO on Pendulum-v1 (a bounded box); trained states: every rollout buffer."""
    return _sb3("ppo", "Pendulum-v1", max(512, int(STEPS["ppo_pendulum"] * steps_scale)), seed, n_steps=256)


def sac_pendulum(steps_scale: float, seed: int) -> Trained:
    """SB3 SAC on Pendulum-v1; trained states: its replay buffer."""
    steps = max(300, int(STEPS["sac_pendulum"] * steps_scale))
    return _sb3("sac", "Pendulum-v1", steps, seed, learning_starts=min(1000, steps // 3), policy_kwargs={"net_arch": [64, 64]})


AGENTS: dict[str, Callable[[float, int], Trained]] = {
    "dqn_pointmass": dqn_pointmass,
    "ppo_cartpole": ppo_cartpole,
    "ppo_pendulum": ppo_pendulum,
    "sac_pendulum": sac_pendulum,
    "torchrl_dqn_pointmass": torchrl_dqn_pointmass,
}
