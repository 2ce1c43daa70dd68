"""The composition matrix: every planner with every model adapter and every cost adapter.

On a linear toy (a 2-d point mass ``s' = s + 0.25 a``, goal within reach) the learned model
adapters are set to implement exactly that dynamics, and the cost adapters wrap functions whose
optimum is the goal: each planner must bring the state to the goal. On a real env
(``PointMaze_UMaze-v3``) the adapters wrap untrained networks and the true simulator: each
combination must run inside ``env.rollout`` and return in-spec actions. Combinations that cannot
work must say why.
"""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded
from torchrl.modules import CEMPlanner, MPPIPlanner
from torchrl.objectives.value import TDLambdaEstimator

from torchrl_goalplan.modules import (
    DynamicsEnsemble,
    GCStateActor,
    GCStateQValue,
    GoalValueNet,
    ResidualStatePredictor,
    StateVAE,
    VAELatentDistance,
    make_gc_actor,
    make_gc_qvalue,
)
from torchrl_goalplan.modules.latent_prior import LatentPrior
from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.planners import (
    AchievedGoalThresholdReward,
    GoalConditionedCEMPlanner,
    GoalModelEnv,
    GoalValueCost,
    GOPlanPlanner,
    LastStateMSECost,
    LatentBeamPlanner,
    LearnedDistanceCost,
    RewardSumCost,
    RolloutModel,
    SimulatorModel,
    as_rollout_model,
    as_step_model,
)

D = A = 2
STEP = 0.25  # s' = s + STEP * a
SPEC = Bounded(-1.0, 1.0, shape=(A,))


# ---------------------------------------------------------------- exact linear models
def _identity_relu_layers(first: torch.Tensor, last: torch.Tensor, a_offset: int) -> None:
    """Hidden = relu([a; -a]), out = STEP * (h[:A] - h[A:]) = STEP * a (weights (out, in))."""
    first.zero_()
    for i in range(A):
        first[i, a_offset + i] = 1.0
        first[A + i, a_offset + i] = -1.0
    last.zero_()
    for i in range(A):
        last[i, i] = STEP
        last[i, A + i] = -STEP


def linear_predictor() -> ResidualStatePredictor:
    model = ResidualStatePredictor(D, A, num_cells=(2 * A,))
    with torch.no_grad():
        _identity_relu_layers(model.net[0].weight, model.net[-1].weight, a_offset=D)
        model.net[0].bias.zero_()
        model.net[-1].bias.zero_()
    return model


def linear_ensemble() -> DynamicsEnsemble:
    model = DynamicsEnsemble(D, A, num_members=3, num_cells=(2 * A,))
    with torch.no_grad():
        first, last = model.net.layers[0], model.net.layers[-1]
        for k in range(3):  # EnsembleLinear weights are (members, in, out)
            w1, w2 = torch.empty(2 * A, D + A), torch.empty(D, 2 * A)
            _identity_relu_layers(w1, w2, a_offset=D)
            first.weight[k] = w1.t()
            last.weight[k] = w2.t()
        first.bias.zero_()
        last.bias.zero_()
    return model


TOY_MODELS = {
    "residual_predictor": linear_predictor,
    "dynamics_ensemble": linear_ensemble,
    "rollout_of_a_function": lambda: RolloutModel(lambda s, a: s + STEP * a),
}


class _ExactDistance:
    """A distance object with a learned distance's interface: ``distance(td) -> steps``."""

    def distance(self, td):
        return (td["observation"] - td["desired_goal"]).norm(dim=-1) / STEP


class _IdentityVAE:
    def encode(self, x):
        return 3.0 * x, None


TOY_COSTS = {
    "learned_distance": lambda: LearnedDistanceCost(_ExactDistance()),
    "goal_value": lambda: GoalValueCost(lambda s, g: -(s - g).norm(dim=-1, keepdim=True)),
    "state_mse": lambda: LastStateMSECost(goal_indices=[0, 1]),
    "goal_reward": lambda: RewardSumCost(AchievedGoalThresholdReward(threshold=0.2)),
    "vae_latent": lambda: VAELatentDistance(_IdentityVAE()),
}
GOAL = torch.tensor([[0.6, -0.45]])


def test_linear_toy_models_are_exact():
    s, a = torch.randn(5, D), torch.rand(5, 4, A) * 2 - 1
    expected = s[:, None] + STEP * a.cumsum(1)
    for name, make in TOY_MODELS.items():
        torch.testing.assert_close(as_rollout_model(make())(s, a), expected, msg=name)
        step = as_step_model(make())
        torch.testing.assert_close(step(s, a[:, 0]), expected[:, 0], msg=name)


def _run_to_goal(planner_fn, steps: int = 12) -> torch.Tensor:
    state = torch.zeros(1, D)
    for _ in range(steps):
        action = planner_fn(state, GOAL)
        assert action.shape == (1, A) and action.abs().max() <= 1 + 1e-6
        state = state + STEP * action
    return state


def _final_distance(state: torch.Tensor) -> float:
    return float((state - GOAL).norm())


@pytest.mark.parametrize("model_name", list(TOY_MODELS))
@pytest.mark.parametrize("cost_name", list(TOY_COSTS))
def test_cem_reaches_the_toy_optimum(model_name, cost_name):
    torch.manual_seed(0)
    planner = GoalConditionedCEMPlanner(
        TOY_MODELS[model_name](),
        TOY_COSTS[cost_name](),
        SPEC,
        num_candidates=64,
        num_iterations=3,
        num_elites=8,
        horizon=4,
        replan_every=1,
        init_std=0.8,
    )
    with torch.no_grad():
        state = _run_to_goal(lambda s, g: planner.plan(s, g).actions[:, 0])
    # the goal is 3 steps away at full speed; 12 steps leave room to settle on it
    assert _final_distance(state) < 0.2, (model_name, cost_name, state)


@pytest.mark.parametrize("model_name", list(TOY_MODELS))
@pytest.mark.parametrize("cost_name", list(TOY_COSTS))
def test_goplan_reaches_the_toy_optimum(model_name, cost_name):
    torch.manual_seed(0)
    planner = GOPlanPlanner(
        lambda s, g: torch.rand(s.shape[0], A) * 2 - 1,  # uniform proposals
        TOY_MODELS[model_name](),
        cost=TOY_COSTS[cost_name](),
        action_spec=SPEC,
        num_candidates=32,
        num_copies=2,
        horizon=3,
        kappa=20.0,
    )
    with torch.no_grad():
        state = _run_to_goal(planner.plan, steps=14)
    assert _final_distance(state) < 0.25, (model_name, cost_name, state)


def test_goplan_with_a_reward_sum_cost_plans_as_with_the_reward():
    reward = AchievedGoalThresholdReward(threshold=0.3)
    kwargs = dict(action_spec=SPEC, num_candidates=16, num_copies=3, horizon=4)
    policy = lambda s, g: torch.rand(s.shape[0], A) * 2 - 1  # noqa: E731
    by_reward = GOPlanPlanner(policy, linear_ensemble(), reward, **kwargs)
    by_cost = GOPlanPlanner(policy, linear_ensemble(), cost=RewardSumCost(reward), **kwargs)
    obs, goal = torch.randn(5, D) * 0.3, torch.randn(5, D) * 0.3
    torch.manual_seed(3)
    cand_r, ret_r = by_reward.score_candidates(obs, goal)
    torch.manual_seed(3)
    cand_c, ret_c = by_cost.score_candidates(obs, goal)
    torch.testing.assert_close(cand_r, cand_c)
    torch.testing.assert_close(ret_r, ret_c)


@pytest.mark.parametrize("cost_name", list(TOY_COSTS))
def test_tap_beam_search_finds_the_cost_optimum_over_all_plans(cost_name):
    """Exhaustive beam (E >= K, B >= K^(M-1), distinct codes): the best of all K^M plans."""
    torch.manual_seed(0)
    k, step = 4, 2
    vqvae = TrajectoryVQVAE(D + D, A, horizon=2 * step, latent_step=step, num_codes=k,
                            code_dim=4, embed_dim=16, num_layers=1, num_heads=2).eval()  # fmt: skip
    prior = LatentPrior(D + D, k, max_codes=2, embed_dim=8, num_layers=1, num_heads=2).eval()
    cost = TOY_COSTS[cost_name]()
    # no likelihood term (prob_weight=0): the search optimises the cost alone
    planner = LatentBeamPlanner(vqvae, prior, horizon=2 * step, beam_width=k, expansion=k,
                                prob_weight=0.0, replacement=False, cost=cost,
                                goal_key="desired_goal")  # fmt: skip
    obs, goal = torch.randn(3, D), torch.randn(3, D)
    with torch.no_grad():
        out = planner.plan(obs, goal)
        codes = torch.cartesian_prod(torch.arange(k), torch.arange(k))  # all K^M plans
        state = torch.cat([obs, goal], -1).repeat_interleave(len(codes), 0)
        traj = vqvae.decode_indices(codes.repeat(3, 1), state)
        decoded = traj["observation"][..., :D]
        all_costs = cost(decoded, goal.repeat_interleave(len(codes), 0)).reshape(3, -1)
    best = all_costs.argmin(-1)
    chosen = (out["codes"][:, None] == codes[None]).all(-1).float().argmax(-1)
    picked = all_costs.gather(1, chosen[:, None]).squeeze(1)
    torch.testing.assert_close(picked, all_costs.gather(1, best[:, None]).squeeze(1))


def _toy_value_module():
    net = lambda s, g: -(s - g).norm(dim=-1, keepdim=True) / STEP  # noqa: E731
    return TensorDictModule(net, in_keys=["observation", "desired_goal"], out_keys=["state_value"])


@pytest.mark.parametrize("model_name", list(TOY_MODELS))
@pytest.mark.parametrize("torchrl_planner", ["cem", "mppi"])
def test_torchrl_planners_reach_the_toy_optimum_through_goal_model_env(model_name, torchrl_planner):
    torch.manual_seed(0)
    horizon = 4
    if torchrl_planner == "cem":
        env = GoalModelEnv(TOY_MODELS[model_name](), D, D, SPEC,
                           cost=LastStateMSECost(), horizon=horizon)  # fmt: skip
        planner = CEMPlanner(env, planning_horizon=horizon, optim_steps=3, num_candidates=64,
                             top_k=8)  # fmt: skip
    else:
        env = GoalModelEnv(TOY_MODELS[model_name](), D, D, SPEC,
                           reward=lambda s, g: -(s - g).norm(dim=-1))  # fmt: skip
        advantage = TDLambdaEstimator(gamma=0.99, lmbda=0.95, value_network=_toy_value_module())
        planner = MPPIPlanner(env, advantage, temperature=0.05, planning_horizon=horizon,
                              optim_steps=3, num_candidates=64, top_k=8)  # fmt: skip

    def plan(s, g):
        td = TensorDict({"observation": s[0], "desired_goal": g[0],
                         "step_count": torch.zeros(1, dtype=torch.int64)}, [])  # fmt: skip
        return planner(td)["action"][None]

    with torch.no_grad():
        state = _run_to_goal(plan, steps=14)
    assert _final_distance(state) < 0.25, (model_name, torchrl_planner, state)


# ---------------------------------------------------------------- combinations that cannot work
def test_combinations_that_cannot_work_say_why():
    vqvae = TrajectoryVQVAE(D, A, horizon=4, latent_step=2, num_codes=4, code_dim=4,
                            embed_dim=8, num_layers=1, num_heads=2)  # fmt: skip
    with pytest.raises(TypeError, match="decodes latent codes.*LatentBeamPlanner"):
        GoalConditionedCEMPlanner(vqvae, LastStateMSECost(), SPEC)
    with pytest.raises(TypeError, match="decodes latent codes"):
        GOPlanPlanner(lambda s, g: s, vqvae, cost=LastStateMSECost())
    with pytest.raises(ValueError, match="exactly one of reward= .* and cost="):
        GOPlanPlanner(lambda s, g: s, linear_ensemble())
    with pytest.raises(ValueError, match="exactly one of reward="):
        GOPlanPlanner(lambda s, g: s, linear_ensemble(), AchievedGoalThresholdReward(),
                      cost=LastStateMSECost())  # fmt: skip
    with pytest.raises(ValueError, match="not both"):
        GOPlanPlanner(lambda s, g: s, linear_ensemble(), dynamics=linear_ensemble(),
                      reward=AchievedGoalThresholdReward())  # fmt: skip
    with pytest.raises(ValueError, match="needs goal_key|goal_key= too"):
        LatentBeamPlanner(vqvae, None, horizon=4, mode="uniform", cost=LastStateMSECost())
    with pytest.raises(ValueError, match="score_fn= or cost="):
        LatentBeamPlanner(vqvae, None, horizon=4, mode="uniform", cost=LastStateMSECost(),
                          score_fn=lambda t: t["reward"].sum((1, 2)), goal_key="g")  # fmt: skip
    with pytest.raises(ValueError, match="exactly one of reward= and cost="):
        GoalModelEnv(linear_ensemble(), D, D, SPEC)
    with pytest.raises(ValueError, match="pass horizon="):
        GoalModelEnv(linear_ensemble(), D, D, SPEC, cost=LastStateMSECost())
    # the VAE latent distance compares two observations: an achieved-goal goal does not fit
    vae_cost = VAELatentDistance(StateVAE(4, 2, num_cells=(8,)))
    with pytest.raises(ValueError, match="goal observation"):
        vae_cost(torch.zeros(3, 5, 4), torch.zeros(3, 2))
    with pytest.raises(TypeError, match="no distance"):
        LearnedDistanceCost(object())
    oracle = SimulatorModel("FetchReach-v4")
    with pytest.raises(RuntimeError, match="set_reference_state"):
        oracle(torch.zeros(1, 10), torch.zeros(1, 2, 4))


# ---------------------------------------------------------------- one real env
REAL = "PointMaze_UMaze-v3"
OBS, GOAL_DIM = 4, 2


def _real_models():
    return {
        "residual_predictor": ResidualStatePredictor(OBS, A, num_cells=(16,)),
        "dynamics_ensemble": DynamicsEnsemble(OBS, A, num_members=3, num_cells=(16,)),
        "simulator": SimulatorModel(REAL),
    }


def _real_costs():
    loss = GCDistanceLoss(
        make_gc_actor(GCStateActor(OBS, GOAL_DIM, A, num_cells=(16,), batch_norm=False)),
        make_gc_qvalue(GCStateQValue(OBS, GOAL_DIM, A, num_cells=(16,))),
        num_random_actions=2,
    )
    return {
        "learned_distance": LearnedDistanceCost(loss),
        "goal_value": GoalValueCost(GoalValueNet(OBS, GOAL_DIM, num_cells=(16,))),
        "state_mse": LastStateMSECost(goal_indices=[0, 1]),
        "goal_reward": RewardSumCost(
            AchievedGoalThresholdReward(goal_indices=[0, 1], threshold=0.45)
        ),  # fmt: skip
    }


@pytest.fixture(scope="module")
def real_env():
    from torchrl_goalplan.envs import make_env

    env = make_env(REAL, seed=0, max_episode_steps=3)
    yield env
    env.close()


def _check_in_spec(env, td, combination):
    action = td["action"]
    assert action.shape == (3, A), combination
    assert torch.isfinite(action).all(), combination
    assert all(env.action_spec.is_in(a) for a in action), combination


@pytest.mark.parametrize("planner_name", ["cem", "goplan"])
def test_every_model_and_cost_plans_on_a_real_env(real_env, planner_name):
    models, costs = _real_models(), _real_costs()
    for model_name, model in models.items():
        for cost_name, cost in costs.items():
            if planner_name == "cem":
                planner = GoalConditionedCEMPlanner(
                    model, cost, env=real_env, num_candidates=12, num_iterations=2,
                    num_elites=3, horizon=3, replan_every=1, init_std=0.5,
                )  # fmt: skip
            else:
                planner = GOPlanPlanner(
                    lambda s, g: torch.rand(s.shape[0], A) * 2 - 1, model, cost=cost,
                    action_spec=real_env.action_spec, num_candidates=6, num_copies=2, horizon=2,
                )  # fmt: skip
            with torch.no_grad():
                td = real_env.rollout(3, planner)
            _check_in_spec(real_env, td, (model_name, cost_name))
    assert models["simulator"].env is not None


def test_tap_with_every_cost_plans_on_a_real_env(real_env):
    vqvae = TrajectoryVQVAE(OBS + GOAL_DIM, A, horizon=4, latent_step=2, num_codes=4,
                            code_dim=4, embed_dim=8, num_layers=1, num_heads=2).eval()  # fmt: skip
    prior = LatentPrior(OBS + GOAL_DIM, 4, max_codes=2, embed_dim=8, num_layers=1,
                        num_heads=2).eval()  # fmt: skip
    for cost_name, cost in _real_costs().items():
        planner = LatentBeamPlanner(vqvae, prior, horizon=4, beam_width=3, expansion=2,
                                    cost=cost, goal_key="desired_goal",
                                    action_spec=real_env.action_spec)  # fmt: skip
        with torch.no_grad():
            td = real_env.rollout(3, planner)
        _check_in_spec(real_env, td, cost_name)


def test_oracle_simulator_model_predicts_the_real_env():
    from torchrl_goalplan.envs import make_env

    env = make_env(REAL, seed=3)
    td = env.reset()
    actions = torch.rand(5, A) * 2 - 1
    real = []
    for a in actions:
        td["action"] = a
        td = env.step(td)
        real.append(td["next", "observation"])
        td = td["next"]
    oracle = SimulatorModel(REAL)
    first = make_env(REAL, seed=3).reset()["observation"]  # the same start state
    pred = oracle(first[None], actions[None])[0]
    torch.testing.assert_close(pred, torch.stack(real), atol=1e-5, rtol=0)
    # its one-step form is the first step of the rollout
    torch.testing.assert_close(oracle.step(first[None], actions[:1]), pred[:1])
    env.close()
