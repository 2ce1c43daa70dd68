"""GOPlan on FetchReach, composed by hand from the package's parts, top to bottom.

Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with Learned
Models", 2023 (arXiv 2310.20025). This script is for reading: pretraining (dynamics ensemble,
advantage-weighted CGAN prior, goal value), then rounds of reanalysis (imagined trajectories
that reach relabelled goals, cut where the ensemble disagrees) and finetuning on them, then the
prior and the planner on held-out goals. No config system, checkpoints or result tables: the
trainer with all of that (and the GCSL / WGCSL baselines) is ``torchrl-goalplan train goplan``
(``torchrl_goalplan/recipes/goplan.py``); ``docs/goplan_example.md`` has measured results.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python examples/goplan/goplan_fetch.py
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import torch  # import torch before MuJoCo creates a GL context
from torchrl.data import LazyTensorStorage
from torchrl.envs import SerialEnv
from torchrl.objectives import SoftUpdate

from torchrl_goalplan.data import (
    FutureUniformGoals,
    GoalRelabelReplayBuffer,
    ThresholdSuccess,
    collect_dataset,
    load_lerobot_dataset,
)
from torchrl_goalplan.envs import generate_test_goals, get_task, make_env
from torchrl_goalplan.modules.cgan import CGANDiscriminator, CGANGenerator
from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble
from torchrl_goalplan.modules.goal_value import GoalValue
from torchrl_goalplan.objectives.awcgan import AdvantageWeightedCGANLoss
from torchrl_goalplan.objectives.dynamics import DynamicsEnsembleLoss
from torchrl_goalplan.objectives.goal_value import GoalValueLoss
from torchrl_goalplan.planners.goplan import AchievedGoalThresholdReward, GOPlanPlanner
from torchrl_goalplan.reanalysis import GOPlanReanalysis, make_reanalysis_buffer
from torchrl_goalplan.recipes.goplan import achieved_goal_slice
from torchrl_goalplan.training import progress_bar  # tqdm, throttled when not a terminal

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--episodes", type=int, default=200, help="scripted-expert episodes")
parser.add_argument("--pretrain-steps", type=int, default=6000, help="paper: 500k")
parser.add_argument("--rounds", type=int, default=5, help="reanalysis + finetuning rounds")
parser.add_argument("--reanalysed", type=int, default=100, help="intra and inter, per round")
parser.add_argument("--finetune-steps", type=int, default=400, help="per round")
parser.add_argument("--goals", type=int, default=10, help="held-out test goals")
parser.add_argument("--root", default="outputs/examples/goplan_fetch")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
torch.manual_seed(args.seed)
torch.set_num_threads(1)
TASK, T = "FetchReach-v4", 50
spec = get_task(TASK)

# 1. Data: a noisy scripted expert that takes a uniformly random action half of the time.
root = Path(args.root) / f"data_{args.episodes}_s{args.seed}"
if not root.exists():
    collect_dataset(
        TASK, "scripted", root=root, num_episodes=args.episodes, episode_steps=T,
        seed=args.seed, policy_kwargs={"std": 0.2, "epsilon": 0.5},
    )  # fmt: skip
data = load_lerobot_dataset(root)
obs, ag = data["observation"], data["achieved_goal"]
obs_dim, goal_dim, act_dim = obs.shape[-1], ag.shape[-1], data["action"].shape[-1]
goal_indices = achieved_goal_slice(obs, ag)  # where the gripper position sits in the state

# 2. Relabelled batches: goals are achieved goals of the same episode's future (uniform).
rb = GoalRelabelReplayBuffer(
    {FutureUniformGoals(): 1.0},
    success_fn=ThresholdSuccess(spec.success_threshold),
    storage=LazyTensorStorage(data.shape[0]),
    batch_size=256,
)
rb.extend(data)

# 3. Networks (the quick preset's widths; the paper's are 512) and their losses.
generator = CGANGenerator(obs_dim, goal_dim, act_dim, noise_dim=16, num_cells=(128, 128))
discriminator = CGANDiscriminator(obs_dim, goal_dim, act_dim, num_cells=(128, 128))
value = GoalValue(obs_dim, goal_dim, num_cells=(128, 128))
dynamics = DynamicsEnsemble(obs_dim, act_dim, num_members=5, num_cells=(128, 128))
for net in (generator, discriminator, value):
    net.fit_normalization(obs, ag)
dynamics.fit_normalization(obs, data["next", "observation"])
value_loss = GoalValueLoss(value, gamma=0.98)
target_update = SoftUpdate(value_loss, tau=0.005)
prior_loss = AdvantageWeightedCGANLoss(generator, discriminator, value, beta=60.0, gamma=0.98)
dynamics_loss = DynamicsEnsembleLoss(dynamics)
opt = {
    "g": torch.optim.Adam(generator.parameters(), lr=1e-4),
    "d": torch.optim.Adam(discriminator.parameters(), lr=1e-4),
    "v": torch.optim.Adam(value.parameters(), lr=1e-3),
    "dyn": torch.optim.Adam(dynamics.parameters(), lr=1e-3),
}


def step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One gradient step of ``loss``."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def train_gan(loss_module: AdvantageWeightedCGANLoss, gen_opt, batch, k: int) -> torch.Tensor:
    """One value, discriminator and generator update (the order of GOPlan's code)."""
    step(opt["v"], value_loss(batch)["loss_value"])
    step(opt["d"], loss_module.discriminator_loss(batch)[0])
    loss_g, _ = loss_module.generator_loss(batch)  # with the updated discriminator
    step(gen_opt, loss_g)
    if k % 2 == 0:
        target_update.step()
    return loss_g


# 4. Pretraining: dynamics, then the advantage-weighted prior and V on the same batch.
for k in progress_bar(range(args.pretrain_steps), desc="pretrain"):
    batch = rb.sample()
    step(opt["dyn"], dynamics_loss(batch)["loss_dynamics"])
    train_gan(prior_loss, opt["g"], batch, k)

# 5. Reanalysis + finetuning: a copy of the prior plans through the ensemble from dataset
#    states toward relabelled goals (intra- and inter-trajectory); imagined steps whose ensemble
#    disagreement exceeds 0.1 are cut; the copy is finetuned on what was kept.
reward = AchievedGoalThresholdReward(goal_indices, spec.success_threshold)
action_spec = make_env(TASK).action_spec
policy = copy.deepcopy(generator)
opt["policy"] = torch.optim.Adam(policy.parameters(), lr=1e-4)
opt["policy"].load_state_dict(opt["g"].state_dict())
finetune_loss = AdvantageWeightedCGANLoss(policy, discriminator, value, beta=60.0, gamma=0.98)


def planner(proposal: torch.nn.Module) -> GOPlanPlanner:
    """Proposals of ``proposal`` rolled through the ensemble, the best first action taken."""
    return GOPlanPlanner(
        proposal, dynamics, reward, action_spec=action_spec,
        num_candidates=10, num_copies=5, horizon=10, kappa=2.0,
    )  # fmt: skip


buffer = make_reanalysis_buffer(2_000_000, batch_size=256)
reanalysis = GOPlanReanalysis(
    planner(policy), dynamics, reward, uncertainty_fn=dynamics.disagreement,
    uncertainty_threshold=0.1, buffer=buffer,
)  # fmt: skip
trajectories = data.reshape(-1, T)
for _ in progress_bar(range(args.rounds), desc="finetune rounds"):
    policy.eval()
    dynamics.eval()
    with torch.no_grad():
        reanalysis.reanalyse(trajectories, args.reanalysed, args.reanalysed)
    policy.train()
    for k in range(args.finetune_steps):
        train_gan(finetune_loss, opt["policy"], buffer.sample(), k)

# 6. Evaluation on held-out goals: the prior alone (z = 0) and GOPlan's planner.
goals = generate_test_goals(TASK, args.goals, seed=1000)
n_env = 5 if args.goals % 5 == 0 else 1
env = SerialEnv(
    n_env,
    [
        lambda i=i: make_env(
            TASK,
            seed=args.seed + i,
            max_episode_steps=T,
            test_goals=goals,
            test_goal_offset=i,
            test_goal_stride=n_env,
        )  # fmt: skip
        for i in range(n_env)
    ],
)
generator.eval()
generator.deterministic = True
policy.eval()
policy.deterministic = False  # the planner samples proposals
for name, actor in (("prior (z = 0)", generator), ("GOPlan planner", planner(policy))):
    torch.manual_seed(args.seed)
    returns = []
    with torch.no_grad():
        for _ in range(args.goals // n_env):  # each reset moves every env to its next goal
            returns.append(env.rollout(T, actor, break_when_any_done=False)["next", "reward"])
    ret = torch.cat(returns).sum((1, 2))
    print(f"{name}: mean return {ret.mean():.2f} over {args.goals} goals (max {T})")
