"""Small CPU batches scored in numpy agree with the packed torch path and the unfused reference."""

from __future__ import annotations

import copy
import warnings

import pytest
import torch
from torch import nn

from reliability_wrapper import BoxSampler, ReliabilityInputError, ReliabilityMonitor, input_of
from reliability_wrapper._small_batch import SmallBatch
from reliability_wrapper.fused import PackedEstimators

torch.set_num_threads(1)


def monitor(rnd: bool = True, seed: int = 0, taps: tuple[str, ...] = ("input", "features"), **kw: object) -> ReliabilityMonitor:
    torch.manual_seed(seed)
    pol = nn.Sequential(nn.Linear(20, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 9))
    points = {"input": input_of(pol), "features": input_of(pol[4])}
    rnd_kw = kw.pop("rnd_kwargs", {k: v for k, v in kw.items() if k in ("hidden", "out_features", "activation")})
    m = ReliabilityMonitor(pol, BoxSampler(-torch.ones(20), torch.ones(20)), {t: points[t] for t in taps}, rnd=rnd,
                           estimator_kwargs=kw, rnd_kwargs=rnd_kw, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    for _ in range(5):
        m.update(torch.randn(64, 20, generator=g) * 0.3)
    return m


def scores(m: ReliabilityMonitor, obs: torch.Tensor, numpy_rows: int | None) -> tuple[dict, dict]:
    """Reliability and RND of ``obs``: unfused (``None``), packed torch (0) or numpy (``numpy_rows``)."""
    m.fused = numpy_rows is not None
    m._scorer.numpy_rows = numpy_rows or 0
    out = m.score(obs)
    return out.reliability, out.rnd


def assert_same(a: tuple[dict, dict], b: tuple[dict, dict], rtol: float = 1e-5) -> None:
    for x, y in zip(a, b):
        assert list(x) == list(y)  # same keys, same order
        for k in x:
            torch.testing.assert_close(x[k], y[k], rtol=rtol, atol=1e-6)


CASES = [
    {},  # the defaults: softsign (8, 8) x 4, far-state factor, input gate
    {"far_decay": None},
    {"activation": "relu", "hidden": (16, 12), "out_features": 3},
    {"activation": "tanh", "hidden": (10,), "out_features": 5},
    {"activation": "elu", "hidden": (8, 8, 8)},
    {"standardize": True},
    {"rnd_kwargs": {"hidden": (6,), "out_features": 2}},  # reliability and RND of other shapes: two groups
]


@pytest.mark.parametrize("kw", CASES, ids=str)
@pytest.mark.parametrize("rnd", [False, True])
@pytest.mark.parametrize("batch", [1, 5, 20])
def test_numpy_path_agrees_with_torch_and_unfused(kw: dict, rnd: bool, batch: int) -> None:
    m = monitor(rnd=rnd, **copy.deepcopy(kw))
    obs = torch.randn(batch, 20, generator=torch.Generator().manual_seed(7)) * 0.6
    if batch > 1:
        obs[0] *= 8.0  # one far row: its factor is below 1
    small = scores(m, obs, 64)
    layout = next(iter(m._scorer._layouts.values()))
    assert isinstance(layout.small, SmallBatch) and batch <= layout.small.max_rows  # the numpy path really ran
    assert float(small[0]["both"].max()) > 0
    assert_same(small, scores(m, obs, 0))
    assert_same(small, scores(m, obs, None))


@pytest.mark.parametrize("taps", [("input",), ("features",)])
def test_one_tap_and_no_gate(taps: tuple[str, ...]) -> None:
    m = monitor(rnd=True, taps=taps)
    obs = torch.randn(3, 20) * 2
    assert_same(scores(m, obs, 64), scores(m, obs, None))
    m.input_factor = False
    assert_same(scores(m, obs, 64), scores(m, obs, None))


def test_float64() -> None:
    m = monitor(rnd=True)
    m.double()
    m.policy.double()
    obs = torch.randn(4, 20, dtype=torch.float64)
    small = scores(m, obs, 64)
    assert small[0]["both"].dtype == torch.float64
    assert_same(small, scores(m, obs, None), rtol=1e-10)


def test_batches_past_numpy_rows_take_the_torch_path() -> None:
    m = monitor(rnd=False)
    m._scorer.numpy_rows = 4
    m.score(torch.randn(5, 20))
    assert all(lay.small is False for lay in m._scorer._layouts.values())  # never built
    m.score(torch.randn(4, 20))
    (layout,) = m._scorer._layouts.values()
    assert isinstance(layout.small, SmallBatch)


def test_products_stay_on_the_calling_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    """Past ``max_rows`` (a product of more than 2^18 multiply-adds) the torch path runs."""
    m = monitor(rnd=True, hidden=(32, 32))
    m._scorer.numpy_rows = 512
    m.score(torch.randn(1, 20))
    (layout,) = m._scorer._layouts.values()
    small = layout.small
    widest = max(w.size for g in small.groups for w in (g.w1, *(h for h, _ in g.hidden), g.wl))
    assert small.max_rows == (1 << 18) // widest < 512
    calls: list[int] = []
    original = SmallBatch.__call__
    monkeypatch.setattr(SmallBatch, "__call__", lambda self, xs, *a: calls.append(len(xs["input"])) or original(self, xs, *a))
    for rows in (small.max_rows, small.max_rows + 1):
        obs = torch.randn(rows, 20)
        assert_same(scores(m, obs, 512), scores(m, obs, None))
    assert calls == [small.max_rows]


def test_declines_an_activation_without_a_numpy_form() -> None:
    m = monitor(rnd=True, activation="gausswave")
    obs = torch.randn(3, 20)
    small = scores(m, obs, 64)
    assert all(lay.small is None for lay in m._scorer._layouts.values())
    assert_same(small, scores(m, obs, None))


def test_overflow_and_non_finite_rows_as_the_torch_path() -> None:
    m = monitor(rnd=True)
    huge = torch.full((2, 20), 3e38)
    huge[1] = 0.1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy RuntimeWarning leaks out
        small = scores(m, huge, 64)
    torch_path = scores(m, huge, 0)
    big = torch.finfo(torch.float32).max
    # the overflowing row: reliability 0 and RND saturated on the input tap in both paths (which other
    # products overflow at the edge of float range depends on each BLAS's summation order)
    for rel, unc in (small, torch_path):
        assert float(rel["input"][0]) == 0.0 and float(rel["both"][0]) == 0.0
        assert float(unc["input"][0]) == big
    assert_same(({k: v[1:] for k, v in small[0].items()}, {}), ({k: v[1:] for k, v in torch_path[0].items()}, {}))
    assert float(small[0]["both"][1]) > 0
    bad = torch.randn(3, 20)
    bad[1, 4] = float("nan")
    messages = []
    for rows in (64, 0):
        m._scorer.numpy_rows = rows
        with pytest.raises(ReliabilityInputError) as err:
            m._scorer({"input": bad, "features": torch.randn(3, 64)}, "input")
        messages.append(str(err.value))
    assert messages[0] == messages[1] and "input" in messages[0]


def test_scores_are_fresh_tensors() -> None:
    m = monitor(rnd=False)
    obs = torch.randn(2, 20)
    first = scores(m, obs, 64)[0]
    keep = {k: v.clone() for k, v in first.items()}
    for v in first.values():
        v.fill_(-1.0)
    again = scores(m, obs, 64)[0]
    for k in keep:
        torch.testing.assert_close(again[k], keep[k])


@pytest.mark.parametrize("bad", [-1, 1.5, True, "8"])
def test_numpy_rows_is_checked(bad: object) -> None:
    m = monitor(rnd=False)
    with pytest.raises(ValueError, match="numpy_rows"):
        PackedEstimators(m.reliability, m.rnd, numpy_rows=bad)
