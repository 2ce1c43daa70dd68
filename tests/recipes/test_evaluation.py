"""The engine's evaluation contract (recipes/evaluation.py): one runner, one goal maker."""

import dataclasses
import inspect

import pytest
import torch

from torchrl_goalplan.envs import generate_test_goals, get_task
from torchrl_goalplan.recipes import RECIPES
from torchrl_goalplan.recipes.engine import Recipe
from torchrl_goalplan.recipes.evaluation import (
    EvalSettings,
    eval_mode,
    evaluate_methods,
    evaluate_on_goals,
    run_test_goals,
    success_row,
)

TASK = "PointMaze_UMaze-v3"


def _toward_goal(env):
    """A batch-independent controller: push the ball toward its goal."""

    def policy(td):
        push = td["desired_goal"] - td["achieved_goal"]
        td["action"] = (4.0 * push).clamp(-1.0, 1.0)
        return td

    return policy


@pytest.fixture(scope="module")
def goals():
    return generate_test_goals(TASK, 6, seed=3)


def test_stopping_at_success_changes_no_success_and_asks_the_policy_less(goals):
    """Envs at their goal get zero actions and are not asked: success at any step is the same
    as in the full episodes, and every success ends the asking for its env."""
    full = evaluate_on_goals(
        TASK, goals, _toward_goal, policy_needs_env=True,
        settings=EvalSettings(steps=40, num_envs=6, success="any"),
    )  # fmt: skip
    stop = evaluate_on_goals(
        TASK, goals, _toward_goal, policy_needs_env=True,
        settings=EvalSettings(steps=40, num_envs=6, success="any", stop_at_success=True),
    )  # fmt: skip
    assert full["success"].any(), "the controller should reach some goals in 40 steps"
    assert torch.equal(full["success"], stop["success"])
    assert torch.equal(full["steps_to_success"], stop["steps_to_success"])
    hit = stop["steps_to_success"] > 0
    assert (stop["steps_to_success"][~hit] == -1).all()
    assert set(full) >= {"reached", "final_distance", "return", "seconds", "decisions_per_s"}


def test_batches_of_envs_run_every_goal_once_in_order(goals):
    """2 envs x 3 batches and one batch of 6 give the same per-goal results."""
    one = evaluate_on_goals(TASK, goals, _toward_goal, num_envs=6, steps=15, policy_needs_env=True)
    three = evaluate_on_goals(
        TASK, goals, _toward_goal, num_envs=2, steps=15, policy_needs_env=True
    )
    for key in ("success", "reached", "final_distance", "return"):
        assert torch.allclose(one[key].float(), three[key].float(), atol=1e-5), key
    assert one["final_distance"].shape == (6,)


def test_success_final_and_any_differ_as_defined(goals):
    """'final' is the distance at the last step; 'any' is a success flag at any step."""
    kw = dict(policy_needs_env=True)
    final = evaluate_on_goals(
        TASK, goals, _toward_goal, settings=EvalSettings(steps=20, success="final"), **kw
    )
    assert torch.equal(
        final["success"], final["final_distance"] <= get_task(TASK).success_threshold
    )
    anyt = evaluate_on_goals(
        TASK, goals, _toward_goal, settings=EvalSettings(steps=20, success="any"), **kw
    )
    assert torch.equal(anyt["success"], anyt["reached"])
    assert (anyt["success"] | ~final["success"]).all()  # success at the end was reached


def test_settings_refuse_bad_values_and_mixed_arguments(goals):
    with pytest.raises(ValueError, match="steps must be >= 1"):
        EvalSettings(steps=0)
    with pytest.raises(ValueError, match="num_envs"):
        EvalSettings(steps=5, num_envs=0)
    with pytest.raises(ValueError, match="'auto', 'final' or 'any'"):
        EvalSettings(steps=5, success="last")
    with pytest.raises(ValueError, match="either settings or"):
        evaluate_on_goals(TASK, goals, _toward_goal, steps=5, settings=EvalSettings(steps=5))
    with pytest.raises(ValueError, match="either settings or"):  # a seed is not dropped silently
        evaluate_on_goals(TASK, goals, _toward_goal, seed=3, settings=EvalSettings(steps=5))
    with pytest.raises(ValueError, match="needs steps"):
        evaluate_on_goals(TASK, goals, _toward_goal)


def test_methods_are_seeded_alike_and_their_networks_restored(goals):
    """Each method starts from the same torch seed, whatever ran before it; the networks are in
    eval mode during the evaluation and get their flags back after."""
    net = torch.nn.Linear(2, 2)
    seen = []

    def noisy(env):
        def policy(td):
            seen.append(net.training)
            td["action"] = torch.rand(td.batch_size[0], 2) * 2 - 1
            return td

        return policy

    rows = evaluate_methods(
        {"a": noisy, "b": noisy}, TASK, goals, EvalSettings(steps=5, num_envs=6), modules=[net]
    )
    assert rows[0]["mean_final_distance"] == rows[1]["mean_final_distance"]
    assert rows[0]["success_per_goal"] == rows[1]["success_per_goal"]
    assert seen and not any(seen) and net.training


def test_eval_mode_restores_each_flag_even_on_error():
    a, b = torch.nn.Linear(1, 1), torch.nn.Linear(1, 1).eval()
    with pytest.raises(RuntimeError), eval_mode([a, b, None]):
        assert not a.training
        raise RuntimeError
    assert a.training and not b.training


def test_success_row_reports_steps_to_success_and_decisions():
    result = {
        "success": torch.tensor([True, False, True]),
        "reached": torch.tensor([True, True, True]),
        "steps_to_success": torch.tensor([4, 9, 8]),
        "final_distance": torch.zeros(3),
        "return": torch.ones(3),
        "seconds": 1.0,
        "decisions_per_s": 50.0,
    }
    row = success_row("m", result)
    assert row["successes"] == 2 and row["reached"] == 3
    assert row["mean_steps_to_success"] == 6.0  # of the successes only
    assert row["success_per_goal"] == [1, 0, 1] and row["decisions_per_s"] == 50.0


def test_run_test_goals_are_made_once_and_kept(tmp_path):
    first = run_test_goals(tmp_path, TASK, 3, seed=5)
    (path,) = tmp_path.glob("test_goals_*.pt")
    assert path.name == f"test_goals_{TASK}_n3_seed5.pt"
    again = run_test_goals(tmp_path, TASK, 3, seed=5)
    assert torch.equal(first["desired_goal"], again["desired_goal"])
    path.rename(tmp_path / "test_goals_PointMaze_Open-v3_n3_seed5.pt")  # another task's name
    with pytest.raises(ValueError, match="holds goals of task"):
        run_test_goals(tmp_path, "PointMaze_Open-v3", 3, seed=5)
    with pytest.raises(ValueError, match="kind must be"):
        run_test_goals(tmp_path, TASK, 3, seed=5, kind="nearby")


def test_maze_goals_lie_the_asked_number_of_cells_away(tmp_path):
    from torchrl_goalplan.data.collection.maze_expert import MazeGeometry
    from torchrl_goalplan.envs.adapters import make_goal_env

    goals = run_test_goals(tmp_path, "PointMaze_Medium-v3", 4, seed=1, kind="maze", cells=(2, 3))
    assert (tmp_path / "test_goals_PointMaze_Medium-v3_n4_seed1_cells2-3.pt").is_file()
    env = make_goal_env(get_task("PointMaze_Medium-v3"))
    geometry = MazeGeometry.from_env(env)
    env.close()
    for start, goal in zip(goals["start_achieved_goal"], goals["desired_goal"], strict=True):
        cells = geometry.distance[geometry.cell_index(goal), geometry.cell_index(start)]
        assert 2 <= int(cells) <= 3


def test_former_names_warn_and_give_the_same_goals(tmp_path):
    from torchrl_goalplan.recipes.common import fixed_test_goals
    from torchrl_goalplan.recipes.mbold import make_test_goals
    from torchrl_goalplan.recipes.tap_goal import evaluate_reach, maze_test_goals

    new = run_test_goals(tmp_path / "new", TASK, 2, seed=0)
    for old in (
        lambda: fixed_test_goals(tmp_path / "old", TASK, 2, 0),
        lambda: make_test_goals(tmp_path / "old2", TASK, 2, 0),
    ):
        with pytest.warns(DeprecationWarning, match="is deprecated"):
            assert torch.equal(old()["desired_goal"], new["desired_goal"])
    with pytest.warns(DeprecationWarning, match="maze_test_goals"):
        maze_test_goals("PointMaze_Medium-v3", 2, seed=0, min_cells=2, max_cells=4)
    policy = _toward_goal(None)
    with pytest.warns(DeprecationWarning, match="evaluate_reach"):
        out = evaluate_reach(policy, TASK, new, 10)
    assert out["success"].shape == (2,)


def test_the_runner_is_still_importable_from_its_former_home():
    from torchrl_goalplan.recipes import common, evaluation

    for name in ("evaluate_on_goals", "success_row", "markdown_table"):
        assert getattr(common, name) is getattr(evaluation, name)


def test_every_evaluating_recipe_implements_the_contract():
    """A recipe evaluates through the runner (eval_settings + make_policy) or overrides
    evaluate as a whole (returns on a reward task); none keeps a loop of its own beside it."""
    for name, cls in RECIPES.items():
        own = {k for k in ("eval_settings", "make_policy", "evaluate") if k in vars(cls)}
        through_runner = {"eval_settings", "make_policy"} <= {
            k for k in ("eval_settings", "make_policy")
            if getattr(cls, k) is not getattr(Recipe, k)
        }  # fmt: skip
        assert through_runner or "evaluate" in own, name
        if through_runner and "evaluate" in own:  # an override may only add to the runner's
            assert "super().evaluate()" in inspect.getsource(cls.evaluate), name


def test_settings_are_a_frozen_value():
    settings = EvalSettings(steps=5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.steps = 6  # type: ignore[misc]
    assert dataclasses.replace(settings, steps=6).steps == 6


def test_a_policy_device_gives_the_same_episodes(goals):
    """``device`` moves the batch for the policy and the actions back to the envs."""
    kw = dict(policy_needs_env=True)
    here = evaluate_on_goals(TASK, goals, _toward_goal, settings=EvalSettings(steps=8), **kw)
    moved = evaluate_on_goals(
        TASK, goals, _toward_goal, settings=EvalSettings(steps=8, device="cpu"), **kw
    )
    assert torch.equal(here["final_distance"], moved["final_distance"])
