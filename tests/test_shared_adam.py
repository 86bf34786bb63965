"""The shared fused Adam kernel of a training step is bit for bit each estimator's own ``optimizer.step()``."""

from __future__ import annotations

import copy

import torch
from torch import nn

import reliability_wrapper._pair as pair
from reliability_wrapper import BoxSampler, ReliabilityMonitor, input_of
from reliability_wrapper._adam import step_all

torch.set_num_threads(1)


def monitor() -> ReliabilityMonitor:
    torch.manual_seed(0)
    pol = nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(), nn.Linear(16, 3))
    return ReliabilityMonitor(pol, BoxSampler(-torch.ones(6), torch.ones(6)), {"input": input_of(pol), "features": input_of(pol[4])}, rnd=True)


def optimiser_states(m: ReliabilityMonitor) -> list[torch.Tensor]:
    return [v for e in (*m.reliability.values(), *m.rnd.values()) for st in e.optimizer.state.values() for v in st.values()]


def test_shared_kernel_equals_each_step(monkeypatch) -> None:
    a = monitor()
    b = copy.deepcopy(a)
    g = torch.Generator().manual_seed(3)
    batches = [torch.randn(64, 6, generator=g) * 0.4 for _ in range(6)]
    shared = []
    for x in batches:
        shared.append(a.update(x))
    monkeypatch.setattr(pair, "step_all", lambda opts: list(range(len(opts))))  # every optimiser through step()
    for x in batches:
        assert b.update(x) == shared.pop(0)
    sa, sb = a.state_dict(), b.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    oa, ob = optimiser_states(a), optimiser_states(b)
    assert len(oa) == len(ob) > 0 and all(torch.equal(x, y) for x, y in zip(oa, ob))


def test_hooked_or_fresh_optimisers_are_left_to_their_own_step() -> None:
    m = monitor()
    ests = [*m.reliability.values(), *m.rnd.values()]
    m.update(torch.randn(32, 6) * 0.3)
    calls = []
    ests[0].optimizer.register_step_post_hook(lambda opt, args, kwargs: calls.append(opt))
    ests[1].optimizer.state.clear()  # no state yet: Adam's step creates it
    for e in ests:
        for p in e.optimizer.param_groups[0]["params"]:
            p.grad = torch.zeros_like(p)
    assert step_all([e.optimizer for e in ests]) == [0, 1]
    m.update(torch.randn(32, 6) * 0.3)  # through the monitor: the hooked one still steps (and calls its hook)
    assert calls == [ests[0].optimizer]
