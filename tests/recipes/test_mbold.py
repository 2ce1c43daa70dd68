"""The MBOLD recipe: fused update == loss modules, compiled == eager, resume, config, CLI."""

import json
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.cli import main as cli_main
from torchrl_goalplan.recipes import ConfigError, MBOLDConfig, MBOLDRecipe, restore, train
from torchrl_goalplan.recipes.common import load_or_collect
from torchrl_goalplan.recipes.fused import UnsupportedModuleError

sys.path.insert(0, str(Path(__file__).parent))
from test_engine import read_scalar  # noqa: E402

LOSSES = ("loss_qvalue", "loss_cql", "loss_actor", "loss_alpha", "loss_prediction")
# tiny networks: the checks are about the update's arithmetic, not its size
TINY = dict(
    distance_cells=(32, 32),
    predictor_cells=(32, 32),
    distance_batch_size=16,
    predictor_batch_size=4,
    cem_horizon=5,
)


@pytest.fixture(scope="module")
def reach_root(tmp_path_factory):
    """8 random reach-v3 episodes of 30 steps in a LeRobot dataset (collected once)."""
    root = tmp_path_factory.mktemp("mbold") / "dataset"
    load_or_collect(
        root, task="reach-v3", policy="correlated_noise", num_episodes=8, episode_steps=30, seed=0
    )
    return root


def make(tmp_path, name, root, **kw):
    cfg = MBOLDConfig(run_dir=str(tmp_path / name), dataset_root=str(root), steps=10, **kw)
    recipe = MBOLDRecipe(cfg)
    restore(recipe)
    return recipe


def params(recipe):
    dl = recipe.distance_loss
    out = {f"p.{k}": v for k, v in dl.named_parameters()}
    for tag, td in (("t", dl.target_qvalue_network_params), ("ta", dl.target_actor_network_params)):
        out.update({f"{tag}.{k}": v for k, v in td.flatten_keys(".").items()})
    out.update({f"m.{k}": v for k, v in recipe.predictor.named_parameters()})
    return out


def test_fused_update_matches_the_loss_modules(tmp_path, reach_root):
    """Same batches and random draws: equal losses, parameters and targets after 6 updates."""
    fused = make(tmp_path, "fused", reach_root, impl="fused")
    ref = make(tmp_path, "modules", reach_root, impl="modules")
    for k, (a, b) in enumerate(zip(params(fused).values(), params(ref).values(), strict=True)):
        assert torch.equal(a, b), k  # same seed, same build: same initial weights
    for step in range(6):
        batch, windows = fused.sample()
        torch.manual_seed(step)
        out = {**fused.fused_distance(batch), **fused.fused_prediction(windows)}
        torch.manual_seed(step)
        ref_out, ref_pout = ref._update_modules(step, batch, windows)
        ref_out.update(ref_pout)
        for key in (*LOSSES, "cql_penalty", "alpha", "q_data", "prediction_error_last"):
            torch.testing.assert_close(out[key], ref_out[key], rtol=1e-5, atol=1e-6, msg=key)
    pf, pr = params(fused), params(ref)
    assert pf.keys() == pr.keys()
    for key in pf:  # Adam moves every weight by ~lr per step: 1e-6 is far below one step
        torch.testing.assert_close(pf[key], pr[key], rtol=0, atol=1e-6, msg=key)
    moved = (
        (
            pf["t.module.net.mlp.0.weight"]
            - ref.distance_loss.qvalue_network_params.get(("module", "net", "mlp", "0", "weight"))
        )
        .abs()
        .max()
    )
    assert moved > 0  # the targets lag the critics (polyak 0.995)


def test_fused_path_refuses_what_it_does_not_cover(tmp_path, reach_root):
    recipe = make(tmp_path, "run", reach_root, impl="modules")
    from torchrl_goalplan.recipes.fused import FusedDistanceUpdate

    recipe.distance_loss.loss_function = "smooth_l1"
    with pytest.raises(UnsupportedModuleError, match="smooth_l1"):
        FusedDistanceUpdate(recipe.distance_loss, recipe.optimizers, polyak=0.995)


def test_compiled_losses_match_eager_for_200_steps(tmp_path, reach_root):
    """torch.compile of the fused losses: 200 updates, losses within rtol 1e-3 of eager."""
    eager = make(tmp_path, "eager", reach_root, **TINY)
    compiled = make(tmp_path, "compiled", reach_root, compile=True, **TINY)
    worst = {k: 0.0 for k in LOSSES}
    for step in range(200):
        torch.manual_seed(step)
        a = eager.update(step)
        torch.manual_seed(step)
        b = compiled.update(step)
        for key in LOSSES:
            rel = float((a[key] - b[key]).abs() / a[key].abs().clamp_min(1e-3))
            worst[key] = max(worst[key], rel)
    assert max(worst.values()) < 1e-3, worst


def test_resume_continues_bit_for_bit(tmp_path, reach_root):
    kw = dict(dataset_root=str(reach_root), steps=40, log_every=1, checkpoint_every=10, **TINY)
    ref = train(MBOLDRecipe(MBOLDConfig(run_dir=str(tmp_path / "ref"), **kw)), progress=False)
    split = MBOLDConfig(run_dir=str(tmp_path / "split"), **kw)
    assert train(MBOLDRecipe(split), progress=False, stop_after=15).step == 15
    assert train(MBOLDRecipe(split), progress=False).step == 40
    for key in LOSSES:
        assert read_scalar(split.run_dir, key) == read_scalar(ref.run_dir, key), key


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"task": "FetchReach-v4"}, "Meta-World"),
        ({"methods": ("cem_distance", "teleport")}, "teleport"),
        ({"impl": "modules", "compile": True}, "compile needs impl"),
        ({"cem_horizon": 30}, "episode_steps"),
        ({"noise_std": (0.1, 0.2)}, "noise_std"),
    ],
)
def test_config_errors_name_the_field(override, match):
    with pytest.raises(ConfigError, match=match):
        replace(MBOLDConfig(), **override).validate()


def test_cli_trains_and_evaluates(tmp_path, reach_root, capsys):
    run = tmp_path / "run"
    args = ["train", "mbold", "--run-dir", str(run), "--dataset-root", str(reach_root)]
    args += ["--steps", "20", "--log-every", "10", "--checkpoint-every", "20"]
    args += ["--num-goals", "2", "--eval-envs", "2", "--methods", "actor", "random"]
    args += ["--distance-cells", "32", "32", "--predictor-cells", "32", "32"]
    assert cli_main(args) == 0
    rows = json.loads((run / "results.json").read_text())
    assert [r["method"] for r in rows] == ["actor", "random"]
    assert all(r["episodes"] == 2 and 0 <= r["success_rate"] <= 1 for r in rows)
    assert "| actor |" in capsys.readouterr().out
    # a second run of the same command resumes (nothing left to train) and evaluates again
    assert cli_main(args) == 0
    again = json.loads((run / "results.json").read_text())
    drop = ("eval_seconds",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in again] == [
        {k: v for k, v in r.items() if k not in drop} for r in rows
    ]
