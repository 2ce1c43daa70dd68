"""The short examples run as written, end to end, at tiny sizes.

Each runs as ``__main__`` in this process (``runpy``, with its command line in ``sys.argv``):
the same code path as ``python examples/...``, without a fresh interpreter's imports.
"""

import contextlib
import io
import json
import re
import runpy
import sys
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.cli import main as cli_main

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def run_example(relpath: str, *args: str) -> str:
    """Runs ``examples/<relpath>`` with ``args`` as ``__main__``; returns what it printed."""
    path = EXAMPLES / relpath
    argv, threads = sys.argv, torch.get_num_threads()
    out = io.StringIO()
    sys.argv = [str(path), *args]
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_path(str(path), run_name="__main__")
    finally:
        sys.argv = argv
        torch.set_num_threads(threads)  # the examples set one thread
    return out.getvalue()


def test_mbold_states(tmp_path):
    out = run_example(
        "mbold/mbold_states.py", "--episodes", "4", "--steps", "20", "--goals", "1",
        "--root", str(tmp_path),
    )  # fmt: skip
    assert re.search(r"CEM \+ learned distance, reach-v3: [01]/1 goals reached", out), out
    assert (tmp_path / "data_reach-v3_4_s0" / "meta" / "info.json").is_file()  # a LeRobot dataset


@pytest.fixture(scope="module")
def goplan_example(tmp_path_factory):
    """examples/goplan/goplan_fetch.py at a tiny size; returns (stdout, its dataset folder)."""
    root = tmp_path_factory.mktemp("goplan_example")
    out = run_example(
        "goplan/goplan_fetch.py", "--episodes", "4", "--pretrain-steps", "10", "--rounds", "1",
        "--reanalysed", "2", "--finetune-steps", "5", "--goals", "1", "--root", str(root),
    )  # fmt: skip
    return out, root / "data_4_s0"


def test_goplan_fetch(goplan_example):
    out, data = goplan_example
    returns = re.findall(r"^(prior \(z = 0\)|GOPlan planner): mean return ([\d.]+)", out, re.M)
    assert [name for name, _ in returns] == ["prior (z = 0)", "GOPlan planner"], out
    assert all(0 <= float(r) <= 50 for _, r in returns)
    assert (data / "meta" / "info.json").is_file()


def test_ablate_proposals_on_a_recipe_run(goplan_example, tmp_path):
    _, data = goplan_example
    run = tmp_path / "run"
    tiny = dict(
        gan_cells=8, value_cells=8, dyn_cells=8, bc_cells=8, noise_dim=2, dyn_members=2,
        batch_size=16, pretrain_steps=4, bc_steps=2, finetune_rounds=0, num_candidates=2,
        num_copies=2, horizon=2, log_every=2, checkpoint_every=2, num_goals=1, eval_envs=1,
    )  # fmt: skip
    args = ["train", "goplan", "--run-dir", str(run), "--dataset-root", str(data)]
    args += ["--methods", "prior"]
    for key, value in tiny.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    assert cli_main(args) == 0
    out = run_example(
        "goplan/ablate_proposals.py", str(run), "--gan-steps", "2", "--mle-steps", "1"
    )
    rows = json.loads((run / "ablation_proposals.json").read_text())
    names = ["ACGAN (GOPlan prior)", "CGAN", "Gaussian", "weighted Gaussian", "CVAE"]
    names += ["weighted CVAE"]
    assert [r["method"] for r in rows] == [f"{n}, {m}" for n in names for m in ("alone", "planner")]
    assert all(r["episodes"] == 1 and 0 <= r["mean_return"] <= 50 for r in rows)
    assert "| CGAN, planner |" in out


def test_tap_hopper(tmp_path):
    out = run_example(
        "tap/tap_hopper.py", "--sac-steps", "200", "--random-episodes", "2", "--vqvae-steps",
        "3", "--prior-steps", "3", "--episodes", "2", "--max-steps", "4", "--root", str(tmp_path),
    )  # fmt: skip
    assert re.search(r"TAP on Hopper-v5: return -?[\d.]+ \+- [\d.]+ over 2", out), out
