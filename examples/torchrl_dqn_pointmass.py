"""DQN in TorchRL (Collector, DQNLoss, replay buffer) on the point-mass task, with reliability.

The reliability module sits inside the collector's policy, so every collected transition
carries ``("reliability", <tap>)`` and ``("rnd", <tap>)`` into the replay
buffer; a loss module trains the estimators from replay samples next to ``DQNLoss``,
never touching the Q-network. At the end the greedy policy runs from the 441 grid starts
of Eq. 13 and the script prints the reliability on the start ring vs outside the arena
and writes the reliability maps.

Reliability: higher = more trustworthy, in [0, 1]. RND uncertainty: higher = less known.

Run: ``python examples/torchrl_dqn_pointmass.py`` (``--frames 2048`` for a quick check).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import GymWrapper
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from reliability_wrapper import save_checkpoint
from reliability_wrapper.integrations.torchrl import ReliabilityLoss, ReliabilityModule
from reliability_wrapper.keys import flatten
from reliability_wrapper.metrics import auroc
from reliability_wrapper.pointmass import (
    N_ACTIONS,
    OBS_DIM,
    ConsistentStateSampler,
    PointMassVecEnv,
    evaluate_grid,
    on_ring,
    outside_arena,
    score_map,
)
from reliability_wrapper.pointmass.plots import plot_score_maps


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=153_600, help="environment frames collected (a multiple of --frames-per-batch)")
    p.add_argument("--num-envs", type=int, default=8, help="batched point-mass copies")
    p.add_argument("--frames-per-batch", type=int, default=256)
    p.add_argument("--batch-size", type=int, default=1024, help="monitor batch (paper: 1024)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/torchrl_dqn_pointmass"), help="folder for the map")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    start = time.perf_counter()
    env = GymWrapper(PointMassVecEnv(args.num_envs))
    env.set_seed(args.seed)
    check_env_specs(env)
    actor = QValueActor(MLP(in_features=OBS_DIM, out_features=N_ACTIONS, num_cells=[64, 64]), in_keys=["observation"],
                        spec=env.action_spec)
    # Reliability: a monitor on the actor, a module that writes the keys, a loss that trains it.
    scored = ReliabilityModule(actor, ConsistentStateSampler(), seed=args.seed)
    rel_loss = ReliabilityLoss(scored)

    greedy = EGreedyModule(env.action_spec, eps_init=1.0, eps_end=0.05, annealing_num_steps=int(0.3 * args.frames))
    collector = Collector(env, TensorDictSequential(scored, greedy), frames_per_batch=args.frames_per_batch,
                          total_frames=args.frames, auto_register_policy_transforms=False)
    buffer = ReplayBuffer(storage=LazyTensorStorage(200_000))
    dqn_loss = DQNLoss(actor, action_space=env.action_spec, delay_value=True, loss_function="smooth_l1")  # as SB3
    dqn_loss.make_value_estimator(gamma=0.99)
    target = SoftUpdate(dqn_loss, tau=0.01)
    optim = torch.optim.Adam(dqn_loss.parameters(), lr=1e-3)
    updates_per_batch = max(1, args.frames_per_batch // (2 * args.num_envs))  # one DQN step per 16 frames

    rel_updates, collected_rel = 0, float("nan")
    for data in collector:
        collected_rel = float(data["reliability", "both"].mean())
        buffer.extend(data.reshape(-1))
        greedy.step(data.numel())
        if len(buffer) < 1000:
            continue
        for _ in range(updates_per_batch):
            losses = dqn_loss(buffer.sample(256))
            optim.zero_grad()
            losses["loss"].backward()
            torch.nn.utils.clip_grad_norm_(dqn_loss.parameters(), 10.0)  # as SB3
            optim.step()
            target.step()
        sample = buffer.sample(args.batch_size)
        rel_loss.update(sample)
        rel_updates += 1
    collector.shutdown()
    replay_rel = float(buffer.sample(args.batch_size)["reliability", "both"].mean())

    @torch.no_grad()
    def policy(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        td = scored(TensorDict({"observation": torch.as_tensor(obs)}, batch_size=[len(obs)]))
        scores = flatten(td.select("reliability", "rnd").numpy())
        return td["action"].argmax(-1).numpy(), scores

    grid = evaluate_grid(policy)
    ring, outside = on_ring(grid.starts), outside_arena(grid.starts)
    rel, rnd = grid.start_scores["reliability/both"], grid.start_scores["rnd/both"]
    args.out.mkdir(parents=True, exist_ok=True)
    figure = plot_score_maps(
        {tap: score_map(grid, f"reliability/{tap}") for tap in ("input", "features", "both")},
        args.out / "reliability_map.png", title=f"TorchRL DQN, {args.frames} frames: reliability per cell",
    )
    checkpoint = save_checkpoint(scored.monitor, args.out / "monitor.safetensors")
    result = {
        "frames": args.frames,
        "monitor_updates": rel_updates,
        "reliability_last_collected_batch": collected_rel,
        "reliability_replay_sample": replay_rel,
        "goal_ratio_grid": grid.goal_ratio,
        "goal_ratio_ring": float(grid.reached[ring].mean()),
        "reliability_ring": float(rel[ring].mean()),
        "reliability_outside": float(rel[outside].mean()),
        "auroc_reliability_ring_vs_outside": auroc(rel[ring], rel[outside]),
        "auroc_rnd_ring_vs_outside": auroc(-rnd[ring], -rnd[outside]),
        "figure": str(figure),
        "estimators": str(checkpoint),
        "seconds": time.perf_counter() - start,
    }
    for key, value in result.items():
        print(f"{key:36s} {value:.3f}" if isinstance(value, float) else f"{key:36s} {value}")
    return result


if __name__ == "__main__":
    main()
