"""What the point-mass DQN benchmarks share: the agent's config, a trained agent with its
reliability monitors, and the scored greedy policy.

The trainers that build such agents (SB3 and TorchRL) are in :mod:`dqn_trainers`; the
config-to-CLI path and the independent jobs of every benchmark in :mod:`jobs`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from reliability_wrapper import ReliabilityMonitor
from reliability_wrapper.pointmass import RolloutResult

from jobs import check_ranges

SamplerFn = Callable[[int, torch.Generator], torch.Tensor]


@dataclass
class AgentConfig:
    """The DQN and its estimators (Table 1 of the paper where it says)."""

    framework: str = "sb3"
    """sb3 (stable-baselines3 DQN) or torchrl (Collector + DQNLoss + replay buffer)"""
    full_steps: int = 60_000
    """most environment steps of the full-ring model (it stops once its training starts are solved)"""
    quadrant_steps: int = 60_000
    """most environment steps of each quadrant model (Eq. 19), with the same early stop"""
    n_envs: int = 8
    """batched env copies; one DQN gradient step per batched step"""
    learning_starts: int = 2_000
    """environment steps before the DQN and the estimators start learning"""
    buffer_size: int = 200_000
    """replay buffer size"""
    batch_size: int = 1024
    """DQN batch (Table 1)"""
    learning_rate: float = 1e-3
    """DQN Adam learning rate (Table 1)"""
    tau: float = 0.01
    """soft target update (Table 1)"""
    l1: float = 1e-4
    """L1 regularisation of the DQN's weights (Table 1)"""
    gamma: float = 0.99
    """discount"""
    exploration_fraction: float = 0.3
    """fraction of training over which epsilon decays"""
    exploration_final_eps: float = 0.05
    """final epsilon"""
    net_arch: tuple[int, ...] = (64, 64)
    """Q-network hidden sizes (ReLU; the paper does not state them)"""
    estimator_every: int = 8
    """batched env steps between two estimator updates (about 600 updates for the full model)"""
    estimator_batch: int = 1024
    """observations per estimator update (Table 1's batch)"""
    check_every: int = 2_500
    """environment steps between two checks of the goal ratio from 64 training starts"""
    stop_goal_ratio: float = 0.98
    """stop the DQN at the first check where this fraction reaches the goal (0: never stop early);
    otherwise keep the weights of the best check, as SB3's EvalCallback keeps its best model"""
    final_estimator_updates: int = 300
    """estimator updates on the final (kept) DQN's features, from its replay buffer"""
    refit_estimators: bool = False
    """fit the estimators to the final (kept) DQN only, from a fresh start
    (``ReliabilityCallback.refit``), instead of training them beside the DQN and continuing"""
    refit_source: str = "buffer"
    """what a refit learns from: ``buffer`` (the final replay buffer: every state the DQN
    experienced, early exploration included) or ``rollouts`` (the kept policy's own states:
    ``collect_policy_states`` in its training env, ``refit_rollout_steps`` observations with
    ``refit_rollout_eps`` random actions; sb3 only)"""
    refit_rollout_steps: int = 16_384
    """observations collected from the kept policy's roll-outs when ``refit_source`` is ``rollouts``"""
    refit_rollout_eps: float = 0.1
    """random-action probability in those roll-outs (a wider cover of the policy's paths)"""


@dataclass
class TrainedAgent:
    """A trained Q-network with its monitors (one per sampler; the first has RND too)."""

    monitors: dict[str, ReliabilityMonitor]
    untrained: RolloutResult
    stats: dict[str, float] = field(default_factory=dict)
    model: Any = None
    new_monitor: Callable[[SamplerFn, int], ReliabilityMonitor] | None = None
    """a fresh monitor (reliability only, untrained) on the same policy: ``new_monitor(sampler, seed)``"""


class AdamL1(torch.optim.Adam):
    """Adam on the loss plus ``l1 * sum |theta|`` (Table 1's L1 regularisation, sub-gradient sign)."""

    def __init__(self, params: Any, l1: float = 1e-4, **kwargs: Any) -> None:
        super().__init__(params, **kwargs)
        self.l1 = float(l1)

    @torch.no_grad()
    def step(self, closure: Any = None) -> Any:
        if self.l1:
            for group in self.param_groups:
                for p in group["params"]:
                    if p.grad is not None:
                        p.grad.add_(p.sign(), alpha=self.l1)
        return super().step(closure)


def set_tail_quantile(mon: ReliabilityMonitor, quantile: float) -> None:
    """Make every reliability estimator's far-state ``tail`` the running ``quantile`` of ``m`` (a study knob).

    Only the quantile the running statistics track changes (``RunningStandardizer.quantile``);
    the networks, the loss and the factor's formula stay the library's. Call it before training.
    """
    if not 0 < quantile <= 1:
        raise ValueError(f"tail quantile must be in (0, 1], got {quantile}")
    for est in mon.reliability.values():
        if getattr(est, "standardizer", None) is not None:
            est.standardizer.quantile = float(quantile)


REFIT_SOURCES = ("buffer", "rollouts")


def check_refit(cfg: AgentConfig) -> None:
    """Refuse a refit source the config's trainer cannot give (one message for every benchmark)."""
    if cfg.refit_source not in REFIT_SOURCES:
        raise ValueError(f"refit_source must be one of {REFIT_SOURCES}, got {cfg.refit_source!r}")
    if cfg.refit_estimators and cfg.refit_source == "rollouts" and cfg.framework != "sb3":
        raise ValueError(f"refit_source='rollouts' needs framework='sb3' (got {cfg.framework!r}); use refit_source='buffer'")
    if cfg.refit_source == "rollouts" and (cfg.refit_rollout_steps <= 0 or not 0.0 <= cfg.refit_rollout_eps <= 1.0):
        raise ValueError(f"refit_rollout_steps must be > 0 and refit_rollout_eps in [0, 1], got "
                         f"{cfg.refit_rollout_steps} and {cfg.refit_rollout_eps}")


AGENT_RANGES: dict[str, tuple[float | None, float | None]] = {
    "full_steps": (0, None), "quadrant_steps": (0, None), "n_envs": (1, None), "learning_starts": (0, None),
    "buffer_size": (1, None), "batch_size": (1, None), "l1": (0, None), "gamma": (0, 1),
    "exploration_fraction": (0, 1), "exploration_final_eps": (0, 1), "estimator_every": (1, None),
    "estimator_batch": (1, None), "check_every": (1, None), "stop_goal_ratio": (0, 1), "final_estimator_updates": (0, None),
}
"""Inclusive ``(low, high)`` of every numeric :class:`AgentConfig` field (``None``: unbounded)."""


def check_agent(cfg: AgentConfig) -> None:
    """Refuse an agent config the trainers cannot run (ranges, Adam's rate, the network); see also :func:`check_refit`.

    :raises ValueError: naming the flag and the value.
    """
    check_ranges(cfg, AGENT_RANGES)
    if not cfg.learning_rate > 0 or not 0 < cfg.tau <= 1:
        raise ValueError(f"--learning-rate must be > 0 and --tau in (0, 1], got {cfg.learning_rate} and {cfg.tau}")
    if not cfg.net_arch or any(int(h) < 1 for h in cfg.net_arch):
        raise ValueError(f"--net-arch needs at least one hidden size, each >= 1, got {tuple(cfg.net_arch)}")


def q_values(output: Any) -> torch.Tensor:
    """Q-values from a monitor's output: SB3 gives the tensor, TorchRL a TensorDict."""
    return output if isinstance(output, torch.Tensor) else output["action_value"]


def scored_policy(main: ReliabilityMonitor, extra: dict[str, ReliabilityMonitor] | None = None):
    """Greedy actions of a monitored Q-network, with every score of every monitor."""

    def act(obs: np.ndarray):
        x = torch.as_tensor(obs)
        out = main.score(x)
        q = q_values(out.output)
        scores = {k: v.numpy() for k, v in out.flat().items()}
        for name, mon in (extra or {}).items():
            scores.update({f"sampler_{name}/{k}": v.numpy() for k, v in mon.score(x).flat().items()})
        return q.argmax(-1).numpy(), scores

    return act
