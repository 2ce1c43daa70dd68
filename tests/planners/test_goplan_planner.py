"""Tests of GOPlan's planner (torchrl_goalplan.planners.goplan)."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_goalplan.planners.goplan import (
    AchievedGoalThresholdReward,
    FunctionEnsemble,
    GOPlanPlanner,
)

# ---------------------------------------------------------------- stand-ins


def gaussian_policy(std=0.5):
    """Stochastic proposal: a ~ N(0, std^2) per row, whatever the state and goal."""

    def policy(obs, goal):
        return std * torch.randn(obs.shape[0], 1, dtype=obs.dtype, device=obs.device)

    return policy


def latch_dynamics(obs, action):
    """State (x, v, started): the first action sets the velocity for good, x integrates it.

    The return of a candidate is then a deterministic function of the first action only.
    """
    x, v, started = obs.unbind(-1)
    v = torch.where(started > 0, v, action[:, 0])
    return torch.stack([x + v, v, torch.ones_like(x)], -1)


def latch_planner(**kwargs):
    # goal 20 with threshold 10: a state counts when x >= 10 (x never exceeds 21 < 30), so
    # the return is nondecreasing in the first action and the best action is +1
    kwargs.setdefault("action_spec", Bounded(-1.0, 1.0, shape=(1,)))
    return GOPlanPlanner(
        gaussian_policy(),
        latch_dynamics,
        AchievedGoalThresholdReward(goal_indices=[0], threshold=10.0),
        **kwargs,
    )


def latch_td(goals):
    goals = torch.as_tensor(goals, dtype=torch.float32).view(-1, 1)
    return TensorDict(
        {"observation": torch.zeros(goals.shape[0], 3), "desired_goal": goals},
        batch_size=[goals.shape[0]],
    )


# ---------------------------------------------------------------- spec, shapes, keys


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_action_in_spec_batched(batch, device, on_device):
    torch.manual_seed(0)
    spec = Bounded(torch.tensor([-0.5, -1.0]), torch.tensor([1.0, 0.2]), shape=(2,))

    def wild_policy(obs, goal):  # proposals far outside the bounds
        return 5.0 * torch.randn(obs.shape[0], 2, device=obs.device)

    planner = GOPlanPlanner(
        wild_policy,
        lambda s, a: s + a.sum(-1, keepdim=True),
        AchievedGoalThresholdReward([0, 1], threshold=0.5),
        action_spec=spec,
        num_candidates=7,
        num_copies=3,
        horizon=4,
    )
    td = TensorDict(
        {"observation": torch.randn(*batch, 3), "desired_goal": torch.randn(*batch, 2)},
        batch_size=batch,
    ).to(device)
    before = td.clone()
    out = planner.to(device)(td)
    action = out["action"]
    on_device(action, planner.action_low)
    assert action.shape == (*batch, 2)
    assert spec.is_in(action.reshape(-1, 2)[0])
    low, high = spec.space.low.to(device), spec.space.high.to(device)
    assert bool((action >= low).all() and (action <= high).all())
    # input keys untouched
    assert (out["observation"] == before["observation"]).all()
    assert (out["desired_goal"] == before["desired_goal"]).all()


def test_custom_keys_and_tensordict_policy():
    torch.manual_seed(0)
    tdm = TensorDictModule(
        lambda o, g: 0.5 * torch.randn(o.shape[0], 1), in_keys=["obs", "goal"], out_keys=["act"]
    )
    planner = latch_planner(
        num_candidates=4, num_copies=2, horizon=3, observation_key="obs", goal_key="goal"
    )
    planner_td = GOPlanPlanner(
        tdm,
        latch_dynamics,
        planner.reward,
        action_spec=planner.action_spec,
        num_candidates=4,
        num_copies=2,
        horizon=3,
        observation_key="obs",
        goal_key="goal",
        action_key="act",
    )
    td = TensorDict({"obs": torch.zeros(2, 3), "goal": torch.full((2, 1), 5.0)}, [2])
    torch.manual_seed(1)
    a = planner(td.clone())["action"]
    torch.manual_seed(1)
    b = planner_td(td.clone())["act"]
    assert torch.equal(a, b)
    assert planner_td.in_keys == ["obs", "goal"] and planner_td.out_keys == ["act"]


def test_invalid_arguments():
    with pytest.raises(ValueError):
        latch_planner(num_candidates=0)
    with pytest.raises(ValueError):
        latch_planner(kappa=-1.0)
    with pytest.raises(ValueError):
        latch_planner(discount=0.0)
    with pytest.raises(TypeError):
        GOPlanPlanner(3, latch_dynamics, lambda s, g: s[:, 0])


# ---------------------------------------------------------------- weighting


def test_returns_are_sum_over_k_plus_one_states_with_discount():
    torch.manual_seed(0)
    k, gamma = 20, 0.9
    planner = latch_planner(num_candidates=6, num_copies=3, horizon=k, discount=gamma)
    cand, returns = planner.score_candidates(torch.zeros(1, 3), torch.full((1, 1), 20.0))
    v = cand[0, :, 0]
    h = torch.arange(k + 1, dtype=torch.float32)
    # state s_{t+1+h} = v (h + 1), rewarded when >= 10, weight gamma^h
    expected = ((v[:, None] * (h + 1) >= 10).float() * gamma**h).sum(-1)
    torch.testing.assert_close(returns[0], expected)


def test_weighted_mean_monotone_in_kappa_and_plain_mean_at_zero():
    planner = latch_planner()  # the paper's C = 20, H = 10, K = 20
    td = latch_td([20.0])
    torch.manual_seed(3)
    cand, returns = planner.score_candidates(td["observation"], td["desired_goal"])
    assert returns.std() > 0  # the toy separates the candidates
    actions = []
    for kappa in [0.0, 1e-9, 0.1, 0.3, 1.0, 3.0, 30.0]:
        planner.kappa = kappa
        torch.manual_seed(3)  # same candidates and returns for every kappa
        actions.append(planner(td.clone())["action"][0, 0])
    actions = torch.stack(actions)
    mean = cand[0, :, 0].mean()
    torch.testing.assert_close(actions[0], mean)
    torch.testing.assert_close(actions[1], mean)
    assert bool((actions.diff() >= -1e-6).all()), actions
    assert actions[-1] > actions[0] + 0.1
    # large kappa: the weight concentrates on the best candidates
    best = cand[0, returns[0] == returns.max(), 0].mean()
    torch.testing.assert_close(actions[-1], best, atol=1e-3, rtol=0)


def test_weighting_numerically_stable():
    planner = latch_planner(kappa=1e4)
    cand = torch.tensor([[[0.2], [0.4], [0.9]]])
    action = planner.weighted_action(cand, torch.tensor([[0.0, 21.0, 20.0]]))
    torch.testing.assert_close(action, torch.tensor([[0.4]]))


def test_batched_envs_independent():
    planner = latch_planner(num_candidates=10, num_copies=4, horizon=20)
    torch.manual_seed(5)
    a = planner(latch_td([20.0, -20.0, 20.0]))["action"]
    torch.manual_seed(5)
    b = planner(latch_td([20.0, -20.0, 0.3]))["action"]  # only env 2 changes
    assert torch.equal(a[:2], b[:2])
    assert a[0, 0] > 0 and a[1, 0] < 0  # each env goes toward its own goal


def test_ensemble_dynamics_and_gaussian_point_mass():
    torch.manual_seed(0)
    ens = FunctionEnsemble([lambda s, a: s + a, lambda s, a: s + 1.01 * a])
    planner = GOPlanPlanner(
        lambda s, g: (0.7 * torch.randn_like(s)).clamp(-1, 1),
        ens,
        AchievedGoalThresholdReward(threshold=0.3),
        action_spec=Bounded(-1.0, 1.0, shape=(1,)),
        num_candidates=20,
        num_copies=10,
        horizon=5,
        kappa=5.0,
    )
    td = TensorDict({"observation": torch.zeros(8, 1), "desired_goal": torch.ones(8, 1)}, [8])
    action = planner(td)["action"]
    assert bool((action > 0).all())


@pytest.mark.parametrize("prior", ["cvae", "gaussian"])
def test_package_priors_as_proposals(prior, device, on_device):
    """The table-2 prior variants plug in as proposals: actions inside the spec, every row."""
    from torchrl_goalplan.modules.gc_actor import GCCVAEActor, GCGaussianActor

    torch.manual_seed(0)
    cls = GCCVAEActor if prior == "cvae" else GCGaussianActor
    policy = cls(1, 1, 1, num_cells=(8,))
    planner = GOPlanPlanner(
        policy,
        FunctionEnsemble([lambda s, a: s + a, lambda s, a: s + 0.9 * a]),
        AchievedGoalThresholdReward(threshold=0.3),
        action_spec=Bounded(-0.5, 0.5, shape=(1,)),
        num_candidates=6,
        num_copies=3,
        horizon=4,
    )
    td = TensorDict({"observation": torch.zeros(5, 1), "desired_goal": torch.ones(5, 1)}, [5])
    action = planner.to(device)(td.to(device))["action"]  # moves the policy with the planner
    on_device(action, *policy.parameters())
    assert action.shape == (5, 1) and bool((action.abs() <= 0.5).all())


@pytest.mark.filterwarnings("ignore:autocast_dtype=torch.bfloat16:RuntimeWarning")
def test_bf16_autocast_keeps_states_and_output_in_float32():
    """autocast_dtype=bfloat16 with the package's modules: float32 results, the same plan."""
    from torchrl_goalplan.modules.cgan import CGANGenerator
    from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble

    torch.manual_seed(0)
    policy = CGANGenerator(4, 2, 2, noise_dim=4, num_cells=(16, 16)).eval()
    ens = DynamicsEnsemble(4, 2, num_members=3, num_cells=(16, 16), mode="grouped").eval()
    kw = dict(action_spec=Bounded(-1.0, 1.0, shape=(2,)), num_candidates=6, num_copies=3, horizon=4)
    reward = AchievedGoalThresholdReward(goal_indices=slice(0, 2), threshold=0.5)
    exact = GOPlanPlanner(policy, ens, reward, **kw)
    fast = GOPlanPlanner(policy, ens, reward, autocast_dtype=torch.bfloat16, **kw)
    obs, goal = torch.randn(5, 4), torch.randn(5, 2)
    torch.manual_seed(1)
    cand_e, ret_e = exact.score_candidates(obs, goal)
    torch.manual_seed(1)
    cand_f, ret_f = fast.score_candidates(obs, goal)
    assert cand_f.dtype == torch.float32 and ret_f.dtype == torch.float32
    torch.testing.assert_close(cand_f, cand_e, atol=0.05, rtol=0.05)  # bfloat16 resolution
    action = fast.plan(obs, goal)
    assert action.dtype == torch.float32 and bool((action.abs() <= 1).all())


# ---------------------------------------------------------------- env.rollout


class PointMassEnv(EnvBase):
    """1-D point mass, batch [B], x' = x + a, goal reached within 0.25."""

    def __init__(self, num_envs=4, device="cpu"):
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, 1)), desired_goal=Unbounded(shape=(*bs, 1)), shape=bs
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*bs, 1))
        self.reward_spec = Unbounded(shape=(*bs, 1))

    def _reset(self, tensordict=None):
        n = self.batch_size[0]
        goal = torch.linspace(-3.0, 3.0, n).view(n, 1)
        return TensorDict(
            {
                "observation": torch.zeros(n, 1),
                "desired_goal": goal,
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
            self.batch_size,
        ).to(self.device)

    def _step(self, tensordict):
        x = tensordict["observation"] + tensordict["action"]
        goal = tensordict["desired_goal"]
        reward = ((x - goal).abs() <= 0.25).float()
        return TensorDict(
            {
                "observation": x,
                "desired_goal": goal,
                "reward": reward,
                "done": torch.zeros_like(reward, dtype=torch.bool),
                "terminated": torch.zeros_like(reward, dtype=torch.bool),
            },
            self.batch_size,
        )

    def _set_seed(self, seed):
        return seed


def test_env_rollout(device, on_device):
    torch.manual_seed(0)
    env = PointMassEnv(4, device=device)
    planner = GOPlanPlanner(
        lambda s, g: (g - s).clamp(-1, 1) + 0.5 * torch.randn_like(s),  # noisy prior
        lambda s, a: s + a,
        AchievedGoalThresholdReward(threshold=0.25),
        action_spec=env.action_spec,
        num_candidates=20,
        num_copies=2,
        horizon=4,
        kappa=5.0,
    )
    traj = env.rollout(8, policy=planner.to(device))
    assert traj.shape == (4, 8)
    on_device(traj)
    action = traj["action"]
    assert bool((action.abs() <= 1).all())
    start = (traj[:, 0]["observation"] - traj[:, 0]["desired_goal"]).abs()
    end = (traj[:, -1]["next", "observation"] - traj[:, -1]["desired_goal"]).abs()
    assert bool((end < start).all()) and bool((end <= 0.5).all()), end.squeeze(-1)
    assert bool((traj["next", "reward"].sum(1) > 0).all())  # every env reached its goal


def test_tensordict_dynamics_and_reward():
    dyn = TensorDictModule(
        latch_dynamics, in_keys=["observation", "action"], out_keys=[("next", "observation")]
    )
    rew = TensorDictModule(
        AchievedGoalThresholdReward([0], 10.0),
        in_keys=[("next", "observation"), "desired_goal"],
        out_keys=["reward"],
    )
    planner = GOPlanPlanner(gaussian_policy(), dyn, rew, num_candidates=5, horizon=20)
    reference = latch_planner(num_candidates=5, horizon=20, action_spec=None)
    torch.manual_seed(2)
    a = planner(latch_td([20.0]))["action"]
    torch.manual_seed(2)
    b = reference(latch_td([20.0]))["action"]
    assert torch.equal(a, b)


def test_tensordict_policy_with_extra_outputs():
    tdm = TensorDictModule(
        lambda o, g: (0.5 * torch.randn(o.shape[0], 1), torch.zeros(o.shape[0], 1)),
        in_keys=["observation", "desired_goal"],
        out_keys=["action", "log_prob"],
    )
    planner = GOPlanPlanner(
        tdm, latch_dynamics, AchievedGoalThresholdReward([0], 10.0), num_candidates=5
    )
    reference = latch_planner(num_candidates=5, action_spec=None)
    torch.manual_seed(4)
    a = planner(latch_td([20.0, -20.0]))["action"]
    torch.manual_seed(4)
    b = reference(latch_td([20.0, -20.0]))["action"]
    assert torch.equal(a, b)


def test_in_collector():
    from torchrl.collectors import Collector

    env = PointMassEnv(2)
    planner = GOPlanPlanner(
        lambda s, g: (g - s).clamp(-1, 1),
        lambda s, a: s + a,
        AchievedGoalThresholdReward(threshold=0.25),
        action_spec=env.action_spec,
        num_candidates=4,
        num_copies=2,
        horizon=2,
    )
    collector = Collector(
        env, planner, frames_per_batch=6, total_frames=6, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.numel() == 6
    assert bool((batch["action"].abs() <= 1).all())
