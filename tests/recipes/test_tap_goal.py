"""The goal-conditioned TAP recipe: config errors, the three phases, resume, evaluation."""

import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.data import make_policy
from torchrl_goalplan.data.collection.maze_expert import MazeGeometry, MazeWaypointPolicy
from torchrl_goalplan.envs import make_env
from torchrl_goalplan.recipes import ConfigError, tap_goal, train
from torchrl_goalplan.recipes.tap_goal import TAPGoalConfig, TAPGoalRecipe

sys.path.insert(0, str(Path(__file__).parent))
from test_engine import read_scalar  # noqa: E402

TASK = "PointMaze_Medium-v3"
# tiny data, networks and schedule: 10 VQ-VAE, 10 prior and 10 GCBC steps
TINY = dict(
    num_episodes=4,
    episode_steps=30,
    stats_chunks=256,
    horizon=6,
    plan_horizon=6,
    num_codes=16,
    code_dim=8,
    embed_dim=16,
    num_layers=1,
    num_heads=2,
    batch_size=16,
    vqvae_steps=10,
    prior_steps=10,
    bc_steps=10,
    bc_batch_size=16,
    bc_cells=16,
    beam_width=4,
    expansion=2,
    num_goals=2,
    eval_max_steps=8,
    methods=("TAP", "TAP-distance", "GCBC"),
    log_every=5,
    checkpoint_every=10,
)
SCALARS = (
    "vqvae/recon",
    "vqvae/commit",
    "vqvae/usage",
    "vqvae/perplexity",
    "prior/loss",
    "prior/accuracy",
    "gcbc/loss",
)


@pytest.fixture(scope="module")
def maze_data():
    """4 episodes of 30 steps of the noisy waypoint controller, in memory (collected once).

    The controller and seeds of the recipe's collector, without its LeRobot writer, whose
    import alone takes ~15 s on our CPUs; the collection path is tested below.
    """
    env = make_env(TASK, seed=0, max_episode_steps=30)
    policy = MazeWaypointPolicy(MazeGeometry.from_env(env), noise_std=0.3, seed=0)
    with torch.no_grad():
        episodes = [env.rollout(30, policy) for _ in range(4)]
    env.close()
    for k, ep in enumerate(episodes):
        ep["episode"] = torch.full((ep.shape[0],), k)
    keys = ("observation", "achieved_goal", "action", "episode", ("next", "achieved_goal"))
    return torch.cat(episodes).select(*keys)


def recipe(tmp_path, name, data, **kw):
    """The recipe with ``data`` in place of its dataset folder."""
    cfg = TAPGoalConfig(run_dir=str(tmp_path / name), **{**TINY, **kw})
    out = TAPGoalRecipe(cfg)
    out.build = lambda: out.setup(data.clone())
    return out


@pytest.fixture(scope="module")
def ref_run(tmp_path_factory, maze_data):
    """The uninterrupted tiny run (30 steps)."""
    return train(recipe(tmp_path_factory.mktemp("tap_goal"), "ref", maze_data), progress=False)


def test_build_collects_the_waypoint_controller_through_the_collector(tmp_path, monkeypatch):
    """build() asks the package's load-or-collect for the maze_waypoint behaviour policy."""
    calls = []

    def fake_load_or_collect(root, **kwargs):
        calls.append((root, kwargs))
        raise RuntimeError("stop here")

    monkeypatch.setattr(tap_goal, "load_or_collect", fake_load_or_collect)
    cfg = TAPGoalConfig(run_dir=str(tmp_path / "run"), expert_noise=0.2, data_seed=7, **TINY)
    with pytest.raises(RuntimeError, match="stop here"):
        TAPGoalRecipe(cfg).build()
    [(root, kwargs)] = calls
    assert root == cfg.dataset_path
    assert kwargs == dict(
        task=TASK, policy="maze_waypoint", num_episodes=cfg.num_episodes,
        episode_steps=cfg.episode_steps, seed=7, policy_kwargs={"std": 0.2},
    )  # fmt: skip


def test_maze_waypoint_is_a_named_behaviour_policy():
    """make_policy("maze_waypoint") is the fixture's controller: the same actions, seed for seed."""
    actions = []
    for build in (
        lambda env: make_policy("maze_waypoint", env, task=TASK, std=0.3, seed=0),
        lambda env: MazeWaypointPolicy(MazeGeometry.from_env(env), noise_std=0.3, seed=0),
    ):
        env = make_env(TASK, seed=0, max_episode_steps=10)
        with torch.no_grad():
            actions.append(env.rollout(10, build(env))["action"])
        env.close()
    assert torch.equal(actions[0], actions[1])
    with pytest.raises(ValueError, match="needs task"):
        make_policy("maze_waypoint", env)


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"task": "FetchReach-v4"}, "give dataset_root"),
        ({"plan_horizon": 16}, "multiples of latent_step"),
        ({"plan_horizon": 18}, "plan_horizon"),
        ({"episode_steps": 10}, "episode_steps"),
        ({"methods": ("TAP", "TAP-magic")}, "TAP-magic"),
        ({"goal_strategy": "past"}, "goal_strategy"),
        ({"goal_max_offset": -1}, "goal_max_offset"),
        ({"goal_min_cells": 5}, "goal_min_cells"),
        ({"max_return_steps": 5}, "max_return_steps"),
        ({"beam_width": 0}, "beam_width"),
        ({"bc_lr": 0.0}, "bc_lr"),
    ],
)
def test_config_errors_name_the_field(override, match):
    with pytest.raises(ConfigError, match=match):
        replace(TAPGoalConfig(), **override).validate()


def test_quick_preset_and_command_line():
    cfg = TAPGoalConfig.from_sources(preset="quick", overrides=["--bc-steps", "100"])
    assert cfg.steps == 800 + 500 + 100 and cfg.discount == 0.99 and cfg.num_goals == 20
    with pytest.raises(ConfigError, match="return_mode"):
        TAPGoalConfig.from_sources(overrides=["--return-mode", "sideways"])


@pytest.mark.parametrize("strategy", ["future_uniform", "future_geometric"])
def test_goal_max_offset_caps_the_chunks_goals(tmp_path, maze_data, strategy):
    """With ``goal_max_offset = 3`` no chunk's goal lies more than 3 steps past its start."""
    run = recipe(tmp_path, strategy, maze_data, goal_strategy=strategy, goal_max_offset=3)
    run.build()
    chunks = run.sampler.sample(512)
    offset = chunks["goal_step"][:, 0] - chunks["step"][:, 0]
    assert 0 <= offset.min() and offset.max() <= 3 - 1 and offset.max() > 0
    uncapped = recipe(tmp_path, f"{strategy}-uncapped", maze_data, goal_strategy=strategy)
    uncapped.build()
    chunks = uncapped.sampler.sample(512)
    assert (chunks["goal_step"][:, 0] - chunks["step"][:, 0]).max() > 3


def test_trains_the_three_phases_and_checkpoints(ref_run):
    cfg = ref_run.cfg
    assert cfg.steps == ref_run.step == 30
    for key in SCALARS[:4]:
        assert set(read_scalar(cfg.run_dir, key)) == {5, 10}, key
    assert set(read_scalar(cfg.run_dir, "prior/loss")) == {15, 20}
    assert set(read_scalar(cfg.run_dir, "gcbc/loss")) == {25, 30}
    ckpts = sorted(p.name for p in (Path(cfg.run_dir) / "checkpoints").iterdir())
    assert ckpts == ["step_000000020.pt", "step_000000030.pt"]
    state = torch.load(Path(cfg.run_dir) / "checkpoints" / ckpts[-1], weights_only=False)
    assert set(state["recipe"]["modules"]) == {"vqvae", "prior", "gcbc"}
    assert set(state["recipe"]["stats"]) >= {"obs_mean", "goal_std", "rtg_mean", "rew_std"}


def test_resume_mid_phase_matches_the_uninterrupted_run(tmp_path, maze_data, ref_run):
    first = train(recipe(tmp_path, "split", maze_data), progress=False, stop_after=15)
    assert first.step == 15  # inside the prior phase
    resumed = train(recipe(tmp_path, "split", maze_data), progress=False)
    assert resumed.step == 30
    for key in SCALARS:
        assert read_scalar(resumed.cfg.run_dir, key) == read_scalar(ref_run.cfg.run_dir, key), key
    for name in ("vqvae", "prior", "gcbc"):
        a, b = resumed.modules[name].state_dict(), ref_run.modules[name].state_dict()
        for k in a:
            assert torch.equal(a[k], b[k]), f"{name}.{k}"


def test_evaluates_every_method_on_maze_test_goals(ref_run):
    rows = ref_run.evaluate()
    assert [r["method"] for r in rows] == ["TAP", "TAP-distance", "GCBC"]
    for r in rows:
        assert r["episodes"] == 2 and len(r["success_per_goal"]) == 2
        assert 0 <= r["ci95_low"] <= r["success_rate"] <= r["ci95_high"] <= 1
        assert r["decisions_per_s"] > 0
    assert "| GCBC | 2 |" in ref_run.results_table(rows)
    # the goals, saved in the run folder, lie 2-4 cells along the maze from the start
    goals = ref_run.test_goals()
    assert list(Path(ref_run.cfg.run_dir).glob("test_goals_*.pt"))
    env = make_env(TASK)
    geo = MazeGeometry.from_env(env)
    env.close()
    cells = geo.distance[
        geo.cell_index(goals["desired_goal"]), geo.cell_index(goals["start_achieved_goal"])
    ]
    assert ((cells >= 2) & (cells <= 4)).all(), cells


def test_other_goal_tasks_train_on_a_given_dataset_with_the_envs_goals(tmp_path):
    """FetchReach from in-memory random data: env goals, TAP-distance on the achieved slice."""
    from torchrl_goalplan.envs import get_task

    env = make_env("FetchReach-v4", seed=0, max_episode_steps=30)
    with torch.no_grad():
        episodes = [env.rollout(30) for _ in range(4)]
    env.close()
    for k, ep in enumerate(episodes):
        ep["episode"] = torch.full((ep.shape[0],), k)
    data = torch.cat(episodes)
    cfg = TAPGoalConfig(run_dir=str(tmp_path / "run"), task="FetchReach-v4",
                        dataset_root=str(tmp_path / "data"), **TINY)  # fmt: skip
    cfg.validate()
    run = TAPGoalRecipe(cfg)
    run.build = lambda: run.setup(data.clone())
    train(run, progress=False)
    goals = run.test_goals()
    assert goals["desired_goal"].shape == (2, 3)
    assert (tmp_path / "run" / "test_goals_FetchReach-v4_n2_seed1000.pt").is_file()
    score = run.make_planner("TAP-distance").planner.score_fn
    assert score.goal_indices == list(get_task("FetchReach-v4").achieved_indices)
    rows = run.evaluate()
    assert [r["method"] for r in rows] == ["TAP", "TAP-distance", "GCBC"]
    assert all(r["episodes"] == 2 for r in rows)


class _CountingPlanner:
    """A stand-in beam planner: plan ``j`` of row ``i`` is the actions ``100 j + 10 i + s``."""

    def __init__(self, horizon=6):
        self.calls = 0
        self.horizon = horizon

    def plan(self, obs, goal):
        from tensordict import TensorDict

        n = obs.shape[0]
        steps = torch.arange(self.horizon, dtype=torch.float32)
        act = 100.0 * self.calls + 10.0 * torch.arange(n)[:, None] + steps  # (n, horizon)
        self.calls += 1
        act = act[..., None].expand(n, self.horizon, 2)
        traj = TensorDict({"action": act}, batch_size=[n, self.horizon])
        return TensorDict({"action": act[:, 0], "trajectory": traj}, batch_size=[n])


def test_open_loop_planner_executes_replan_every_actions_of_each_plan():
    from tensordict import TensorDict

    from torchrl_goalplan.recipes.tap import NormalizedPlanner

    zeros = {f"{k}_mean": torch.zeros(2) for k in ("obs", "goal", "act")}
    zeros.update({f"{k}_std": torch.ones(2) for k in ("obs", "goal", "act")})
    td = TensorDict({"observation": torch.zeros(3, 2), "g": torch.zeros(3, 2)}, [3])
    inner = _CountingPlanner()
    policy = NormalizedPlanner(inner, zeros, -1e4, 1e4, goal_key="g", replan_every=3)
    got = [policy(td.clone())["action"][:, 0].tolist() for _ in range(7)]
    assert inner.calls == 3  # plans at calls 0, 3 and 6
    assert got[:4] == [[0, 10, 20], [1, 11, 21], [2, 12, 22], [100, 110, 120]]
    assert got[6] == [200, 210, 220]
    with pytest.raises(ValueError, match="batch changed"):
        policy(td[:2].clone())  # call 7: inside the third plan
    policy.reset()
    assert policy(td[:2].clone())["action"][:, 0].tolist() == [300, 310]
    # a reset env (InitTracker's is_init) replans within a plan
    td2 = td[:2].clone().set("is_init", torch.tensor([[False], [True]]))
    assert policy(td2)["action"][:, 0].tolist() == [400, 410] and inner.calls == 5
    # ... and that plan runs its replan_every actions from there
    later = [policy(td[:2].clone())["action"][0, 0].item() for _ in range(3)]
    assert later == [401, 402, 500]
    # replan_every=1 (TAP's) plans at every call
    every = NormalizedPlanner(_CountingPlanner(), zeros, -1e4, 1e4, goal_key="g")
    assert [every(td.clone())["action"][0, 0].item() for _ in range(3)] == [0, 100, 200]
    with pytest.raises(ValueError, match="replan_every"):
        NormalizedPlanner(inner, zeros, -1.0, 1.0, replan_every=0)


def test_replan_every_in_the_recipe_and_its_evaluation(ref_run):
    """An open-loop TAP planner runs the maze evaluation (every env, in order, each step)."""
    from torchrl_goalplan.recipes.evaluation import evaluate_on_goals

    ref_run.cfg = replace(ref_run.cfg, replan_every=3)
    try:
        policy = ref_run.make_planner("TAP")
        assert policy.replan_every == 3
        settings = replace(ref_run.eval_settings(), steps=8)
        result = evaluate_on_goals(TASK, ref_run.test_goals(), policy, settings=settings)
        assert result["success"].shape == (2,)
        assert policy._calls == 8 or bool(result["success"].all())  # it stops once all reach
    finally:
        ref_run.cfg = replace(ref_run.cfg, replan_every=1)
    with pytest.raises(ConfigError, match="replan_every"):
        replace(TAPGoalConfig(), replan_every=16).validate()


def test_presets_may_need_fields_of_later_sources():
    """The ogbench preset names an OGBench task, which needs dataset_root: the merged sources
    are validated once, so the command line can give it."""
    with pytest.raises(ConfigError, match="dataset_root"):
        TAPGoalConfig.from_sources(preset="ogbench")
    cfg = TAPGoalConfig.from_sources(preset="ogbench", overrides=["--dataset-root", "d"])
    assert cfg.dataset_root == "d" and cfg.replan_every == 5 and cfg.eval_max_steps == 1000


def test_waypoints_wrap_every_method_of_the_recipe(ref_run, maze_data):
    """tap-goal evaluates through the engine's runner, so `eval --waypoints` wraps TAP's beam
    search and GCBC alike: one waypoint planner per method, each asked for every decision."""
    from torchrl_goalplan.recipes import waypoints

    options = waypoints.WaypointOptions(distance="oracle", nodes=20)
    data = maze_data.clone()
    data["step"] = torch.arange(30).repeat(4)  # the dataset layout's step index
    graph = waypoints.build_graph(ref_run, options, data)
    with waypoints.waypoint_evaluation(graph, options) as planners:
        rows = ref_run.evaluate()
    assert [r["method"] for r in rows] == list(ref_run.methods)
    assert len(planners) == len(ref_run.methods)
    assert [type(p.policy).__name__ for p in planners] == [
        "GCActor" if m == "GCBC" else "NormalizedPlanner" for m in ref_run.methods
    ]
