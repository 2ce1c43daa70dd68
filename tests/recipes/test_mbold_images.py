"""The mbold-images recipe: config checks, a tiny run end to end, bit-for-bit resume."""

import sys
from dataclasses import fields, replace
from pathlib import Path

import pytest
import torch
import yaml

from torchrl_goalplan.recipes import ConfigError, train
from torchrl_goalplan.recipes.mbold_images import METHODS, MBOLDImagesConfig, MBOLDImagesRecipe

sys.path.insert(0, str(Path(__file__).parent))
from test_engine import read_scalar  # noqa: E402

EPISODE_STEPS = 8
LOSSES = ("loss_qvalue", "loss_cql", "loss_actor", "loss_alpha", "loss_prediction")
# toy networks and planners: the checks are about the recipe's plumbing, not its results
TINY = dict(
    episode_steps=EPISODE_STEPS,
    q_layers=2,
    actor_layers=2,
    head_width=16,
    distance_batch_size=4,
    cql_actions=2,
    predictor_filters=(4, 8),
    predictor_batch_size=2,
    cem_horizon=3,
    cem_replan_every=2,
    cem_candidates=6,
    cem_elites=2,
    cem_iterations=1,
    shooting_actions=4,
    num_goals=2,
    eval_envs=2,
    eval_steps=3,
    heatmap_grid=3,
)


@pytest.fixture(scope="module")
def pixel_root(tmp_path_factory):
    """2 random reach-v3 episodes of 8 steps with 64x64 renders (collected once, in-process)."""
    from torchrl_goalplan.data import collect_dataset

    root = tmp_path_factory.mktemp("mbold_images") / "dataset"
    collect_dataset(
        "reach-v3",
        "correlated_noise",
        root=root,
        num_episodes=2,
        episode_steps=EPISODE_STEPS,
        seed=0,
        from_pixels=True,
        progress=False,
    )
    return root


def make_cfg(tmp_path, name, root, **kw):
    return MBOLDImagesConfig(run_dir=str(tmp_path / name), dataset_root=str(root), **{**TINY, **kw})


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"task": "FetchReach-v4"}, "task: this recipe runs Meta-World tasks"),
        ({"methods": ("cem_distance", "teleport")}, "methods: unknown"),
        ({"cem_horizon": 29}, "episode_steps"),
        ({"image_size": 60}, "image_size"),
        ({"q_layers": 1}, "q_layers"),
        ({"gamma": 0.95}, "gamma"),
        ({"cem_elites": 1}, "cem_elites"),
        ({"cem_replan_every": 14}, "cem_replan_every"),
        ({"predictor_lr": 0.0}, "predictor_lr"),
        ({"negative_fraction": 1.5}, "negative_fraction"),
        ({"predictor": "savp"}, "predictor: unknown"),
        ({"heatmap_half_width": 0.0}, "heatmap_half_width"),
        ({"predictor_updates": 0}, "predictor_updates"),
        ({"predictor_change_weight": -1.0}, "predictor_change_weight must be >= 0"),
    ],
)
def test_config_errors_name_the_field(override, match):
    with pytest.raises(ConfigError, match=match):
        replace(MBOLDImagesConfig(), **override).validate()


def test_presets_and_field_docs():
    docs = MBOLDImagesConfig.field_docs()
    assert all(docs.get(f.name) for f in fields(MBOLDImagesConfig)), "a field has no docstring"
    quick = MBOLDImagesConfig.from_sources(preset="quick")
    assert (quick.num_episodes, quick.steps, quick.num_goals) == (10, 20, 2)
    assert quick.predictor_filters == (8, 16, 32)
    cpu = MBOLDImagesConfig.from_sources(preset="cpu")
    cpu.validate()
    assert (cpu.image_size, cpu.predictor, cpu.num_goals, cpu.vmap_critics) == (
        48,
        "latent",
        50,
        False,
    )
    assert (cpu.num_episodes, cpu.steps, cpu.predictor_composite) == (500, 3000, "residual")
    paper = MBOLDImagesConfig.from_sources(preset="paper")
    assert (paper.num_episodes, paper.steps, paper.num_goals) == (10000, 200_000, 100)
    assert MBOLDImagesConfig.from_dict(yaml.safe_load(quick.to_yaml())) == quick  # run dirs


def test_tiny_run_trains_checkpoints_and_evaluates(tmp_path, pixel_root):
    # two methods in one env each (each costs ~4 s of env construction and resets on 2 CPU
    # cores); test_every_policy_writes_bounded_actions covers all of them on a batch of 2
    methods = ("cem_distance", "q_shooting")
    kw = dict(steps=4, log_every=2, checkpoint_every=2, methods=methods, eval_envs=1)
    cfg = make_cfg(tmp_path, "run", pixel_root, **kw)
    recipe = train(MBOLDImagesRecipe(cfg), progress=False)
    assert recipe.step == 4
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("step_*.pt"))
    assert ckpts == [f"step_{2:09d}.pt", f"step_{4:09d}.pt"]
    logged_keys = ("cql_penalty", "alpha", "prediction_error_last", "success_fraction")
    sensitivity = ("action_effect_last", "true_change_last")  # logged steps only
    for key in (*LOSSES, *logged_keys, *sensitivity):
        logged = read_scalar(cfg.run_dir, key)
        assert sorted(logged) == [2, 4] and all(
            torch.isfinite(torch.tensor(v)) for v in logged.values()
        ), key
    assert recipe.distance_loss.training and recipe.predictor.training
    rows = recipe.evaluate()
    assert [r["method"] for r in rows] == list(methods)
    assert all(r["episodes"] == 2 and 0.0 <= r["success_rate"] <= 1.0 for r in rows)
    assert recipe.distance_loss.training and recipe.predictor.training  # back to training mode
    assert "| cem_distance |" in recipe.results_table(rows)
    # the image heatmap: 3 x 3 renders around test goal 0, scored against its goal image
    saved = torch.load(tmp_path / "run" / "distance_heatmap.pt")
    learned, mse, true = saved["maps"].values()
    assert learned.shape == mse.shape == true.shape == (3, 3) and torch.isfinite(learned).all()
    assert list(saved["maps"])[1] == "pixel MSE to the goal image"
    assert (mse >= 0).all() and (mse > 0).any()  # the renders differ from the goal image
    # the true distance is measured from where the hand got to: within 1 cm of the grid's
    # geometry (the mocap-driven arm stops a few mm short), smallest at the goal
    dx, dy = torch.meshgrid(
        saved["x"] - saved["goal"][0], saved["y"] - saved["goal"][1], indexing="xy"
    )
    torch.testing.assert_close(true, 100.0 * torch.hypot(dx, dy).float(), rtol=0.0, atol=1.0)
    assert float(true.min()) == float(true[1, 1])
    assert (tmp_path / "run" / "distance_heatmap.png").is_file()


def test_more_predictor_updates_per_step_and_change_weighted_errors(tmp_path, pixel_root):
    kw = dict(steps=2, log_every=1, checkpoint_every=2, methods=(), heatmap=False)
    cfg = make_cfg(tmp_path, "run", pixel_root, predictor_updates=3, **kw)
    cfg.predictor_change_weight = 4.0
    recipe = train(MBOLDImagesRecipe(cfg), progress=False)
    state = recipe.optimizers["predictor"].state_dict()["state"]
    assert {int(v["step"]) for v in state.values()} == {6}  # 2 steps x 3 predictor updates
    assert {int(v["step"]) for v in recipe.optimizers["critic"].state_dict()["state"].values()} == {
        2
    }
    assert recipe.prediction_loss.change_weight == 4.0
    effect = read_scalar(cfg.run_dir, "action_effect_last")
    assert sorted(effect) == [1, 2] and all(v >= 0 for v in effect.values())


def test_resume_reproduces_the_uninterrupted_losses(tmp_path, pixel_root):
    kw = dict(steps=4, log_every=1, checkpoint_every=2)
    ref = train(MBOLDImagesRecipe(make_cfg(tmp_path, "ref", pixel_root, **kw)), progress=False)
    split = make_cfg(tmp_path, "split", pixel_root, **kw)
    assert train(MBOLDImagesRecipe(split), progress=False, stop_after=2).step == 2
    assert train(MBOLDImagesRecipe(split), progress=False).step == 4
    for key in LOSSES:
        assert read_scalar(split.run_dir, key) == read_scalar(ref.run_dir, key), key


@pytest.mark.parametrize("predictor", ["frame", "latent"])
def test_every_policy_writes_bounded_actions(tmp_path, pixel_root, predictor):
    """Each method's controller on a batch of 2 image observations (no env: its specs only)."""
    from types import SimpleNamespace

    from torchrl.data import Bounded, Composite

    from torchrl_goalplan.modules import ConvLatentActionPredictor

    cfg = make_cfg(
        tmp_path, "policies", pixel_root, steps=1, log_every=1, predictor=predictor, methods=METHODS
    )
    recipe = MBOLDImagesRecipe(cfg)
    train(recipe, progress=False)
    assert isinstance(recipe.predictor, ConvLatentActionPredictor) == (predictor == "latent")
    assert torch.isfinite(torch.tensor(read_scalar(cfg.run_dir, "loss_gcbc")[1]))
    spec = Bounded(-1.0, 1.0, shape=(2, 4))
    env = SimpleNamespace(action_spec=spec, full_action_spec=Composite(action=spec, shape=(2,)))
    obs = recipe.distance_rb.sample()[:2].select("pixels", "goal_pixels")  # relabelled goals
    dl, predictor = recipe.distance_loss.eval(), recipe.predictor.eval()
    recipe.gcbc_loss.eval()
    for method in METHODS:
        policy = recipe.make_policy(method, env, dl, predictor)
        td = obs.clone().set("is_init", torch.ones(2, 1, dtype=torch.bool))
        with torch.no_grad():
            action = policy(td)["action"]
        assert action.shape == (2, 4) and spec.is_in(action), method


def test_planning_diagnosis_replays_the_candidates_from_where_it_placed_the_hand(
    tmp_path, pixel_root
):
    import importlib.util

    path = Path(__file__).parents[2] / "diagnostics" / "diagnose_image_planning.py"
    spec = importlib.util.spec_from_file_location("diagnose_image_planning", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    kw = dict(steps=2, log_every=2, checkpoint_every=2, methods=("actor",))
    cfg = make_cfg(tmp_path, "run", pixel_root, **kw)
    train(MBOLDImagesRecipe(cfg), progress=False)
    result = bench.measure(cfg.run_dir, num_goals=2, num_candidates=6, near_cm=3.0)
    assert result["step"] == 2 and set(result["costs"]) == set(bench.COSTS)
    # the hand starts 3 cm from each goal (the mocap-driven arm stops a few mm short)
    torch.testing.assert_close(
        torch.tensor(result["start_cm"]), torch.full((2,), 3.0), atol=1.0, rtol=0
    )
    floor = torch.tensor(result["floor_cm"])
    for name, m in result["costs"].items():
        rho, elites = torch.tensor(m["rho"]), torch.tensor(m["elites_cm"])
        assert rho.shape == (2,) and (rho.abs() <= 1 + 1e-9).all(), name
        assert (elites >= floor - 1e-9).all(), name  # no subset beats the best by the truth
        assert (torch.tensor(m["top1_cm"]) >= 0).all(), name
    again = bench.measure(cfg.run_dir, num_goals=2, num_candidates=6, near_cm=3.0, cem=True)
    assert again["mean_cm"] == result["mean_cm"]  # the replays are deterministic
    assert "| pixel MSE, true frame |" in bench.table(result) and not result["cem"]
    # whole CEM plans (the run's planner, batches of eval_envs goals), each replayed
    assert len(again["cem"]) == 3 and again["threshold_cm"] == 5.0
    for name, m in again["cem"].items():
        assert len(m["plan_cm"]) == 2 and all(0 <= cm < 50 for cm in m["plan_cm"]), name
    third = bench.measure(cfg.run_dir, num_goals=2, num_candidates=6, near_cm=3.0, cem=True)
    assert third["cem"] == again["cem"]  # the same noise, the same plans, the same replays
    assert "| whole CEM plan |" in bench.table(again)
