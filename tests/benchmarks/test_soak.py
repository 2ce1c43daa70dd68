"""The soak benchmark at a tiny size: 3 kills (SIGKILL and SIGTERM), then identical runs."""

import json
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).parents[2] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
from soak_resume import main  # noqa: E402


def test_three_kills_leave_the_run_identical_to_an_uninterrupted_one(tmp_path):
    assert main(["--smoke", "--out", str(tmp_path / "soak")]) == 0
    result = json.loads((tmp_path / "soak" / "soak.json").read_text())
    assert result["interruptions"] + 1 <= result["starts"]
    assert result["max_abs_difference"] == 0.0 and result["logs_identical"]
    assert result["tensors"] > 10 and result["log_rows"] > 10
