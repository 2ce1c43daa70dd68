"""End-to-end smoke test of examples/mbold/train.py: results table, checkpoint, resume."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "mbold" / "train.py"
TINY = [
    "--quick",
    "--steps",
    "40",
    "--episodes",
    "6",
    "--goals",
    "2",
    "--eval-envs",
    "2",
    "--cem-candidates",
    "20",
    "--checkpoint-every",
    "20",
]


def _run(run_dir: Path, *extra: str) -> str:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), HF_HUB_OFFLINE="1")
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *TINY, "--run-dir", str(run_dir), *extra],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


@pytest.mark.timeout(600)
def test_train_script_writes_results_and_resumes(tmp_path):
    run_dir = tmp_path / "run"
    out = _run(run_dir)
    assert "| method | success |" in out
    results = run_dir / "results.md"
    assert results.is_file()
    rows = list(csv.DictReader(open(run_dir / "results.csv")))
    assert [r["method"] for r in rows] == ["cem_distance", "cem_state_mse", "actor", "q_shooting"]
    assert all(int(r["episodes"]) == 2 for r in rows)
    assert all(0.0 <= float(r["ci95_low"]) <= float(r["ci95_high"]) <= 1.0 for r in rows)
    ckpts = sorted((run_dir / "checkpoints").glob("step_*.pt"))
    assert ckpts and ckpts[-1].name == "step_000000040.pt"
    assert not list((run_dir / "checkpoints").glob("*.tmp"))
    assert list(run_dir.glob("test_goals_*.pt"))
    # the plot and MBOLD's figure-6 heatmap: distances over the x-y grid, finite, >= 0
    assert (run_dir / "results.png").stat().st_size > 0
    assert (run_dir / "distance_heatmap.png").stat().st_size > 0
    heat = torch.load(run_dir / "distance_heatmap.pt")
    assert heat["distance"].shape == (heat["y"].numel(), heat["x"].numel())
    assert torch.isfinite(heat["distance"]).all() and (heat["distance"] >= 0).all()
    assert list((run_dir / "logs").rglob("*.csv"))

    # same run dir, more steps: resumes at step 40 (the finished steps are skipped), reuses the
    # dataset and the test goals
    out2 = _run(run_dir, "--steps", "60", "--methods", "actor")
    assert "resumed from" in out2 and "(step 40)" in out2
    assert "collecting" not in out2
    ckpts = sorted((run_dir / "checkpoints").glob("step_*.pt"))
    assert [c.name for c in ckpts] == ["step_000000040.pt", "step_000000060.pt"]
    logs = (run_dir / "logs").rglob("loss_qvalue.csv")
    steps = [int(line.split(",")[0]) for f in logs for line in open(f) if line.strip()]
    assert steps == sorted(steps) and len(steps) == len(set(steps))  # no step trained twice


def _load_train_module():
    """Imports examples/mbold/train.py as a module (registered: its dataclasses need it)."""
    import importlib.util

    name = "mbold_train_script"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, SCRIPT)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def test_collection_and_reset_flags_reach_the_env_and_policy():
    train = _load_train_module()
    default = train.parse_args(["--task", "push-v3"])
    assert default.env_kwargs == {} and default.policy_std is None  # defaults unchanged
    cfg = train.parse_args(
        [
            "--task",
            "push-v3",
            "--episode-steps",
            "50",
            "--eval-steps",
            "40",
            "--noise-std",
            "1",
            "1",
            "0.2",
            "0.3",
            "--reset-hand-z",
            "0.04",
            "--reset-obj-offset",
            "0.03",
        ]
    )
    assert cfg.episode_steps == 50 and cfg.eval_steps == 40
    assert cfg.policy_std == (1.0, 1.0, 0.2, 0.3)
    kw = cfg.env_kwargs
    assert kw["hand_low"][2] == kw["hand_high"][2] == 0.04
    assert kw["obj_offset"] == 0.03
    # the factory accepts them and resets the hand at that height
    env = train.make_env("push-v3", seed=0, **kw)
    td = env.reset()
    assert abs(float(td["observation"][2]) - 0.04) < 0.01
    env.close()
    assert train.parse_args(["--noise-std", "0.5"]).policy_std == 0.5


@pytest.mark.parametrize(
    "argv",
    [
        ["--task", "push-v3", "--noise-std", "1", "1"],
        ["--task", "push-v3", "--noise-std", "-1"],
        ["--task", "push-v3", "--reset-obj-offset", "0"],
    ],
)
def test_bad_collection_flags_raise(argv):
    train = _load_train_module()
    with pytest.raises(ValueError):
        train.parse_args(argv)
