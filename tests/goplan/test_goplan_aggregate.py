"""examples/goplan/aggregate.py: per-seed results -> mean over seeds, interval, plot."""

import csv
import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "goplan" / "aggregate.py"


def _load():
    spec = importlib.util.spec_from_file_location("goplan_aggregate", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _fake_run(path: Path, returns: dict[str, float], success: dict[str, float]) -> Path:
    path.mkdir()
    with open(path / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["method", "episodes", "return_mean", "success_mean"])
        writer.writeheader()
        for m, r in returns.items():
            writer.writerow(
                {"method": m, "episodes": 25, "return_mean": r, "success_mean": success[m]}
            )
    (path / "learning_curve.json").write_text(json.dumps([{"round": 0, "return": 40.0}]))
    return path


def test_aggregate_mean_interval_and_pooled_success(tmp_path):
    pytest.importorskip("matplotlib")
    agg = _load()
    runs = [
        _fake_run(tmp_path / "s0", {"GCSL": 40.0, "GOPlan": 46.0}, {"GCSL": 0.8, "GOPlan": 1.0}),
        _fake_run(tmp_path / "s1", {"GCSL": 44.0, "GOPlan": 48.0}, {"GCSL": 0.6, "GOPlan": 0.96}),
    ]
    table = agg.main([str(r) for r in runs] + ["--out", str(tmp_path / "out")])
    _, summary = agg.aggregate(runs)
    assert summary["GCSL"]["mean"] == pytest.approx(42.0)
    assert summary["GCSL"]["low"] < 42.0 < summary["GCSL"]["high"]
    assert summary["GOPlan"]["success"] == pytest.approx((25 + 24) / 50)
    assert "| GOPlan | 2 x 25 | 47.00 |" in table
    assert (tmp_path / "out" / "summary.md").read_text() == table
    assert (tmp_path / "out" / "learning_curves.png").stat().st_size > 0


def test_aggregate_proposals_means_over_seeds(tmp_path):
    agg = _load()
    runs = []
    for i, (alone, planned) in enumerate(((40.0, 44.0), (42.0, 48.0))):
        run = tmp_path / f"s{i}"
        run.mkdir()
        res = {
            "ACGAN": {
                "alone": {"returns": [alone, alone + 2.0], "success": [1.0, 1.0]},
                "planner": {"returns": [planned] * 2, "success": [1.0, 0.0]},
            }
        }
        (run / "ablation_proposals.json").write_text(json.dumps(res))
        runs.append(run)
    table = agg.main([str(r) for r in runs] + ["--out", str(tmp_path / "out"), "--proposals"])
    # alone: per-seed means 41 and 43 -> 42; planner: 44 and 48 -> 46
    assert "| ACGAN | 42.00 [" in table
    assert "] | 46.00 [" in table and table.rstrip().endswith("| 44.00, 48.00 |")
    assert (tmp_path / "out" / "proposals.md").read_text() == table
