"""The GOPlan example end to end in a subprocess, with a tiny budget, then resumed."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "examples" / "goplan" / "train.py"

TINY = [
    "--quick",
    "--num-episodes", "6",
    "--collect-envs", "1",
    "--gan-cells", "32",
    "--value-cells", "32",
    "--dyn-cells", "32",
    "--bc-cells", "32",
    "--dyn-members", "2",
    "--noise-dim", "4",
    "--batch-size", "32",
    "--pretrain-steps", "25",
    "--bc-steps", "15",
    "--checkpoint-every", "10",
    "--finetune-rounds", "2",
    "--num-intra", "4",
    "--num-inter", "4",
    "--finetune-steps", "5",
    "--num-candidates", "3",
    "--num-copies", "2",
    "--horizon", "3",
    "--num-test-goals", "2",
    "--eval-envs", "2",
]  # fmt: skip


def _run(run_dir: Path, *extra: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), HF_HUB_OFFLINE="1")
    return subprocess.run(
        [sys.executable, str(SCRIPT), *TINY, "--run-dir", str(run_dir), *extra],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=300,
    )


@pytest.mark.timeout(600)
def test_train_script_writes_results_and_resumes(tmp_path):
    run_dir = tmp_path / "run"
    first = _run(run_dir)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]

    # results table (markdown + CSV), checkpoint, test goals, logs
    table = (run_dir / "results.md").read_text()
    methods = ["GCSL", "WGCSL", "prior (AW-CGAN)", "GOPlan", "GOPlan2"]
    for method in methods:
        assert f"| {method} |" in table
        assert f"| {method} |" in first.stdout  # the table is printed
    with open(run_dir / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == methods
    for r in rows:
        assert int(r["episodes"]) == 2
        assert 0.0 <= float(r["return_mean"]) <= 50.0
        assert 0.0 <= float(r["success_mean"]) <= 1.0
        assert (
            float(r["return_ci95_low"]) <= float(r["return_mean"]) <= float(r["return_ci95_high"])
        )
    ckpt = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert ckpt["stage"] == "done"
    assert set(ckpt["results"]) == set(methods)
    # learning curve: the prior (round 0) and one point per finetuning round
    assert [p["round"] for p in ckpt["curve"]] == [0, 1, 2]
    assert (run_dir / "learning_curve.png").stat().st_size > 0
    assert {"generator", "finetuned", "dynamics", "value_loss", "gcsl", "wgcsl_loss"} <= set(
        ckpt["models"]
    )
    assert {"generator", "discriminator", "value", "dynamics"} <= set(ckpt["optimizers"])
    assert ckpt["reanalysis"] is not None and ckpt["reanalysis"].shape[0] > 0
    assert (run_dir / "test_goals.pt").is_file()
    assert not list(run_dir.glob("*.tmp"))
    assert list((run_dir / "logs").rglob("*.csv")), "CSVLogger wrote nothing"

    # second invocation: every stage is skipped, the dataset is loaded, the same table comes out
    second = _run(run_dir)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert "resuming from" in second.stdout
    assert "loading the existing dataset" in second.stdout
    for stage in ("pretrain", "bc", "finetune", "eval"):
        assert f"stage {stage}: done (checkpoint), skipping" in second.stdout
    assert (run_dir / "results.md").read_text() == table


def test_train_script_resumes_inside_a_stage(tmp_path):
    """A checkpoint in the middle of pretraining continues from its step, not from 0."""
    run_dir = tmp_path / "run"
    first = _run(run_dir, "--pretrain-steps", "20", "--bc-steps", "0", "--finetune-rounds", "0")
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    ckpt = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    # rewind the checkpoint to the middle of pretraining (step 10)
    ckpt.update(stage="pretrain", step=10, results={})
    torch.save(ckpt, run_dir / "checkpoint.pt")
    second = _run(run_dir, "--pretrain-steps", "20", "--bc-steps", "0", "--finetune-rounds", "0")
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert "stage 'pretrain', step 10" in second.stdout
    assert "10/20" in second.stderr  # tqdm starts at the checkpoint's step


def test_train_script_refuses_foreign_run_dir(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("a user file")
    out = _run(run_dir)
    assert out.returncode != 0
    assert "no checkpoint of this script" in out.stderr
    assert (run_dir / "notes.txt").read_text() == "a user file"


def test_train_script_stop_after_bc_then_resume_a_copy_with_other_finetuning(tmp_path):
    """``--stop-after bc`` leaves a checkpoint before finetuning; a copy resumed with a mixed
    finetuning batch (``--finetune-data-fraction``) and the code's fake weighting finishes and
    records the changed flags."""
    import shutil

    run_dir = tmp_path / "run"
    first = _run(run_dir, "--stop-after", "bc", "--finetune-rounds", "1")
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert "stop_after bc" in first.stdout
    ckpt = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert (ckpt["stage"], ckpt["step"], ckpt["results"]) == ("finetune", 0, {})
    assert not (run_dir / "results.md").exists()

    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    flags = ["--finetune-rounds", "1", "--finetune-data-fraction", "0.5"]
    second = _run(copy, *flags, "--fake-weighting", "mean")
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert "stage pretrain: done (checkpoint), skipping" in second.stdout
    assert "stage bc: done (checkpoint), skipping" in second.stdout
    assert "| GOPlan |" in (copy / "results.md").read_text()
    changes = (copy / "config_changes.jsonl").read_text()
    assert "finetune_data_fraction" in changes and "stop_after" in changes
    assert '"finetune_data_fraction": 0.5' in (copy / "config.json").read_text()
    # the source run dir is untouched
    assert not (run_dir / "results.md").exists()

    # more rounds than the finished run: finetuning continues at round 1, then a new evaluation
    third = _run(copy, "--finetune-rounds", "2", *flags[2:], "--fake-weighting", "mean")
    assert third.returncode == 0, third.stdout[-3000:] + third.stderr[-3000:]
    assert "extending finetuning from 1 to 2 rounds" in third.stdout
    ckpt = torch.load(copy / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert ckpt["stage"] == "done"
    assert [p["round"] for p in ckpt["curve"]] == [0, 1, 2]
    assert "| GOPlan |" in (copy / "results.md").read_text()


@pytest.mark.parametrize(
    "flags",
    [
        ["--finetune-data-fraction", "1.0"],
        ["--finetune-data-fraction", "-0.1"],
        ["--fake-weighting", "max"],
        ["--stop-after", "eval"],
    ],
)
def test_train_script_rejects_bad_flags(flags):
    import importlib.util

    spec = importlib.util.spec_from_file_location("goplan_train", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
    finally:
        sys.modules.pop(spec.name, None)
    with pytest.raises(ValueError):
        module.parse_config(flags)
