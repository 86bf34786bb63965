"""Reliability for any ``nn.Module`` policy, no RL library: train, score, capture, save.

A small MLP policy learns, by imitation, to steer a 2-d point toward the origin (4 actions:
+x, -x, +y, -y), from states inside the unit disk only. A monitor taps its input and its
hidden layer and is trained on the same states, with uniform states in ``[-3, 3]^2`` as the
irrelevant ones. The script prints, per region (the training disk, the ring 1 < r < 2, and
2 < r < 3), the mean reliability and how often the policy's action is the right one, then
shows the two ways of scoring: ``monitor.score(obs)`` (one pass) and ``monitor.capture()``
around a forward pass run by your own code; finally a checkpoint round trip.

Reliability: higher = more trustworthy, in [0, 1]. RND uncertainty: higher = less known.

Run: ``python examples/plain_torch.py`` (``--steps 50`` for a quick check).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

from reliability_wrapper import BoxSampler, ReliabilityMonitor, input_of, load_checkpoint, save_checkpoint

DIRECTIONS = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def expert(states: torch.Tensor) -> torch.Tensor:
    """The action whose direction is best aligned with the way to the origin."""
    return (-states @ DIRECTIONS.T).argmax(dim=1)


def in_rings(n: int, low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    """``n`` points uniform in area on the ring ``low < r < high``."""
    r = torch.sqrt(low**2 + (high**2 - low**2) * torch.rand(n, generator=generator))
    phi = 2 * torch.pi * torch.rand(n, generator=generator)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi)], dim=1)


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=600, help="training steps of policy and monitor")
    p.add_argument("--batch-size", type=int, default=1024)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    gen = torch.Generator().manual_seed(args.seed)
    torch.manual_seed(args.seed)
    hidden = nn.Sequential(nn.Linear(2, 32), nn.Tanh(), nn.Linear(32, 32), nn.Tanh())
    policy = nn.Sequential(hidden, nn.Linear(32, 4))  # any nn.Module works
    optim = torch.optim.Adam(policy.parameters(), lr=3e-3)

    monitor = ReliabilityMonitor(
        policy, BoxSampler([-3.0, -3.0], [3.0, 3.0]), taps={"input": input_of(policy), "features": hidden}, seed=args.seed
    )
    for _ in range(args.steps):
        states = in_rings(args.batch_size, 0.0, 1.0, gen)  # the policy is trained inside the unit disk only
        loss = nn.functional.cross_entropy(policy(states), expert(states))
        optim.zero_grad()
        loss.backward()
        optim.step()
        monitor.update(states)  # the estimators learn the same states (never changes the policy)

    result: dict[str, Any] = {"steps": args.steps}
    for name, (low, high) in {"disk_r<1": (0.0, 1.0), "ring_1<r<2": (1.0, 2.0), "ring_2<r<3": (2.0, 3.0)}.items():
        states = in_rings(2000, low, high, gen)
        scores = monitor.score(states)  # one policy pass: the output plus every tap's score
        result[f"reliability_{name}"] = float(scores.reliability["both"].mean())
        result[f"rnd_{name}"] = float(scores.rnd["both"].mean())
        result[f"accuracy_{name}"] = float((scores.output.argmax(1) == expert(states)).float().mean())

    # Your own forward pass (e.g. inside a larger program), scored from what the taps captured.
    states = in_rings(8, 0.0, 3.0, gen)
    with torch.no_grad(), monitor.capture() as feats:
        logits = policy(states)
    captured = monitor.score_features(feats).reliability["both"]
    result["capture_matches_score"] = bool(torch.allclose(captured, monitor.score(states).reliability["both"]))
    result["policy_untouched_by_taps"] = bool(torch.equal(logits, policy(states).detach()))

    with tempfile.TemporaryDirectory() as tmp:
        path = save_checkpoint(monitor, Path(tmp) / "monitor.safetensors")
        twin = ReliabilityMonitor(policy, monitor.sampler, taps={"input": input_of(policy), "features": hidden}, seed=99)
        load_checkpoint(path, into=twin)
        result["checkpoint_round_trip"] = bool(torch.equal(twin.score(states).reliability["both"], captured))
        twin.detach()
    result["seconds"] = time.perf_counter() - start
    for key, value in result.items():
        print(f"{key:28s} {value:.4g}" if isinstance(value, float) else f"{key:28s} {value}")
    return result


if __name__ == "__main__":
    main()
