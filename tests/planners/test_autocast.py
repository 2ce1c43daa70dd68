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
