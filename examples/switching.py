"""Two policies switched state by state by their reliability (the paper's Sec. 6), on the point-mass task.

Policy "west" is trained (by imitation of a goal-seeking controller) only on states with
x < 0 of the arena, policy "east" only on x > 0; each has its own monitor trained on the
states its policy saw. The switch acts, at every step, with the policy whose reliability
("both": the mean over input and features) is higher. The script rolls out from start
positions on the ring (Eq. 4) and prints how often the switch picked the policy trained
on the side the point is on, the mean reliability of each policy on each side, and the
goal ratios of west alone, east alone and the switch (ties go to the policy listed first).

Reliability: higher = more trustworthy, in [0, 1].

Run: ``python examples/switching.py`` (``--steps 30 --starts 16`` for a quick check).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch
from torch import nn

from reliability_wrapper import ReliabilityMonitor, ReliabilitySwitch, input_of
from reliability_wrapper.pointmass import N_ACTIONS, OBS_DIM, ConsistentStateSampler, consistent_frames
from reliability_wrapper.pointmass import evaluate_ring, goal_seeking_policy

EXPERT = goal_seeking_policy()


def side_states(n: int, side: float, generator: torch.Generator) -> torch.Tensor:
    """Arena states with ``sign(x) == side``, past frames consistent with the velocity."""
    pos, vel = ConsistentStateSampler(half_width=400.0).sample_states(n, generator)
    pos[:, 0] = side * pos[:, 0].abs()
    return consistent_frames(pos, vel).to(torch.float32)


def train_policy(side: float, steps: int, batch: int, seed: int) -> tuple[nn.Module, ReliabilityMonitor]:
    """Imitation-train one policy on one side, with its monitor trained on the same states."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    body = nn.Sequential(nn.Linear(OBS_DIM, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU())
    policy = nn.Sequential(body, nn.Linear(64, N_ACTIONS))
    monitor = ReliabilityMonitor(policy, ConsistentStateSampler(), taps={"input": input_of(policy), "features": body},
                                 rnd=False, seed=seed)
    optim = torch.optim.Adam(policy.parameters(), lr=1e-3)
    for _ in range(steps):
        obs = side_states(batch, side, gen)
        target = torch.as_tensor(EXPERT(obs.numpy()))
        loss = nn.functional.cross_entropy(policy(obs), target)
        optim.zero_grad()
        loss.backward()
        optim.step()
        monitor.update(obs)
    return policy, monitor


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=800, help="training steps of each policy and its monitor")
    p.add_argument("--batch-size", type=int, default=1024)
    p.add_argument("--starts", type=int, default=200, help="ring starts to roll out from")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.steps < 0 or args.batch_size < 1 or args.starts < 1:  # refused before training, not after it
        p.error(f"--steps must be >= 0, --batch-size and --starts >= 1; got {args.steps}, {args.batch_size}, {args.starts}")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    (west, mon_w), (east, mon_e) = (train_policy(s, args.steps, args.batch_size, args.seed + i) for i, s in enumerate((-1.0, 1.0)))
    switch = ReliabilitySwitch([mon_w, mon_e])

    def alone(net: nn.Module):
        return lambda obs: net(torch.as_tensor(obs)).argmax(1).numpy()

    def switched(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        out = switch(torch.as_tensor(obs))
        return out.action.numpy(), {"index": out.index.numpy(), "rel_west": out.values[:, 0].numpy(),
                                    "rel_east": out.values[:, 1].numpy()}

    with torch.no_grad():
        runs = {name: evaluate_ring(pol, args.starts, seed=args.seed, terminate_outside=True)
                for name, pol in (("west", alone(west)), ("east", alone(east)), ("switch", switched))}
    sw = runs["switch"]
    x = sw.positions[:, :-1, 0][sw.step_mask]
    index = sw.scores["index"][sw.step_mask]
    rel_w, rel_e = sw.scores["rel_west"][sw.step_mask], sw.scores["rel_east"][sw.step_mask]
    west_side, east_side = x < 0, x > 0
    result = {
        "picked_own_side_policy": float(np.mean(np.where(west_side, index == 0, index == 1)[west_side | east_side])),
        "reliability_west_on_west": float(rel_w[west_side].mean()),
        "reliability_west_on_east": float(rel_w[east_side].mean()),
        "reliability_east_on_east": float(rel_e[east_side].mean()),
        "reliability_east_on_west": float(rel_e[west_side].mean()),
        **{f"goal_ratio_{name}": run.goal_ratio for name, run in runs.items()},
        "seconds": time.perf_counter() - start,
    }
    for key, value in result.items():
        print(f"{key:28s} {value:.3f}")
    return result


if __name__ == "__main__":
    main()
