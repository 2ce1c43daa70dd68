"""`torchrl-goalplan eval RUN --waypoints ...`: a run's methods with waypoints on its dataset."""

import json

import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.cli import main
from torchrl_goalplan.recipes import train
from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.evaluation import _POLICY_WRAPPERS
from torchrl_goalplan.recipes.gcbc import GCBCConfig, GCBCRecipe

TASK = "PointMaze_UMaze-v3"


@pytest.fixture(scope="module")
def gcbc_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("wp") / "gcbc"
    cfg = GCBCConfig(
        run_dir=str(run), task=TASK, policy="maze_waypoint", num_episodes=6,
        episode_steps=60, steps=40, log_every=20, checkpoint_every=40, cells=(32, 32),
        batch_size=64, num_goals=4, eval_envs=4,
    )  # fmt: skip
    train(GCBCRecipe(cfg), progress=False)
    assert main(["eval", str(run)]) == 0
    return run


def test_eval_with_oracle_waypoints_writes_its_own_results(gcbc_run, capsys):
    own = (gcbc_run / "results.json").read_text()
    assert main(["eval", str(gcbc_run), "--waypoints", "oracle", "--graph-nodes", "40"]) == 0
    assert "+ waypoints (oracle)" in capsys.readouterr().out
    rows = json.loads((gcbc_run / "results_waypoints-oracle.json").read_text())
    assert [r["method"] for r in rows] == [
        f"{r['method']} + waypoints (oracle)" for r in json.loads(own)
    ]
    graph = rows[0]["waypoints"].pop("graph")
    assert rows[0]["waypoints"] == {"distance": "oracle", "nodes": 40, "reach": 1.5}
    assert graph["edges"] > 0 and 0 < graph["edge_target_length_median"]
    assert graph["edge_target_length_max"] < 3.0  # oracle edges of <= 2 cells, not across walls
    assert rows[0]["no_path_steps"] >= 0 and rows[0]["episodes"] == 4
    assert (gcbc_run / "results.json").read_text() == own  # the run's own results stay
    assert (gcbc_run / "results_waypoints-oracle_paths.png").stat().st_size > 0  # the picture
    assert _POLICY_WRAPPERS == []  # the wrapping ended with the evaluation


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--waypoints", "run"], "needs --graph-distance-run"),
        (["--waypoints", "oracle", "--graph-nodes", "100000"], "more than the dataset's"),
        (
            ["--waypoints", "run", "--graph-distance-run", "{run}", "--graph-nodes", "40"],
            "has no learned distance",
        ),
    ],
)
def test_eval_waypoint_refusals(gcbc_run, capsys, argv, message):
    argv = [a.replace("{run}", str(gcbc_run)) for a in argv]
    assert main(["eval", str(gcbc_run), *argv]) == 2
    assert message in capsys.readouterr().err


def test_eval_waypoints_refuses_a_recipe_whose_evaluation_it_cannot_wrap(
    gcbc_run, capsys, monkeypatch
):
    """No row is labelled "+ waypoints" unless a waypoint planner really ran."""
    rows = [{"method": "own loop", "successes": 1, "episodes": 1}]
    monkeypatch.setattr(GCBCRecipe, "evaluate", lambda self: rows)
    argv = ["eval", str(gcbc_run), "--waypoints", "oracle", "--graph-nodes", "40"]
    assert main(argv) == 2
    assert "cannot wrap its methods" in capsys.readouterr().err


def test_a_learned_distance_scores_64_candidate_nodes_and_the_others_all_nodes():
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    from torchrl_goalplan.planners import EuclideanDistance, WaypointGraph
    from torchrl_goalplan.recipes import evaluation
    from torchrl_goalplan.recipes.config import ConfigError
    from torchrl_goalplan.recipes.waypoints import WaypointOptions, waypoint_evaluation

    assert WaypointOptions(distance="run", distance_run="x").resolved_candidates() == 64
    assert WaypointOptions(distance="euclidean").resolved_candidates() is None
    assert WaypointOptions(distance="oracle", candidates=8).resolved_candidates() == 8
    with pytest.raises(ConfigError, match="candidates must be >= 1"):
        WaypointOptions(candidates=0)
    xy = torch.arange(6.0)[:, None].repeat(1, 2)
    graph = WaypointGraph(
        TensorDict({"observation": xy, "achieved_goal": xy}, [6]), EuclideanDistance()
    )
    actor = TensorDictModule(lambda s, g: g - s, ["observation", "desired_goal"], ["action"])
    options = WaypointOptions(distance="run", distance_run="x", candidates=4)
    with waypoint_evaluation(graph, options) as made:
        planner = evaluation._POLICY_WRAPPERS[-1](actor)
    assert made == [planner] and planner.candidates == 4
    assert planner.candidate_key == "achieved_goal"


def test_eval_last_composes_with_waypoints(gcbc_run, capsys):
    """`--last K --waypoints`: the waypoint rows per checkpoint and their mean in their own file."""
    argv = ["eval", str(gcbc_run), "--waypoints", "oracle", "--graph-nodes", "40"]
    assert main([*argv, "--last", "1"]) == 0
    (row,) = json.loads((gcbc_run / "results_waypoints-oracle_last1.json").read_text())
    single = json.loads((gcbc_run / "results_waypoints-oracle_step000000040.json").read_text())
    assert row["method"] == single[0]["method"] == "gcbc + waypoints (oracle)"
    assert row["steps"] == [40] and row["successes"] == single[0]["successes"]
    capsys.readouterr()
    assert main([*argv, "--last", "2"]) == 2  # the fixture keeps one checkpoint
    assert "keep_checkpoints >= 2" in capsys.readouterr().err


class _ToyDistanceLoss:
    """A loss-like object whose distance is the straight line in steps of 0.1 (x scale)."""

    def __init__(self, scale):
        self.scale = scale

    def eval(self):
        return self

    def distance(self, td):
        obs, goal = td["observation"], td["desired_goal"]
        return self.scale * (obs[..., -1, :2] - goal).norm(dim=-1) / 0.1


def test_eval_with_an_ensemble_of_distance_runs(gcbc_run, capsys, monkeypatch):
    """Several --graph-distance-run: their distances' maximum weighs the edges (SoRB)."""
    from torchrl_goalplan.planners import EnsembleStepDistance, LearnedStepDistance
    from torchrl_goalplan.recipes import waypoints

    made = {}

    def fake_run_distance(run_dir, task, floor):
        made[run_dir] = LearnedStepDistance(_ToyDistanceLoss(len(made) + 1.0), min_distance=floor)
        return made[run_dir]

    monkeypatch.setattr(waypoints, "_run_distance", fake_run_distance)
    options = waypoints.WaypointOptions(distance="run", distance_run=("a", "b"))
    recipe = GCBCRecipe(GCBCConfig(task=TASK))
    ensemble = waypoints._distance(recipe, options, TensorDict({}, [0]))
    assert isinstance(ensemble, EnsembleStepDistance) and list(made) == ["a", "b"]
    s, g = torch.zeros(3, 4), torch.tensor([[0.3, 0.4], [0.0, 0.0], [1.0, 0.0]])
    assert torch.allclose(ensemble(s, g), torch.stack([d(s, g) for d in made.values()]).amax(0))
    assert options.label == "waypoints (run x2)"
    assert waypoints.results_stem(options) == "results_waypoints-run-x2"
    single = waypoints.WaypointOptions(distance="run", distance_run="a")
    assert single.distance_runs == ("a",) and waypoints.results_stem(single).endswith("-run")

    made.clear()
    argv = ["eval", str(gcbc_run), "--waypoints", "run", "--graph-nodes", "40", "--max-edge", "40"]
    assert main([*argv, "--graph-distance-run", "r1", "r2"]) == 0
    assert "+ waypoints (run x2)" in capsys.readouterr().out
    (row,) = json.loads((gcbc_run / "results_waypoints-run-x2.json").read_text())
    assert row["waypoints"]["distance_runs"] == ["r1", "r2"] and row["episodes"] == 4
    assert main([*argv, "--graph-distance-run", "r1", "r1"]) == 2
    assert "names a run twice" in capsys.readouterr().err

    # the speed bound: the row says the dataset's top speed, the results go to their own file
    for mode in ("prune", "floor"):
        assert main([*argv, "--graph-distance-run", "r1", "--graph-speed-bound", mode]) == 0
        assert f"+ waypoints (run, speed {mode})" in capsys.readouterr().out
        (row,) = json.loads((gcbc_run / f"results_waypoints-run-speed-{mode}.json").read_text())
        assert row["waypoints"]["speed_bound"] == mode
        assert 0 < row["waypoints"]["speed_bound_max_step"] < 1.0
    # "a": the straight line in steps of 0.1; the data move 0.05 a step at most
    slow = TensorDict({"achieved_goal": g * 0.05, "episode": torch.zeros(3, dtype=torch.long)}, [3])

    def bounded(mode, **kw):
        made.clear()
        opts = waypoints.WaypointOptions(distance="run", distance_run="a", speed_bound=mode, **kw)
        return waypoints._distance(recipe, opts, slow)

    floor = bounded("floor")
    assert floor.max_step == pytest.approx(0.05) and floor.horizon is None
    assert made["a"](s, g).tolist() == pytest.approx([5.0, 1.0, 10.0])  # min_distance 1
    assert floor(s, g).tolist() == pytest.approx([10.0, 1.0, 20.0])  # the line at top speed
    prune = bounded("prune", max_edge_length=15.0)  # the prune's horizon: the longest edge
    assert prune.horizon == 15.0
    assert prune(s, g).tolist() == pytest.approx([5.0, 1.0, float("inf")])  # 20 steps > 15
    argv_oracle = ["eval", str(gcbc_run), "--waypoints", "oracle", "--graph-speed-bound", "prune"]
    assert main(argv_oracle) == 2
    assert "in goal units already" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="graph-speed-bound: no transition"):
        waypoints._distance(
            recipe,
            waypoints.WaypointOptions(distance="run", distance_run="a", speed_bound="prune"),
            TensorDict({"achieved_goal": g, "episode": torch.arange(3)}, [3]),
        )
    with pytest.raises(ConfigError, match="prune or floor"):
        waypoints.WaypointOptions(distance="run", distance_run="a", speed_bound="max")


def test_eval_waypoints_wraps_every_mbold_method(gcbc_run, tmp_path, capsys):
    """MBOLD's actor, GCBC, Q-shooting, random and CEM rows all run inside the planner."""
    from torchrl_goalplan.recipes import MBOLDConfig, MBOLDRecipe

    methods = ("cem_distance", "actor", "q_shooting", "gcbc", "random")
    run = tmp_path / "mbold"
    cfg = MBOLDConfig(
        run_dir=str(run), task=TASK, dataset_root=str(gcbc_run / "dataset"), steps=4,
        log_every=2, checkpoint_every=4, distance_cells=(16, 16), predictor_cells=(16, 16),
        distance_batch_size=16, predictor_batch_size=4, cem_candidates=8, cem_elites=4,
        cem_horizon=3, cem_replan_every=3, shooting_actions=4, num_goals=2, eval_envs=2,
        eval_steps=10, heatmap=False, methods=methods,
    )  # fmt: skip
    train(MBOLDRecipe(cfg), progress=False)
    argv = ["eval", str(run), "--waypoints", "run", "--graph-distance-run", str(run),
            "--graph-nodes", "20", "--graph-speed-bound", "prune"]  # fmt: skip
    assert main(argv) == 0
    rows = json.loads((run / "results_waypoints-run-speed-prune.json").read_text())
    check = rows[0]["waypoints"]["distance_check"]  # the critic on the dataset's own pairs
    assert set(check) == {"near_joined", "far_joined", "near_pairs", "far_pairs", "max_step"}
    assert 0.0 <= check["near_joined"] <= 1.0 and check["near_pairs"] > 0
    assert [r["method"] for r in rows] == [f"{m} + waypoints (run, speed prune)" for m in methods]
    assert all(r["episodes"] == 2 for r in rows)
    # --methods: some of the recipe's methods, into files of their own; the run's are kept
    own = {f.name: f.read_bytes() for f in run.glob("results*")}
    assert main(["eval", str(run), "--methods", "random", "actor"]) == 0
    chosen = json.loads((run / "results_methods-random-actor.json").read_text())
    assert [r["method"] for r in chosen] == ["random", "actor"]
    assert own and not (run / "results.json").exists()
    assert main([*argv, "--methods", "actor"]) == 0
    (row,) = json.loads((run / "results_waypoints-run-speed-prune_methods-actor.json").read_text())
    assert row["method"] == "actor + waypoints (run, speed prune)"
    assert all((run / name).read_bytes() == data for name, data in own.items())
    capsys.readouterr()
    assert main(["eval", str(run), "--methods", "bogus"]) == 2
    assert "bogus" in capsys.readouterr().err
    assert main(["eval", str(run), "--methods", "actor", "actor"]) == 2
    assert "['actor'] given more than once" in capsys.readouterr().err
    assert main(["eval", str(gcbc_run), "--methods", "gcbc"]) == 2
    assert "recipe gcbc has no choice of methods" in capsys.readouterr().err


def test_the_distance_check_reads_the_critic_not_its_prune():
    """Under the speed prune far pairs are unreachable by construction; the check must not
    report that as the critic's answer."""
    from torchrl_goalplan.planners import SpeedBoundDistance, WaypointGraph
    from torchrl_goalplan.recipes import waypoints

    xy = torch.stack([torch.arange(200.0) * 0.1, torch.zeros(200)], -1)
    data = TensorDict(
        {"observation": xy, "achieved_goal": xy, "episode": torch.zeros(200, dtype=torch.long)},
        [200],
    )
    optimist = lambda s, g: torch.ones(s.shape[0])  # noqa: E731  (every pair one step)
    pruned = SpeedBoundDistance(optimist, 0.1, horizon=15.0)
    graph = WaypointGraph(data[::20], pruned, max_edge_length=15.0)
    opts = waypoints.WaypointOptions(distance="run", distance_run="a", speed_bound="prune")
    check = waypoints.distance_check(graph, opts, data)
    assert check["near_joined"] == 1.0 and check["far_joined"] == 1.0  # the optimist's own
    assert waypoints.distance_check(graph, waypoints.WaypointOptions(), data) == {}
