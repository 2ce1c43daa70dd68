"""Tests of GOPlan's reanalysis (torchrl_goalplan.reanalysis): the six cases of figure 3."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.planners.goplan import (
    AchievedGoalThresholdReward,
    FunctionEnsemble,
    GOPlanPlanner,
)
from torchrl_goalplan.reanalysis import (
    CASES,
    GOPlanReanalysis,
    ensemble_disagreement,
    make_reanalysis_buffer,
)

# ---------------------------------------------------------------- hand-built world
# 1-D point mass, state = achieved goal = x. The three members agree (all predict x + a) for
# x < 4.5 and disagree (x + a - 1, x + a, x + a + 1) for x >= 4.5: the disagreement of a step
# is exactly 0 there, 2/3 > u = 0.1 elsewhere, and the mean prediction is x + a everywhere.

REGION = 4.5


def member(delta):
    def f(s, a):
        return s + a + delta * (s >= REGION).to(s.dtype)

    return f


ENSEMBLE = FunctionEnsemble([member(-1.0), member(0.0), member(1.0)])
REWARD = AchievedGoalThresholdReward(threshold=0.1)


def greedy_policy(speed=1.0):
    """Deterministic stand-in actor: a step of at most ``speed`` toward the goal."""

    def policy(s, g):
        return (g - s).clamp(-speed, speed)

    return policy


def straight(x0, step, t=8):
    """A [T] trajectory x_t = x0 + step * t with actions `step` and its next states."""
    x = (x0 + step * torch.arange(t + 1, dtype=torch.float32)).view(t + 1, 1)
    return TensorDict(
        {
            "observation": x[:-1],
            "achieved_goal": x[:-1],
            "desired_goal": torch.full((t, 1), 99.0),
            "action": torch.full((t, 1), step),
            "next": {"observation": x[1:], "achieved_goal": x[1:]},
        },
        batch_size=[t],
    )


# tau_0: slow (0.5/step) from 0; tau_1: fast (1/step) from 0; tau_2: slow from 3 into the
# disagreement region; tau_3: slow toward negative x
TRAJS = [straight(0.0, 0.5), straight(0.0, 1.0), straight(3.0, 0.5), straight(0.0, -0.5)]


def make(**kwargs):
    kwargs.setdefault("buffer", make_reanalysis_buffer(1000, batch_size=4))
    return GOPlanReanalysis(greedy_policy(), ENSEMBLE, REWARD, **kwargs)


def contents(rea):
    return rea.buffer[: len(rea.buffer)].exclude("index")


def flat(x):
    return x.reshape(-1).tolist()


# ---------------------------------------------------------------- pieces


def test_disagreement_is_eq4():
    s, a = torch.tensor([[0.0], [5.0]]), torch.zeros(2, 1)
    u = ensemble_disagreement(ENSEMBLE.predict_all(s, a))
    torch.testing.assert_close(u, torch.tensor([0.0, 2.0 / 3.0]))


def test_requires_predict_all():
    with pytest.raises(TypeError):
        GOPlanReanalysis(greedy_policy(), lambda s, a: s + a, REWARD)


# ---------------------------------------------------------------- intra-trajectory: a-1 a-2 a-3


def test_intra_three_cases_in_one_batch(device, on_device):
    rea = make()
    # row 0, a-1: tau_0 from x=0 to the hindsight goal x=2 (k=4 data steps); the actor needs 2
    # row 1, a-2: tau_1 from x=0 to x=3 (k=3); the actor needs 3 = k steps: not fewer
    # row 2, a-3: tau_2 from x=3 to x=6 (k=6); the actor steps 3 -> 4 -> 5, then U(5) > u
    out, counts = rea.intra(
        [t.to(device) for t in TRAJS],
        torch.tensor([0, 1, 2]),
        torch.tensor([0, 0, 0]),
        torch.tensor([4, 3, 6]),
    )
    on_device(out)
    assert counts == {"a-1": 1, "a-2": 1, "a-3": 1}
    stored = contents(rea)  # the reanalysis buffer stores on the CPU
    assert stored.shape == (2 + 3 + 6,)
    assert (stored == out.cpu()).all()
    case = stored["reanalysis", "case"]
    assert flat(case) == [0] * 2 + [1] * 3 + [2] * 6
    assert flat(stored["reanalysis", "imagined"]) == [True] * 2 + [False] * 9
    # a-1: the imagined, shorter trajectory, goal phi(s_{t+k}) = 2
    a1 = stored[case == 0]
    assert flat(a1["observation"]) == [0.0, 1.0]
    assert flat(a1["next", "observation"]) == [1.0, 2.0]
    assert flat(a1["action"]) == [1.0, 1.0]
    assert flat(a1["desired_goal"]) == [2.0, 2.0]
    assert flat(a1["next", "reward"]) == [0.0, 1.0]
    assert flat(a1["achieved_goal"]) == [0.0, 1.0]
    # a-2: the original segment tau_1[0:3], relabelled with its hindsight goal 3
    a2 = stored[case == 1]
    assert flat(a2["observation"]) == [0.0, 1.0, 2.0]
    assert flat(a2["next", "observation"]) == [1.0, 2.0, 3.0]
    assert flat(a2["action"]) == [1.0, 1.0, 1.0]
    assert flat(a2["desired_goal"]) == [3.0] * 3
    assert flat(a2["next", "reward"]) == [0.0, 0.0, 1.0]
    # a-3: the original segment tau_2[0:6] (x 3 .. 6 by 0.5), goal 6
    a3 = stored[case == 2]
    assert flat(a3["observation"]) == [3.0, 3.5, 4.0, 4.5, 5.0, 5.5]
    assert flat(a3["action"]) == [0.5] * 6
    assert flat(a3["desired_goal"]) == [6.0] * 6
    assert flat(a3["next", "reward"]) == [0.0] * 5 + [1.0]
    # segments: fresh episode ids, steps from 0, truncated at their last transition
    assert flat(stored["episode"]) == [0] * 2 + [1] * 3 + [2] * 6
    assert flat(stored["step"]) == [0, 1, 0, 1, 2, 0, 1, 2, 3, 4, 5]
    last = [1, 4, 10]
    assert stored["next", "truncated"].nonzero()[:, 0].tolist() == last
    assert not stored["next", "terminated"].any()
    assert torch.equal(stored["next", "done"], stored["next", "truncated"])
    assert torch.equal(stored["next", "success"], stored["next", "reward"] > 0)


def test_intra_a3_goal_inside_region_reached_only_through_uncertainty():
    # the same start and goal as a-1 would be better, but crossing x >= 4.5 is uncertain
    rea = make()
    _, counts = rea.intra(TRAJS, torch.tensor([2]), torch.tensor([2]), torch.tensor([6]))
    assert counts == {"a-1": 0, "a-2": 0, "a-3": 1}
    stored = contents(rea)
    assert flat(stored["observation"]) == [4.0, 4.5, 5.0, 5.5, 6.0, 6.5]  # original
    assert flat(stored["desired_goal"]) == [7.0] * 6


def test_intra_a2_with_a_slow_actor_and_k_equal_1():
    rea = GOPlanReanalysis(
        greedy_policy(speed=0.25), ENSEMBLE, REWARD, buffer=make_reanalysis_buffer(100)
    )
    _, counts = rea.intra(TRAJS, torch.tensor([0, 0]), torch.tensor([1, 5]), torch.tensor([4, 1]))
    assert counts == {"a-1": 0, "a-2": 2, "a-3": 0}
    stored = contents(rea)
    assert flat(stored["observation"]) == [0.5, 1.0, 1.5, 2.0, 2.5]
    assert flat(stored["desired_goal"]) == [2.5] * 4 + [3.0]


def test_intra_rejects_bad_offsets():
    rea = make()
    with pytest.raises(ValueError):
        rea.intra(TRAJS, torch.tensor([0]), torch.tensor([0]), torch.tensor([0]))
    with pytest.raises(ValueError):
        rea.intra(TRAJS, torch.tensor([0]), torch.tensor([5]), torch.tensor([4]))  # 9 > T


# ---------------------------------------------------------------- inter-trajectory: b-1 b-2 b-3


def test_inter_three_cases_in_one_batch():
    rea = make(inter_horizon=3)
    # row 0, b-1: from tau_0's x=0 to tau_3's x=-3, reached in exactly the 3 allowed steps
    # row 1, b-2: from x=0 to -5: 3 steps reach -3 only: relabelled with the goal -3
    # row 2, b-3: from tau_2's x=4 to 8: 4 -> 5, then U(5) > u: dropped
    # row 3, b-3: from x=4.5 to 5.5: uncertainty is tested before success on the same step
    goal = torch.tensor([[-3.0], [-5.0], [8.0], [5.5]])
    out, counts = rea.inter(TRAJS, torch.tensor([0, 0, 2, 2]), torch.tensor([0, 0, 2, 3]), goal)
    assert counts == {"b-1": 1, "b-2": 1, "b-3": 2}
    stored = contents(rea)
    assert stored.shape == (6,) and (stored == out).all()
    case = stored["reanalysis", "case"]
    assert flat(case) == [3] * 3 + [4] * 3
    assert bool(stored["reanalysis", "imagined"].all())
    b1, b2 = stored[case == 3], stored[case == 4]
    assert flat(b1["observation"]) == [0.0, -1.0, -2.0]
    assert flat(b1["next", "observation"]) == [-1.0, -2.0, -3.0]
    assert flat(b1["desired_goal"]) == [-3.0] * 3
    assert flat(b1["next", "reward"]) == [0.0, 0.0, 1.0]
    assert flat(b2["observation"]) == [0.0, -1.0, -2.0]
    assert flat(b2["action"]) == [-1.0] * 3  # planned toward -5
    assert flat(b2["desired_goal"]) == [-3.0] * 3  # relabelled: phi(s_hat_T)
    assert flat(b2["next", "reward"]) == [0.0, 0.0, 1.0]
    assert flat(stored["episode"]) == [0] * 3 + [1] * 3


def test_inter_default_horizon_is_trajectory_length():
    rea = make()
    _, counts = rea.inter(TRAJS, torch.tensor([0]), torch.tensor([0]), torch.tensor([[-9.5]]))
    assert counts["b-2"] == 1
    stored = contents(rea)
    assert stored.shape == (8,)  # T = 8 imagined steps
    assert flat(stored["desired_goal"]) == [-8.0] * 8


def test_inter_b3_stores_nothing():
    rea = make()
    _, counts = rea.inter(TRAJS, torch.tensor([2]), torch.tensor([3]), torch.tensor([[9.0]]))
    assert counts == {"b-1": 0, "b-2": 0, "b-3": 1}
    assert len(rea.buffer) == 0


def test_random_member_transition():
    rea = make(transition="random", inter_horizon=3)
    _, counts = rea.inter(TRAJS, torch.tensor([0]), torch.tensor([0]), torch.tensor([[-3.0]]))
    assert counts["b-1"] == 1  # members agree for x < 4.5


# ---------------------------------------------------------------- sampling and invariants


def random_world(n=6, t=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    act = torch.rand(n, t, 2, generator=g) - 0.5
    x = torch.cat([torch.rand(n, 1, 2, generator=g) * 2, act], 1).cumsum(1)
    return TensorDict(
        {
            "observation": x[:, :-1],
            "achieved_goal": x[:, :-1],
            "desired_goal": torch.zeros(n, t, 2),
            "action": act,
            "next": {"observation": x[:, 1:], "achieved_goal": x[:, 1:]},
        },
        batch_size=[n, t],
    )


def test_samplers(device, on_device):
    trajs = random_world().to(device)
    rea = GOPlanReanalysis(greedy_policy(0.5), ENSEMBLE, AchievedGoalThresholdReward(None, 0.05))
    g = torch.Generator().manual_seed(1)  # a CPU generator: the same draws on every device
    tr, t, k = rea.sample_intra(trajs, 200, generator=g)
    assert tr.device.type == t.device.type == k.device.type == "cpu"  # indices on the host
    assert len(tr) > 150
    assert bool((k >= 1).all() and (t + k <= 10).all() and (tr < 6).all())
    states = torch.cat([trajs["observation"], trajs["next", "observation"][:, -1:]], 1)
    assert bool(((states[tr, t] - states[tr, t + k]).norm(dim=-1) > 0.05).all())
    tr, t, goal = rea.sample_inter(trajs, 200, generator=g)
    on_device(goal)
    assert goal.shape == (len(tr), 2) and bool((t <= 10).all())
    # every goal is a state of another trajectory
    d = (goal[:, None, None] - states[None]).norm(dim=-1)  # (M, N, S)
    own = d[torch.arange(len(tr)), tr].min(-1).values
    other = d.clone()
    other[torch.arange(len(tr)), tr] = float("inf")
    assert bool((other.flatten(1).min(-1).values == 0).all())
    assert bool((own > 0).all())


def test_reanalyse_round_with_planner_every_segment_ends_at_its_goal():
    torch.manual_seed(0)
    trajs = random_world()
    reward = AchievedGoalThresholdReward(None, 0.05)
    ens = FunctionEnsemble(
        [lambda s, a: s + a, lambda s, a: s + a + 0.2 * (s[:, :1] > 1.5), lambda s, a: s + a]
    )
    planner = GOPlanPlanner(
        lambda s, g: (g - s).clamp(-0.5, 0.5) + 0.05 * torch.randn_like(s),
        ens,
        reward,
        num_candidates=4,
        num_copies=2,
        horizon=3,
    )
    rea = GOPlanReanalysis(planner, buffer=make_reanalysis_buffer(10_000, batch_size=16))
    counts = rea.reanalyse(trajs, 40, 40, generator=torch.Generator().manual_seed(0))
    assert sum(counts[c] for c in CASES[:3]) <= 40 and sum(counts[c] for c in CASES[3:]) <= 40
    assert counts["stored"] == len(rea.buffer) > 0
    stored = contents(rea)
    ends = stored["next", "truncated"].squeeze(-1)
    # every stored segment (all cases but b-3) ends with reward 1 under its (relabelled) goal
    assert bool((stored["next", "reward"][ends] == 1).all())
    assert int(ends.sum()) == sum(counts[c] for c in CASES[:5])
    assert not bool((stored["reanalysis", "case"] == 5).any())
    # imagined transitions follow the ensemble mean
    img = stored[stored["reanalysis", "imagined"].squeeze(-1)]
    pred = ens.predict_all(img["observation"], img["action"]).mean(0)
    torch.testing.assert_close(img["next", "observation"], pred)
    batch = rea.buffer.sample()
    assert batch.shape == (16,) and "desired_goal" in batch.keys()


def test_imagine_runs_only_unfinished_samples():
    sizes = []

    def actor(s, g):
        sizes.append(s.shape[0])
        return (g - s).clamp(-1, 1)

    rea = GOPlanReanalysis(actor, ENSEMBLE, REWARD, buffer=make_reanalysis_buffer(10))
    img = rea.imagine(torch.zeros(3, 1), torch.tensor([[1.0], [3.0], [-2.0]]), 5)
    assert sizes == [3, 2, 1]  # the loop stops once all three reached their goals
    assert img["outcome"].tolist() == [0, 0, 0] and img["length"].tolist() == [1, 3, 2]
    assert img["observation"].shape == (3, 4, 1)
    assert flat(img["observation"][2]) == [0.0, -1.0, -2.0, -2.0]  # finished rows stay put


def test_intra_max_offset_caps_the_hindsight_offset():
    """Long trajectories: intra offsets stay within intra_max_offset (and still reach k = cap),
    inter imagination within inter_horizon; a cap below 1 is refused."""
    trajs = random_world()  # 6 trajectories of 10 steps
    rea = GOPlanReanalysis(
        greedy_policy(0.5),
        ENSEMBLE,
        AchievedGoalThresholdReward(None, 0.05),
        intra_max_offset=3,
        inter_horizon=2,
    )
    g = torch.Generator().manual_seed(3)
    tr, t, k = rea.sample_intra(trajs, 400, generator=g)
    assert bool((k >= 1).all() and (k <= 3).all() and (t + k <= 10).all())
    assert set(k.tolist()) == {1, 2, 3}
    out, _ = rea.inter(trajs, *rea.sample_inter(trajs, 50, generator=g))
    assert int(out["step"].max()) <= 1  # at most 2 imagined transitions per segment
    with pytest.raises(ValueError, match="intra_max_offset"):
        GOPlanReanalysis(greedy_policy(), ENSEMBLE, REWARD, intra_max_offset=0)
