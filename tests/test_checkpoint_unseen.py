"""Checkpoints against the packed scorer's caches and against monitors of another shape.

A load must reach the next score (packed copies rebuilt, the exact 0 back for a file
written before training), and a refused load must leave the monitor bit for bit as it was.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from reliability_wrapper import BoxSampler, ReliabilityMonitor, input_of
from reliability_wrapper.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, state_digest

torch.set_num_threads(1)


def monitor(rnd: bool = True, hidden: tuple[int, ...] = (8, 8), dtype: torch.dtype = torch.float32, steps: int = 0) -> ReliabilityMonitor:
    torch.manual_seed(0)
    pol = nn.Sequential(nn.Linear(3, 16), nn.Tanh(), nn.Linear(16, 8), nn.Tanh(), nn.Linear(8, 2))
    m = ReliabilityMonitor(
        pol, BoxSampler(-torch.ones(3), torch.ones(3)), {"input": input_of(pol), "h": pol[3]}, rnd=rnd,
        estimator_kwargs={"hidden": hidden}, rnd_kwargs={"hidden": hidden}, seed=0,
    ).to(dtype)
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        m.update(torch.randn(64, 3, generator=g) * 0.3)
    return m


OBS = torch.randn(9, 3, generator=torch.Generator().manual_seed(2))


def same_scores(a: ReliabilityMonitor, b: ReliabilityMonitor) -> bool:
    x, y = a.score(OBS), b.score(OBS)
    return all(torch.equal(x.flat()[k], y.flat()[k]) for k in x.flat()) and list(x.flat()) == list(y.flat())


def test_a_load_into_a_scored_monitor_reaches_the_packed_path(tmp_path) -> None:
    src = monitor(steps=4)
    path = save_checkpoint(src, tmp_path / "m.safetensors")
    dst = monitor(steps=2)
    dst.score(OBS)  # packed copies of other weights cached
    load_checkpoint(path, into=dst)
    assert same_scores(src, dst)
    dst.fused = False
    assert all(torch.allclose(dst.score(OBS).flat()[k], v, atol=1e-6) for k, v in src.score(OBS).flat().items())


def test_a_file_written_before_training_brings_the_exact_zero_back(tmp_path) -> None:
    path = save_checkpoint(monitor(), tmp_path / "untrained.safetensors")
    m = monitor(steps=3)
    assert float(m.score(OBS).reliability["both"].max()) > 0
    load_checkpoint(path, into=m)
    assert float(m.score(OBS * 100).reliability["both"].abs().max()) == 0.0
    m.update(torch.randn(64, 3) * 0.3)  # and it trains on from there
    assert int(m.reliability["h"].updates_) == 1


REFUSED = {
    "other hidden sizes": lambda: monitor(hidden=(4,), steps=1),
    "without RND": lambda: monitor(rnd=False, steps=1),
    "float64": lambda: monitor(dtype=torch.float64, steps=1),
}


@pytest.mark.parametrize("into", sorted(REFUSED))
def test_a_refused_load_leaves_the_monitor_untouched(tmp_path, into: str) -> None:
    path = save_checkpoint(monitor(steps=2), tmp_path / "m.safetensors")
    m = REFUSED[into]()
    m.score(OBS)
    before, scores = state_digest(m), m.score(OBS).flat()
    with pytest.raises(CheckpointError):
        load_checkpoint(path, into=m)
    assert state_digest(m) == before
    assert all(torch.equal(m.score(OBS).flat()[k], v) for k, v in scores.items())


def test_a_file_without_rnd_into_a_monitor_with_it_is_refused(tmp_path) -> None:
    path = save_checkpoint(monitor(rnd=False, steps=1), tmp_path / "m.safetensors")
    m = monitor(steps=1)
    before = state_digest(m)
    with pytest.raises(CheckpointError, match="rnd"):
        load_checkpoint(path, into=m)
    assert state_digest(m) == before


@pytest.mark.parametrize("damage", ["half", "last byte cut", "last byte flipped", "a byte appended"])
def test_a_damaged_file_leaves_a_trained_monitor_untouched(tmp_path, damage: str) -> None:
    raw = save_checkpoint(monitor(steps=2), tmp_path / "m.safetensors").read_bytes()
    bad = {"half": raw[: len(raw) // 2], "last byte cut": raw[:-1], "last byte flipped": raw[:-1] + bytes([raw[-1] ^ 1]), "a byte appended": raw + b"x"}[damage]
    (tmp_path / "bad.safetensors").write_bytes(bad)
    m = monitor(steps=1)
    before = state_digest(m)
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "bad.safetensors", into=m)
    assert state_digest(m) == before


def test_a_setting_assigned_after_construction_is_what_the_checkpoint_records(tmp_path) -> None:
    """``est.standardize = ...`` after construction: the saved config and a rebuilt estimator follow it."""
    from reliability_wrapper import ReliabilityEstimator

    est = ReliabilityEstimator(3, hidden=(8,), seed=0)
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        est.update(torch.randn(64, 3, generator=g) * 5 + 2, torch.rand(64, 3, generator=g) * 40 - 20)
    est.standardize = not est.standardize
    assert est.config["standardize"] == est.standardize
    save_checkpoint(est, tmp_path / "est.safetensors")
    back = load_checkpoint(tmp_path / "est.safetensors")
    assert back.standardize == est.standardize
    x = torch.randn(16, 3, generator=g) * 5 + 2
    torch.testing.assert_close(back.reliability(x), est.reliability(x), rtol=0, atol=0)
