"""Waypoint planning over a graph of dataset states (planners/waypoints.py, issue #31)."""

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_goalplan.data.collection.maze_expert import MazeGeometry
from torchrl_goalplan.planners import (
    EuclideanDistance,
    GoalValueStepDistance,
    LearnedStepDistance,
    MazeOracleDistance,
    VAEStepDistance,
    WaypointGraph,
    WaypointPlanner,
    all_pairs_shortest_paths,
    farthest_point_sampling,
    floyd_warshall,
    pairwise_distances,
    select_nodes,
)

ROOT = Path(__file__).resolve().parents[2]

# a 7 x 7 grid with blocked cells (1), free cells (0)
GRID = [
    [0, 0, 0, 1, 0, 0, 0],
    [0, 1, 0, 1, 0, 1, 0],
    [0, 1, 0, 0, 0, 1, 0],
    [0, 1, 1, 1, 1, 1, 0],
    [0, 0, 0, 1, 0, 0, 0],
    [1, 1, 0, 1, 0, 1, 1],
    [0, 0, 0, 1, 0, 0, 1],
]


def _bfs(grid):
    """Breadth-first search from every free cell: {(a, b): steps}."""
    free = [(i, j) for i, r in enumerate(grid) for j, v in enumerate(r) if v == 0]
    out = {}
    for src in free:
        dist, frontier = {src: 0}, [src]
        while frontier:
            nxt = []
            for i, j in frontier:
                for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    c = (i + di, j + dj)
                    if c in free and c not in dist:
                        dist[c] = dist[(i, j)] + 1
                        nxt.append(c)
            frontier = nxt
        for dst in free:
            out[src, dst] = dist.get(dst, float("inf"))
    return free, out


@pytest.mark.parametrize("method", ["floyd_warshall", "dijkstra"])
def test_shortest_paths_equal_bfs_on_grid(method):
    free, bfs = _bfs(GRID)
    xy = torch.tensor(free, dtype=torch.float32)
    nodes = TensorDict({"observation": xy, "achieved_goal": xy}, [len(free)])
    graph = WaypointGraph(nodes, EuclideanDistance(), max_edge_length=1.0, method=method)
    for a, ca in enumerate(free):
        for b, cb in enumerate(free):
            assert graph.dist[a, b].item() == bfs[ca, cb]
            path = graph.path(a, b)
            if bfs[ca, cb] == float("inf"):
                assert path == [] and graph.next_hop[a, b] == -1
                continue
            assert len(path) == bfs[ca, cb] + 1 and path[0] == a and path[-1] == b
            steps = (xy[path[1:]] - xy[path[:-1]]).abs().sum(-1)
            assert bool((steps == 1).all())  # every hop moves to a 4-neighbour


def test_floyd_warshall_matches_dijkstra_on_random_graph():
    g = torch.Generator().manual_seed(0)
    w = torch.rand(40, 40, generator=g) * 10
    w[torch.rand(40, 40, generator=g) < 0.8] = float("inf")
    d1, n1 = floyd_warshall(w)
    d2, _ = all_pairs_shortest_paths(w, "dijkstra")
    assert torch.allclose(d1, d2, atol=1e-4) or bool(
        ((d1 - d2).abs() < 1e-4).logical_or(d1.isinf() & d2.isinf()).all()
    )
    # the next hop is a first step of a shortest path: w[i, n] + d[n, j] == d[i, j]
    ok = torch.isfinite(d1) & ~torch.eye(40, dtype=torch.bool)
    i, j = ok.nonzero(as_tuple=True)
    n = n1[i, j]
    assert torch.allclose(w[i, n] + d1[n, j], d1[i, j], atol=1e-4)


# ------------------------------------------------------------------ toy with a wall
WALL_X, WALL_TOP, STEP = (1.8, 2.2), 3.0, 0.25


def _in_wall(p):
    return (p[:, 0] > WALL_X[0]) & (p[:, 0] < WALL_X[1]) & (p[:, 1] < WALL_TOP)


def toy_step(pos, action):
    """position += clipped action, in 5 sub-steps; a blocked sub-step slides along the wall."""
    delta = action.clamp(-STEP, STEP) / 5
    only_x, only_y = delta * torch.tensor([1.0, 0.0]), delta * torch.tensor([0.0, 1.0])
    for _ in range(5):
        new, nx, ny = ((pos + d).clamp(0.0, 4.0) for d in (delta, only_x, only_y))
        slide = torch.where(_in_wall(nx)[:, None], torch.where(_in_wall(ny)[:, None], pos, ny), nx)
        pos = torch.where(_in_wall(new)[:, None], slide, new)
    return pos


def toy_dataset(num_envs=40, steps=150, seed=0):
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(num_envs, 2, generator=g) * torch.tensor([1.7, 4.0])
    pos[num_envs // 2 :, 0] += 2.3  # half the walks start right of the wall
    rows = []
    for _ in range(steps):
        rows.append(pos)
        pos = toy_step(pos, (torch.rand(num_envs, 2, generator=g) * 2 - 1) * STEP)
    obs = torch.stack(rows, 1).reshape(-1, 2)  # [env, t] flattened: episodes contiguous
    return TensorDict(
        {
            "observation": obs,
            "achieved_goal": obs.clone(),
            "episode": torch.arange(num_envs).repeat_interleave(steps),
            "step": torch.arange(steps).repeat(num_envs),
        },
        [num_envs * steps],
    )


def greedy_actor():
    return TensorDictModule(
        lambda s, g: (g - s).clamp(-STEP, STEP), ["observation", "desired_goal"], ["action"]
    )


def run_toy(policy, start, goal, steps=80):
    pos = start.clone()
    for t in range(steps):
        init = torch.full((len(pos), 1), t == 0)
        td = TensorDict({"observation": pos, "desired_goal": goal, "is_init": init}, [len(pos)])
        pos = toy_step(pos, policy(td)["action"])
    return (pos - goal).norm(dim=-1) < 0.2


@pytest.fixture(scope="module")
def toy_graph():
    data = toy_dataset()
    # steps of STEP length; edges at most 1.5 steps (0.375 < the wall's 0.4 width)
    return WaypointGraph.from_dataset(
        data, 250, EuclideanDistance(step_size=STEP), max_edge_length=1.5
    )


TOY_STARTS = torch.tensor([[1.0, 1.0], [1.0, 0.3], [3.0, 1.0], [0.5, 2.0]])
TOY_GOALS = torch.tensor([[3.0, 1.0], [3.5, 0.5], [1.0, 0.5], [3.2, 2.5]])


def test_toy_wall_waypoints_reach_goals_the_greedy_controller_cannot(toy_graph):
    bare = run_toy(greedy_actor(), TOY_STARTS, TOY_GOALS)
    assert not bare.any()  # every goal is behind the wall
    planner = WaypointPlanner(greedy_actor(), toy_graph, reach=1.4)
    assert run_toy(planner, TOY_STARTS, TOY_GOALS).all()
    planner = WaypointPlanner(greedy_actor(), toy_graph, reach=1.4, replan_every=3)
    assert run_toy(planner, TOY_STARTS, TOY_GOALS).all()


def test_batched_goals_give_the_same_waypoints_as_one_env_at_a_time(toy_graph):
    g = torch.Generator().manual_seed(1)
    data = toy_dataset(num_envs=4, steps=30, seed=3)
    states = data["observation"][torch.randperm(len(data), generator=g)[:12]]
    goals = toy_graph.node_target[torch.randperm(toy_graph.num_nodes, generator=g)[:12]] + 0.05
    planner = WaypointPlanner(greedy_actor(), toy_graph, reach=2.0)
    wp, no_path = planner.plan(states, goals)
    for b in range(len(states)):
        wp1, np1 = planner.plan(states[b : b + 1], goals[b : b + 1])
        assert torch.equal(wp1[0], wp[b]) and bool(np1[0] == no_path[b])
    # through forward, with a [3, 4] batch
    td = TensorDict(
        {"observation": states.reshape(3, 4, 2), "desired_goal": goals.reshape(3, 4, 2)}, [3, 4]
    )
    out = planner(td)
    assert torch.equal(out["waypoint", "goal"].reshape(12, 2), wp)
    assert torch.equal(out["desired_goal"].reshape(12, 2), goals)  # the real goal is restored
    assert out["waypoint", "no_path"].shape == (3, 4, 1)


def test_replan_every_keeps_waypoints_and_is_init_replans(toy_graph):
    planner = WaypointPlanner(greedy_actor(), toy_graph, reach=1.4, replan_every=100)
    td = TensorDict({"observation": TOY_STARTS, "desired_goal": TOY_GOALS}, [4])
    w0 = planner(td.clone())["waypoint", "goal"]
    moved = td.clone()
    moved["observation"] = TOY_GOALS.clone()  # far away: a replan would change the waypoints
    assert torch.equal(planner(moved.clone())["waypoint", "goal"], w0)
    moved["is_init"] = torch.tensor([[True], [False], [False], [False]])
    w2 = planner(moved.clone())["waypoint", "goal"]
    assert torch.equal(w2[0], TOY_GOALS[0]) and torch.equal(w2[1:], w0[1:])
    planner.reset(torch.tensor([False, True, False, False]))
    moved["is_init"][:] = False
    w3 = planner(moved.clone())["waypoint", "goal"]
    assert torch.equal(w3[1], TOY_GOALS[1]) and torch.equal(w3[2:], w0[2:])


class _CountingGoalSide:
    """Wraps a planner's ``goal_side`` and records how many goals each call computed."""

    def __init__(self, planner):
        self.calls, self._inner = [], planner.goal_side
        planner.goal_side = self

    def __call__(self, goal):
        self.calls.append(goal.shape[0])
        return self._inner(goal)


class _RowWise(EuclideanDistance):
    """The toy's distance without the ``pairwise`` fast path (as a learned distance)."""

    pairwise = None


def test_goal_side_is_cached_and_refreshed_on_new_goal_is_init_and_reset(toy_graph):
    saved = toy_graph.distance
    toy_graph.distance = _RowWise(step_size=STEP)
    try:
        _check_goal_side_cache(toy_graph, fast=False)
    finally:
        toy_graph.distance = saved
    _check_goal_side_cache(toy_graph, fast=True)


def _check_goal_side_cache(graph, fast):
    planner = WaypointPlanner(greedy_actor(), graph, reach=1.4)
    count = _CountingGoalSide(planner)
    goals = TOY_GOALS.clone()

    def step(obs, goal, init=None):
        td = TensorDict({"observation": obs, "desired_goal": goal}, [4])
        if init is not None:
            td["is_init"] = torch.tensor(init)[:, None]
        wp = planner(td)["waypoint", "goal"]
        fresh = WaypointPlanner(greedy_actor(), graph, reach=1.4).plan(obs, goal)[0]
        assert torch.equal(wp, fresh)  # the cached goal side gives the uncached waypoints
        return wp

    one = 4 if fast else 1  # a cheap (pairwise) distance refreshes every env's goal side
    step(TOY_STARTS, goals)
    assert count.calls == [4]
    moved = TOY_STARTS + 0.1
    step(moved, goals)  # same goals, new states: no goal-side work
    assert count.calls == [4]
    goals[2] = torch.tensor([0.5, 3.5])
    step(moved, goals)  # one new goal
    assert count.calls == [4, one]
    step(moved, goals, init=[True, False, False, False])  # a reset env: its goal side again
    assert count.calls == [4, one, one]
    planner.reset(torch.tensor([False, False, False, True]))
    step(moved, goals)
    assert count.calls == [4, one, one, one]
    planner.reset()
    step(moved, goals)
    assert count.calls == [4, one, one, one, 4]
    # with a cadence, a new goal is picked up at the env's next replanning step
    planner = WaypointPlanner(greedy_actor(), graph, reach=1.4, replan_every=3)
    count = _CountingGoalSide(planner)
    td = TensorDict({"observation": moved, "desired_goal": TOY_GOALS.clone()}, [4])
    for t in range(7):
        if t == 1:
            td["desired_goal"][0] = torch.tensor([0.5, 3.5])
        planner(td.clone())
    assert count.calls == [4, one]  # steps 0 and 3 replanned


@pytest.mark.parametrize("key", [None, "achieved_goal"])
def test_candidate_preselection_equals_full_search_when_it_covers_all_nodes(toy_graph, key):
    g = torch.Generator().manual_seed(2)
    data = toy_dataset(num_envs=4, steps=30, seed=5)
    states = data["observation"][torch.randperm(len(data), generator=g)[:16]]
    goals = toy_graph.node_target[torch.randperm(toy_graph.num_nodes, generator=g)[:16]] + 0.05
    full = WaypointPlanner(greedy_actor(), toy_graph, reach=1.4)
    want = full.plan(states, goals)
    k = toy_graph.num_nodes
    for c in (k, k + 7):
        near = WaypointPlanner(
            greedy_actor(), toy_graph, reach=1.4, candidates=c, candidate_key=key
        )
        assert near.candidates == k
        got = near.plan(states, goals, point=states)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    # through forward, reading the state's candidate_key entry (the achieved goal here)
    td = TensorDict({"observation": states, "achieved_goal": states, "desired_goal": goals}, [16])
    near = WaypointPlanner(greedy_actor(), toy_graph, reach=1.4, candidates=k, candidate_key=key)
    assert torch.equal(near(td)["waypoint", "goal"], want[0])
    # a few candidates: the distance scores B * c state rows, not B * K
    rows = []

    class Counting(EuclideanDistance):
        def forward(self, source, target):
            rows.append(source.shape[0])
            return super().forward(source, target)

    few = WaypointPlanner(greedy_actor(), toy_graph, reach=1.4, candidates=8, candidate_key=key)
    few.graph.distance, saved = Counting(step_size=STEP), few.graph.distance
    try:
        wp, no_path = few.plan(states, goals, point=states, goal_side=full.goal_side(goals))
    finally:
        few.graph.distance = saved
    assert rows == [16 * 8, 16]  # the candidates, then the direct d(s, g)
    assert wp.shape == goals.shape and not no_path.any()
    with pytest.raises(ValueError, match="candidates must be >= 1"):
        WaypointPlanner(greedy_actor(), toy_graph, reach=1.4, candidates=0)
    if key is not None:
        with pytest.raises(ValueError, match="pass point="):
            few.plan(states, goals)
        with pytest.raises(KeyError, match="achieved_goal"):
            few(TensorDict({"observation": states, "desired_goal": goals}, [16]))
    with pytest.raises(ValueError, match="candidate_key 'pixels'"):
        WaypointPlanner(greedy_actor(), toy_graph, reach=1.4, candidates=4, candidate_key="pixels")


def test_reach_table_gives_the_waypoints_of_the_search_over_all_nodes(toy_graph):
    g = torch.Generator().manual_seed(4)
    data = toy_dataset(num_envs=6, steps=40, seed=7)
    states = data["observation"][torch.randperm(len(data), generator=g)[:64]]
    goals = data["achieved_goal"][torch.randperm(len(data), generator=g)[:64]]
    for reach in (0.5, 1.4, 3.0):
        table = WaypointPlanner(greedy_actor(), toy_graph, reach=reach)
        assert table.reach_nodes is not None and table.reach_nodes.shape[1] < toy_graph.num_nodes
        assert bool(table.reach_valid.any(1).all())  # every node is within reach of itself
        full = WaypointPlanner(greedy_actor(), toy_graph, reach=reach)
        full.reach_nodes = full.reach_valid = None
        a, b = table.plan(states, goals), full.plan(states, goals)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    far = WaypointPlanner(greedy_actor(), toy_graph, reach=1e6)
    assert far.reach_nodes is None  # every node within reach: the (B, K) search


def test_no_path_steps_count_the_flagged_env_steps():
    xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [11.0, 0.0]])
    nodes = TensorDict({"observation": xy, "achieved_goal": xy}, [4])
    graph = WaypointGraph(nodes, EuclideanDistance(), max_edge_length=1.5)
    planner = WaypointPlanner(greedy_actor(), graph, reach=1.2, replan_every=3)
    flagged = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for t in range(10):
            goal = torch.tensor([[11.0, 0.0], [1.0, 0.5] if t < 4 else [10.0, 0.0]])
            td = TensorDict({"observation": torch.zeros(2, 2), "desired_goal": goal}, [2])
            td["is_init"] = torch.tensor([[t == 5], [t == 5]])
            flagged += int(planner(td)["waypoint", "no_path"].sum())
            assert int(planner.no_path_steps) == flagged
        planner.reset()
        assert int(planner.no_path_steps) == flagged > 10


def test_no_path_gives_the_goal_warns_once_and_flags():
    xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [11.0, 0.0]])
    nodes = TensorDict({"observation": xy, "achieved_goal": xy}, [4])
    graph = WaypointGraph(nodes, EuclideanDistance(), max_edge_length=1.5)
    planner = WaypointPlanner(greedy_actor(), graph, reach=1.2)
    td = TensorDict(
        {"observation": torch.zeros(2, 2), "desired_goal": torch.tensor([[11.0, 0.0], [1.0, 0.5]])},
        [2],
    )
    with pytest.warns(UserWarning, match="no path"):
        out = planner(td.clone())
    assert out["waypoint", "no_path"].squeeze(-1).tolist() == [True, False]
    assert torch.equal(out["waypoint", "goal"][0], td["desired_goal"][0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = planner(td.clone())  # warned once only
    assert out["waypoint", "no_path"].squeeze(-1).tolist() == [True, False]


def test_refusals_have_clear_messages(toy_graph):
    data = toy_dataset(num_envs=2, steps=5)
    with pytest.raises(ValueError, match="num_nodes=11 but the dataset has 10"):
        select_nodes(data, 11)
    with pytest.raises(KeyError, match="no \\['pixels'\\]"):
        select_nodes(data, 3, key="pixels")
    with pytest.raises(ValueError, match="flat"):
        select_nodes(data.reshape(2, 5), 3)
    with pytest.raises(TypeError, match="TensorDict"):
        select_nodes({"achieved_goal": torch.zeros(3, 2)}, 2)
    bad = data.clone()
    bad["achieved_goal"][3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        select_nodes(bad, 3)
    with pytest.raises(ValueError, match="num <= 4"):
        farthest_point_sampling(torch.zeros(4, 2), 5)
    with pytest.raises(ValueError, match="square"):
        floyd_warshall(torch.zeros(3, 4))
    with pytest.raises(ValueError, match=">= 0"):
        floyd_warshall(-torch.ones(3, 3))
    with pytest.raises(ValueError, match="method"):
        all_pairs_shortest_paths(torch.zeros(3, 3), "bellman")
    nodes = select_nodes(data, 4)
    with pytest.raises(ValueError, match="max_edge_length"):
        WaypointGraph(nodes, EuclideanDistance(), max_edge_length=0.0)
    with pytest.raises(ValueError, match="edges must index"):
        WaypointGraph(nodes, EuclideanDistance(), edges=torch.tensor([[0, 9]]))
    with pytest.raises(ValueError, match="\\(M,\\)"):
        WaypointGraph(nodes, lambda s, g: torch.zeros(len(s), 3))
    with pytest.raises(TypeError, match="TensorDict module"):
        WaypointPlanner(lambda td: td, toy_graph, reach=1.0)
    with pytest.raises(ValueError, match="reach"):
        WaypointPlanner(greedy_actor(), toy_graph, reach=0.0)
    with pytest.raises(ValueError, match="waypoint_node_key"):
        WaypointPlanner(greedy_actor(), toy_graph, reach=1.0, waypoint_node_key="pixels")
    planner = WaypointPlanner(greedy_actor(), toy_graph, reach=1.0)
    with pytest.raises(KeyError, match="desired_goal"):
        planner(TensorDict({"observation": torch.zeros(2, 2)}, [2]))
    with pytest.raises(ValueError, match="per-env shape \\(3,\\)"):
        planner(
            TensorDict({"observation": torch.zeros(2, 2), "desired_goal": torch.zeros(2, 3)}, [2])
        )
    nan_goal = torch.tensor([[0.0, 0.0], [float("nan"), 1.0]])
    with pytest.raises(ValueError, match="goal holds NaN"):
        planner(TensorDict({"observation": torch.zeros(2, 2), "desired_goal": nan_goal}, [2]))
    with pytest.raises(ValueError, match="state holds NaN"):
        planner(TensorDict({"observation": nan_goal, "desired_goal": torch.zeros(2, 2)}, [2]))
    with pytest.raises(TypeError, match="distance"):
        LearnedStepDistance(object())
    with pytest.raises(ValueError, match="gamma"):
        GoalValueStepDistance(lambda s, g: s[:, 0], gamma=1.0)


def test_learned_adapters_give_steps():
    from torchrl_goalplan.modules import (
        GCStateActor,
        GCStateQValue,
        GoalValue,
        StateVAE,
        make_gc_actor,
        make_gc_qvalue,
    )
    from torchrl_goalplan.objectives import GCDistanceLoss

    s, g = torch.randn(6, 4), torch.randn(6, 2)
    loss = GCDistanceLoss(
        make_gc_actor(GCStateActor(4, 2, 2, num_cells=(8,))),
        make_gc_qvalue(GCStateQValue(4, 2, 2, num_cells=(8,))),
    )
    d = LearnedStepDistance(loss)
    td = TensorDict({"observation": s, "desired_goal": g}, [6])
    assert torch.allclose(d(s, g), loss.distance(td).clamp_min(0).detach())
    floored = LearnedStepDistance(loss, min_distance=1.0)  # no zero-length edges
    assert torch.allclose(floored(s, g), loss.distance(td).clamp_min(1).detach())
    with pytest.raises(ValueError, match="min_distance must be >= 0"):
        LearnedStepDistance(loss, min_distance=-1.0)
    # GOPlan's value: V = gamma^(d - 1) -> d; the TensorDict module GoalValue is accepted
    gamma = 0.9
    v = GoalValueStepDistance(lambda s, g: gamma ** (s[:, 0].abs() + 2), gamma=gamma)
    assert torch.allclose(v(s, g), s[:, 0].abs() + 3, atol=1e-4)
    paper = GoalValueStepDistance(
        lambda s, g: gamma ** (s[:, 0].abs() + 2) / (1 - gamma),
        gamma=gamma,
        stop_bootstrap_on_success=False,
    )
    assert torch.allclose(paper(s, g), s[:, 0].abs() + 3, atol=1e-4)
    assert GoalValueStepDistance(GoalValue(4, 2, num_cells=(8,)), gamma=0.98)(s, g).shape == (6,)
    vae = VAEStepDistance(StateVAE(4, 2, num_cells=(8,)), steps_per_unit=3.0)
    assert vae(s, s[:, :4]).abs().max() < 1e-5 and vae(s, s.flip(0)).shape == (6,)
    # the generic pairwise path equals the fast one
    e = EuclideanDistance(goal_indices=(0, 1))
    assert torch.allclose(
        pairwise_distances(e, s, g), pairwise_distances(lambda a, b: e(a, b), s, g, chunk_size=7)
    )


# ------------------------------------------------------------------ PointMaze UMaze, oracle
@pytest.fixture(scope="module")
def umaze():
    from torchrl_goalplan.data.collection.maze_expert import MazeWaypointPolicy
    from torchrl_goalplan.envs import make_env

    env = make_env("PointMaze_UMaze-v3", seed=0)
    geo = MazeGeometry.from_env(env)
    policy = MazeWaypointPolicy(geo, noise_std=0.3, seed=0)
    with torch.no_grad():
        data = env.rollout(300, policy, break_when_any_done=False)
    env.close()
    data = data.exclude("next")
    data["episode"] = torch.zeros(len(data), dtype=torch.long)
    data["step"] = torch.arange(len(data))
    return geo, data


def p_controller(kp=10.0, kd=1.0):
    def act(obs, goal):
        return (kp * (goal - obs[..., :2]) - kd * obs[..., 2:4]).clamp(-1, 1)

    return TensorDictModule(act, ["observation", "desired_goal"], ["action"])


def test_oracle_graph_solves_every_umaze_test_goal(umaze):
    from torchrl_goalplan.envs import generate_test_goals, make_env

    geo, data = umaze
    graph = WaypointGraph.from_dataset(data, 60, MazeOracleDistance(geo), max_edge_length=1.5)
    goals = generate_test_goals("PointMaze_UMaze-v3", 12, seed=0)
    results = {}
    for name, policy in (
        ("bare", p_controller()),
        ("waypoints", WaypointPlanner(p_controller(), graph, reach=1.0, replan_every=2)),
    ):
        env = make_env("PointMaze_UMaze-v3", seed=0, num_envs=12, test_goals=goals)
        with torch.no_grad():
            out = env.rollout(300, policy, break_when_any_done=False)
        env.close()
        results[name] = out["next", "success"].any(1).squeeze(-1)
        if name == "waypoints":
            assert not out["waypoint", "no_path"].any()
            assert torch.equal(out["desired_goal"][:, -1], out["desired_goal"][:, 0])
    assert results["waypoints"].all(), results
    assert not results["bare"].all(), results  # some goals are around the U's wall


def test_benchmark_smoke():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_waypoints.py"), "--smoke"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "overhead" in out.stdout and "CPU" in out.stdout


def test_an_ensemble_keeps_the_wall_that_one_member_misses():
    """SoRB's pessimistic ensemble: one critic's shortcut through a wall is outvoted."""
    from torchrl_goalplan.planners import EnsembleStepDistance

    class Shortcut(torch.nn.Module):  # the straight line, but 0 -> 5 looks one step long
        def forward(self, source, target):
            d = (source - target).norm(dim=-1)
            jump = (source[:, 0] < 0.5) & (target[:, 0] > 4.5)
            return torch.where(jump, torch.ones_like(d), d)

    xy = torch.stack([torch.arange(6.0), torch.zeros(6)], -1)
    nodes = TensorDict({"observation": xy, "achieved_goal": xy}, [6])
    good = EuclideanDistance()
    bad = WaypointGraph(nodes, Shortcut(), max_edge_length=1.5)
    assert bad.path(0, 5) == [0, 5]  # the member alone takes the shortcut
    ensemble = EnsembleStepDistance([good, Shortcut()])
    assert not hasattr(ensemble, "pairwise")  # one member has no fast path
    kept = WaypointGraph(nodes, ensemble, max_edge_length=1.5)
    assert kept.path(0, 5) == [0, 1, 2, 3, 4, 5]
    # the shortcut shows in the graph's edge lengths before any evaluation
    assert bad.edge_summary()["edge_target_length_max"] == 5.0
    assert kept.edge_summary() == {
        "edges": 10, "edges_per_node": 10 / 6, "edge_target_length_median": 1.0,
        "edge_target_length_max": 1.0,
    }  # fmt: skip
    s, g = torch.randn(7, 2), torch.randn(7, 2)
    both = EnsembleStepDistance([good, EuclideanDistance(step_size=0.5)], reduce="mean")
    assert torch.allclose(both(s, g), 1.5 * good(s, g))
    assert torch.allclose(both.pairwise(s, g), 1.5 * torch.cdist(s, g))
    inf = EnsembleStepDistance([good, lambda s, g: torch.full((s.shape[0],), float("inf"))])
    assert torch.isinf(inf(s, g)).all()
    with pytest.raises(ValueError, match="at least two"):
        EnsembleStepDistance([good])
    with pytest.raises(ValueError, match="reduce"):
        EnsembleStepDistance([good, good], reduce="min")
    with pytest.raises(ValueError, match=r"\(M,\)"):
        EnsembleStepDistance([good, lambda s, g: torch.zeros(s.shape[0] + 1)])(s, g)


class _Optimist(torch.nn.Module):
    """A critic that scores every pair one step apart (through the wall too)."""

    def forward(self, source, target):
        return torch.ones(source.shape[0])

    def pairwise(self, source, target):
        return torch.ones(source.shape[0], target.shape[0])


@pytest.mark.parametrize("horizon", [None, 1.0])
def test_the_speed_bound_removes_an_optimistic_critics_edges_through_the_wall(horizon):
    """No edge spans more than the data's top speed allows: the floor or the prune (#31)."""
    from torchrl_goalplan.planners import SpeedBoundDistance

    data = toy_dataset()
    bound = SpeedBoundDistance.from_data(_Optimist(), data, horizon=horizon)
    assert STEP <= bound.max_step <= STEP * 2**0.5 + 1e-6  # one clipped action per axis
    # 1 step of max_step < the wall's width: no edge can cross it
    optimist = WaypointGraph.from_dataset(data, 250, _Optimist(), max_edge_length=1.0)
    bounded = WaypointGraph.from_dataset(data, 250, bound, max_edge_length=1.0)
    if horizon is not None:  # the prune keeps the critic's lengths of the pairs it keeps
        kept = torch.isfinite(bounded.weights) & ~torch.eye(250, dtype=torch.bool)
        assert (bounded.weights[kept] == 1.0).all()
    assert optimist.edge_summary()["edge_target_length_max"] > 3.0  # corner to corner

    def crossing(graph):  # edges with one end on each side of the wall, below its top
        i, j = (torch.isfinite(graph.weights) & ~torch.eye(250, dtype=torch.bool)).nonzero().T
        a, b = graph.node_target[i], graph.node_target[j]
        low = (a[:, 1] < WALL_TOP) | (b[:, 1] < WALL_TOP)
        return int(((a[:, 0] < WALL_X[0]) & (b[:, 0] > WALL_X[1]) & low).sum())

    assert crossing(optimist) > 100 and crossing(bounded) == 0
    # the critic's edges (not the dataset's transitions) are at most one top-speed step long
    assert bounded.edge_summary()["edge_target_length_median"] <= bound.max_step
    fooled = WaypointPlanner(greedy_actor(), optimist, reach=1.0)
    assert not run_toy(fooled, TOY_STARTS, TOY_GOALS).any()  # straight at the goal, the wall
    planner = WaypointPlanner(greedy_actor(), bounded, reach=1.0)
    assert run_toy(planner, TOY_STARTS, TOY_GOALS).all()


def test_speed_bound_rows_and_pairs_agree_and_its_refusals():
    from torchrl_goalplan.planners.waypoints import SpeedBoundDistance, max_goal_step

    g = torch.Generator().manual_seed(0)
    s, t = torch.randn(9, 3, generator=g), torch.randn(5, 2, generator=g)
    d = SpeedBoundDistance(EuclideanDistance(goal_indices=(0, 1), step_size=0.1), 0.3,
                           goal_indices=(0, 1))  # fmt: skip
    rows = d(s.repeat_interleave(5, 0), t.repeat(9, 1)).reshape(9, 5)
    assert torch.allclose(d.pairwise(s, t), rows)
    assert torch.allclose(rows, torch.cdist(s[:, :2], t) / 0.1)  # the inner one is larger
    loose = SpeedBoundDistance(EuclideanDistance(goal_indices=(0, 1)), 0.5, goal_indices=(0, 1))
    assert torch.allclose(loose(s[:5], t), (s[:5, :2] - t).norm(dim=-1) / 0.5)
    # the prune: the inner distance within the horizon at top speed, inf beyond
    prune = SpeedBoundDistance(EuclideanDistance(goal_indices=(0, 1)), 0.5, goal_indices=(0, 1),
                               horizon=3.0)  # fmt: skip
    line = torch.cdist(s[:, :2], t)
    expected = torch.where(line / 0.5 > 3.0, float("inf"), line)
    assert torch.equal(prune.pairwise(s, t), expected) and torch.isinf(expected).any()
    assert torch.equal(prune(s[:5], t), expected.diagonal())
    assert not hasattr(SpeedBoundDistance(lambda a, b: a[:, 0], 1.0), "pairwise")
    inf = SpeedBoundDistance(lambda a, b: torch.full((a.shape[0],), float("inf")), 1.0)
    assert torch.isinf(inf(t, t)).all()
    # the next key, or consecutive rows of one episode
    ag = torch.tensor([[0.0, 0.0], [0.6, 0.8], [5.0, 5.0]])
    nxt = TensorDict({"achieved_goal": ag[[1, 1, 2]]}, [3])
    assert max_goal_step(TensorDict({"achieved_goal": ag, "next": nxt}, [3])) == 1.0
    eps = TensorDict({"achieved_goal": ag, "episode": torch.tensor([0, 0, 1])}, [3])
    assert max_goal_step(eps) == 1.0
    with pytest.raises(KeyError, match="'episode'"):
        max_goal_step(TensorDict({"achieved_goal": ag}, [3]))
    with pytest.raises(KeyError, match="achieved_goal"):
        max_goal_step(TensorDict({"observation": ag}, [3]))
    with pytest.raises(ValueError, match="moves"):
        max_goal_step(TensorDict({"achieved_goal": ag, "episode": torch.arange(3)}, [3]))
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="max_step"):
            SpeedBoundDistance(EuclideanDistance(), bad)
        with pytest.raises(ValueError, match="horizon"):
            SpeedBoundDistance(EuclideanDistance(), 1.0, horizon=bad)


def test_unreachable_pairs_stay_infinite_not_the_largest_float():
    """``inf`` (and NaN) from a distance is no edge: it must not become float max (3.4e38)."""
    inf_far = lambda s, g: torch.where(  # noqa: E731
        (s - g).norm(dim=-1) > 1.5, float("inf"), (s - g).norm(dim=-1)
    )
    xy = torch.stack([torch.arange(4.0), torch.zeros(4)], -1)
    full = pairwise_distances(inf_far, xy, xy)
    assert torch.isinf(full[0, 2]) and full[0, 1] == 1.0
    nan = pairwise_distances(lambda s, g: torch.full((s.shape[0],), float("nan")), xy, xy)
    assert torch.isinf(nan).all()
    # a known-feasible (episode) edge the distance calls unreachable is no path either
    nodes = TensorDict({"observation": xy, "achieved_goal": xy}, [4])
    g = WaypointGraph(nodes, inf_far, max_edge_length=1.5, edges=torch.tensor([[0, 3]]))
    assert torch.isinf(g.weights[0, 3]) and g.path(0, 3) == [0, 1, 2, 3]
    # the planner's state-side distances too (row calls on candidate nodes, no edge cut)
    open_graph = WaypointGraph(nodes, inf_far)
    planner = WaypointPlanner(greedy_actor(), open_graph, reach=1.0, candidates=4)
    ds, _ = planner._state_side(xy[:1], xy[:1])
    assert ds.tolist() == [[0.0, 1.0, float("inf"), float("inf")]]


def test_check_step_distance_tells_a_sound_critic_from_an_optimist_and_a_pessimist():
    """The data's own near pairs should join, pairs no motion could join should not (#31)."""
    from torchrl_goalplan.planners import check_step_distance, max_goal_step

    data = toy_dataset()
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    kw = dict(max_edge_length=5.0, near_steps=3)
    sound = check_step_distance(EuclideanDistance(step_size=STEP), data, **kw, generator=gen())
    assert sound["near_joined"] == 1.0 and sound["far_joined"] == 0.0
    assert sound["near_pairs"] > 15_000 and sound["far_pairs"] > 5_000
    assert sound["max_step"] == pytest.approx(max_goal_step(data))
    optimist = check_step_distance(_Optimist(), data, **kw, generator=gen())
    assert optimist["near_joined"] == 1.0 and optimist["far_joined"] == 1.0
    far = lambda s, g: torch.full((s.shape[0],), 100.0)  # noqa: E731
    pessimist = check_step_distance(far, data, **kw, generator=gen())
    assert pessimist["near_joined"] == 0.0 and pessimist["far_joined"] == 0.0
    # the same pairs for the same generator: the reports are comparable across critics
    assert optimist["far_pairs"] == pessimist["far_pairs"] == sound["far_pairs"]
    with pytest.raises(ValueError, match="near_steps"):
        check_step_distance(far, data, max_edge_length=5.0, near_steps=0)
    with pytest.raises(ValueError, match="no far pairs"):
        check_step_distance(far, data, max_edge_length=1e6)
    with pytest.raises(KeyError, match="episode"):
        check_step_distance(far, data.exclude("episode"), max_edge_length=5.0)
