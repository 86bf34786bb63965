"""Wall time of SB3 DQN ``model.learn()`` on the point-mass task with and without ReliabilityCallback.

Same seed, same steps, same hyper-parameters; the callback trains reliability and RND
estimators on the input and the features (4 estimators) with the paper's batch of 1024.
Runs alternate (plain, callback, plain, callback, ...) so load from other processes hits
both alike; the reported ratios are of the medians, of wall time and of this process's CPU
time (``time.process_time``, steadier than wall time on a shared machine with one torch thread).

Run: ``python benchmarks/sb3_callback_overhead.py`` (``--help`` for the budget).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import asdict, dataclass
from typing import Any

import torch


@dataclass
class Config:
    timesteps: int = 40_000
    """environment steps per ``learn()`` call."""
    repeats: int = 3
    """timed runs of each variant (alternating)."""
    num_envs: int = 8
    """point-mass copies in the SB3 VecEnv."""
    dqn_batch_size: int = 1024
    """DQN mini-batch (paper Table 1)."""
    dqn_train_freq: int = 4
    """DQN update every this many vector steps."""
    batch_size: int = 1024
    """monitor batch (paper Table 1)."""
    train_freq: int = 64
    """monitor update every this many vector steps (the callback's default)."""
    threads: int = 1
    """torch threads."""
    seed: int = 0
    """seed of agent, env and monitor."""


def build(cfg: Config) -> Any:
    from stable_baselines3 import DQN

    from reliability_wrapper.pointmass import make_sb3_vec_env

    env = make_sb3_vec_env(cfg.num_envs, seed=cfg.seed)
    return DQN(
        "MlpPolicy", env, learning_rate=1e-3, batch_size=cfg.dqn_batch_size, tau=0.01, train_freq=cfg.dqn_train_freq,
        learning_starts=1000, buffer_size=100_000, policy_kwargs={"net_arch": [64, 64]}, seed=cfg.seed, device="cpu",
    )


def timed_learn(cfg: Config, with_callback: bool) -> tuple[float, float, dict[str, torch.Tensor], int]:
    from reliability_wrapper.pointmass import ConsistentStateSampler
    from reliability_wrapper.integrations.sb3 import ReliableModel

    model = build(cfg)
    callback = None
    if with_callback:
        callback = ReliableModel(model, ConsistentStateSampler(), seed=cfg.seed).callback(
            batch_size=cfg.batch_size, train_freq=cfg.train_freq
        )
    start, cpu = time.perf_counter(), time.process_time()
    model.learn(cfg.timesteps, callback=callback)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    params = {k: v.clone() for k, v in model.policy.state_dict().items()}
    return elapsed, cpu, params, callback.updates if callback else 0


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name, default in asdict(Config()).items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(default), default=default)
    cfg = Config(**vars(parser.parse_args(argv)))
    torch.set_num_threads(cfg.threads)
    runs: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    updates, same = 0, True
    for _ in range(cfg.repeats):
        t0, c0, p0, _ = timed_learn(cfg, False)
        t1, c1, p1, updates = timed_learn(cfg, True)
        runs[False].append((t0, c0))
        runs[True].append((t1, c1))
        same = same and all(torch.equal(p0[k], p1[k]) for k in p0)

    def median(with_callback: bool, i: int) -> float:
        return statistics.median(r[i] for r in runs[with_callback])

    result = {
        "config": asdict(cfg),
        "plain_wall_s": [round(r[0], 2) for r in runs[False]],
        "callback_wall_s": [round(r[0], 2) for r in runs[True]],
        "plain_cpu_s": [round(r[1], 2) for r in runs[False]],
        "callback_cpu_s": [round(r[1], 2) for r in runs[True]],
        "monitor_updates": updates,
        "ratio_wall": round(median(True, 0) / median(False, 0), 3),
        "ratio_cpu": round(median(True, 1) / median(False, 1), 3),
        "identical_dqn_parameters": same,
    }
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
