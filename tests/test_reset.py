"""``reset()`` of the estimators and ``ReliabilityMonitor.reset_estimators``: back to exactly untrained."""

import torch
from torch import nn

from reliability_wrapper import ReliabilityEstimator, ReliabilityMonitor, RNDEstimator

torch.set_num_threads(1)


def _trained(est, n=30, seed=0, rnd=False):
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        x = 0.5 + 0.1 * torch.randn(64, 6, generator=g)
        est.update(x) if rnd else est.update(x, 3 * torch.rand(64, 6, generator=g) - 1.5)
    return est


def test_reliability_reset_reads_zero_and_retrains_as_a_fresh_estimator():
    fresh = ReliabilityEstimator(6, seed=3)
    est = _trained(ReliabilityEstimator(6, seed=3), seed=1)
    probe = torch.randn(50, 6)
    assert est.reliability(probe).max() > 0
    est.reset()
    assert int(est.updates_) == 0 and not est.optimizer.state
    assert torch.equal(est.reliability(probe), torch.zeros(50))
    for name, t in fresh.state_dict().items():
        assert torch.equal(t, est.state_dict()[name]), name
    # retrained on the same batches it follows the fresh estimator exactly
    _trained(fresh, seed=2)
    _trained(est, seed=2)
    assert torch.equal(fresh.reliability(probe), est.reliability(probe))


def test_rnd_reset_restores_the_initial_predictor():
    fresh = RNDEstimator(6, seed=4)
    est = _trained(RNDEstimator(6, seed=4), rnd=True)
    probe = torch.randn(20, 6)
    assert not torch.equal(est.uncertainty(probe), fresh.uncertainty(probe))
    est.reset()
    assert int(est.updates_) == 0
    assert torch.equal(est.uncertainty(probe), fresh.uncertainty(probe))


def test_monitor_reset_estimators_scores_zero_on_the_packed_path_then_learns_again():
    policy = nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Linear(16, 3))
    mon = ReliabilityMonitor(policy, lambda n, g: 3 * torch.rand(n, 6, generator=g) - 1.5,
                             {"input": policy[0], "features": policy[2]}, seed=0)
    g = torch.Generator().manual_seed(0)
    data = 0.5 + 0.1 * torch.randn(512, 6, generator=g)
    for _ in range(40):
        mon.update(data[torch.randint(512, (128,), generator=g)])
    before = mon.score(data[:64]).reliability["both"]
    assert before.mean() > 0.05
    mon.reset_estimators()
    out = mon.score(data[:64])
    assert all(torch.equal(v, torch.zeros(64)) for v in out.reliability.values())
    assert all(int(e.updates_) == 0 for e in (*mon.reliability.values(), *mon.rnd.values()))
    for _ in range(40):
        mon.update(data[torch.randint(512, (128,), generator=g)])
    assert mon.score(data[:64]).reliability["both"].mean() > 0.05


def test_updates_train_under_no_grad_too():
    """An update called inside ``torch.no_grad()`` (as in a user's evaluation loop) still trains."""
    policy = nn.Sequential(nn.Linear(6, 8), nn.ReLU(), nn.Linear(8, 3))
    mon = ReliabilityMonitor(policy, lambda n, g: 3 * torch.rand(n, 6, generator=g) - 1.5, seed=0)
    est, rnd = ReliabilityEstimator(6, seed=1), RNDEstimator(6, seed=2)
    x = 0.5 + 0.1 * torch.randn(32, 6, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        mon.update(x)
        est.update(x, torch.rand(32, 6))
        rnd.update(x)
        assert not torch.is_grad_enabled()  # the caller's mode is left as it was
    assert int(est.updates_) == int(rnd.updates_) == 1
    assert all(int(e.updates_) == 1 for e in (*mon.reliability.values(), *mon.rnd.values()))
    assert est.reliability(x).max() > 0
