"""OGBench's mazes through make_env: keys and specs, OGBench's evaluation goals and success rule,
the noisy BFS oracle, and the regenerated navigate dataset's statistics."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_goalplan.compat import ogbench_error
from torchrl_goalplan.data import (
    MazeGeometry,
    OGBenchOraclePolicy,
    collect_dataset,
    load_lerobot_dataset,
    make_policy,
)
from torchrl_goalplan.envs import generate_test_goals, get_task, make_env, make_goal_env

MISSING = ogbench_error()
needs_ogbench = pytest.mark.skipif(MISSING is not None, reason=str(MISSING))
MAZES = (
    "pointmaze-medium-navigate-v0",
    "pointmaze-large-navigate-v0",
    "antmaze-medium-navigate-v0",
)


@pytest.mark.skipif(MISSING is None, reason="ogbench imports here")
def test_a_missing_ogbench_is_named_with_the_reason():
    with pytest.raises(ModuleNotFoundError, match="ogbench.*labmaze"):
        make_env("pointmaze-medium-navigate-v0")


@needs_ogbench
@pytest.mark.parametrize("name", MAZES)
def test_keys_specs_and_ogbench_observation(name):
    spec = get_task(name)
    env = make_env(name, seed=0)
    check_env_specs(env)
    td = env.rollout(5)
    raw = env.base_env._env.env.unwrapped  # OGBench's MazeEnv under our adapter
    assert (
        td["observation"].shape == (5, spec.obs_dim) and td["action"].shape[-1] == spec.action_dim
    )
    # our observation is OGBench's own: the point's qpos, or the ant's qpos + qvel
    ob = np.concatenate([raw.data.qpos, raw.data.qvel]) if "ant" in name else raw.data.qpos
    np.testing.assert_allclose(td["next", "observation"][-1].numpy(), ob, atol=1e-6)
    np.testing.assert_allclose(td["desired_goal"][0].numpy(), raw.cur_goal_xy, atol=1e-5)
    assert torch.equal(td["achieved_goal"], td["observation"][:, :2])
    env.close()


@needs_ogbench
@pytest.mark.parametrize("name", ("pointmaze-medium-navigate-v0", "antmaze-medium-navigate-v0"))
def test_evaluation_goals_are_ogbench_task_goals(name):
    goals = generate_test_goals(name, 10, seed=3)
    assert goals["task_id"].tolist() == [1, 2, 3, 4, 5] * 2
    env = make_goal_env(get_task(name))
    tasks = env.env.unwrapped.task_infos
    assert len(tasks) == 5
    for k in range(10):
        task = tasks[int(goals["task_id"][k]) - 1]
        # OGBench's noise: uniform within a quarter cell (1.0) per axis, on the goal and start
        # (the start also gets the point env's own +-0.1 reset noise, under OGBench's set_xy)
        assert np.abs(goals["desired_goal"][k].numpy() - task["goal_xy"]).max() <= 1.0
        assert np.abs(goals["start_achieved_goal"][k].numpy() - task["init_xy"]).max() <= 1.0
    # same task, different seeds: different noise; same seed: the same goals
    assert not torch.equal(goals["desired_goal"][0], goals["desired_goal"][5])
    again = generate_test_goals(name, 10, seed=3)
    assert all(torch.equal(goals[k], again[k]) for k in goals.keys())
    # an env fed the goals resets to them, and NumPy's global generator is left alone
    state = np.random.get_state()[1].copy()
    tenv = make_env(name, test_goals=goals)
    for k in range(3):
        td = tenv.reset()
        torch.testing.assert_close(td["desired_goal"], goals["desired_goal"][k])
        torch.testing.assert_close(td["achieved_goal"], goals["start_achieved_goal"][k])
    assert np.array_equal(np.random.get_state()[1], state)
    tenv.close()
    env.close()


@needs_ogbench
@pytest.mark.parametrize("name", ("pointmaze-large-navigate-v0", "antmaze-medium-navigate-v0"))
def test_success_is_ogbench_rule(name):
    """Success iff ||xy - goal|| <= 1.0 (point) / 0.5 (ant), and OGBench's env agrees."""
    spec = get_task(name)
    env = make_goal_env(spec, seed=0)
    env.reset(options={"task_id": 2})
    goal = env.desired_goal
    raw = env.env.unwrapped
    for offset, expected in (
        (spec.success_threshold - 1e-3, True),
        (spec.success_threshold + 1e-3, False),
    ):
        env.place_achieved_goal(goal + np.array([offset, 0.0]))
        assert env._make_obs()[1] is expected
        assert raw.compute_success() is expected  # OGBench's own test, on the same state
    assert spec.success_threshold == raw._goal_tol
    env.close()


@needs_ogbench
def test_oracle_follows_ogbench_bfs_subgoals():
    """The vectorised oracle's direction is OGBench's get_oracle_subgoal direction."""
    env = make_goal_env(get_task("pointmaze-large-navigate-v0"))
    raw = env.env.unwrapped
    geo = MazeGeometry.from_ogbench_env(env)
    policy = OGBenchOraclePolicy(geo, noise_std=0.0)
    rng = np.random.default_rng(0)
    cells = geo.centers.numpy()
    xy = cells[rng.integers(len(cells), size=200)] + rng.uniform(-1.9, 1.9, size=(200, 2))
    goal = cells[rng.integers(len(cells), size=200)] + rng.uniform(-1.0, 1.0, size=(200, 2))
    ours = policy.direction(torch.as_tensor(xy), torch.as_tensor(goal)).numpy()
    for k in range(200):
        sub, _ = raw.get_oracle_subgoal(xy[k], goal[k])
        d = sub - xy[k]
        np.testing.assert_allclose(ours[k], d / (np.linalg.norm(d) + 1e-6), atol=1e-5)
    with pytest.raises(ValueError, match="pointmaze"):
        make_policy("ogbench_oracle", None, task="antmaze-medium-navigate-v0")
    env.close()


@needs_ogbench
def test_navigate_dataset_follows_the_recipe(tmp_path):
    """2 episodes of 1001 steps: lengths, goal changes on arrival, and action noise std 0.5."""
    root = tmp_path / "pm"
    res = collect_dataset(
        "pointmaze-medium-navigate-v0",
        "ogbench_oracle",
        root=root,
        num_episodes=2,
        episode_steps=1001,
        seed=0,
        policy_kwargs={"std": [0.5]},
        progress=False,
    )
    assert res.num_episodes == 2 and res.num_frames == 2002
    data = load_lerobot_dataset(root)
    assert data["episode"].bincount().tolist() == [1001, 1001]
    # navigate: a reached goal is replaced, so goals change within an episode, right after a
    # success, and only there
    same_ep = data["episode"][1:] == data["episode"][:-1]
    changed = (data["desired_goal"][1:] != data["desired_goal"][:-1]).any(-1) & same_ep
    success = data["next", "success"].squeeze(-1)[:-1]
    assert changed.sum() >= 2 and torch.equal(changed, success & same_ep)
    # the actions are clip(oracle + N(0, 0.5^2)): the fraction of clipped entries and the mean
    # action match their expectation given the oracle's direction for std 0.5, not 0.35 / 0.65
    geo = MazeGeometry.from_ogbench_env(make_goal_env(get_task("pointmaze-medium-navigate-v0")))
    oracle = (
        OGBenchOraclePolicy(geo, noise_std=0.0)
        .direction(data["observation"], data["desired_goal"])
        .double()
    )
    action = data["action"].double()
    clipped = (action.abs() >= 1.0 - 1e-6).double().mean().item()
    normal = torch.distributions.Normal(0.0, 1.0)

    def expected_clip_fraction(std):
        return (normal.cdf((-1 - oracle) / std) + 1 - normal.cdf((1 - oracle) / std)).mean().item()

    se = math.sqrt(clipped * (1 - clipped) / action.numel())
    assert abs(clipped - expected_clip_fraction(0.5)) < 3 * se + 0.005
    assert abs(clipped - expected_clip_fraction(0.35)) > 3 * se
    assert abs(clipped - expected_clip_fraction(0.65)) > 3 * se
    gen = torch.Generator().manual_seed(0)
    draws = oracle + 0.5 * torch.randn((64, *oracle.shape), generator=gen, dtype=torch.float64)
    expected_mean = draws.clamp(-1, 1).mean(0)
    assert (action - expected_mean).mean(0).abs().max() < 0.02


@needs_ogbench
def test_gcbc_recipe_follows_ogbench_protocol(tmp_path):
    """Test goals cycle OGBench's 5 tasks; success is "reached at any step", as OGBench counts."""
    from torchrl_goalplan.recipes import GCBCConfig, GCBCRecipe, train
    from torchrl_goalplan.recipes.evaluation import evaluate_on_goals, run_test_goals

    root = tmp_path / "data"
    collect_dataset(
        "pointmaze-medium-navigate-v0", "ogbench_oracle", root=root, num_episodes=2,
        episode_steps=60, seed=0, progress=False,
    )  # fmt: skip
    cfg = GCBCConfig.from_sources(
        preset="ogbench",
        overrides=dict(
            run_dir=str(tmp_path / "run"), dataset_root=str(root), steps=3, cells=(16,),
            batch_size=32, num_goals=10, eval_envs=5, episode_steps=40, log_every=1,
        ),
    )  # fmt: skip
    recipe = train(GCBCRecipe(cfg), progress=False)
    goals = run_test_goals(recipe.run_dir, cfg.task, cfg.num_goals, cfg.goal_seed)
    assert goals["task_id"].tolist() == [1, 2, 3, 4, 5] * 2
    (row,) = recipe.evaluate()
    result = evaluate_on_goals(
        cfg.task, goals, recipe.actor.cpu().eval(), num_envs=5, steps=40, seed=cfg.seed
    )
    assert row["episodes"] == 10 and row["successes"] == int(result["reached"].sum())
    assert row["reached"] == row["successes"]
    # per task (OGBench's table reports them): each task ran twice
    assert list(row["per_task"]) == ["1", "2", "3", "4", "5"]
    assert [n for _, n in row["per_task"].values()] == [2] * 5
    assert sum(s for s, _ in row["per_task"].values()) == row["successes"]
    per_goal = result["reached"].reshape(2, 5).sum(0).tolist()  # goal i runs task i % 5 + 1
    assert [s for s, _ in row["per_task"].values()] == per_goal
    # OGBench's success is "reached at any step", not "held at the last step"
    assert torch.equal(result["success"], result["reached"])
    held = result["final_distance"] <= get_task(cfg.task).success_threshold
    assert bool((result["reached"] | ~held).all())


@needs_ogbench
def test_mbold_and_tap_recipes_run_on_ogbench_tasks_and_goals(tmp_path):
    """The MBOLD and TAP recipes train on a regenerated navigate dataset and evaluate on
    OGBench's evaluation tasks (cycling 1..5), counting OGBench's success (reached at any step).
    """
    from torchrl_goalplan.recipes import (
        MBOLDConfig,
        MBOLDRecipe,
        TAPGoalConfig,
        TAPGoalRecipe,
        train,
    )

    task, root = "pointmaze-medium-navigate-v0", tmp_path / "data"
    collect_dataset(task, "ogbench_oracle", root=root, num_episodes=4, episode_steps=60,
                    num_envs=4, seed=0, progress=False)  # fmt: skip
    mbold = MBOLDConfig.from_sources(
        overrides=dict(
            task=task, dataset_root=str(root), run_dir=str(tmp_path / "mbold"), steps=2,
            log_every=1, checkpoint_every=2, distance_cells=(16,), predictor_cells=(16,),
            distance_batch_size=8, predictor_batch_size=4, num_goals=5, eval_envs=5,
            eval_steps=20, cem_candidates=8, cem_elites=2, cem_horizon=4, cem_replan_every=4,
            methods=("cem_distance", "actor"),
        ),
    )  # fmt: skip
    recipe = train(MBOLDRecipe(mbold), progress=False)
    assert recipe.test_goals()["task_id"].tolist() == [1, 2, 3, 4, 5]
    rows = recipe.evaluate()
    assert [r["method"] for r in rows] == ["cem_distance", "actor"]
    assert all(r["episodes"] == 5 and r["successes"] == r["reached"] for r in rows)
    tap = TAPGoalConfig.from_sources(
        overrides=dict(
            task=task, dataset_root=str(root), run_dir=str(tmp_path / "tap"), vqvae_steps=2,
            prior_steps=2, bc_steps=2, log_every=1, checkpoint_every=2, batch_size=8,
            bc_batch_size=8, num_codes=8, code_dim=8, embed_dim=8, num_goals=5,
            eval_max_steps=20, beam_width=2, stats_chunks=50, episode_steps=60,
        ),
    )  # fmt: skip
    recipe = train(TAPGoalRecipe(tap), progress=False)
    assert recipe.test_goals()["task_id"].tolist() == [1, 2, 3, 4, 5]
    rows = recipe.evaluate()
    assert [r["method"] for r in rows] == ["TAP", "GCBC"] and all(r["episodes"] == 5 for r in rows)


# ------------------------------------------------------------------------------ cube-single
CUBE = "cube-single-play-v0"


@needs_ogbench
def test_cube_keys_specs_goals_and_success_rule():
    """OGBench's cube-single: its 28-d observation, its 5 task targets as test goals, its
    0.04 m success rule (0.4 in the observation's x10 coordinates), reproducible resets."""
    spec = get_task(CUBE)
    goals = generate_test_goals(CUBE, 5, seed=0)
    assert goals["task_id"].tolist() == [1, 2, 3, 4, 5]
    env = make_env(CUBE, test_goals=goals, seed=0)
    check_env_specs(env)
    raw = env.base_env._env.env.unwrapped  # OGBench's CubeEnv under our adapter
    for task, goal in zip(raw.task_infos, goals["desired_goal"], strict=True):
        # the target of each task, in OGBench's observation coordinates
        expected = (task["goal_xyzs"][0] - np.array([0.425, 0.0, 0.0])) * 10.0
        np.testing.assert_allclose(goal.numpy(), expected, atol=1e-5)
    td = env.rollout(4, break_when_any_done=False)
    assert td["observation"].shape == (4, spec.obs_dim) and td["action"].shape == (4, 5)
    assert torch.equal(td["achieved_goal"], td["observation"][:, 19:22])
    assert torch.equal(td["proprio"], td["observation"][:, :19])
    np.testing.assert_allclose(
        td["next", "observation"][-1].numpy(), raw.compute_observation(), atol=1e-6
    )
    # the same seed and actions: the same trajectory
    actions = td["action"]
    again = make_env(CUBE, test_goals=goals, seed=0)
    again.reset()  # check_env_specs used up the first reset of `env`
    td2 = again.rollout(4, policy=_replay(actions), break_when_any_done=False)
    assert torch.equal(td2["observation"], td["observation"])

    adapter = make_goal_env(spec, seed=1)
    adapter.reset(options={"task_id": 4})
    u = adapter.env.unwrapped
    target = adapter.desired_goal / 10.0 + np.array([0.425, 0.0, 0.0])
    for offset, inside in ((0.0, True), (0.035, True), (0.045, False)):
        adapter.place_achieved_goal(adapter.desired_goal + np.array([offset * 10.0, 0.0, 0.0]))
        obs, success = adapter._make_obs()
        assert success is inside and bool(u._compute_successes()[0]) is inside, offset
        np.testing.assert_allclose(u.data.joint("object_joint_0").qpos[0], target[0] + offset)
    env.close()
    again.close()


def _replay(actions):
    from tensordict.nn import TensorDictModule

    steps = iter(actions)
    return TensorDictModule(lambda obs: next(steps), in_keys=["observation"], out_keys=["action"])
