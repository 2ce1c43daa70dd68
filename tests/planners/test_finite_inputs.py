"""Every planner refuses NaN / inf observations and goals instead of planning from them."""

import pytest
import torch
from torchrl.data import Bounded

from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble
from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.modules.latent_prior import LatentPrior
from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
from torchrl_goalplan.planners.goplan import AchievedGoalThresholdReward, GOPlanPlanner
from torchrl_goalplan.planners.latent_beam import LatentBeamPlanner

BAD = [float("nan"), float("inf"), -float("inf")]


def goplan():
    policy = GCActor(4, 2, 2, num_cells=(8,))
    ensemble = DynamicsEnsemble(4, 2, num_members=2, num_cells=(8,))
    planner = GOPlanPlanner(
        policy,
        ensemble.predict_sampled,
        AchievedGoalThresholdReward(goal_indices=slice(0, 2), threshold=0.05),
        action_spec=Bounded(-1.0, 1.0, shape=(2,)),
        num_candidates=4,
        num_copies=2,
        horizon=3,
    )
    return planner, 4, 2


@pytest.mark.parametrize("name", ["cem", "goplan"])
@pytest.mark.parametrize("bad", BAD)
@pytest.mark.parametrize("where", ["goal", "observation"])
def test_planner_refuses_non_finite_inputs(name, bad, where, tiny_cem):
    planner, obs_dim, goal_dim = (tiny_cem(), 2, 2) if name == "cem" else goplan()
    obs, goal = torch.zeros(3, obs_dim), torch.zeros(3, goal_dim)
    (goal if where == "goal" else obs)[1, 0] = bad
    with pytest.raises(ValueError, match=rf"the {where} holds NaN or inf values \(first in row 1"):
        planner.plan(obs, goal)
    (goal if where == "goal" else obs)[1, 0] = 0.0
    planner.plan(obs, goal)  # finite inputs plan as before


def test_latent_beam_refuses_a_nan_goal():
    obs_dim, act_dim, goal_dim = 3, 2, 2
    cond = obs_dim + goal_dim  # goal-conditioned mode: the models read [s, g]
    vqvae = TrajectoryVQVAE(
        cond, act_dim, horizon=6, num_codes=8, code_dim=4, embed_dim=16, num_layers=1, num_heads=2
    ).eval()
    prior = LatentPrior(cond, 8, max_codes=2, embed_dim=16, num_layers=1, num_heads=2).eval()
    planner = LatentBeamPlanner(vqvae, prior, horizon=6, beam_width=2, expansion=2)
    goal = torch.zeros(1, goal_dim)
    goal[0, 1] = float("nan")
    with pytest.raises(ValueError, match="the goal holds NaN or inf values"):
        planner.plan(torch.zeros(1, obs_dim), goal)
