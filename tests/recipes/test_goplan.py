"""The GOPlan recipe: its phase schedule, resume across reanalysis rounds, config, CLI."""

import json
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.cli import main as cli_main
from torchrl_goalplan.recipes import ConfigError, GOPlanConfig, GOPlanRecipe, restore, train
from torchrl_goalplan.recipes.common import load_or_collect

sys.path.insert(0, str(Path(__file__).parent))
from test_engine import read_scalar  # noqa: E402

# tiny networks and schedule: pretrain 12, baselines 6, 2 rounds of 6 finetuning steps
TINY = dict(
    gan_cells=16,
    value_cells=16,
    dyn_cells=16,
    bc_cells=16,
    noise_dim=4,
    dyn_members=2,
    batch_size=32,
    pretrain_steps=12,
    bc_steps=6,
    finetune_rounds=2,
    finetune_steps=6,
    num_intra=3,
    num_inter=3,
    num_candidates=3,
    num_copies=2,
    horizon=3,
    log_every=2,
    checkpoint_every=4,
)


@pytest.fixture(scope="module")
def reach_root(tmp_path_factory):
    """6 random FetchReach-v4 episodes of 20 steps in a LeRobot dataset (collected once)."""
    root = tmp_path_factory.mktemp("goplan") / "dataset"
    load_or_collect(
        root, task="FetchReach-v4", policy="correlated_noise", num_episodes=6, episode_steps=20,
        seed=0,
    )  # fmt: skip
    return root


def config(tmp_path, name, root, **kw):
    return GOPlanConfig(
        run_dir=str(tmp_path / name), dataset_root=str(root), episode_steps=20, **{**TINY, **kw}
    )


def test_schedule_runs_the_three_phases(tmp_path, reach_root):
    cfg = config(tmp_path, "run", reach_root)
    assert cfg.steps == 12 + 6 + 2 * 6
    recipe = GOPlanRecipe(cfg)
    restore(recipe)
    phases = []
    for step in range(cfg.steps):
        if step == cfg.pretrain_steps:  # the prior as it is when pretraining ends
            prior = {k: v.clone() for k, v in recipe.generator.state_dict().items()}
        metrics = recipe.update(step)
        phases.append({k.split("/")[0] for k in metrics})
        if step == cfg.pretrain_steps:  # GOPlan's policy started from that prior
            for k, v in recipe.finetuned.state_dict().items():
                assert torch.equal(v, prior[k]), k
        if step in (18, 24):  # each round starts with reanalysis into the buffer
            assert "reanalysis" in phases[-1] and len(recipe.reanalysis_buffer) > 0
    assert phases[:12] == [{"pretrain"}] * 12
    assert phases[12:18] == [{"bc"}] * 6
    assert phases[18] == {"reanalysis", "finetune"} and phases[19] == {"finetune"}
    # the prior does not move after pretraining; the finetuned policy does
    for k, v in recipe.generator.state_dict().items():
        assert torch.equal(v, prior[k]), k
    moved = [not torch.equal(v, prior[k]) for k, v in recipe.finetuned.state_dict().items()]
    assert any(moved)


def test_resume_mid_finetuning_continues_the_same_run(tmp_path, reach_root):
    """Stop inside the second round (after its reanalysis): the buffer and RNGs come back."""
    ref = train(GOPlanRecipe(config(tmp_path, "ref", reach_root)), progress=False)
    split = config(tmp_path, "split", reach_root)
    assert train(GOPlanRecipe(split), progress=False, stop_after=26).step == 26
    resumed = train(GOPlanRecipe(split), progress=False)
    assert resumed.step == split.steps
    assert len(resumed.reanalysis_buffer) == len(ref.reanalysis_buffer)
    for key in ("finetune/loss_generator", "finetune/loss_value", "pretrain/loss_dynamics"):
        assert read_scalar(split.run_dir, key) == read_scalar(ref.run_dir, key), key
    # The logged losses above are equal to the last digit, and so are the final weights in nearly
    # every run. Twice in full-suite runs (2026-12-17 `context_layer.weight`, 2026-12-20 on the
    # py313 set `context_layer.bias`) a few weights differed by more than 1e-6; never in
    # isolation (0 of 6 repeats then, 0 of 6 with the allocator perturbed between runs now).
    # Adam amplifies rounding-level noise in near-zero gradients (m / sqrt(v) is O(1) whatever
    # the gradient's size), so such an element can move by up to a few learning rates. A wrong
    # resume moves nearly every weight: measured, a resume with the RNG reseeded after restore
    # changed 93% of the 784 weights by more than 1e-6 (max 0.078), another seed 96%. Hence: at
    # most 5% of the weights may differ by more than 1e-6, none by more than 1e-3 (10 Adam steps
    # at the finetuning lr 1e-4).
    ref_sd = ref.finetuned.state_dict()
    diffs = {k: (v - ref_sd[k]).abs().flatten() for k, v in resumed.finetuned.state_dict().items()}
    diff = torch.cat(list(diffs.values()))
    report = {k: (int((d > 1e-6).sum()), float(d.max())) for k, d in diffs.items() if d.max() > 0}
    assert (diff > 1e-6).float().mean() <= 0.05, report
    assert diff.max() <= 1e-3, report


def test_fused_pretraining_matches_the_loss_modules(tmp_path, reach_root):
    """Same batches and random draws: equal losses and parameters after 6 pretraining steps."""
    fused = GOPlanRecipe(config(tmp_path, "fused", reach_root, impl="fused"))
    ref = GOPlanRecipe(config(tmp_path, "modules", reach_root, impl="modules"))
    restore(fused)
    restore(ref)
    keys = ("loss_dynamics", "loss_discriminator", "loss_generator", "loss_value", "weight")
    for step in range(6):
        batch = fused.rb.sample()
        torch.manual_seed(step)
        out = fused._pretrain_step(step, batch)
        torch.manual_seed(step)
        ref_out = ref._pretrain_step(step, batch)
        for key in (f"pretrain/{k}" for k in keys):
            torch.testing.assert_close(out[key], ref_out[key], rtol=1e-5, atol=1e-6, msg=key)
    for name in ("generator", "discriminator", "dynamics", "value_loss"):
        a, b = fused.modules[name].state_dict(), ref.modules[name].state_dict()
        assert a.keys() == b.keys()
        for k in a:  # batch-norm statistics and the target value network included
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=f"{name}.{k}")


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"methods": ("GOPlan", "GOPlan3")}, "GOPlan3"),
        ({"finetune_data_fraction": 1.0}, "finetune_data_fraction"),
        ({"task": "FetchTeleport-v1"}, "task"),
        ({"finetune_steps": 0}, "finetune_steps"),
        ({"goal_max_offset": -1}, "goal_max_offset"),
    ],
)
def test_config_errors_name_the_field(override, match):
    with pytest.raises(ConfigError, match=match):
        replace(GOPlanConfig(), **override).validate()


@pytest.mark.parametrize("max_offset", [0, 3])
def test_goal_max_offset_caps_the_hindsight_goals(tmp_path, reach_root, max_offset):
    """The relabelled batches (prior, value, GCSL, WGCSL): goals at most H steps ahead; 0: any."""
    recipe = GOPlanRecipe(config(tmp_path, "run", reach_root, goal_max_offset=max_offset))
    restore(recipe)
    offsets = torch.cat([recipe.rb.sample()["goal_info", "offset"] for _ in range(20)])
    assert offsets.min() >= 1
    if max_offset:
        assert offsets.max() == max_offset  # capped, and the cap is reached
    else:  # 20-step episodes: goals up to the episode's end, far beyond 3 steps
        assert offsets.max() > 10


def test_cli_trains_and_evaluates(tmp_path, reach_root, capsys):
    run = tmp_path / "run"
    args = ["train", "goplan", "--run-dir", str(run), "--dataset-root", str(reach_root)]
    args += ["--episode-steps", "20", "--num-goals", "2", "--eval-envs", "2"]
    args += ["--methods", "GCSL", "prior", "GOPlan2"]
    for key, value in TINY.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    assert cli_main(args) == 0
    rows = json.loads((run / "results.json").read_text())
    assert [r["method"] for r in rows] == ["GCSL", "prior", "GOPlan2"]
    for r in rows:
        assert r["episodes"] == 2 and 0 <= r["mean_return"] <= 20
        assert r["return_ci95_low"] <= r["mean_return"] <= r["return_ci95_high"]
    assert "| GOPlan2 |" in capsys.readouterr().out


def test_collection_shows_its_progress_and_a_failure_gives_the_collector_error(tmp_path, capfd):
    """load_or_collect runs the collector in a subprocess: its progress bar reaches stderr."""
    root = tmp_path / "tiny"
    data = load_or_collect(
        root, task="FetchReach-v4", policy="correlated_noise", num_episodes=1, episode_steps=3,
        seed=0,
    )  # fmt: skip
    assert data.shape[0] == 3  # one episode of 3 transitions
    assert "collect FetchReach-v4" in capfd.readouterr().err
    with pytest.raises(RuntimeError, match=r"collection failed \(.*teleport") as info:
        load_or_collect(
            tmp_path / "bad", task="FetchReach-v4", policy="teleport", num_episodes=1,
            episode_steps=3, seed=0,
        )  # fmt: skip
    assert "teleport" in str(info.value).split("):", 1)[1]  # the collector's own message


def test_reanalysis_horizon_and_grouped_rollouts_reach_the_reanalysis(tmp_path, reach_root):
    """reanalysis_horizon caps the imagined steps (intra offsets and inter horizon), and
    rollout_members="grouped" is the ensemble's mode in the planner's rollouts."""
    cfg = config(tmp_path, "capped", reach_root, reanalysis_horizon=3, rollout_members="grouped")
    recipe = GOPlanRecipe(cfg)
    restore(recipe)
    assert recipe.dynamics.mode == "grouped"
    for step in range(cfg.phases[1] + 1):  # up to the first round's reanalysis
        recipe.update(step)
    rea = recipe._reanalysis
    assert rea.inter_horizon == 3 and rea.intra_max_offset == 3
    stored = recipe.reanalysis_buffer[: len(recipe.reanalysis_buffer)]
    assert len(stored) > 0 and int(stored["step"].max()) <= 2  # segments of <= 3 transitions
    assert config(tmp_path, "full", reach_root).reanalysis_horizon == 0  # the paper's: T
    with pytest.raises(ConfigError, match="reanalysis_horizon"):
        replace(GOPlanConfig(), reanalysis_horizon=-1).validate()


def test_ogbench_preset():
    cfg = GOPlanConfig.from_sources(preset="ogbench", overrides=["--dataset-root", "d"])
    assert cfg.task == "pointmaze-medium-navigate-v0" and cfg.episode_steps == 1000
    assert cfg.gamma == 0.99 and cfg.wgcsl_beta == 100.0 and "GOPlan2" not in cfg.methods
    assert cfg.steps == 4000 + 4000 + 2 * 500
