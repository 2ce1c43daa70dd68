"""Goal relabelling: each strategy picks goals from the right part of the right episode."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Transform

from torchrl_goalplan.data import (
    EpisodeBounds,
    EpisodeGoals,
    ExactMatchSuccess,
    FinalGoals,
    FutureGeometricGoals,
    FutureUniformGoals,
    GoalRelabeler,
    GoalRelabelReplayBuffer,
    ProprioNeighborGoals,
    RandomGoals,
    ThresholdSuccess,
    cross_episode_neighbors,
)


def make_data(lengths, *, goal_dim=2, proprio_dim=3, pixels=False, seed=0):
    """Episodes stored back to back; achieved goals encode (episode, state step) exactly."""
    g = torch.Generator().manual_seed(seed)
    eps, steps = [], []
    for e, length in enumerate(lengths):
        eps.append(torch.full((length,), e))
        steps.append(torch.arange(length))
    ep = torch.cat(eps)
    step = torch.cat(steps)
    n = ep.numel()
    last = torch.cat([torch.arange(length) == length - 1 for length in lengths])[:, None]

    def ag(s):  # achieved goal of state s_k of each row's episode: (episode, k)
        return torch.stack([ep.float(), s.float()], -1).repeat(1, goal_dim // 2)

    td = TensorDict(
        {
            "observation": torch.randn(n, 5, generator=g),
            "achieved_goal": ag(step),
            "desired_goal": torch.full((n, goal_dim), -7.0),
            "proprio": torch.randn(n, proprio_dim, generator=g),
            "action": torch.rand(n, 2, generator=g) * 2 - 1,
            "episode": ep,
            "step": step,
            "next": {
                "observation": torch.randn(n, 5, generator=g),
                "achieved_goal": ag(step + 1),
                "desired_goal": torch.full((n, goal_dim), -7.0),
                "reward": torch.zeros(n, 1),
                "success": torch.zeros(n, 1, dtype=torch.bool),
                "done": last.clone(),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": last.clone(),
            },
        },
        [n],
    )
    if pixels:
        code = (ep * 16 + step).to(torch.uint8)
        td["pixels"] = code.view(n, 1, 1, 1).expand(n, 4, 4, 3).clone()
        td["next", "pixels"] = (code + 1).view(n, 1, 1, 1).expand(n, 4, 4, 3).clone()
    return td


def goal_state(batch, goal_dim=2):
    """Decodes (episode, state step) of the relabelled goal."""
    g = batch["desired_goal"][:, :2]
    return g[:, 0].long(), g[:, 1].long()


LENGTHS = [7, 1, 12, 3, 9, 20, 5]


def relabel(strategy, data, idx, **kwargs):
    relabeler = GoalRelabeler({strategy: 1.0}, success_fn=ThresholdSuccess(0.0), **kwargs)
    return relabeler(data, idx)


@pytest.mark.parametrize(
    "strategy", [FutureGeometricGoals(0.3), FutureGeometricGoals(1.0), FutureUniformGoals()]
)
def test_future_goals_are_later_states_of_same_episode(strategy):
    data = make_data(LENGTHS)
    idx = torch.randint(data.shape[0], (5000,), generator=torch.Generator().manual_seed(1))
    out = relabel(strategy, data, idx)
    ep, k = goal_state(out)
    assert (ep == data["episode"][idx]).all()
    t = data["step"][idx]
    length = torch.tensor(LENGTHS)[ep]
    assert (k >= t + 1).all() and (k <= length).all()  # s_{t+1} ... s_T
    assert (out["goal_info", "offset"] == k - t).all()
    assert out["goal_info", "from_next"].all()
    if isinstance(strategy, FutureGeometricGoals) and strategy.p == 1.0:
        assert (k == t + 1).all()
    # the episode's final state s_T is reachable as a goal
    assert (k == length).any()


def test_final_and_episode_goals():
    data = make_data(LENGTHS)
    idx = torch.randint(data.shape[0], (5000,), generator=torch.Generator().manual_seed(2))
    out = relabel(FinalGoals(), data, idx)
    ep, k = goal_state(out)
    assert (ep == data["episode"][idx]).all()
    assert (k == torch.tensor(LENGTHS)[ep]).all()

    out = relabel(EpisodeGoals(), data, idx)
    ep, k = goal_state(out)
    assert (ep == data["episode"][idx]).all()
    length = torch.tensor(LENGTHS)[ep]
    assert (k >= 0).all() and (k <= length).all()
    # both ends of the episode occur: s_0 (from the root keys) and s_T (from "next")
    assert (k == 0).any() and (k == length).any()
    assert (out["goal_info", "from_next"] == (k > 0)).all()


def test_random_goals_cover_the_dataset():
    data = make_data(LENGTHS)
    idx = torch.zeros(20000, dtype=torch.long)
    out = relabel(RandomGoals(), data, idx)
    ep, _ = goal_state(out)
    assert set(ep.tolist()) == set(range(len(LENGTHS)))
    assert (out["goal_info", "offset"] == -1).all()


def test_geometric_offsets_follow_geometric_distribution(device, on_device):
    # one very long episode so that clamping at the end is negligible (P(Delta > 2000) ~ 0)
    p = 0.3
    data = make_data([2100]).to(device)
    n = 200_000
    idx = torch.zeros(n, dtype=torch.long, device=device)
    gen = torch.Generator().manual_seed(0)  # a CPU generator: the same draws on every device
    relabeler = GoalRelabeler({FutureGeometricGoals(p): 1.0}, success_fn=ThresholdSuccess(0.0))
    out = relabeler(data, idx, generator=gen)
    on_device(out)
    delta = out["goal_info", "offset"].double()
    # mean 1/p: standard error sqrt(1-p)/p/sqrt(n) ~ 0.0063; tolerance 5 standard errors
    se = math.sqrt(1 - p) / p / math.sqrt(n)
    assert abs(delta.mean().item() - 1 / p) < 5 * se
    # pmf of the first values within 0.005 absolute (binomial s.e. <= 0.0011)
    for k in range(1, 8):
        expected = (1 - p) ** (k - 1) * p
        assert abs((delta == k).double().mean().item() - expected) < 0.005, k
    assert delta.min() >= 1


def test_geometric_max_offset_draws_the_truncated_distribution():
    """``max_offset = H``: offsets in 1..H with pmf q^(k-1) p / (1 - q^H); None: MBOLD's."""
    p, cap, n = 0.05, 10, 200_000
    data = make_data([2100])
    idx = torch.zeros(n, dtype=torch.long)
    out = relabel(FutureGeometricGoals(p, max_offset=cap), data, idx)
    delta = out["goal_info", "offset"]
    assert delta.min() >= 1 and delta.max() == cap  # capped, and the cap is drawn
    mass = 1 - (1 - p) ** cap
    for k in range(1, cap + 1):  # binomial s.e. <= 0.0011
        expected = (1 - p) ** (k - 1) * p / mass
        assert abs((delta == k).double().mean().item() - expected) < 0.005, k
    # without a cap the same draws give the uncapped offsets, far beyond 10 (mean 20)
    gen = torch.Generator().manual_seed(3)
    plain = GoalRelabeler({FutureGeometricGoals(p): 1.0}, success_fn=ThresholdSuccess(0.0))
    default = GoalRelabeler(
        {FutureGeometricGoals(p, max_offset=None): 1.0}, success_fn=ThresholdSuccess(0.0)
    )
    a = plain(data, idx[:1000], generator=gen)["goal_info", "offset"]
    b = default(data, idx[:1000], generator=torch.Generator().manual_seed(3))["goal_info", "offset"]
    assert torch.equal(a, b) and a.max() > 50
    with pytest.raises(ValueError, match="max_offset"):
        FutureGeometricGoals(p, max_offset=0)


def test_geometric_clamps_to_episode_end():
    data = make_data([4])
    idx = torch.full((5000,), 2)  # transition t = 2, only s_3 and s_4 are ahead
    out = relabel(FutureGeometricGoals(0.05), data, idx)
    _, k = goal_state(out)
    assert set(k.tolist()) == {3, 4}
    # P(Delta >= 2) = 0.95 with p = 0.05: most offsets are clamped to s_T = s_4
    assert (k == 4).double().mean() > 0.9


def test_negatives_are_nearest_neighbours_in_other_episodes():
    data = make_data(LENGTHS, proprio_dim=3)
    num = 3
    strategy = ProprioNeighborGoals(num, backend="torch")
    idx = torch.arange(data.shape[0]).repeat(20)
    out = relabel(strategy, data, idx)
    j = out["goal_info", "index"]
    ep = data["episode"]
    assert (ep[j] != ep[idx]).all()  # never the own episode, so never the state itself
    assert not out["goal_info", "from_next"].any()
    # among the `num` nearest of other episodes, by brute force
    prop = data["proprio"]
    d = torch.cdist(prop, prop)
    d[ep[:, None] == ep[None, :]] = float("inf")
    kth = d.topk(num, dim=1, largest=False).values[:, -1]
    assert (d[idx, j] <= kth[idx] + 1e-5).all()
    # goal is the neighbour's current achieved goal
    assert torch.equal(out["desired_goal"], data["achieved_goal"][j])
    # every one of the num neighbours gets drawn
    assert len(set(zip(idx.tolist(), j.tolist(), strict=True))) > data.shape[0] * (num - 1)


def test_faiss_and_exact_neighbours_agree():
    g = torch.Generator().manual_seed(0)
    n = 6000
    keys = torch.randn(n, 4, generator=g)
    episode = torch.arange(n) // 30
    i_exact, d_exact = cross_episode_neighbors(keys, episode, 2, backend="torch", base_chunk=1000)
    i_faiss, d_faiss = cross_episode_neighbors(
        keys, episode, 2, backend="faiss", faiss_nlist=20, faiss_nprobe=20
    )
    assert (episode[i_faiss] != episode[:, None]).all()
    # with every list probed the IVF search is exact up to ties
    torch.testing.assert_close(d_faiss, d_exact, rtol=1e-4, atol=1e-4)
    assert (i_faiss == i_exact).float().mean() > 0.99
    # the exact result is correct against a dense computation
    dense = torch.cdist(keys, keys)
    dense[episode[:, None] == episode[None, :]] = float("inf")
    torch.testing.assert_close(d_exact, dense.topk(2, largest=False).values, rtol=1e-4, atol=1e-4)


def test_faiss_neighbours_of_long_smooth_episodes_match_exact():
    """1,500-step random walks: a row's nearest rows are its own episode's, so the FAISS search
    must widen its window (from 33 rows, doubling) until other episodes appear; the result is
    the exact one."""
    g = torch.Generator().manual_seed(0)
    steps = torch.randn(6, 1500, 2, generator=g) * 0.01
    keys = (steps.cumsum(1) + torch.randn(6, 1, 2, generator=g) * 0.1).reshape(-1, 2)
    episode = torch.arange(6).repeat_interleave(1500)
    i_exact, d_exact = cross_episode_neighbors(keys, episode, 1, backend="torch")
    i_faiss, d_faiss = cross_episode_neighbors(
        keys, episode, 1, backend="faiss", faiss_nlist=20, faiss_nprobe=20
    )
    assert (episode[i_faiss] != episode[:, None]).all()
    # squared distances lose digits near 0 (||x||^2 + ||y||^2 - 2 x.y): an absolute tolerance
    torch.testing.assert_close(d_faiss, d_exact, rtol=0.0, atol=1e-3)
    assert (i_faiss == i_exact).float().mean() > 0.99


def test_neighbours_bad_input():
    keys = torch.randn(10, 2)
    with pytest.raises(ValueError, match="at least\\s+two episodes"):
        cross_episode_neighbors(keys, torch.zeros(10, dtype=torch.long))
    bad = keys.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        cross_episode_neighbors(bad, torch.arange(10) // 5)
    with pytest.raises(ValueError, match="shape"):
        cross_episode_neighbors(keys[:, 0], torch.arange(10) // 5)
    with pytest.raises(ValueError, match="backend"):
        cross_episode_neighbors(keys, torch.arange(10) // 5, backend="annoy")


def test_mixing_fractions_hold_exactly(device, on_device):
    data = make_data(LENGTHS)
    rb = GoalRelabelReplayBuffer(
        {FutureGeometricGoals(0.3): 0.5, ProprioNeighborGoals(1): 0.3, FinalGoals(): 0.1},
        success_fn=ThresholdSuccess(0.0),
        storage=LazyTensorStorage(data.shape[0], device=device),  # sampled onto the device
    )
    rb.extend(data)
    for batch_size in (10, 64, 257):
        batch = rb.sample(batch_size)
        on_device(batch.exclude("index"))
        sid = batch["goal_info", "strategy"]
        counts = [(sid == s).sum().item() for s in (0, 1, 2, -1)]
        fr = [0.5, 0.3, 0.1]
        assert sum(counts) == batch_size
        for c, f in zip(counts, fr, strict=False):
            assert abs(c - f * batch_size) <= 1
        kept = sid == -1
        # kept transitions keep their stored goal and reward
        assert (batch["desired_goal"][kept] == -7.0).all()
        assert (batch["goal_info", "index"][kept] == -1).all()


def test_reward_success_done_recomputed():
    data = make_data(LENGTHS)
    idx = torch.randint(data.shape[0], (4000,), generator=torch.Generator().manual_seed(3))
    out = relabel(FutureGeometricGoals(0.5), data, idx, terminate_on_success=True)
    reached = out["goal_info", "offset"] == 1  # the goal is s_{t+1}, reached by this step
    assert torch.equal(out["next", "success"].squeeze(-1), reached)
    assert torch.equal(out["next", "reward"].squeeze(-1), reached.float())
    assert torch.equal(out["next", "terminated"].squeeze(-1), reached)
    expected_done = reached | data["next", "truncated"][idx].squeeze(-1)
    assert torch.equal(out["next", "done"].squeeze(-1), expected_done)
    assert torch.equal(out["next", "desired_goal"], out["desired_goal"])

    # a user reward function: 1 per step, 10 at the goal (MBOLD's code)
    relabeler = GoalRelabeler(
        {FutureGeometricGoals(0.5): 1.0},
        success_fn=ThresholdSuccess(0.0),
        reward_fn=lambda td: 1.0 + 9.0 * td["next", "success"].float(),
    )
    out = relabeler(data, idx)
    reached = out["goal_info", "offset"] == 1
    assert torch.equal(out["next", "reward"].squeeze(-1), 1.0 + 9.0 * reached.float())


def test_image_goals_from_dataset_frames():
    data = make_data(LENGTHS, pixels=True)
    idx = torch.randint(data.shape[0], (2000,), generator=torch.Generator().manual_seed(4))
    relabeler = GoalRelabeler(
        {FutureGeometricGoals(0.3): 0.5, ProprioNeighborGoals(2): 0.5},
        goal_keys={"desired_goal": "achieved_goal", "goal_pixels": "pixels"},
        success_fn=ExactMatchSuccess(achieved_key=("next", "pixels"), goal_key="goal_pixels"),
    )
    out = relabeler(data, idx)
    assert out["goal_pixels"].dtype == torch.uint8
    assert out["goal_pixels"].shape == (2000, 4, 4, 3)
    ep, k = goal_state(out)
    # the goal frame is the frame of the goal state (codes are episode * 16 + step)
    assert (out["goal_pixels"][:, 0, 0, 0] == (ep * 16 + k).to(torch.uint8)).all()
    reached = out["goal_info", "offset"] == 1
    assert torch.equal(out["next", "success"].squeeze(-1), reached)


def test_pack_and_per_key_gather_agree(device, on_device):
    data = make_data(LENGTHS, pixels=True).to(device)
    idx = torch.randint(data.shape[0], (300,), generator=torch.Generator().manual_seed(5))
    idx = idx.to(device)
    outs = []
    for pack in (True, False):
        relabeler = GoalRelabeler({FutureGeometricGoals(0.3): 0.7}, pack=pack)
        outs.append(relabeler(data, idx, generator=torch.Generator().manual_seed(0)))
        assert (relabeler._pack is not None) == pack
    on_device(*outs)
    assert (outs[0] == outs[1]).all()
    assert outs[0]["step"].dtype == torch.int64 and outs[0]["next", "done"].dtype == torch.bool


def test_buffer_applies_transforms_after_relabelling_and_memmap(tmp_path):
    class Scale(Transform):
        def forward(self, td):
            td["desired_goal"] = td["desired_goal"] * 2
            return td

    data = make_data(LENGTHS)
    rb = GoalRelabelReplayBuffer(
        {FinalGoals(): 1.0},
        storage=LazyMemmapStorage(data.shape[0], scratch_dir=tmp_path),
        transform=Scale(),
        batch_size=64,
    )
    rb.extend(data)
    batch = rb.sample()
    ep = batch["episode"]
    assert (batch["desired_goal"][:, 0] == 2 * ep.float()).all()
    assert (batch["desired_goal"][:, 1] == 2 * torch.tensor(LENGTHS)[ep].float()).all()
    assert torch.equal(batch["index"], batch["index"])  # index key present
    assert rb.relabeler._pack is None  # memory-mapped data is read per key, never copied


def test_multidimensional_storage_rows_are_episodes():
    # a [num_envs, T] storage as a collector writes it; each row holds one episode
    num_envs, t = 3, 6
    td = make_data([t] * num_envs).reshape(num_envs, t)
    del td["episode"]
    rb = GoalRelabelReplayBuffer(
        {FutureUniformGoals(): 1.0},
        storage=LazyTensorStorage(num_envs * t, ndim=2),
        success_fn=ThresholdSuccess(0.0),
        batch_size=500,
    )
    rb.extend(td)
    batch = rb.sample()
    ep, k = goal_state(batch)
    own_ep = batch["achieved_goal"][:, 0].long()
    assert (ep == own_ep).all()
    assert (k > batch["step"]).all() and (k <= t).all()


def test_wraparound_cursor_is_a_boundary():
    data = make_data([4, 4])
    bounds = EpisodeBounds.from_data(data, episode_key=None, cursor=2)
    assert bounds.end[:2].tolist() == [1, 1]
    assert bounds.start[2:4].tolist() == [2, 2]
    assert bounds.end[2:4].tolist() == [3, 3]


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="\\(0, 1\\]"):
        FutureGeometricGoals(0.0)
    with pytest.raises(ValueError, match="sum to"):
        GoalRelabeler({FutureUniformGoals(): 0.7, FinalGoals(): 0.6})
    with pytest.raises(TypeError, match="GoalStrategy"):
        GoalRelabeler({"future": 1.0})
    with pytest.raises(ValueError, match="At least one"):
        GoalRelabeler({})
    data = make_data(LENGTHS)
    with pytest.raises(KeyError, match="achieved_goal_typo"):
        GoalRelabeler(
            {FinalGoals(): 1.0}, goal_keys={"desired_goal": "achieved_goal_typo"}
        ).prepare(data)
    with pytest.raises(KeyError, match="proprioo"):
        GoalRelabeler({ProprioNeighborGoals(key="proprioo"): 1.0}).prepare(data)
    with pytest.raises(ValueError, match="empty"):
        GoalRelabeler({FinalGoals(): 1.0}).prepare(data[:0])
    no_bounds = data.exclude(
        "episode", ("next", "done"), ("next", "terminated"), ("next", "truncated")
    )
    with pytest.raises(KeyError, match="episode boundaries"):
        GoalRelabeler({FinalGoals(): 1.0}).prepare(no_bounds)
    rb = GoalRelabelReplayBuffer({FinalGoals(): 1.0}, storage=LazyTensorStorage(10))
    with pytest.raises(RuntimeError, match="empty"):
        rb.sample(4)


def test_matches_torchrl_her_final_strategy():
    """Our "final" goal is the episode's last achieved goal, as in TorchRL's HERReplayBuffer
    (whose "final" reads the last transition's current state, one step before ours)."""
    from torchrl.data import HERReplayBuffer

    data = make_data([5, 8])
    her = HERReplayBuffer(
        reward_fn=lambda td: torch.zeros(td.shape[0], 1),
        her_ratio=1.0,
        strategy="final",
        storage=LazyTensorStorage(data.shape[0]),
    )
    her.extend(data)
    b = her.sample(64)
    ours = relabel(FinalGoals(), data, b["index"])
    # TorchRL's goal: s_{T-1}; ours: s_T, one step later in the same episode
    assert torch.equal(ours["desired_goal"][:, 0], b["desired_goal"][:, 0])
    assert torch.equal(ours["desired_goal"][:, 1], b["desired_goal"][:, 1] + 1)
    assert isinstance(her, TensorDictReplayBuffer)


def test_goal_shape_and_dtype_mismatch_raise():
    data = make_data(LENGTHS)
    bad = data.clone()
    bad["desired_goal"] = torch.zeros(bad.shape[0], 3)
    with pytest.raises(ValueError, match="desired_goal"):
        GoalRelabeler({FinalGoals(): 1.0}).prepare(bad)
    bad = data.clone()
    bad["achieved_goal"] = bad["achieved_goal"].double()
    with pytest.raises(ValueError, match="must match"):
        GoalRelabeler({FinalGoals(): 1.0}).prepare(bad)


def test_sequence_buffer_rejects_episodes_shorter_than_slices():
    from torchrl_goalplan.data import make_replay_buffer

    data = make_data([3, 4, 5])
    with pytest.raises(ValueError, match="shorter than slice_len=8"):
        make_replay_buffer(data, batch_size=8, slice_len=8)
    with pytest.warns(UserWarning, match="2 of 3 episodes are shorter"):
        rb = make_replay_buffer(data, batch_size=10, slice_len=5)
    assert (rb.sample()["episode"] == 2).all()


def test_buffer_sees_data_written_after_the_first_sample():
    first, second = make_data([5, 6]), make_data([4, 7], seed=1)
    second["episode"] += 2
    second["achieved_goal"][:, 0] += 2  # goals encode the episode id
    second["next", "achieved_goal"][:, 0] += 2
    rb = GoalRelabelReplayBuffer(
        {FinalGoals(): 1.0}, storage=LazyTensorStorage(first.shape[0] + second.shape[0])
    )
    rb.extend(first)
    assert set(goal_state(rb.sample(200))[0].tolist()) == {0, 1}
    rb.extend(second)
    batch = rb.sample(400)
    ep, k = goal_state(batch)
    assert set(ep.tolist()) == {0, 1, 2, 3}
    assert (k == torch.tensor([5, 6, 4, 7])[ep]).all()


def _ogbench_pmf(t, length):
    """OGBench's goal-state pmf for transition t of a T-transition episode (its s_{T-1} end)."""
    a, b = min(t + 1, length - 1), length - 1
    if a == b:
        return {b: 1.0}
    pmf = {k: 1.0 / (b - a) for k in range(a, b + 1)}
    pmf[a] = pmf[b] = 0.5 / (b - a)  # the rounding: half the interval at each end
    return pmf


def test_ogbench_trajectory_goals_draw_ogbench_rule():
    """s_{t+1} .. s_{T-1}, the ends at half weight, never s_T; the own state at t = T - 1."""
    from torchrl_goalplan.data import OGBenchTrajectoryGoals

    lengths, n = [6, 1, 2, 12], 40_000
    data = make_data(lengths)
    starts = torch.tensor([0, *lengths[:-1]]).cumsum(0)
    for e, (start, length) in enumerate(zip(starts.tolist(), lengths, strict=True)):
        for t in {0, length // 2, length - 2, length - 1} - {-1}:
            out = relabel(OGBenchTrajectoryGoals(), data, torch.full((n,), start + t))
            ep, k = goal_state(out)
            assert (ep == e).all()
            freq = torch.bincount(k, minlength=length + 1).double() / n
            expected = torch.zeros(length + 1, dtype=torch.double)
            for state, p in _ogbench_pmf(t, length).items():
                expected[state] = p
            assert torch.allclose(freq, expected, atol=0.01), (e, t, freq, expected)
            own = ~out["goal_info", "from_next"]
            assert bool(own.any()) == (t == length - 1)  # the own state only there


def test_gcbc_goal_rule_picks_the_strategy_and_refuses_a_cap():
    from torchrl_goalplan.data import OGBenchTrajectoryGoals
    from torchrl_goalplan.recipes.config import ConfigError
    from torchrl_goalplan.recipes.gcbc import GCBCConfig, _goal_strategy

    assert isinstance(_goal_strategy(GCBCConfig(goal_rule="ogbench")), OGBenchTrajectoryGoals)
    capped = _goal_strategy(GCBCConfig(goal_max_offset=50))
    assert isinstance(capped, FutureUniformGoals) and capped.max_offset == 50
    with pytest.raises(ConfigError, match="goal_max_offset"):
        GCBCConfig(goal_rule="ogbench", goal_max_offset=50).validate()
    with pytest.raises(ConfigError, match="goal_rule"):
        GCBCConfig(goal_rule="geometric").validate()
