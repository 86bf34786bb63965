"""Everything follows .to(device) like any module. On this CPU-only CI the accelerator case
runs only where one exists; the CPU and dtype cases always run."""

import pytest
import torch
from torch import nn

from reliability_wrapper import BoxSampler, ReliabilityMonitor, ReliabilitySwitch, input_of

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_monitor_and_switch_follow_the_policy_device(device):
    policy = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 2)).to(device)
    mon = ReliabilityMonitor(policy, BoxSampler([-2.0] * 3, [2.0] * 3), {"input": input_of(policy), "features": policy[1]})
    assert all(p.device.type == device for p in mon.parameters())
    x = torch.randn(32, 3, device=device)
    before = mon.score(x).reliability["both"]
    assert before.device.type == device and torch.count_nonzero(before) == 0
    for _ in range(20):
        mon.update(x)
    after = mon.score(x)
    assert float(after.reliability["both"].mean()) > 0
    out = ReliabilitySwitch([mon, mon])(x)
    assert out.action.device.type == device


def test_monitor_moves_with_to():
    policy = nn.Sequential(nn.Linear(3, 4))
    mon = ReliabilityMonitor(policy, BoxSampler([-1.0] * 3, [1.0] * 3)).to(torch.float64)
    assert all(p.dtype == torch.float64 for p in mon.parameters())
    mon.update(torch.randn(4, 3))
    assert mon.score(torch.randn(2, 3)).reliability["input"].dtype == torch.float64
