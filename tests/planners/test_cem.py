"""Tests of the goal-conditioned CEM planner (MBOLD's MPC controller)."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from torchrl_goalplan.planners import (
    MBOLD_INIT_STD,
    CallableCost,
    CorrelatedNoiseSampler,
    GoalConditionedCEMPlanner,
    LastStateMSECost,
    QValueCost,
    correlated_noise_filter_matrix,
)


def point_mass(obs, actions):
    """s_{t+1} = s_t + a_t, all h steps at once: (M, D), (M, h, D) -> (M, h, D)."""
    return obs.unsqueeze(1) + actions.cumsum(1)


class CountingModel(nn.Module):
    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, obs, actions):
        self.calls += 1
        return point_mass(obs, actions)


class PointMassEnv(EnvBase):
    """Batched 2-d point mass, s' = s + a, with a goal; the test env for rollouts."""

    def __init__(self, batch_size=(4,), seed=0, device="cpu"):
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded((*bs, 2)), desired_goal=Unbounded((*bs, 2)), shape=bs
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*bs, 2))
        self.reward_spec = Unbounded((*bs, 1))
        self.gen = torch.Generator().manual_seed(seed)

    def _reset(self, td):
        bs = self.batch_size
        obs = torch.rand((*bs, 2), generator=self.gen) * 2 - 1
        goal = obs + torch.rand((*bs, 2), generator=self.gen) * 6 - 3
        done = torch.zeros((*bs, 1), dtype=torch.bool)
        return TensorDict(
            {"observation": obs, "desired_goal": goal, "done": done, "terminated": done.clone()},
            bs,
        ).to(self.device)

    def _step(self, td):
        obs = td["observation"] + td["action"].clamp(-1, 1)
        goal = td["desired_goal"]
        reward = -(obs - goal).norm(dim=-1, keepdim=True)
        done = torch.zeros_like(reward, dtype=torch.bool)
        return TensorDict(
            {
                "observation": obs,
                "desired_goal": goal,
                "reward": reward,
                "done": done,
                "terminated": done.clone(),
            },
            td.batch_size,
        )

    def _set_seed(self, seed):
        self.gen.manual_seed(seed)


def make_planner(model=point_mass, cost=None, low=-1.0, high=1.0, **kw):
    kw.setdefault("init_std", 0.5)
    kw.setdefault("replan_every", 1)
    return GoalConditionedCEMPlanner(
        model,
        cost if cost is not None else LastStateMSECost(),
        Bounded(low, high, shape=(2,)),
        **kw,
    )


def td_of(obs, goal, **extra):
    return TensorDict({"observation": obs, "desired_goal": goal, **extra}, obs.shape[:-1])


# --------------------------------------------------------------------------- defaults, specs
def test_defaults_are_mbold():
    spec = Bounded(-1.0, 1.0, shape=(4,))
    p = GoalConditionedCEMPlanner(point_mass, LastStateMSECost(), spec, init_std=MBOLD_INIT_STD)
    assert (p.num_candidates, p.num_iterations, p.num_elites, p.horizon) == (200, 3, 10, 13)
    assert p.replan_every == 6 and p.beta == 0.5 and p.return_mode == "best"
    torch.testing.assert_close(p.init_std, torch.tensor(MBOLD_INIT_STD))
    assert p.in_keys == ["observation", "desired_goal"] and p.out_keys == ["action"]


def test_invalid_arguments_raise():
    spec = Bounded(-1.0, 1.0, shape=(2,))
    with pytest.raises(ValueError, match="init_std has 4 entries"):  # MBOLD's 4-d std, 2-d spec
        GoalConditionedCEMPlanner(point_mass, LastStateMSECost(), spec, init_std=MBOLD_INIT_STD)
    with pytest.raises(ValueError, match="num_elites"):
        make_planner(num_elites=300)
    with pytest.raises(ValueError, match="replan_every"):
        make_planner(horizon=4, replan_every=5)
    with pytest.raises(ValueError, match="beta"):
        make_planner(beta=0.0)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_action_inside_bounded_spec(batch, device, on_device):
    low, high = -0.3, 0.5
    spec = Bounded(low, high, shape=(*batch, 2))
    planner = GoalConditionedCEMPlanner(
        point_mass,
        LastStateMSECost(),
        spec,
        init_std=2.0,
        num_candidates=32,
        horizon=4,
        replan_every=2,
    )
    obs = torch.randn(*batch, 2)
    goal = obs + torch.randn(*batch, 2) * 10  # mostly out of reach: pushes onto the bounds
    out = planner(td_of(obs.to(device), goal.to(device)))  # the spec stays on the CPU
    assert out["action"].shape == (*batch, 2)
    assert spec.is_in(out["action"])
    res = planner.last_result
    assert (res.actions >= low).all() and (res.actions <= high).all()
    on_device(out["action"], *res)


# --------------------------------------------------------------------------- optimisation
def test_finds_known_optimum_on_point_mass(device, on_device):
    # MBOLD's settings (3 iterations, beta 0.5): the last predicted state reaches a goal that is
    # reachable in h steps.
    torch.manual_seed(0)
    h = 5
    obs = torch.tensor([[0.0, 0.0], [0.5, -0.5], [-1.0, 2.0]], device=device)
    goal = obs + torch.tensor([[2.0, -1.5], [-2.5, 0.5], [0.5, 2.5]], device=device)
    planner = make_planner(horizon=h).to(device)
    # the noise plan() would draw on the CPU, drawn here: the same candidates on every device
    noise = torch.randn(3, planner.num_iterations, planner.num_candidates, h, 2)
    res = planner.plan(obs, goal, noise=noise.to(device))
    on_device(*res)
    final = point_mass(obs, res.actions)[:, -1]
    assert (final - goal).norm(dim=-1).max() < 0.1


def test_plans_the_known_optimal_actions():
    # Cost = sum over the predicted trajectory of the squared distance to the goal, actions in
    # [-1, 1]: the unique optimum moves as fast as possible, a = (1, -1), (1, -0.5), 0, 0, 0.
    # Independent noise (beta = 1), more iterations, elite mean and a std floor against the
    # premature collapse of CEM: the smooth correlated noise of MBOLD does not resolve this kink
    # precisely in a few iterations. Over 10 seeds the largest error was 0.04 (tolerance 0.1).
    torch.manual_seed(0)
    cost = CallableCost(lambda s, g: (s - g.unsqueeze(1)).pow(2).sum((-1, -2)), last_only=False)
    planner = make_planner(
        cost=cost,
        horizon=5,
        beta=1.0,
        init_std=1.0,
        num_iterations=30,
        num_candidates=400,
        num_elites=20,
        min_std=0.05,
        return_mode="mean",
    )
    res = planner.plan(torch.zeros(2, 2), torch.tensor([[2.0, -1.5], [2.0, -1.5]]))
    optimum = torch.tensor([[1.0, -1.0], [1.0, -0.5], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    torch.testing.assert_close(res.actions, optimum.expand(2, 5, 2), atol=0.1, rtol=0)


@pytest.mark.filterwarnings("ignore:autocast_dtype=torch.bfloat16:RuntimeWarning")
def test_bfloat16_autocast_finds_the_optimum_and_ranks_in_float32():
    # The model and cost run under autocast (bf16 matmuls); a model that keeps its state in
    # float32 (like ResidualStatePredictor) still reaches a goal reachable in h steps.
    torch.manual_seed(0)
    lin = nn.Linear(2, 2)
    with torch.no_grad():
        lin.weight.copy_(torch.eye(2))
        lin.bias.zero_()

    def model(obs, actions):  # s + W a, W = I through a matmul (bf16 under autocast)
        return obs.unsqueeze(1) + lin(actions).float().cumsum(1)

    obs = torch.tensor([[0.0, 0.0], [0.5, -0.5]])
    goal = obs + torch.tensor([[2.0, -1.5], [-2.5, 0.5]])
    planner = make_planner(model=model, horizon=5, autocast_dtype=torch.bfloat16)
    res = planner.plan(obs, goal)
    assert res.best_cost.dtype == torch.float32 and res.actions.dtype == torch.float32
    assert (point_mass(obs, res.actions)[:, -1] - goal).norm(dim=-1).max() < 0.15
    with pytest.raises(ValueError, match="autocast_dtype"):
        make_planner(autocast_dtype=torch.int8)


def test_cost_decreases_over_iterations():
    torch.manual_seed(1)
    obs = torch.zeros(8, 2)
    goal = torch.randn(8, 2) * 2
    planner = make_planner(horizon=5, num_iterations=5)
    res = planner.plan(obs, goal)
    best = res.best_cost_history  # (B, I)
    assert (best[:, 1:] <= best[:, :-1]).all()
    torch.testing.assert_close(best[:, -1], res.best_cost)
    # Elites concentrate: their mean cost drops from the first to the last iteration.
    assert (res.elite_cost_history[:, -1] < res.elite_cost_history[:, 0]).all()
    # the returned plan is the best one evaluated
    cost = LastStateMSECost()(point_mass(obs, res.actions), goal)
    torch.testing.assert_close(cost, res.best_cost)


def test_mean_return_mode_and_min_std():
    torch.manual_seed(2)
    planner = make_planner(horizon=4, return_mode="mean", min_std=0.2)
    res = planner.plan(torch.zeros(3, 2), torch.ones(3, 2))
    torch.testing.assert_close(res.actions, res.mean)
    assert (res.std >= 0.2).all()


# --------------------------------------------------------------------------- correlated noise
def test_filter_matrix_matches_recursion(device, on_device, tol):
    beta, h = 0.5, 13
    n = torch.randn(7, h, 4)
    u = torch.empty_like(n)
    u[:, 0] = n[:, 0]
    for t in range(1, h):
        u[:, t] = beta * n[:, t] + (1 - beta) * u[:, t - 1]
    filtered = CorrelatedNoiseSampler(beta).filter(n.to(device))
    on_device(filtered)
    torch.testing.assert_close(filtered.cpu(), u, **tol)
    identity = correlated_noise_filter_matrix(h, 1.0, device=device)
    on_device(identity)
    torch.testing.assert_close(identity.cpu(), torch.eye(h))
    # a seeded CPU generator gives the same correlated noise on every device
    std = torch.tensor(MBOLD_INIT_STD, device=device)
    a = CorrelatedNoiseSampler(beta)((3, h, 4), std, generator=torch.Generator().manual_seed(0))
    b = CorrelatedNoiseSampler(beta)(
        (3, h, 4), std.cpu(), generator=torch.Generator().manual_seed(0)
    )
    on_device(a)
    torch.testing.assert_close(a.cpu(), b, **tol)


def test_correlated_sampler_lag1_autocorrelation():
    # u_t = beta n_t + (1 - beta) u_{t-1}: away from t = 0 (burn-in (1 - beta)^(2*6) ~ 2e-4) the
    # lag-1 autocorrelation is 1 - beta = 0.5 and std(u) = sigma / sqrt(3). With 20000 x 7
    # pairs per dimension the standard error of the correlation is ~0.002: tolerance 0.02.
    gen = torch.Generator().manual_seed(0)
    sampler = CorrelatedNoiseSampler(beta=0.5)
    std = torch.tensor(MBOLD_INIT_STD)
    u = sampler((20000, 13, 4), std, generator=gen)[:, 6:]  # (S, 7, A)
    x, y = u[:, 1:].reshape(-1, 4), u[:, :-1].reshape(-1, 4)
    x, y = x - x.mean(0), y - y.mean(0)
    corr = (x * y).mean(0) / (x.std(0, correction=0) * y.std(0, correction=0))
    torch.testing.assert_close(corr, torch.full((4,), 0.5), atol=0.02, rtol=0)
    expected_std = std * 0.5 / math.sqrt(1 - 0.25)
    torch.testing.assert_close(u.reshape(-1, 4).std(0), expected_std, rtol=0.02, atol=0)
    # first step keeps the full std (u_0 = n_0)
    u0 = sampler((20000, 13, 4), std, generator=gen)[:, 0]
    torch.testing.assert_close(u0.std(0), std, rtol=0.03, atol=0)


# --------------------------------------------------------------------------- MPC caching
def test_replanning_cadence_and_cached_plan():
    torch.manual_seed(3)
    model = CountingModel()
    planner = make_planner(model, horizon=5, replan_every=3, num_iterations=2)
    td = td_of(torch.zeros(4, 2), torch.ones(4, 2) * 3)
    actions, calls = [], []
    for _ in range(7):
        actions.append(planner(td.clone())["action"])
        calls.append(model.calls)
        if len(actions) == 1:
            first_plan = planner.last_result.actions.clone()
    # model called (num_iterations times) only at steps 0, 3, 6
    assert calls == [2, 2, 2, 4, 4, 4, 6]
    for t in range(3):
        torch.testing.assert_close(actions[t], first_plan[:, t])


def test_warm_start_shifts_previous_solution():
    torch.manual_seed(4)
    h, k = 6, 2
    planner = make_planner(horizon=h, replan_every=k, init_mean=0.1)
    seen = []
    orig_plan = planner.plan

    def spy(obs, goal, init_mean=None, *args, **kwargs):
        seen.append(init_mean.clone())
        return orig_plan(obs, goal, init_mean, *args, **kwargs)

    planner.plan = spy
    td = td_of(torch.zeros(3, 2), torch.ones(3, 2))
    planner(td.clone())
    prev_mean = planner.last_result.mean.clone()
    torch.testing.assert_close(seen[0], torch.full((3, h, 2), 0.1))  # cold start: prior
    for _ in range(k):
        planner(td.clone())
    assert len(seen) == 2
    torch.testing.assert_close(seen[1][:, : h - k], prev_mean[:, k:])
    torch.testing.assert_close(seen[1][:, h - k :], torch.full((3, k, 2), 0.1))

    cold = make_planner(horizon=h, replan_every=k, warm_start=False)
    cold.plan = spy
    seen.clear()
    for _ in range(k + 1):
        cold(td.clone())
    torch.testing.assert_close(seen[1], torch.zeros(3, h, 2))


def test_is_init_and_reset_restart_plans(device, on_device):
    torch.manual_seed(5)
    model = CountingModel()
    planner = make_planner(model, horizon=5, replan_every=4, num_iterations=1).to(device)
    not_init = torch.zeros(2, 1, dtype=torch.bool, device=device)
    td = td_of(torch.zeros(2, 2), torch.ones(2, 2), is_init=torch.ones(2, 1, dtype=torch.bool)).to(
        device
    )
    planner(td.clone())
    plan0 = planner.last_result.actions.clone()
    td["is_init"] = not_init
    planner(td.clone())
    assert model.calls == 1
    # env 1 resets: a replan happens, env 1 restarts from the prior, env 0 keeps its plan
    td["is_init"] = torch.tensor([[False], [True]], device=device)
    a = planner(td.clone())["action"]
    assert model.calls == 2
    on_device(a, plan0)
    torch.testing.assert_close(a[0], plan0[0, 2])
    torch.testing.assert_close(a[1], planner.last_result.actions[1, 0])
    # without is_init: reset() forces a replan of every env on the next call
    td = td_of(torch.zeros(2, 2), torch.ones(2, 2)).to(device)
    planner.reset()
    planner(td.clone())
    assert model.calls == 3
    planner.reset(torch.tensor([True, False], device=device))
    planner(td.clone())
    assert model.calls == 4
    on_device(planner._cold, planner._steps)


def test_sync_replan_keeps_envs_in_phase():
    model = CountingModel()
    planner = make_planner(model, horizon=5, replan_every=3, num_iterations=1, sync_replan=True)
    td = td_of(torch.zeros(2, 2), torch.ones(2, 2), is_init=torch.ones(2, 1, dtype=torch.bool))
    planner(td.clone())
    td["is_init"] = torch.tensor([[False], [True]])
    planner(td.clone())
    assert model.calls == 2
    assert (planner._steps == 1).all()


# --------------------------------------------------------------------------- batching
def test_batched_envs_are_independent(device, on_device, tol):
    obs = torch.tensor([[0.0, 0.0], [1.0, 1.0]], device=device)
    goal = torch.tensor([[2.0, -1.0], [3.0, 3.0]], device=device)
    planner = make_planner(horizon=5).to(device)
    g = torch.Generator().manual_seed(0)  # a CPU generator, whatever the device
    ref = planner.plan(obs, goal, generator=g)
    on_device(*ref)
    # same noise, other inputs for env 1: env 0's result must not move at all
    obs2, goal2 = obs.clone(), goal.clone()
    obs2[1], goal2[1] = -5.0, 7.0
    g.manual_seed(0)
    other = planner.plan(obs2, goal2, generator=g)
    for a, b in zip(ref, other, strict=True):
        assert torch.equal(a[0], b[0])
    # env 0 alone, with env 0's noise, gives env 0's result of the batch
    eps = torch.randn(2, planner.num_iterations, planner.num_candidates, 5, 2).to(device)
    alone = planner.plan(obs[:1], goal[:1], noise=eps[:1])
    batch = planner.plan(obs, goal, noise=eps)
    for a, b in zip(alone, batch, strict=True):
        torch.testing.assert_close(a[0], b[0], **tol)
    if device != "cpu":  # the CPU generator's noise gives the CPU plan (up to rounding)
        cpu = make_planner(horizon=5).plan(
            obs.cpu(), goal.cpu(), generator=torch.Generator().manual_seed(0)
        )
        torch.testing.assert_close(ref.best_cost.cpu(), cpu.best_cost, **tol)
    # env 0 alone reaches the same optimum as env 0 inside a batch of 4
    torch.manual_seed(6)
    alone = planner.plan(obs[:1], goal[:1])
    batch = planner.plan(torch.cat([obs, obs]), torch.cat([goal, goal]))
    reached_alone = point_mass(obs[:1], alone.actions)[:, -1]
    reached_batch = point_mass(torch.cat([obs, obs]), batch.actions)[:, -1]
    torch.testing.assert_close(reached_alone[0], goal[0], atol=0.15, rtol=0)
    torch.testing.assert_close(reached_batch[[0, 2]], goal[[0, 0]], atol=0.15, rtol=0)


# --------------------------------------------------------------------------- interfaces
def test_tensordict_module_model_and_custom_keys_images():
    class ImageModel(nn.Module):
        """Toy image predictor: every pixel moves by the running sum of action 0."""

        def forward(self, pixels, actions):  # (M, 8, 8, 3) uint8, (M, h, 2)
            shift = actions[..., 0].cumsum(1)[:, :, None, None, None] * 50
            return pixels.float().unsqueeze(1) + shift

    model = TensorDictModule(ImageModel(), in_keys=["pixels", "act"], out_keys=["pred"])
    planner = GoalConditionedCEMPlanner(
        model,
        LastStateMSECost(),
        Bounded(-1.0, 1.0, shape=(2,)),
        init_std=0.5,
        observation_key="pixels",
        goal_key="goal_pixels",
        action_key="act",
        horizon=4,
        replan_every=1,
    )
    pixels = torch.full((3, 8, 8, 3), 100, dtype=torch.uint8)
    goal = torch.full((3, 8, 8, 3), 200, dtype=torch.uint8)  # needs sum(a_0) = 2
    out = planner(TensorDict({"pixels": pixels, "goal_pixels": goal}, [3]))
    assert "act" in out.keys() and "action" not in out.keys()
    assert planner.in_keys == ["pixels", "goal_pixels"]
    total = planner.last_result.actions[..., 0].sum(1)
    torch.testing.assert_close(total, torch.full((3,), 2.0), atol=0.1, rtol=0)


def test_callable_and_q_costs():
    pred = torch.zeros(4, 3, 2)
    goal = torch.ones(4, 2)
    c = CallableCost(lambda s, g: (s - g).pow(2).sum(-1, keepdim=True))
    torch.testing.assert_close(c(pred, goal), torch.full((4,), 2.0))
    c = CallableCost(lambda s, g: s.sum((1, 2)), last_only=False, negate=True)
    torch.testing.assert_close(c(pred + 1, goal), torch.full((4,), -6.0))
    q = QValueCost(
        lambda s, a, g: torch.stack([-(s - g).sum(-1), -(s - g).sum(-1) - 1], -1),
        lambda s, g: s,
        reduce="min",
    )
    torch.testing.assert_close(q(pred, goal), torch.full((4,), -1.0))
    tdc = TensorDictModule(lambda s, g: (s - g).abs().sum(-1), ["s", "g"], ["c"])
    torch.testing.assert_close(CallableCost(tdc)(pred, goal), torch.full((4,), 2.0))


def test_state_dict_holds_model_parameters():
    net = nn.Linear(4, 2)
    planner = make_planner(
        lambda o, a: point_mass(o, a), CallableCost(lambda s, g: net(torch.cat([s, g], -1)).sum(-1))
    )
    planner.module.extra = net  # registered pieces move with .to()
    assert any(k.endswith("extra.weight") for k in planner.state_dict())
    mlp_model = nn.Sequential(nn.Linear(2, 2))
    p = GoalConditionedCEMPlanner(
        lambda o, a: point_mass(o, a),
        CallableCost(mlp_model),
        Bounded(-1.0, 1.0, shape=(2,)),
        init_std=0.5,
        horizon=6,
    )
    assert "module.cost.fn.0.weight" in p.state_dict()


# --------------------------------------------------------------------------- TorchRL envs
def test_policy_in_env_rollout(device, on_device):
    torch.manual_seed(7)
    env = TransformedEnv(PointMassEnv(batch_size=(4,), device=device), InitTracker())
    # cost on the whole predicted trajectory: get to the goal fast and stay there
    cost = CallableCost(lambda s, g: (s - g.unsqueeze(1)).pow(2).sum((-1, -2)), last_only=False)
    planner = GoalConditionedCEMPlanner(
        point_mass, cost, env=env, init_std=0.5, horizon=6, replan_every=3
    )
    ro = env.rollout(9, planner.to(device))
    assert ro.batch_size == (4, 9)
    on_device(ro["action"], ro["is_init"], *planner.last_result)
    assert (ro["action"].abs() <= 1).all()
    start = (ro["observation"][:, 0] - ro["desired_goal"][:, 0]).norm(dim=-1)
    end = (ro["next", "observation"][:, -1] - ro["desired_goal"][:, 0]).norm(dim=-1)
    assert (end < 0.2).all() and (end < start).all()
    # a second rollout resets: is_init restarts the plans (cadence counted from the reset)
    ro2 = env.rollout(2, planner)
    torch.testing.assert_close(ro2["action"][:, 0], planner.last_result.actions[:, 0])


def test_policy_in_collector_replans_at_resets_and_cadence():
    from torchrl.collectors import Collector
    from torchrl.envs import Compose, StepCounter

    model = CountingModel()
    env = TransformedEnv(
        PointMassEnv(batch_size=(2,)), Compose(InitTracker(), StepCounter(max_steps=3))
    )
    planner = GoalConditionedCEMPlanner(
        model,
        LastStateMSECost(),
        env=env,
        init_std=0.5,
        num_candidates=32,
        horizon=4,
        replan_every=2,
        num_iterations=1,
    )
    collector = Collector(env, planner, frames_per_batch=12, total_frames=12)
    before = model.calls  # the collector may call the policy once when it is built
    batches = list(collector)
    collector.shutdown()
    batch = batches[0]
    assert batch.batch_size == (2, 6)
    assert (batch["action"].abs() <= 1).all()
    # episodes of 3 steps, replan every 2: plans at t = 0 (reset), 2 (cadence), 3 (reset), 5
    assert batch["is_init"][0, :, 0].tolist() == [True, False, False, True, False, False]
    assert model.calls - before == 4


# --------------------------------------------------------------------------- compile
def test_torch_compile_core_runs():
    torch.manual_seed(8)
    planner = make_planner(
        horizon=5, num_candidates=64, compile={"backend": "aot_eager", "fullgraph": True}
    )
    td = td_of(torch.zeros(2, 2), torch.ones(2, 2))
    a = planner(td)["action"]
    assert a.shape == (2, 2)
    eager = make_planner(horizon=5, num_candidates=64)
    eps = torch.randn(2, 3, 64, 5, 2)
    r1 = planner.plan(torch.zeros(2, 2), torch.ones(2, 2), noise=eps)
    r2 = eager.plan(torch.zeros(2, 2), torch.ones(2, 2), noise=eps)
    torch.testing.assert_close(r1.actions, r2.actions)


@pytest.mark.parametrize("dim", [2, 4, 7])
def test_the_default_init_std_fits_any_action_spec(dim):
    spec = Bounded(-torch.ones(dim), torch.ones(dim) * 3.0, shape=(dim,))
    planner = GoalConditionedCEMPlanner(point_mass, LastStateMSECost(), spec)
    assert torch.equal(planner.init_std, torch.full((dim,), 1.0))  # a quarter of the range
    free = GoalConditionedCEMPlanner(point_mass, LastStateMSECost(), Unbounded(shape=(dim,)))
    assert torch.equal(free.init_std, torch.ones(dim))
    mbold = GoalConditionedCEMPlanner(point_mass, LastStateMSECost(), spec, init_std=0.2)
    assert torch.equal(mbold.init_std, torch.full((dim,), 0.2))


def test_the_default_init_std_builds_on_a_maze_env():
    from torchrl_goalplan.envs import make_env
    from torchrl_goalplan.planners import SimulatorModel

    env = make_env("PointMaze_Large-v3")
    try:
        planner = GoalConditionedCEMPlanner(
            SimulatorModel("PointMaze_Large-v3"), LastStateMSECost(), env=env
        )
        assert torch.equal(planner.init_std, torch.full((2,), 0.5))
        with pytest.raises(ValueError, match="init_std has 4 entries but the action spec has 2"):
            GoalConditionedCEMPlanner(
                point_mass, LastStateMSECost(), env=env, init_std=MBOLD_INIT_STD
            )
    finally:
        env.close()
