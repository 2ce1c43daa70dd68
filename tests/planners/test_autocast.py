"""The planners' shared autocast context and its warning on CPUs without native bfloat16."""

import warnings

import pytest
import torch

from torchrl_goalplan.planners import common
from torchrl_goalplan.planners.common import planner_autocast


def test_disabled_without_dtype_and_enabled_with_one():
    a, b = torch.randn(4, 3), torch.randn(3, 5)
    with planner_autocast("cpu", None):
        assert (a @ b).dtype == torch.float32
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with planner_autocast(torch.device("cpu"), torch.bfloat16):
            assert (a @ b).dtype == torch.bfloat16


def test_warns_for_bfloat16_on_a_cpu_that_emulates_it(monkeypatch):
    monkeypatch.setattr(common, "cpu_has_native_bfloat16", lambda: False)
    with pytest.warns(RuntimeWarning, match="without native bfloat16"):
        planner_autocast("cpu", torch.bfloat16)


def test_silent_when_the_cpu_has_bfloat16_or_no_low_precision(monkeypatch):
    monkeypatch.setattr(common, "cpu_has_native_bfloat16", lambda: True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        planner_autocast("cpu", torch.bfloat16)
    monkeypatch.setattr(common, "cpu_has_native_bfloat16", lambda: False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        planner_autocast("cpu", None)
        planner_autocast("cpu", torch.float16)  # only bfloat16 is known to be emulated


def test_native_bfloat16_probe_returns_a_bool():
    assert isinstance(common.cpu_has_native_bfloat16(), bool)


def _independent_speedup(rows=2048, width=512, repeats=3):
    """fp32 / bf16 time of a matmul of another shape than the probe's (an independent check)."""
    import time

    best = {}
    for dtype in (torch.float32, torch.bfloat16):
        x, w = torch.randn(rows, width).to(dtype), torch.randn(width, width).to(dtype)
        x @ w
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            x @ w
            times.append(time.perf_counter() - t0)
        best[dtype] = min(times)
    return best[torch.float32] / best[torch.bfloat16]


def test_native_bfloat16_agrees_with_a_measurement():
    speedup = _independent_speedup()
    if 0.7 < speedup < 1.4:
        pytest.skip(f"bfloat16 / float32 too close to call here ({speedup:.2f}x)")
    assert common.bfloat16_matmul_speedup() > 0
    assert common.cpu_has_native_bfloat16() == (speedup > 1), speedup


def test_planner_warns_where_bfloat16_is_measured_slower(tiny_cem):
    if common.cpu_has_native_bfloat16():
        pytest.skip("bfloat16 matmuls are not slower than float32 on this CPU")
    planner = tiny_cem(autocast_dtype=torch.bfloat16)
    with pytest.warns(RuntimeWarning, match=r"measured [0-9.]+x slower than float32"):
        planner.plan(torch.zeros(1, 2), torch.ones(1, 2))


def test_bfloat16_probe_leaves_the_global_rng_alone():
    common.bfloat16_matmul_speedup.cache_clear()
    torch.manual_seed(3)
    expected = torch.rand(4)
    torch.manual_seed(3)
    common.bfloat16_matmul_speedup(rows=64, width=32, repeats=1)
    assert torch.equal(torch.rand(4), expected)
