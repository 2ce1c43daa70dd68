"""The TAP recipe: its phase schedule, resume across phases, config errors, CLI."""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.cli import main as cli_main
from torchrl_goalplan.recipes import ConfigError, TAPConfig, TAPRecipe, train

sys.path.insert(0, str(Path(__file__).parent))
from test_engine import read_scalar  # noqa: E402

TINY = dict(
    num_codes=16,
    code_dim=8,
    embed_dim=16,
    num_layers=1,
    num_heads=2,
    batch_size=16,
    vqvae_steps=8,
    prior_steps=6,
    bc_steps=6,
    bc_batch_size=16,
    bc_cells=16,
    beam_width=4,
    expansion=2,
    plan_horizon=6,
    log_every=2,
    checkpoint_every=4,
)


@pytest.fixture(scope="module")
def hopper_root(tmp_path_factory):
    """A tiny Hopper-v5 dataset: the replay of a 400-step SAC run plus 2 random episodes."""
    root = tmp_path_factory.mktemp("tap") / "dataset"
    cmd = [sys.executable, "-m", "torchrl_goalplan.cli", "reward-data", "--env", "Hopper-v5",
           "--root", str(root), "--sac-steps", "400", "--init-random-steps", "200",
           "--random-episodes", "2", "--seed", "0"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True)
    return root


def config(tmp_path, name, root, **kw):
    return TAPConfig(run_dir=str(tmp_path / name), dataset_root=str(root), **{**TINY, **kw})


def test_schedule_and_resume_across_phases(tmp_path, hopper_root):
    cfg = config(tmp_path, "ref", hopper_root)
    assert cfg.steps == 8 + 6 + 6
    ref = train(TAPRecipe(cfg), progress=False)
    logged = {p.name for p in (Path(cfg.run_dir) / "logs" / "scalars").iterdir()}
    assert {"vqvae", "prior", "bc"} <= logged
    assert set(read_scalar(cfg.run_dir, "vqvae/recon")) == {2, 4, 6, 8}
    assert set(read_scalar(cfg.run_dir, "prior/loss")) == {10, 12, 14}
    assert set(read_scalar(cfg.run_dir, "bc/loss")) == {16, 18, 20}
    # stopped inside the prior phase and resumed: the same logs and weights
    split = config(tmp_path, "split", hopper_root)
    assert train(TAPRecipe(split), progress=False, stop_after=11).step == 12
    resumed = train(TAPRecipe(split), progress=False)
    for key in ("vqvae/recon", "prior/loss", "prior/accuracy", "bc/loss"):
        assert read_scalar(split.run_dir, key) == read_scalar(cfg.run_dir, key), key
    for name in ("vqvae", "prior", "bc"):
        a, b = resumed.modules[name].state_dict(), ref.modules[name].state_dict()
        for k in a:
            assert torch.equal(a[k], b[k]), f"{name}.{k}"


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"plan_horizon": 16}, "multiples of latent_step"),
        ({"plan_horizon": 27}, "plan_horizon"),
        ({"methods": ("TAP", "TAP-magic")}, "TAP-magic"),
        ({"beam_width": 0}, "beam_width"),
    ],
)
def test_config_errors_name_the_field(override, match):
    with pytest.raises(ConfigError, match=match):
        replace(TAPConfig(), **override).validate()


def test_cli_trains_and_evaluates(tmp_path, hopper_root, capsys):
    run = tmp_path / "run"
    args = ["train", "tap", "--run-dir", str(run), "--dataset-root", str(hopper_root)]
    args += ["--eval-episodes", "2", "--eval-max-steps", "15", "--methods", "TAP", "BC"]
    for key, value in TINY.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    assert cli_main(args) == 0
    rows = json.loads((run / "results.json").read_text())
    assert [r["method"] for r in rows] == ["dataset (all episodes)", "TAP", "BC"]
    for r in rows[1:]:
        assert r["episodes"] == 2 and 1 <= r["mean_length"] <= 15
        assert r["return_ci95_low"] <= r["mean_return"] <= r["return_ci95_high"]
    assert "| TAP | 2 |" in capsys.readouterr().out
