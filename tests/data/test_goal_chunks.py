"""TAP's goal-conditioned mode: hindsight chunks and the PointMaze waypoint expert.

The trainer (the ``tap-goal`` recipe) is tested in ``tests/recipes/test_tap_goal.py``.
"""

import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.data.collection.maze_expert import MazeGeometry, MazeWaypointPolicy
from torchrl_goalplan.data.relabel.chunks import (
    GoalChunkSampler,
    first_hit_returns_to_go,
    relabelled_returns_to_go,
)
from torchrl_goalplan.data.relabel.strategies import (
    FutureGeometricGoals,
    FutureUniformGoals,
    RandomGoals,
)


# ----------------------------------------------------------------------------- helpers
def line_episodes(lengths, goal_dim=2):
    """Episodes on a line: achieved goal of state t of episode e is (t + 100 e, 0...)."""
    obs, ag, nxt, act, ep = [], [], [], [], []
    for e, n in enumerate(lengths):
        t = torch.arange(n, dtype=torch.float32) + 100.0 * e
        pos = torch.zeros(n, goal_dim)
        pos[:, 0] = t
        ag.append(pos)
        nxt.append(pos + torch.eye(goal_dim)[0])
        obs.append(torch.cat([pos, torch.full((n, 1), float(e))], -1))
        act.append(torch.randn(n, 2).clamp(-1, 1))
        ep.append(torch.full((n,), e, dtype=torch.long))
    return TensorDict(
        {
            "observation": torch.cat(obs),
            "achieved_goal": torch.cat(ag),
            "action": torch.cat(act),
            "episode": torch.cat(ep),
            "next": {"achieved_goal": torch.cat(nxt)},
        },
        batch_size=[sum(lengths)],
    )


def brute_returns(reward, discount, first_hit):
    """Per-row loops: the definitions, for comparison."""
    out = torch.zeros_like(reward, dtype=torch.float64)
    for b in range(reward.shape[0]):
        for u in range(reward.shape[1]):
            if first_hit:
                hits = [k for k in range(u, reward.shape[1]) if reward[b, k] > 0]
                out[b, u] = discount ** (hits[0] - u) if hits else 0.0
            else:
                out[b, u] = sum(
                    discount ** (k - u) * float(reward[b, k]) for k in range(u, reward.shape[1])
                )
    return out


# ----------------------------------------------------------------------------- returns
@pytest.mark.parametrize("discount", [0.0, 0.5, 0.998, 1.0])
def test_returns_match_their_definitions(discount, device, on_device, tol):
    g = torch.Generator().manual_seed(0)
    reward = (torch.rand(6, 12, generator=g) < 0.2).float()
    valid = torch.ones_like(reward, dtype=torch.bool)
    relabelled = relabelled_returns_to_go(reward.to(device), valid.to(device), discount)
    first_hit = first_hit_returns_to_go(reward.to(device), valid.to(device), discount)
    on_device(relabelled, first_hit)
    torch.testing.assert_close(relabelled.cpu(), brute_returns(reward, discount, False), **tol)
    torch.testing.assert_close(first_hit.cpu(), brute_returns(reward, discount, True), **tol)


def test_returns_ignore_steps_past_the_episode_end():
    reward = torch.tensor([[0.0, 1.0, 1.0, 1.0]])
    valid = torch.tensor([[True, True, False, False]])
    assert relabelled_returns_to_go(reward, valid, 0.5).tolist() == [[0.5, 1.0, 0.0, 0.0]]
    assert first_hit_returns_to_go(reward, valid, 0.5).tolist() == [[0.5, 1.0, 0.0, 0.0]]
    with pytest.raises(ValueError, match="discount"):
        relabelled_returns_to_go(reward, valid, 1.5)


# ----------------------------------------------------------------------------- chunks
@pytest.mark.parametrize("mode", ["first_hit", "cumulative"])
def test_chunks_rewards_returns_and_goals_on_a_hand_built_episode(mode, device, on_device):
    data = line_episodes([20, 30]).to(device)
    gamma, eps, horizon = 0.9, 0.5, 6
    sampler = GoalChunkSampler(
        data,
        horizon,
        FutureUniformGoals(),
        success_threshold=eps,
        discount=gamma,
        return_mode=mode,
        generator=torch.Generator().manual_seed(0),  # a CPU generator, whatever the device
    )
    chunk = sampler.sample(64)
    on_device(chunk)
    assert chunk.batch_size == torch.Size([64, horizon])
    assert chunk["observation"].shape == (64, horizon, 3 + 2)
    assert chunk["return_to_go"].dtype == torch.float32
    assert chunk["next", "reward"].shape == (64, horizon, 1)
    step, goal = chunk["step"], chunk["goal"]
    ep = data["episode"][step]
    # a chunk lies in one episode, consecutive steps; goal from that episode, at/after its start
    assert (ep == ep[:, :1]).all()
    assert (step[:, 1:] - step[:, :-1] == 1).all()
    goal_ep = (goal[:, 0, 0] // 100).long()
    assert (goal_ep == ep[:, 0]).all()
    assert (chunk["goal_step"][:, 0] >= step[:, 0]).all()
    # the state token is observation ++ goal
    torch.testing.assert_close(chunk["observation"][..., :3], data["observation"][step])
    torch.testing.assert_close(chunk["observation"][..., 3:], goal)
    # rewards: 1 iff the next achieved goal is within eps of the goal (exactly one step here)
    nxt = data["next", "achieved_goal"][step]
    expected_r = ((nxt - goal).norm(dim=-1) <= eps).float()
    torch.testing.assert_close(chunk["next", "reward"][..., 0], expected_r)
    # returns-to-go: the goal is hit once, after transition j = goal_step, so R_t = g^(j - t)
    j = chunk["goal_step"][:, :1]
    expected = torch.where(step <= j, gamma ** (j - step).float(), torch.zeros((), device=device))
    torch.testing.assert_close(chunk["return_to_go"][..., 0], expected)


def test_cumulative_and_first_hit_differ_on_revisits():
    # an episode that goes 0..4 and back 4..0: a goal is passed twice
    pos = torch.tensor([0.0, 1, 2, 3, 4, 3, 2, 1, 0, 0])
    ag = torch.stack([pos, torch.zeros(10)], -1)
    nxt = torch.cat([ag[1:], ag[-1:]])
    data = TensorDict(
        {
            "observation": ag.clone(),
            "achieved_goal": ag,
            "action": torch.zeros(10, 2),
            "episode": torch.zeros(10, dtype=torch.long),
            "next": {"achieved_goal": nxt},
        },
        [10],
    )
    kw = dict(success_threshold=0.1, discount=0.5, generator=torch.Generator().manual_seed(1))
    fh = GoalChunkSampler(data, 10, FutureGeometricGoals(1.0), return_mode="first_hit", **kw)
    cu = GoalChunkSampler(data, 10, FutureGeometricGoals(1.0), return_mode="cumulative", **kw)
    a, b = fh.sample(1), cu.sample(1)  # start 0, goal = s_1 = (1, 0): hit after t=0 and t=6
    assert a["goal"][0, 0].tolist() == [1.0, 0.0]
    assert a["next", "reward"][0, :, 0].tolist() == [1, 0, 0, 0, 0, 0, 1, 0, 0, 0]
    assert a["return_to_go"][0, 0, 0] == pytest.approx(1.0)
    assert b["return_to_go"][0, 0, 0] == pytest.approx(1.0 + 0.5**6)
    assert a["return_to_go"][0, 1, 0] == pytest.approx(0.5**5)


def test_transitions_for_gcbc_use_the_same_hindsight_goals():
    data = line_episodes([15, 25])
    sampler = GoalChunkSampler(
        data, 5, FutureUniformGoals(), success_threshold=0.5,
        generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    td = sampler.sample_transitions(128)
    assert td["observation"].shape == (128, 3) and td["desired_goal"].shape == (128, 2)
    t = td["observation"][:, 0] - 100 * td["observation"][:, 2]  # time step in the episode
    goal_t = td["desired_goal"][:, 0] - 100 * td["observation"][:, 2]
    assert ((goal_t >= t + 1) & (goal_t // 100 == 0)).all()  # future state, same episode
    assert (td["goal_info", "offset"][:, 0] == (goal_t - t).long()).all()
    assert (td["next", "reward"][:, 0] == (goal_t == t + 1).float()).all()


def test_chunk_sampler_rejects_bad_input():
    data = line_episodes([5, 7])
    with pytest.raises(ValueError, match="no episode has 8 transitions"):
        GoalChunkSampler(data, 8, FutureUniformGoals(), success_threshold=0.5)
    with pytest.raises(ValueError, match="hindsight"):
        GoalChunkSampler(data, 4, RandomGoals(), success_threshold=0.5)
    with pytest.raises(ValueError, match="success_threshold"):
        GoalChunkSampler(data, 4, FutureUniformGoals(), success_threshold=0.0)
    with pytest.raises(ValueError, match="return_mode"):
        GoalChunkSampler(data, 4, FutureUniformGoals(), success_threshold=0.5, return_mode="x")
    for missing in ("achieved_goal", ("next", "achieved_goal"), "action"):
        with pytest.raises(ValueError, match="data has no"):
            GoalChunkSampler(data.exclude(missing), 4, FutureUniformGoals(), success_threshold=0.5)
    sampler = GoalChunkSampler(data, 7, FutureUniformGoals(), success_threshold=0.5)
    assert sampler.starts.tolist() == [5]  # only the 7-step episode fits, from its start
    with pytest.raises(ValueError, match="batch_size"):
        sampler.sample(0)


# ----------------------------------------------------------------------------- maze expert
def test_maze_geometry_shortest_paths():
    geo = MazeGeometry(
        [
            [1, 1, 1, 1, 1],
            [1, 0, 0, 0, 1],
            [1, 1, 1, 0, 1],
            [1, 0, 0, 0, 1],
            [1, 1, 1, 1, 1],
        ]
    )
    cells = [tuple(c) for c in geo.cells.tolist()]
    a, b = cells.index((1, 1)), cells.index((3, 1))
    assert int(geo.distance[a, b]) == 6  # around the wall
    # following next_hop from b reaches a in exactly distance steps, through free cells
    cur, n = b, 0
    while cur != a:
        nxt = int(geo.next_hop[a, cur])
        assert abs(geo.cells[nxt] - geo.cells[cur]).sum() == 1
        cur, n = nxt, n + 1
    assert n == 6
    with pytest.raises(ValueError, match="no free cell"):
        MazeGeometry([[1, 1], [1, 1]])


def test_maze_expert_reaches_targets_in_pointmaze_medium():
    from torchrl_goalplan.envs import make_env

    env = make_env("PointMaze_Medium-v3", seed=3, max_episode_steps=400)
    geo = MazeGeometry.from_env(env)
    assert geo.cells.shape[0] == 26  # free cells of the medium maze
    policy = MazeWaypointPolicy(geo, noise_std=0.3, seed=0)
    ro = env.rollout(400, policy, break_when_any_done=False)
    action = ro["action"]
    assert bool((action.abs() <= 1).all())
    assert env.action_spec.is_in(action[0])
    assert policy.targets_reached >= 2  # >= 2 far targets in 400 steps (measured: 3-5)
    visited = geo.cell_index(ro["achieved_goal"]).unique().numel()
    assert visited >= 8
