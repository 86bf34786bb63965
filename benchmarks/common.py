"""What the benchmarks share: the config-to-CLI path, independent jobs on worker processes, and
DQN agents on the point-mass task with their reliability monitors.

One function per framework builds the same experiment: a DQN with the paper's
hyper-parameters (Table 1: batch 1024, learning rate 1e-3, soft target update 0.01,
Adam, L1 1e-4), monitors on the Q-network's input and last hidden layer trained from
the replay buffer beside it (never touching the DQN), and a grid roll-out of the
untrained agent for the "before training" maps.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import torch

from reliability_wrapper import ReliabilityMonitor
from reliability_wrapper.pointmass import RolloutResult, grid_starts, ring_starts, rollout

C = TypeVar("C")
R = TypeVar("R")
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


def _untrained(monitors: dict[str, ReliabilityMonitor]) -> RolloutResult:
    names = list(monitors)
    return rollout(scored_policy(monitors[names[0]], {n: monitors[n] for n in names[1:]}), grid_starts())


def training_goal_ratio(q_net: Any, quadrant: int | None, seed: int, n: int = 64) -> float:
    """Greedy goal ratio from ``n`` starts of the training distribution (episodes end outside the arena).

    DQN's greedy policy swings between checkpoints on this task (measured: a quadrant model at
    0.00, 1.00, then 0.37 of the ring after 15k, 30k, 45k steps), so training stops at the first
    check that solves the training task instead of at a fixed step count.
    """

    def greedy(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return q_values(q_net(torch.as_tensor(obs))).argmax(-1).numpy()

    starts = ring_starts(n, np.random.default_rng(7_000 + seed), quadrant)
    return rollout(greedy, starts, terminate_outside=True, record_trajectories=False).goal_ratio


class KeepBest:
    """Early stop and keep-best of a DQN, one implementation for every trainer.

    Every ``check_every`` environment steps the greedy goal ratio from the training starts is
    measured (:func:`training_goal_ratio`); the weights of the best check are kept, and training
    stops at the first check that reaches ``stop_goal_ratio`` (0 disables checks and stop).

    :param q_net: the Q-network whose weights are checked and restored.
    :param quadrant: the training starts' quadrant (``None``: the full ring).
    :param seed: the run's seed (the check starts are drawn from it).
    :param cfg: the agent's config (``check_every``, ``stop_goal_ratio``).
    """

    def __init__(self, q_net: torch.nn.Module, quadrant: int | None, seed: int, cfg: AgentConfig) -> None:
        self.q_net, self.quadrant, self.seed = q_net, quadrant, seed
        self.every, self.target = max(int(cfg.check_every), 1), float(cfg.stop_goal_ratio)
        self.next_check = self.every
        self.ratio, self.best = float("nan"), -1.0
        self.best_state: dict[str, torch.Tensor] | None = None

    def step(self, env_steps: int) -> bool:
        """Check when ``env_steps`` passed the next check point; return whether to stop now."""
        if self.target <= 0 or env_steps < self.next_check:
            return False
        self.next_check = (env_steps // self.every + 1) * self.every
        self.ratio = training_goal_ratio(self.q_net, self.quadrant, self.seed)
        if self.ratio > self.best:
            self.best, self.best_state = self.ratio, copy.deepcopy(self.q_net.state_dict())
        return self.ratio >= self.target

    def restore(self) -> None:
        """Load the best check's weights when the last check was worse."""
        if self.best_state is not None and self.ratio < self.best:
            self.q_net.load_state_dict(self.best_state)

    def stats(self) -> dict[str, float]:
        return {"train/last_check_goal_ratio": self.ratio, "train/kept_check_goal_ratio": max(self.best, self.ratio)}


def _bar(total: int, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="step", leave=False, disable=None, mininterval=1.0)


def _desc(seed: int, quadrant: int | None, reward_sign: float) -> str:
    what = f"quadrant {quadrant}" if quadrant else "full ring"
    return f"DQN seed {seed} {what}" + (" (negated reward)" if reward_sign < 0 else "")


def train_sb3(
    cfg: AgentConfig, seed: int, quadrant: int | None, samplers: dict[str, SamplerFn],
    steps: int | None = None, reward_sign: float = 1.0, early_stop: bool = True,
) -> TrainedAgent:
    """Stable-baselines3 DQN with one :class:`ReliabilityCallback` per sampler.

    :param steps: environment steps (default the config's budget for ``quadrant``; 0: untrained).
    :param reward_sign: -1 trains on the negated reward (a model that learns to leave the goal).
    :param early_stop: use :class:`KeepBest` (stop once the training starts are solved).
    """
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from reliability_wrapper.pointmass import make_sb3_vec_env
    from reliability_wrapper.integrations.sb3 import ReliabilityCallback, collect_policy_states, make_monitor

    check_refit(cfg)
    steps = _steps(cfg, quadrant, steps)
    env = make_sb3_vec_env(cfg.n_envs, seed=1000 * seed + 100 * (quadrant or 0), quadrant=quadrant)
    if reward_sign != 1.0:

        class ScaledReward(VecEnvWrapper):
            def reset(self):  # noqa: ANN202 - SB3's VecEnvObs
                return self.venv.reset()

            def step_wait(self):  # noqa: ANN202 - SB3's VecEnvStepReturn
                obs, rew, done, info = self.venv.step_wait()
                return obs, reward_sign * rew, done, info

        env = ScaledReward(env)
    model = DQN(
        "MlpPolicy", env, learning_rate=cfg.learning_rate, batch_size=cfg.batch_size, tau=cfg.tau,
        target_update_interval=cfg.n_envs, gamma=cfg.gamma, train_freq=1, gradient_steps=1,  # soft update every batched step
        learning_starts=cfg.learning_starts, buffer_size=cfg.buffer_size,
        exploration_fraction=cfg.exploration_fraction, exploration_final_eps=cfg.exploration_final_eps,
        policy_kwargs={"net_arch": list(cfg.net_arch), "optimizer_class": AdamL1, "optimizer_kwargs": {"l1": cfg.l1}},
        seed=seed, device="cpu",
    )
    monitors = {name: make_monitor(model, s, rnd=(i == 0), seed=seed) for i, (name, s) in enumerate(samplers.items())}
    untrained = _untrained(monitors)
    callbacks = [
        ReliabilityCallback(m, train_freq=cfg.estimator_every * cfg.n_envs, batch_size=cfg.estimator_batch, learning_starts=cfg.learning_starts)
        for m in monitors.values()
    ]
    keep = KeepBest(model.q_net, quadrant, seed, cfg if early_stop else dataclasses.replace(cfg, stop_goal_ratio=0.0))

    class ProgressAndStop(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = _bar(steps, _desc(seed, quadrant, reward_sign))

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return not keep.step(self.num_timesteps)

        def _on_training_end(self) -> None:
            self.bar.close()

    t0 = time.perf_counter()
    if steps > 0:  # estimators refitted after training do not train beside it
        model.learn(steps, callback=CallbackList([*([] if cfg.refit_estimators else callbacks), ProgressAndStop()]))
        if cfg.refit_estimators:
            for cb in callbacks:
                cb.init_callback(model)  # what refit() samples from
    t_dqn = time.perf_counter() - t0
    keep.restore()
    states, updates = None, 0
    refit = steps > 0 and cfg.final_estimator_updates > 0 and cfg.refit_estimators
    if refit and cfg.refit_source == "rollouts":  # the kept policy's own states, from its training starts
        states = collect_policy_states(model, make_sb3_vec_env(cfg.n_envs, quadrant=quadrant), cfg.refit_rollout_steps,
                                       epsilon=cfg.refit_rollout_eps, seed=20_000 + 1000 * seed + 100 * (quadrant or 0))
    for cb in callbacks:  # align the estimators with the kept features: the DQN no longer moves
        if refit:
            cb.refit(cfg.final_estimator_updates, states=states)
        elif steps > 0 and cfg.final_estimator_updates > 0:
            cb.train(cfg.final_estimator_updates)
        updates = cb.updates
    stats = _stats(t0, t_dqn, model.num_timesteps, model._n_updates, updates, keep)
    if states is not None:
        stats["train/refit_states"] = float(len(states))
    return TrainedAgent(monitors, untrained, stats, model, lambda s, sd: make_monitor(model, s, rnd=False, seed=sd))


def _steps(cfg: AgentConfig, quadrant: int | None, steps: int | None) -> int:
    steps = (cfg.full_steps if quadrant is None else cfg.quadrant_steps) if steps is None else int(steps)
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    return steps


def _stats(t0: float, t_dqn: float, env_steps: float, grads: float, est_updates: float, keep: KeepBest) -> dict[str, float]:
    return {
        "train/seconds": time.perf_counter() - t0,
        "train/dqn_seconds": t_dqn,
        "train/env_steps": float(env_steps),
        "train/dqn_gradient_steps": float(grads),
        "train/estimator_updates": float(est_updates),
        **keep.stats(),
    }


def train_torchrl(
    cfg: AgentConfig, seed: int, quadrant: int | None, samplers: dict[str, SamplerFn],
    steps: int | None = None, reward_sign: float = 1.0, early_stop: bool = True,
) -> TrainedAgent:
    """TorchRL DQN (``Collector``, ``DQNLoss``, ``SoftUpdate``, a replay buffer) with :class:`ReliabilityLoss`.

    :param steps: environment steps (default the config's budget for ``quadrant``; 0: untrained).
    :param reward_sign: -1 trains on the negated reward (a model that learns to leave the goal).
    :param early_stop: use :class:`KeepBest` (stop once the training starts are solved).
    """
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs import GymWrapper, RewardScaling, TransformedEnv
    from torchrl.modules import MLP, EGreedyModule, QValueActor
    from torchrl.objectives import DQNLoss, SoftUpdate

    from reliability_wrapper.pointmass import PointMassVecEnv
    from reliability_wrapper.integrations.torchrl import ReliabilityLoss, ReliabilityModule, make_monitor

    check_refit(cfg)
    steps = _steps(cfg, quadrant, steps)
    torch.manual_seed(seed)
    env = GymWrapper(PointMassVecEnv(cfg.n_envs, quadrant=quadrant), device="cpu")
    env.set_seed(1000 * seed + 100 * (quadrant or 0))
    if reward_sign != 1.0:
        env = TransformedEnv(env, RewardScaling(loc=0.0, scale=reward_sign))
    net = MLP(in_features=env.observation_spec["observation"].shape[-1], out_features=9, num_cells=list(cfg.net_arch))
    actor = QValueActor(net, in_keys=["observation"], spec=env.action_spec)
    monitors = {name: make_monitor(actor, s, rnd=(i == 0), seed=seed) for i, (name, s) in enumerate(samplers.items())}
    untrained = _untrained(monitors)
    main = monitors[next(iter(monitors))]
    rel_losses = [ReliabilityLoss(m) for m in monitors.values()]
    keep = KeepBest(net, quadrant, seed, cfg if early_stop else dataclasses.replace(cfg, stop_goal_ratio=0.0))
    rows = torch.Generator().manual_seed(seed)
    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size)

    def update_estimators() -> int:
        for rl in rel_losses:  # own generator: ReplayBuffer.sample() would use the DQN's stream
            rl.update(buffer[torch.randint(len(buffer), (cfg.estimator_batch,), generator=rows)])
        return 1

    t0, n_frames, grads, est_updates = time.perf_counter(), 0, 0, 0
    if steps > 0:
        greedy = EGreedyModule(env.action_spec, eps_init=1.0, eps_end=cfg.exploration_final_eps,
                               annealing_num_steps=int(cfg.exploration_fraction * steps))
        policy = TensorDictSequential(ReliabilityModule(actor, monitor=main), greedy)
        collector = Collector(env, policy, frames_per_batch=cfg.n_envs, total_frames=steps, init_random_frames=cfg.learning_starts)
        loss = DQNLoss(actor, action_space=env.action_spec, delay_value=True)
        loss.make_value_estimator(gamma=cfg.gamma)
        optim = AdamL1(loss.parameters(), l1=cfg.l1, lr=cfg.learning_rate)
        target = SoftUpdate(loss, tau=cfg.tau)
        bar = _bar(steps, _desc(seed, quadrant, reward_sign))
        for i, data in enumerate(collector):
            buffer.extend(data.reshape(-1))
            n_frames += data.numel()
            greedy.step(data.numel())
            bar.update(data.numel())
            if n_frames < cfg.learning_starts:
                continue
            out = loss(buffer.sample())
            optim.zero_grad()
            out["loss"].backward()
            optim.step()
            target.step()
            grads += 1
            if i % cfg.estimator_every == 0 and not cfg.refit_estimators:
                est_updates += update_estimators()
            if keep.step(n_frames):
                break
        bar.close()
        collector.shutdown()
    t_dqn = time.perf_counter() - t0
    keep.restore()
    if steps > 0 and cfg.refit_estimators and cfg.final_estimator_updates > 0:
        for m in monitors.values():
            m.reset_estimators()
    for _ in range(cfg.final_estimator_updates if steps > 0 else 0):  # align the estimators with the kept features
        est_updates += update_estimators()
    stats = _stats(t0, t_dqn, n_frames, grads, est_updates, keep)
    return TrainedAgent(monitors, untrained, stats, actor, lambda s, sd: make_monitor(actor, s, rnd=False, seed=sd))


TRAINERS: dict[str, Callable[..., TrainedAgent]] = {"sb3": train_sb3, "torchrl": train_torchrl}


def cli(cls: type[C], argv: Sequence[str] | None = None, description: str | None = None) -> C:
    """The one config-to-CLI path of every benchmark: a dataclass parsed by tyro.

    Every field is a ``--flag`` (its docstring is the help); ``--quick`` first switches to the
    class's ``quick_budget()`` (when it has one) and explicitly given flags still win.

    :param cls: the config dataclass.
    :param argv: arguments; ``None`` means ``sys.argv[1:]``.
    :param description: the ``--help`` text; default the class docstring.
    :return: the parsed config.
    """
    import tyro

    args = list(sys.argv[1:] if argv is None else argv)
    default = cls()
    if "--quick" in args and hasattr(default, "quick_budget"):
        default = dataclasses.replace(default, quick=True).quick_budget()
    return tyro.cli(cls, args=args, default=default, description=description)


def run_jobs(fn: Callable[..., R], jobs: Sequence[tuple], workers: int = 1, ray_address: str | None = None) -> list[R]:
    """Run independent jobs ``fn(*job)`` serially, in worker processes, or as Ray tasks; results in job order.

    Each worker is a fresh process (``spawn``, or a Ray worker) with one torch thread, so a
    job's result depends only on its arguments: the same seeds give the same numbers
    serially, in parallel or on a cluster. Jobs must not log to MLflow themselves: the
    caller logs their results, so every run lands in the caller's store.

    :param fn: a module-level function (picklable).
    :param jobs: one argument tuple per job.
    :param workers: processes to use; ``0`` means the machine's cores (ignored with Ray).
    :param ray_address: run the jobs as Ray tasks (one CPU each) on the cluster at this
        address (``"127.0.0.1:6379"``, ``"auto"``, ``"ray://host:10001"``); needs the ``ray``
        extra. The cluster's workers must be able to import this repository (its root and
        ``benchmarks/`` are put on their ``PYTHONPATH``).
    :return: ``[fn(*job) for job in jobs]``.
    """
    if ray_address:
        return _ray_jobs(fn, jobs, ray_address)
    workers = (os.cpu_count() or 1) if workers == 0 else workers
    if workers < 1:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if workers == 1 or len(jobs) <= 1:
        return [fn(*job) for job in jobs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn"), initializer=_one_thread) as pool:
        futures = [pool.submit(fn, *job) for job in jobs]
        return [f.result() for f in futures]


def _one_thread() -> None:
    torch.set_num_threads(1)


def _one_thread_call(fn: Callable[..., R], *args: Any) -> R:
    _one_thread()
    return fn(*args)


def _ray_jobs(fn: Callable[..., R], jobs: Sequence[tuple], address: str) -> list[R]:
    try:
        import ray
    except ImportError as exc:
        raise SystemExit("--ray needs Ray: pip install 'reliability-wrapper[ray]'") from exc
    if not ray.is_initialized():
        here = os.path.dirname(os.path.abspath(__file__))
        path = os.pathsep.join([os.path.dirname(here), here, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        ray.init(address=address, runtime_env={"env_vars": {"PYTHONPATH": path}}, log_to_driver=False)
    task = ray.remote(num_cpus=1)(_one_thread_call)
    return ray.get([task.remote(fn, *job) for job in jobs])
