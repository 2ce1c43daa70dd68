"""The mean over a run's last kept checkpoints (``recipes.checkpoint_mean``, ``eval --last``)."""

from __future__ import annotations

import pytest

from torchrl_goalplan.recipes.checkpoint_mean import (
    mean_over_checkpoints,
    mean_over_checkpoints_table,
)
from torchrl_goalplan.training import wilson_interval


def test_mean_over_checkpoints_pools_successes_and_averages_rates():
    def rows(a, b, tasks):
        return [
            {"method": "gcsl", "successes": a, "episodes": 10, "success_rate": a / 10,
             "reached": a, "mean_return": float(a), "per_task": tasks},
            {"method": "wgcsl", "successes": b, "episodes": 20, "success_rate": b / 20,
             "mean_return": float(b)},
        ]  # fmt: skip

    out = mean_over_checkpoints(
        [
            (100, rows(2, 4, {"1": [2, 5], "2": [0, 5]})),
            (200, rows(6, 20, {"1": [5, 5], "2": [1, 5]})),
        ]
    )
    gcsl, wgcsl = out
    assert gcsl["steps"] == [100, 200] and [c["successes"] for c in gcsl["per_checkpoint"]] == [
        2,
        6,
    ]
    assert (gcsl["successes"], gcsl["episodes"], gcsl["reached"]) == (8, 20, 8)
    assert gcsl["success_rate"] == pytest.approx(0.4)
    assert gcsl["mean_success_rate"] == pytest.approx((0.2 + 0.6) / 2)
    assert (gcsl["ci95_low"], gcsl["ci95_high"]) == pytest.approx(wilson_interval(8, 20))
    assert gcsl["per_task"] == {"1": [7, 10], "2": [1, 10]} and gcsl["mean_return"] == 4.0
    # a row without per-task counts: pooled the same way, no per_task
    assert (wgcsl["successes"], wgcsl["episodes"]) == (24, 40) and "per_task" not in wgcsl
    table = mean_over_checkpoints_table(out)
    assert "| gcsl | 20.0% (2/10) | 60.0% (6/10) | 40.0% | 40.0% (8/20) [" in table
    assert "7/10, 1/10" in table
    with pytest.raises(ValueError, match="step 200 has the methods"):
        mean_over_checkpoints([(100, rows(1, 1, {})), (200, rows(1, 1, {})[:1])])
    with pytest.raises(ValueError, match="at least one"):
        mean_over_checkpoints([])
