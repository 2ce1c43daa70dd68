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
from torchrl_goalplan.recipes.evaluation import _zero_actions, evaluate_on_goals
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
    cem_replan_every=5,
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
        ({"task": "FetchReach-v4", "reset_hand_z": 0.1}, "FetchReach-v4 has none"),
        ({"task": "push-wall-v3", "reset_obj_offset": 0.02}, "push-wall-v3 has none"),
        ({"task": "PointMaze_UMaze-v3", "cem_init_std": (0.5, 0.5, 0.5)}, "cem_init_std"),
        ({"cem_candidates": 8, "cem_elites": 10}, "cem_elites must be in"),
        ({"task": "NoSuchTask-v0"}, "Known ids"),
        ({"methods": ("cem_distance", "teleport")}, "teleport"),
        ({"impl": "modules", "compile": True}, "compile needs impl"),
        ({"cem_horizon": 30}, "episode_steps"),
        ({"cem_horizon": 5, "cem_replan_every": 6}, "cem_replan_every"),
        ({"noise_std": (0.1, 0.2)}, "noise_std"),
        ({"random_goal_fraction": 0.6}, "random_goal_fraction"),
        ({"reset_obj_offset": 0.0}, "reset_obj_offset"),
        ({"gamma": 0.99}, "reward_scheme"),  # (1, 10) rewards need gamma < 0.9
        ({"reward_scheme": (1.0, 1.0)}, "r_goal > r_step"),
        ({"goal_max_offset": -1}, "goal_max_offset"),
    ],
)
def test_config_errors_name_the_field(override, match):
    with pytest.raises(ConfigError, match=match):
        replace(MBOLDConfig(), **override).validate()


@pytest.mark.parametrize("max_offset", [0, 3])
def test_goal_max_offset_caps_the_future_goals(tmp_path, reach_root, max_offset):
    """Distance / actor positives and the gcbc pairs at most H steps ahead; 0: up to the end."""
    recipe = make(
        tmp_path, "run", reach_root, geometric_p=0.05, goal_max_offset=max_offset,
        methods=("actor", "gcbc"), **TINY,
    )  # fmt: skip
    infos = torch.cat([recipe.sample()[0]["goal_info"] for _ in range(20)])
    future = infos["offset"][infos["strategy"] == 0]  # the geometric positives
    pairs = torch.cat([recipe.pairs_rb.sample()["goal_info", "offset"] for _ in range(20)])
    assert future.min() >= 1 and pairs.min() >= 1
    if max_offset:
        assert future.max() == max_offset and pairs.max() == max_offset
    else:  # 30-step episodes, p = 0.05 (mean offset 20): far beyond 3 steps
        assert future.max() > 10 and pairs.max() > 10
    assert (infos["strategy"] == 1).any()  # the negatives are still drawn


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
    maps = torch.load(run / "distance_heatmap.pt")["maps"]  # MBOLD's figure 6, after the methods
    assert (run / "distance_heatmap.png").is_file()
    assert maps["learned distance (CQL-TD3)"].shape == (41, 41)
    # a second run of the same command resumes (nothing left to train) and evaluates again
    assert cli_main(args) == 0
    again = json.loads((run / "results.json").read_text())
    drop = ("eval_seconds", "decisions_per_s")
    assert [{k: v for k, v in r.items() if k not in drop} for r in again] == [
        {k: v for k, v in r.items() if k not in drop} for r in rows
    ]


def test_baselines_train_beside_the_distance_and_are_evaluated(tmp_path, reach_root):
    """cem_temporal and gcbc: trained only when evaluated, logged, planned with, in the heatmap."""
    cem = dict(cem_candidates=8, cem_iterations=1, cem_elites=2)
    cfg = MBOLDConfig(
        run_dir=str(tmp_path / "run"), dataset_root=str(reach_root), steps=6, log_every=3,
        checkpoint_every=6, methods=("cem_temporal", "gcbc"), temporal_cells=(16, 16),
        num_goals=2, eval_envs=2, reset_hand_z=0.1, **TINY, **cem,
    )  # fmt: skip
    assert cfg.env_kwargs["hand_low"][2] == cfg.env_kwargs["hand_high"][2] == 0.1
    recipe = train(MBOLDRecipe(cfg), progress=False)
    assert set(recipe.optimizers) >= {"temporal", "gcbc"}
    for key in ("loss_temporal", "loss_gcbc"):
        assert len(read_scalar(cfg.run_dir, key)) == 2, key
    before = {k: v.clone() for k, v in recipe.gcbc_loss.actor_network_params.items(True, True)}
    rows = recipe.evaluate()
    assert [r["method"] for r in rows] == ["cem_temporal", "gcbc"]
    assert all(r["episodes"] == 2 and 0 <= r["success_rate"] <= 1 for r in rows)
    after = recipe.gcbc_loss.actor_network_params
    assert all(torch.equal(v, after.get(k)) for k, v in before.items())  # evaluation trains nothing
    maps = torch.load(Path(cfg.run_dir) / "distance_heatmap.pt")["maps"]
    assert set(maps) == {"learned distance (CQL-TD3)", "temporal regression", "state MSE (x 1e4)"}
    # the reset override reached the test goals: their rollouts started with the hand at 10 cm
    goals = recipe.test_goals()
    z = goals["start_achieved_goal"][:, 2]  # the mocap hand settles within a few mm
    torch.testing.assert_close(z, torch.full((2,), 0.1), rtol=0, atol=0.01)


def test_object_task_test_goals_are_not_reached_by_doing_nothing(tmp_path):
    cfg = MBOLDConfig(run_dir=str(tmp_path / "push"), task="push-v3", num_goals=1, eval_envs=3)
    recipe = MBOLDRecipe(cfg)  # test goals need no training
    goals = recipe.test_goals()  # 3 generated, the first one zero actions do not reach is kept
    assert goals.shape[0] == 1
    passive = evaluate_on_goals("push-v3", goals, _zero_actions, num_envs=1, steps=30,
                                policy_needs_env=True)["final_distance"]  # fmt: skip
    assert bool((passive > recipe.spec.success_threshold).all())
    path = tmp_path / "push" / "test_goals_push-v3_n1_seed1234_active.pt"
    assert path.is_file()
    assert torch.equal(recipe.test_goals()["desired_goal"], goals["desired_goal"])  # loaded


@pytest.mark.parametrize("task", ["PointMaze_UMaze-v3"])
def test_the_state_recipe_runs_on_other_goal_tasks(tmp_path, task):
    """Any state task of the table: achieved slice, CEM std and test goals come from its spec."""
    from torchrl_goalplan.envs import get_task, make_env
    from torchrl_goalplan.planners import MBOLD_INIT_STD

    cfg = MBOLDConfig(
        run_dir=str(tmp_path / "run"), task=task, num_episodes=6, episode_steps=20, steps=10,
        num_goals=3, eval_envs=3, eval_steps=6, methods=("cem_distance", "actor"), **TINY,
    )  # fmt: skip
    recipe = MBOLDRecipe(cfg)
    restore(recipe)
    train(recipe, progress=False)
    spec = get_task(task)
    assert recipe.predictor.diff_first.numel() == 0  # frame-stack velocities: Meta-World only
    rows = recipe.evaluate()
    assert [r["method"] for r in rows] == ["cem_distance", "actor"]
    assert all(r["episodes"] == 3 for r in rows)
    goals = recipe.test_goals()
    assert goals["desired_goal"].shape == (3, spec.goal_dim)
    env = make_env(task)
    planner = recipe.make_policy("cem_distance", env)
    # MBOLD's std is for 4-d (Sawyer-like) actions; other action sizes get its xy value 0.6
    expected = MBOLD_INIT_STD if spec.action_dim == 4 else (0.6,) * spec.action_dim
    assert torch.allclose(planner.init_std, torch.tensor(expected))
    env.close()


def test_reward_scheme_reaches_the_distance_loss(tmp_path, reach_root):
    """The paper's (0, 1) rewards with gamma 0.99 (the ogbench preset's) build the loss."""
    recipe = make(tmp_path, "paper_rewards", reach_root, reward_scheme=(0.0, 1.0), gamma=0.99)
    assert tuple(recipe.distance_loss.reward_scheme) == (0.0, 1.0)
    assert float(recipe.distance_loss.value_estimator.gamma) == pytest.approx(0.99)
    cfg = MBOLDConfig.from_sources(preset="ogbench")
    assert cfg.reward_scheme == (0.0, 1.0) and cfg.gamma == 0.99 and cfg.eval_steps == 1000
