"""End-to-end test of examples/tap/train.py, tiny: results table, plot, checkpoint, resume."""

import csv
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.data.reward_tasks import SACConfig, make_mixed_reward_dataset

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "tap" / "train.py"
TINY = [
    "--quick",
    "--vqvae-steps", "8",
    "--prior-steps", "4",
    "--bc-steps", "4",
    "--batch-size", "8",
    "--bc-batch-size", "8",
    "--num-codes", "16",
    "--code-dim", "8",
    "--embed-dim", "16",
    "--num-layers", "1",
    "--horizon", "6",
    "--plan-horizon", "6",
    "--beam-width", "4",
    "--expansion", "2",
    "--eval-episodes", "2",
    "--eval-max-steps", "6",
    "--checkpoint-every", "4",
    "--methods", "TAP,TAP-uniform,BC",
]  # fmt: skip


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("tap_train_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    threads = torch.get_num_threads()
    yield module
    sys.modules.pop(spec.name, None)
    torch.set_num_threads(threads)
    torch.set_flush_denormal(False)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("tap") / "hopper_tiny"
    sac = SACConfig(total_steps=120, init_random_steps=80, batch_size=8, hidden=8)
    res = make_mixed_reward_dataset(root, "Hopper-v5", sac=sac, random_episodes=2, seed=0)
    assert res.num_frames > 0 and res.num_random_episodes == 2
    return root


def without_timings(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "decisions_per_s"} for r in rows]


def test_train_script_end_to_end_and_resume(script, dataset, tmp_path, monkeypatch, capsys):
    argv = [*TINY, "--dataset-root", str(dataset)]
    full = tmp_path / "full"
    rows = script.main([*argv, "--run-dir", str(full)])
    methods = [r["method"] for r in rows]
    assert methods[2:] == ["TAP", "TAP-uniform", "BC"] and methods[0].startswith("dataset")
    assert (full / "results.md").exists() and (full / "training.png").stat().st_size > 0
    assert (full / "config.json").exists()
    logs = list(full.rglob("*.csv"))
    assert any("vqvae" in p.parts for p in logs), logs  # TorchRL CSVLogger scalars
    for r in rows[2:]:
        assert int(r["episodes"]) == 2 and 1 <= float(r["mean_length"]) <= 6
        assert float(r["return_ci95_low"]) <= float(r["return_mean"])
    curve = torch.load(script.latest_checkpoint(full / "checkpoints"), weights_only=False)
    usage = curve["state"]["curves"]["vqvae"]
    assert all(0 < c["usage"] <= 1 and 1 <= c["perplexity"] <= 16 for c in usage)

    # a crash in the middle of the VQ-VAE stage (after its checkpoint at step 4), then resume
    crashed = tmp_path / "crashed"
    real_update, calls = script.update, [0]

    def crashing_update(*args, **kwargs):
        calls[0] += 1
        if calls[0] == 7:
            raise RuntimeError("simulated crash")
        return real_update(*args, **kwargs)

    monkeypatch.setattr(script, "update", crashing_update)
    with pytest.raises(RuntimeError, match="simulated crash"):
        script.main([*argv, "--run-dir", str(crashed)])
    monkeypatch.setattr(script, "update", real_update)
    capsys.readouterr()
    resumed = script.main([*argv, "--run-dir", str(crashed)])
    assert "resuming from" in capsys.readouterr().out
    # bit-for-bit the same run: models, optimiser steps, RNG streams and evaluation
    assert without_timings(resumed) == without_timings(rows)
    with open(crashed / "results.csv") as f:
        assert [r["method"] for r in csv.DictReader(f)] == methods
    a = torch.load(script.latest_checkpoint(full / "checkpoints"), weights_only=False)
    b = torch.load(script.latest_checkpoint(crashed / "checkpoints"), weights_only=False)
    for name in ("vqvae", "prior", "bc"):
        for k, v in a["models"][name].items():
            assert torch.equal(v, b["models"][name][k]), (name, k)
    # a finished run only rebuilds the table
    again = script.main([*argv, "--run-dir", str(crashed)])
    assert without_timings(again) == without_timings(rows)


def test_config_validation(script):
    with pytest.raises(ValueError, match="multiple"):
        script.parse_config(["--horizon", "7"])
    with pytest.raises(ValueError, match="unknown methods"):
        script.parse_config(["--methods", "TAP,CEM"])
    cfg = script.parse_config(["--quick", "--beam-width", "8"])
    assert cfg.beam_width == 8 and cfg.vqvae_steps == script.QUICK["vqvae_steps"]


def test_aggregate_over_seeds(tmp_path):
    spec = importlib.util.spec_from_file_location("tap_aggregate", SCRIPT.with_name("aggregate.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    runs = []
    for i, (tap, bc) in enumerate([(10.0, 5.0), (20.0, 7.0)]):
        run = tmp_path / f"s{i}"
        run.mkdir()
        with open(run / "results.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["method", "return_mean"])
            w.writeheader()
            w.writerows(
                [{"method": "TAP", "return_mean": tap}, {"method": "BC", "return_mean": bc}]
            )
        runs.append(run)
    table = module.main([*map(str, runs), "--out", str(tmp_path / "agg.md")])
    assert "| TAP | 2 | 15.0 |" in table and "| BC | 2 | 6.0 |" in table
    assert (tmp_path / "agg.md").read_text() == table
