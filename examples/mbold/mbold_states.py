"""MBOLD on Meta-World states, composed by hand from the package's parts, top to bottom.

Tian et al., "Model-Based Visual Planning with Self-Supervised Functional Distances", ICLR 2021
(arXiv 2012.15373), on flat states. This script is for reading: it shows which components make
MBOLD and how they fit, with no config system, checkpoints or result tables. The trainer with
all of that is ``torchrl-goalplan train mbold`` (``torchrl_goalplan/recipes/mbold.py``, the same
algorithm with fused update steps); ``docs/mbold.md`` has its measured results.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python examples/mbold/mbold_states.py --steps 3000
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch  # import torch before MuJoCo creates a GL context
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import SerialEnv
from torchrl.objectives import SoftUpdate

from torchrl_goalplan.data import (
    ExactMatchSuccess,
    FutureGeometricGoals,
    GoalRelabelReplayBuffer,
    ProprioNeighborGoals,
    collect_dataset,
    load_lerobot_dataset,
)
from torchrl_goalplan.envs import generate_test_goals, get_task, make_env
from torchrl_goalplan.modules import GCStateActor, GCStateQValue, make_gc_actor, make_gc_qvalue
from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.planners import MBOLD_INIT_STD, CallableCost, GoalConditionedCEMPlanner
from torchrl_goalplan.recipes.mbold import StandardizedInputs, achieved_slice
from torchrl_goalplan.training import progress_bar  # tqdm, throttled when not a terminal

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--task", default="reach-v3")
parser.add_argument("--episodes", type=int, default=200, help="random episodes (MBOLD: 10,000)")
parser.add_argument("--steps", type=int, default=3000, help="updates of distance and predictor")
parser.add_argument("--goals", type=int, default=20, help="held-out test goals")
parser.add_argument("--root", default="outputs/examples/mbold_states")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
torch.manual_seed(args.seed)
torch.set_num_threads(1)
HORIZON, EPISODE_STEPS = 13, 30  # MBOLD: plans of 13 actions, 30-step episodes
spec = get_task(args.task)

# 1. Data: random correlated-noise episodes (MBOLD's protocol), written by lerobot, read back.
root = Path(args.root) / f"data_{args.task}_{args.episodes}_s{args.seed}"
if not root.exists():
    collect_dataset(
        args.task, "correlated_noise", root=root, num_episodes=args.episodes,
        episode_steps=EPISODE_STEPS, seed=args.seed,
    )  # fmt: skip
data = load_lerobot_dataset(root)

# 2. Goals: half future states of the same episode (geometric offset, p = 0.3), half
#    proprio nearest-neighbour negatives; reward 1 when the next state is the goal.
distance_rb = GoalRelabelReplayBuffer(
    {FutureGeometricGoals(0.3): 0.5, ProprioNeighborGoals(1): 0.5},
    success_fn=ExactMatchSuccess(),
    terminate_on_success=True,
    storage=LazyTensorStorage(data.shape[0]),
    batch_size=64,
)
distance_rb.extend(data)
# windows of HORIZON + 1 steps for the multi-step predictor loss, with TorchRL's SliceSampler
window_rb = TensorDictReplayBuffer(
    storage=LazyTensorStorage(data.shape[0]),
    sampler=SliceSampler(slice_len=HORIZON + 1, traj_key="episode", strict_length=True),
    batch_size=64 * (HORIZON + 1),
)
window_rb.extend(data.select("observation", "action", "episode"))

# 3. The distance: TD3 twin critics + actor with Lagrangian CQL; inputs standardised, the goal
#    also given relative to the achieved goal inside the state.
obs, goal, sl = data["observation"], data["achieved_goal"], achieved_slice(args.task)
nets = [
    StandardizedInputs(
        cls(spec.obs_dim + spec.goal_dim, spec.goal_dim, spec.action_dim, num_cells=(256, 256)),
        obs,
        goal,
        relative=True,
        goal_slice=sl,
    )  # fmt: skip
    for cls in (GCStateActor, GCStateQValue)
]
distance = GCDistanceLoss(make_gc_actor(nets[0]), make_gc_qvalue(nets[1]), gamma=0.8, cql_tau=3.0)
target_update = SoftUpdate(distance, eps=0.995)
critic_opt = torch.optim.Adam(distance.qvalue_network_params.values(True, True), lr=3e-4)
actor_opt = torch.optim.Adam(distance.actor_network_params.values(True, True), lr=3e-4)
alpha_opt = torch.optim.Adam([distance.log_alpha], lr=1e-3)

# 4. The prediction model: a residual MLP, trained on its own HORIZON-step rollouts (Eq. 1).
half = spec.obs_dim // 2  # Meta-World states are [frame t, frame t - 1]
predictor = ResidualStatePredictor(
    spec.obs_dim,
    spec.action_dim,
    num_cells=(256, 256),
    difference_indices=(range(half), range(half, spec.obs_dim)),
)
predictor.fit_normalization(data["observation"], data["next", "observation"])
prediction = MultiStepPredictionLoss(
    predictor, horizon=HORIZON, error_scale=predictor.delta_norm.scale.clone()
)
predictor_opt = torch.optim.Adam(predictor.parameters(), lr=1e-3)

# 5. Training: one distance update and one predictor update per step.
for step in (bar := progress_bar(range(args.steps), desc="mbold")):
    out = distance(distance_rb.sample())
    loss = out["loss_qvalue"] + out["loss_cql"] + out["loss_alpha"] + out["loss_actor"]
    for opt in (critic_opt, actor_opt, alpha_opt):
        opt.zero_grad(set_to_none=True)
    loss.backward()
    for opt in (critic_opt, actor_opt, alpha_opt):
        opt.step()
    target_update.step()

    pout = prediction(window_rb.sample().reshape(-1, HORIZON + 1))
    predictor_opt.zero_grad(set_to_none=True)
    pout["loss_prediction"].backward()
    predictor_opt.step()
    if step % 500 == 0:  # the only host syncs: one every 500 steps
        bar.set_postfix(q=f"{out['loss_qvalue'].item():.3f}", pred=f"{pout['error_last']:.4f}")

# 6. Planning: CEM over the predictor's rollouts, each candidate scored by the learned distance
#    of its last predicted state to the goal (MBOLD's Eq. 3).
distance.eval()


def learned_distance(state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """The critics' steps-to-goal estimate, the CEM cost."""
    td = TensorDict(observation=state, desired_goal=goal, batch_size=state.shape[:1])
    return distance.distance(td)


goals = generate_test_goals(args.task, args.goals, seed=1234)  # held out from the data seed
num_envs = 10 if args.goals % 10 == 0 else 1
env = SerialEnv(
    num_envs,
    [
        lambda i=i: make_env(
            args.task,
            seed=args.seed + i,
            max_episode_steps=EPISODE_STEPS,
            test_goals=goals,
            test_goal_offset=i,
            test_goal_stride=num_envs,
        )  # fmt: skip
        for i in range(num_envs)
    ],
)
planner = GoalConditionedCEMPlanner(
    predictor,
    CallableCost(learned_distance),
    env=env,
    num_candidates=200,
    num_iterations=3,
    num_elites=10,
    horizon=HORIZON,
    replan_every=6,
    beta=0.5,
    init_std=MBOLD_INIT_STD,
)
successes = []
with torch.no_grad():
    for _ in range(args.goals // num_envs):  # every reset moves each env to its next test goal
        rollout = env.rollout(EPISODE_STEPS, planner, break_when_any_done=False)
        final = rollout["next", "achieved_goal"][:, -1] - rollout["desired_goal"][:, -1]
        successes.append(final.norm(dim=-1) <= spec.success_threshold)  # at the last step
success = torch.cat(successes).float()
print(f"CEM + learned distance, {args.task}: {int(success.sum())}/{args.goals} goals reached")
