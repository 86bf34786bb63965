"""What the far-state factor costs on the trained states themselves.

By design the factor is 1 up to ``tail``, a running 0.99-quantile of the trained rows'
mean squared z-score, so about 1% of fresh trained rows lie beyond it and are reduced
smoothly; the rest are untouched. A thresholded monitor calibrated on trained states
absorbs that share (``docs/far_states.md``). The benchmarks' knob for the quantile
(``common.set_tail_quantile``) moves ``tail`` and that share, nothing else.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from common import set_tail_quantile
from reliability_wrapper import BoxSampler, ReliabilityEstimator, ReliabilityMonitor
from reliability_wrapper.estimator import softsign_distance


def skewed(n: int, gen: torch.Generator, d: int = 6) -> torch.Tensor:
    """Heavy-tailed, skewed, mixed-scale rows: exponential, Student-t-like and uniform features."""
    e = -torch.log(torch.rand(n, d // 3, generator=gen))
    t = torch.randn(n, d // 3, generator=gen) / torch.rand(n, 1, generator=gen).add(0.3)
    u = torch.rand(n, d - 2 * (d // 3), generator=gen)
    return torch.cat([3.0 * e, 0.1 * t, 100.0 * u], 1) + 5.0


@pytest.mark.parametrize(("kw", "below_half"), [({}, 0.005), ({"far_neighbours": 256}, 0.01)])
def test_factor_reduces_only_about_one_percent_of_fresh_trained_rows_and_leaves_the_rest_untouched(kw: dict, below_half: float) -> None:
    # the per-feature factor alone (the default), and with the nearest-row factor (far_neighbours=256):
    # each lowers the trained rows beyond its own running 0.99-quantile (measured: 1.1% and 1.4-1.5% below 1,
    # 0.40-0.46% and 0.64-0.72% below 0.5, seeds 0 and 1)
    gen = torch.Generator().manual_seed(0)
    est = ReliabilityEstimator(6, seed=0, **kw)
    box = BoxSampler([-50.0] * 6, [150.0] * 6)
    for _ in range(400):
        est.update(skewed(256, gen), box(256, gen))
    fresh = skewed(20_000, gen)
    f = est.far_factor(fresh)
    assert 0.002 <= (f < 1).float().mean() <= 0.03  # the tail beyond the running 0.99-quantile, not more
    assert (f < 0.5).float().mean() <= below_half
    with torch.no_grad():
        plain = softsign_distance(est.reference(fresh), est.evaluator(fresh))
    rel = est.reliability(fresh)
    inside = f == 1
    assert torch.equal(rel[inside], plain[inside])  # trained rows within the tail: the paper's score exactly
    beyond = ~inside & (plain > 0)
    assert beyond.any() and (rel[beyond] < plain[beyond]).all()  # beyond the tail: reduced, never raised


def test_tail_quantile_knob_moves_the_tail_and_the_share_of_reduced_trained_rows() -> None:
    policy = nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Linear(16, 3))
    shares, tails = {}, {}
    for q in (0.99, 1.0):
        mon = ReliabilityMonitor(policy, BoxSampler([-50.0] * 6, [150.0] * 6), seed=1, rnd=False)
        if q != 0.99:
            set_tail_quantile(mon, q)
        gen = torch.Generator().manual_seed(2)  # the same trained batches for both
        for _ in range(150):
            mon.update(skewed(256, gen))
        fresh = skewed(8_192, gen)
        est = mon.reliability["input"]
        shares[q] = float((est.far_factor(mon.features(fresh)["input"]) < 1).float().mean())
        tails[q] = float(est.standardizer.tail)
        mon.detach()
    assert tails[1.0] > tails[0.99] and shares[1.0] < shares[0.99]
