"""Trust a policy only where it was trained: a reliability guard with a fallback, on the point-mass task.

A "narrow" policy is trained (by imitation of a goal-seeking controller) only on the states that
controller visits from the first quadrant of the ring; its monitor learns those same states. A
:class:`ReliabilityGuard` hands each state to the policy where reliability ("both": the mean of
input and features) is at least a threshold calibrated on held-out trained states (95% of them
pass) and to a cautious hand-written controller elsewhere. :class:`GuardedEnv` does it inside a
gymnasium env and reports reliability and the decision in ``info``. The script prints the
threshold, the held-out false-reject rate and, from 16 starts on the whole ring and 16 far
outside the arena, how often each controller reaches the goal and how often the guard fell back.

Reliability: higher = more trustworthy, in [0, 1].

Run: ``python examples/guard.py`` (about 20 s; ``--steps 200`` for a quicker check).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch
from torch import nn

from reliability_wrapper import ReliabilityGuard, ReliabilityMonitor, input_of
from reliability_wrapper.integrations.gymnasium import GuardedEnv
from reliability_wrapper.pointmass import N_ACTIONS, OBS_DIM, ConsistentStateSampler, PointMassGoalEnv
from reliability_wrapper.pointmass import goal_seeking_policy, ring_starts, rollout

EXPERT, CAUTIOUS = goal_seeking_policy(0.5), goal_seeking_policy(1.0)


def visited(starts: np.ndarray) -> torch.Tensor:
    """Every observation the expert acts in on its way from ``starts`` to the goal."""
    seen: list[np.ndarray] = []
    rollout(lambda obs: (seen.append(obs.copy()), EXPERT(obs))[1], starts, record_trajectories=False)
    return torch.as_tensor(np.concatenate(seen))


def train(states: torch.Tensor, steps: int, seed: int) -> tuple[nn.Module, ReliabilityMonitor]:
    """Imitate the expert on ``states``, then train the monitor on the same states (through the final weights)."""
    torch.manual_seed(seed)
    body = nn.Sequential(nn.Linear(OBS_DIM, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU())
    policy = nn.Sequential(body, nn.Linear(64, N_ACTIONS))
    monitor = ReliabilityMonitor(policy, ConsistentStateSampler(), {"input": input_of(policy), "features": body}, seed=seed)
    target, optim = torch.as_tensor(EXPERT(states.numpy())), torch.optim.Adam(policy.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(len(states), (1024,), generator=g)
        loss = nn.functional.cross_entropy(policy(states[idx]), target[idx])
        optim.zero_grad()
        loss.backward()
        optim.step()
    for _ in range(steps):
        monitor.update(states[torch.randint(len(states), (1024,), generator=g)])
    return policy, monitor


def episode(env: GuardedEnv, policy: nn.Module, start: np.ndarray) -> tuple[bool, float]:
    """One episode in the guarded env; returns (reached the goal, share of steps the fallback drove)."""
    obs, info = env.reset(options={"start": start})
    fell_back, done = [], False
    while not done:
        with torch.no_grad():
            action = int(policy(torch.as_tensor(obs)[None]).argmax())
        fell_back.append(info["guard"]["fallback"])
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    return bool(info["reached"]), float(np.mean(fell_back))


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=600, help="training steps of the policy and its monitor")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    policy, monitor = train(visited(ring_starts(256, args.seed, quadrant=1)), args.steps, args.seed)
    held_out = visited(ring_starts(128, args.seed + 1, quadrant=1))
    guard = ReliabilityGuard(monitor, fallback=lambda obs: CAUTIOUS(obs.numpy()))
    threshold = guard.calibrate(held_out[::2], accept=0.95)  # calibrate on half, check on the other half
    false_reject = float((monitor.score(held_out[1::2]).reliability["both"] < threshold).float().mean())
    angle = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    starts = {"ring": ring_starts(16, args.seed + 2), "far": 600 * np.stack([np.cos(angle), np.sin(angle)], 1)}
    result: dict[str, Any] = {"threshold": threshold, "held_out_false_reject": false_reject}
    for where, s in starts.items():
        with torch.no_grad():
            result[f"{where}_narrow_alone"] = rollout(lambda o: policy(torch.as_tensor(o)).argmax(1).numpy(), s).goal_ratio
        result[f"{where}_fallback_alone"] = rollout(CAUTIOUS, s).goal_ratio
        env = GuardedEnv(PointMassGoalEnv(terminate_outside=False), guard)  # as the roll-outs: leaving is no end
        runs = [episode(env, policy, p) for p in s]
        result[f"{where}_guarded"] = float(np.mean([r for r, _ in runs]))
        result[f"{where}_guarded_fallback_share"] = float(np.mean([f for _, f in runs]))
    result["seconds"] = time.perf_counter() - t0
    for key, value in result.items():
        print(f"{key:30s} {value:.3f}")
    return result


if __name__ == "__main__":
    main()
