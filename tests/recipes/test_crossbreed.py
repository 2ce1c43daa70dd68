"""Cross-breeds: three tiny runs on one maze dataset, recombined and evaluated on the same goals."""

import json
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.envs import make_env
from torchrl_goalplan.planners import GOPlanPlanner, LearnedDistanceCost
from torchrl_goalplan.recipes import train
from torchrl_goalplan.recipes.common import load_or_collect
from torchrl_goalplan.recipes.crossbreed import (
    CROSSES,
    ORIGINALS,
    DecodedCostScore,
    crossbreed_policies,
    evaluate_crossbreeds,
    results_table,
)
from torchrl_goalplan.recipes.goplan import GOPlanConfig, GOPlanRecipe
from torchrl_goalplan.recipes.mbold import MBOLDConfig, MBOLDRecipe
from torchrl_goalplan.recipes.tap_goal import TAPGoalConfig, TAPGoalRecipe

sys.path.insert(0, str(Path(__file__).parent))
from test_goplan import TINY as GOPLAN_TINY  # noqa: E402
from test_mbold import TINY as MBOLD_TINY  # noqa: E402
from test_tap_goal import TINY as TAP_TINY  # noqa: E402

TASK = "PointMaze_UMaze-v3"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """MBOLD, GOPlan and goal-conditioned TAP trained (a few steps) on one maze dataset."""
    tmp = tmp_path_factory.mktemp("crossbreed")
    root = tmp / "dataset"  # 4 waypoint-controller episodes of 30 steps, in LeRobot format
    load_or_collect(root, task=TASK, policy="maze_waypoint", num_episodes=4, episode_steps=30,
                    seed=0, policy_kwargs={"noise_std": 0.3})  # fmt: skip
    cfgs = {
        "mbold": (MBOLDRecipe, MBOLDConfig, dict(steps=10, log_every=5, checkpoint_every=10,
                                                 **MBOLD_TINY)),
        "goplan": (GOPlanRecipe, GOPlanConfig, dict(episode_steps=20, **GOPLAN_TINY)),
        "tap": (TAPGoalRecipe, TAPGoalConfig, dict(TAP_TINY)),
    }  # fmt: skip
    out = {}
    for name, (recipe_cls, cfg_cls, kw) in cfgs.items():
        cfg = cfg_cls(run_dir=str(tmp / name), task=TASK, dataset_root=str(root), **kw)
        out[name] = train(recipe_cls(cfg), progress=False)
    return out, tmp


def test_every_crossbreed_runs_on_the_same_goals(runs):
    (recipes, tmp) = runs
    rows = evaluate_crossbreeds(
        recipes["mbold"], recipes["goplan"], recipes["tap"], num_goals=3, eval_envs=3,
        eval_steps=5, out_dir=tmp / "x", goals_kind="maze",
    )  # fmt: skip
    assert [r["method"] for r in rows] == [
        "MBOLD", "GOPlan", "TAP", "GOPlan+distance", "TAP+distance", "CEM+ensemble+value",
    ]  # fmt: skip
    assert set(ORIGINALS) | set(CROSSES) == {r["method"] for r in rows}
    for r in rows:
        assert r["episodes"] == 3
        assert 0 <= r["successes"] <= r["reached"] <= 3  # success at the end implies a hit
    # the goals are saved once and shared by all methods
    assert len(list((tmp / "x").glob("test_goals_*_cells2-4.pt"))) == 1
    table = results_table(rows)
    assert table.count("\n") == len(rows) + 1 and "| TAP+distance |" in table


def test_crossbred_planners_use_the_other_papers_parts(runs):
    (recipes, _) = runs
    env = make_env(TASK)
    policies = crossbreed_policies(recipes["mbold"], recipes["goplan"], recipes["tap"])
    goplan_distance = policies["GOPlan+distance"](env)
    assert isinstance(goplan_distance, GOPlanPlanner) and goplan_distance.reward is None
    assert isinstance(goplan_distance.cost, LearnedDistanceCost)
    assert goplan_distance.cost.loss is recipes["mbold"].distance_loss
    tap_distance = policies["TAP+distance"](env)
    assert isinstance(tap_distance.planner.score_fn, DecodedCostScore)
    cem_value = policies["CEM+ensemble+value"](env)
    # GOPlan's value (a TensorDict module) called on tensors
    assert cem_value.module.cost.value.module is recipes["goplan"].value
    td = env.reset()
    for name in ("GOPlan+distance", "TAP+distance", "CEM+ensemble+value"):
        with torch.no_grad():
            action = policies[name](env)(td.clone())["action"]
        assert env.action_spec.is_in(action), name
    env.close()


def test_decoded_cost_score_destandardises_before_the_cost():
    t = torch.tensor
    stats = {"obs_mean": t([1.0, -1.0]), "obs_std": t([2.0, 0.5]),
             "goal_mean": t([0.5, 0.5]), "goal_std": t([1.0, 3.0])}  # fmt: skip
    seen = {}

    def cost(states, goal):
        seen["states"], seen["goal"] = states, goal
        return states[:, -1].sum(-1)

    traj = TensorDict({"observation": torch.ones(2, 3, 2), "goal": torch.ones(2, 3, 2)}, [2, 3])
    score = DecodedCostScore(cost, stats)(traj)
    torch.testing.assert_close(seen["states"][0, 0], torch.tensor([3.0, -0.5]))
    torch.testing.assert_close(seen["goal"][0], torch.tensor([1.5, 3.5]))
    torch.testing.assert_close(score, torch.full((2,), -2.5))


def test_runs_of_different_tasks_or_data_are_refused(runs, tmp_path):
    (recipes, _) = runs
    other = recipes["goplan"]
    saved = other.cfg.dataset_root
    try:
        other.cfg.dataset_root = str(tmp_path / "another")
        with pytest.raises(ValueError, match="different datasets"):
            evaluate_crossbreeds(recipes["mbold"], other, out_dir=tmp_path)
    finally:
        other.cfg.dataset_root = saved
    with pytest.raises(ValueError, match="unknown or unavailable methods"):
        evaluate_crossbreeds(recipes["mbold"], other, out_dir=tmp_path, methods=["TAP"])


def test_command_writes_the_results(runs, tmp_path, capsys):
    from torchrl_goalplan.cli import main

    (recipes, _) = runs
    args = ["crossbreed", "--mbold", str(recipes["mbold"].run_dir), "--goplan",
            str(recipes["goplan"].run_dir), "--out", str(tmp_path / "x"), "--num-goals", "2",
            "--eval-envs", "2", "--eval-steps", "3",
            "--methods", "GOPlan", "GOPlan+distance"]  # fmt: skip
    assert main(args) == 0
    rows = json.loads((tmp_path / "x" / "results.json").read_text())
    assert [r["method"] for r in rows] == ["GOPlan", "GOPlan+distance"]
    assert "| GOPlan+distance |" in capsys.readouterr().out
    bad = ["crossbreed", "--mbold", str(recipes["goplan"].run_dir), "--goplan",
           str(recipes["goplan"].run_dir), "--out", str(tmp_path / "y")]  # fmt: skip
    assert main(bad) == 2
    assert "is a 'goplan' run, not a 'mbold' one" in capsys.readouterr().err
