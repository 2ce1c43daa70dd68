import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.recipes import (
    ConfigError,
    RunDirError,
    make_logger,
    restore,
    train,
)
from torchrl_goalplan.recipes.engine import CHECKPOINT_FORMAT

sys.path.insert(0, str(Path(__file__).parent))
from toy_recipe import ToyConfig, ToyRecipe  # noqa: E402

TOY = Path(__file__).parent / "toy_recipe.py"


def read_scalar(run_dir, name):
    """{step: value} of a CSVLogger scalar; the last line wins for a step written twice."""
    path = Path(run_dir) / "logs" / "scalars" / f"{name}.csv"
    out = {}
    for line in path.read_text().splitlines():
        step, value = line.split(",")
        out[int(step)] = float(value)
    return out


def test_logs_window_means_and_checkpoints(tmp_path):
    cfg = ToyConfig(run_dir=str(tmp_path / "run"), steps=40, log_every=10, checkpoint_every=20)
    recipe = train(ToyRecipe(cfg), progress=False)
    assert recipe.step == 40
    parity = read_scalar(cfg.run_dir, "step_parity")
    assert parity == {10: 0.5, 20: 0.5, 30: 0.5, 40: 0.5}  # mean over each window of 10 steps
    assert set(read_scalar(cfg.run_dir, "loss_actor")) == {10, 20, 30, 40}
    assert (tmp_path / "run" / "logs" / "scalars" / "updates_per_second.csv").is_file()
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert ckpts == ["step_000000020.pt", "step_000000040.pt"]
    state = torch.load(tmp_path / "run" / "checkpoints" / ckpts[-1], weights_only=False)
    assert state["format"] == CHECKPOINT_FORMAT and state["step"] == 40
    assert (tmp_path / "run" / "config.yaml").read_text().startswith("recipe: toy\n")


def test_resume_is_bit_for_bit(tmp_path):
    kw = dict(steps=60, log_every=1, checkpoint_every=10)
    ref = train(ToyRecipe(ToyConfig(run_dir=str(tmp_path / "ref"), **kw)), progress=False)
    split = ToyConfig(run_dir=str(tmp_path / "split"), **kw)
    first = train(ToyRecipe(split), progress=False, stop_after=25)
    assert first.step == 25
    second = train(ToyRecipe(split), progress=False)
    assert second.step == 60
    assert read_scalar(split.run_dir, "loss_actor") == read_scalar(tmp_path / "ref", "loss_actor")
    for a, b in zip(ref.actor.parameters(), second.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    # a finished run does nothing more, and restore() finds its last step
    assert train(ToyRecipe(split), progress=False).step == 60
    assert restore(ToyRecipe(split)) == 60


def test_resume_after_kill_9_logs_the_same_losses(tmp_path):
    steps = 400
    ref = tmp_path / "ref"
    subprocess.run([sys.executable, str(TOY), str(ref), str(steps)], check=True)
    reference = read_scalar(ref, "loss_actor")
    assert len(reference) == steps
    run = tmp_path / "killed"
    kill_at = random.Random(os.getpid()).randint(60, 300)
    proc = subprocess.Popen([sys.executable, str(TOY), str(run), str(steps)])
    csv = run / "logs" / "scalars" / "loss_actor.csv"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if csv.is_file() and len(csv.read_text().splitlines()) >= kill_at:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    proc.wait()
    if proc.returncode != -signal.SIGKILL:
        pytest.skip("the run finished before it could be killed")
    logged_before = len(csv.read_text().splitlines())
    assert logged_before < steps
    resumed_from = restore(
        ToyRecipe(ToyConfig(run_dir=str(run), steps=steps, log_every=1, checkpoint_every=10))
    )
    assert 0 < resumed_from <= logged_before
    subprocess.run([sys.executable, str(TOY), str(run), str(steps)], check=True)
    resumed = read_scalar(run, "loss_actor")
    # the 50 steps after the checkpoint (logged again after the resume) and all later ones
    later = [s for s in reference if s > resumed_from]
    assert len(later) >= 50
    assert [resumed[s] for s in later] == [reference[s] for s in later]


def test_run_dir_refusals(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(RunDirError, match="holds files but no run"):
        train(ToyRecipe(ToyConfig(run_dir=str(foreign), steps=2)), progress=False)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.yaml").write_text("recipe: gcbc\n")
    with pytest.raises(RunDirError, match="is a run of recipe 'gcbc', not 'toy'"):
        train(ToyRecipe(ToyConfig(run_dir=str(other), steps=2)), progress=False)
    bad = tmp_path / "bad"
    (bad / "checkpoints").mkdir(parents=True)
    (bad / "config.yaml").write_text("recipe: toy\n")
    torch.save({"step": 3}, bad / "checkpoints" / "step_000000003.pt")
    with pytest.raises(RunDirError, match="not a checkpoint of torchrl_goalplan.recipes"):
        train(ToyRecipe(ToyConfig(run_dir=str(bad), steps=5)), progress=False)


def test_schedule_validation_and_loggers(tmp_path):
    with pytest.raises(ConfigError, match="must be a multiple of log_every"):
        ToyConfig(log_every=30, checkpoint_every=100)
    with pytest.raises(ConfigError, match="log_every must be >= 1"):
        ToyConfig(log_every=0)
    with pytest.raises(ConfigError, match="unknown logger"):
        make_logger("mlflow", tmp_path)
    for kind, package in (("tensorboard", "tensorboard"), ("wandb", "wandb")):
        try:
            __import__(package)
        except ImportError:
            with pytest.raises(ConfigError, match=f"pip install {package}"):
                make_logger(kind, tmp_path)


class _AutocastProbe(ToyRecipe):
    def update(self, step):
        x = torch.ones(2, 3) @ torch.ones(3, 4)  # a matmul inside the update
        out = super().update(step)
        out["bf16_matmul"] = torch.tensor(float(x.dtype == torch.bfloat16))
        out["weight_fp32"] = torch.tensor(
            float(next(self.actor.parameters()).dtype == torch.float32)
        )
        return out


@pytest.mark.parametrize("autocast", ["none", "bf16"])
def test_autocast_option_runs_updates_in_bfloat16_and_keeps_float32_weights(tmp_path, autocast):
    cfg = ToyConfig(run_dir=str(tmp_path / "run"), steps=4, log_every=2, autocast=autocast)
    train(_AutocastProbe(cfg), progress=False)
    assert read_scalar(cfg.run_dir, "bf16_matmul") == {
        2: float(autocast == "bf16"),
        4: float(autocast == "bf16"),
    }
    assert read_scalar(cfg.run_dir, "weight_fp32") == {2: 1.0, 4: 1.0}
    assert torch.isfinite(torch.tensor(list(read_scalar(cfg.run_dir, "loss_actor").values()))).all()


def test_a_dataset_folder_outside_the_run_is_pinned_as_an_absolute_path(tmp_path, monkeypatch):
    """tap-goal's shared data folder is relative to the working directory: the run's config
    records it absolute, so `eval RUN` from elsewhere finds it; a run-folder dataset is left."""
    from torchrl_goalplan.recipes.engine import _pin_shared_dataset
    from torchrl_goalplan.recipes.gcbc import GCBCConfig, GCBCRecipe
    from torchrl_goalplan.recipes.tap_goal import TAPGoalConfig, TAPGoalRecipe

    monkeypatch.chdir(tmp_path)
    cfg = TAPGoalConfig.from_sources(preset="quick", overrides=["--run-dir", "run"])
    tap = TAPGoalRecipe(cfg)
    _pin_shared_dataset(tap)
    assert tap.cfg.dataset_root == str(tmp_path / cfg.dataset_path)
    assert tap.cfg.steps == cfg.steps and tap.cfg.phases == cfg.phases
    gcbc = GCBCRecipe(GCBCConfig(run_dir="g"))
    _pin_shared_dataset(gcbc)
    assert gcbc.cfg.dataset_root == ""  # RUN/dataset moves with the run folder
