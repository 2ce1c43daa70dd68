"""TAP on Hopper, composed by hand from the package's parts, top to bottom.

Jiang et al., "Efficient Planning in a Compact Latent Action Space" (TAP), ICLR 2023
(arXiv 2208.10291). This script is for reading: a state-conditioned VQ-VAE turns 24-step chunks
of ``(s, a, r, R)`` into discrete codes, a transformer prior models the codes, and beam search
in code space picks the plan with the best predicted return, penalising unlikely codes. No
config system, checkpoints or result tables: the trainer with those (and the ablations and a BC
baseline) is ``torchrl-goalplan train tap`` (``torchrl_goalplan/recipes/tap.py``);
``docs/tap.md`` has measured results. The sizes are the quick preset's, not the paper's.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python examples/tap/tap_hopper.py
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import torch

from torchrl_goalplan.data import load_lerobot_dataset
from torchrl_goalplan.data.collection.reward_tasks import make_reward_env
from torchrl_goalplan.modules.latent_prior import LatentPrior
from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
from torchrl_goalplan.objectives.latent_prior import LatentPriorLoss
from torchrl_goalplan.objectives.vqvae import TrajectoryVQVAELoss
from torchrl_goalplan.planners.latent_beam import LatentBeamPlanner
from torchrl_goalplan.recipes.tap import (
    ChunkSampler,
    NormalizedPlanner,
    add_return_tokens,
    return_score,
    rollout_returns,
    transformer_adamw,
)
from torchrl_goalplan.training import progress_bar  # tqdm, throttled when not a terminal

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--sac-steps", type=int, default=3000, help="SAC steps whose replay is data")
parser.add_argument("--random-episodes", type=int, default=20)
parser.add_argument("--vqvae-steps", type=int, default=400)
parser.add_argument("--prior-steps", type=int, default=300)
parser.add_argument("--episodes", type=int, default=4, help="evaluation episodes")
parser.add_argument("--max-steps", type=int, default=150, help="evaluation episode cap")
parser.add_argument("--root", default="outputs/examples/tap_hopper")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
torch.manual_seed(args.seed)
torch.set_num_threads(1)
torch.set_flush_denormal(True)  # the transformers' tiny activations are ~10x slower otherwise
TASK, DISCOUNT, HORIZON = "Hopper-v5", 0.99, 24

# 1. Mixed-quality data: the replay of a short TorchRL SAC run plus random episodes, written
#    as a LeRobot dataset (in a subprocess: torch runs slower in a process that ran MuJoCo's
#    SAC training, see docs/tap.md).
root = Path(args.root) / f"data_sac{args.sac_steps}_random{args.random_episodes}_s{args.seed}"
if not root.exists():
    subprocess.run(
        [sys.executable, "-m", "torchrl_goalplan.cli", "reward-data", "--env", TASK, "--root",
         str(root), "--sac-steps", str(args.sac_steps), "--init-random-steps",
         str(min(1000, args.sac_steps)), "--random-episodes", str(args.random_episodes),
         "--seed", str(args.seed)],
        check=True,
    )  # fmt: skip
data = load_lerobot_dataset(root)

# 2. Tokens: reward with the termination penalty -100 and discounted returns-to-go, all
#    standardised; chunks of HORIZON steps (past a terminal step: absorbing padding).
add_return_tokens(data, DISCOUNT, termination_penalty=-100.0)
stats = {}
for key, value in (("obs", data["observation"]), ("act", data["action"]),
                   ("rew", data["reward_tok"]), ("rtg", data["return_to_go"])):  # fmt: skip
    stats[f"{key}_mean"], stats[f"{key}_std"] = value.mean(0), value.std(0).clamp_min(1e-6)
chunks = ChunkSampler(data, HORIZON, stats)
obs_dim, act_dim = data["observation"].shape[-1], data["action"].shape[-1]

# 3. The VQ-VAE (one code per 3 steps: 8 codes per chunk) and the prior over its codes.
size = dict(embed_dim=32, num_layers=2, num_heads=2)
vqvae = TrajectoryVQVAE(
    obs_dim, act_dim, horizon=HORIZON, latent_step=3, num_codes=64, code_dim=32, **size
)
prior = LatentPrior(obs_dim, 64, max_codes=vqvae.num_latents, **size)


def train(model, loss_fn, steps: int, desc: str) -> None:
    """AdamW (decay on weight matrices only) with gradient clipping at 1, as TAP's code."""
    opt = transformer_adamw(model, lr=1e-3, weight_decay=0.1)
    model.train()
    for _ in progress_bar(range(steps), desc=desc):
        loss = loss_fn(chunks.sample(64))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    model.eval()


def vqvae_objective(batch):
    """Reconstruction of every token (actions weighted 5) plus the commitment term."""
    out = vq_loss(batch)
    recon = sum(v for k, v in out.items() if k.startswith("loss_reconstruction"))
    return recon + out["loss_commitment"]


vq_loss = TrajectoryVQVAELoss(vqvae, action_weight=5.0)
train(vqvae, vqvae_objective, args.vqvae_steps, "vq-vae")
prior_loss = LatentPriorLoss(prior, vqvae)  # cross-entropy on the frozen VQ-VAE's codes
train(prior, lambda b: prior_loss(b)["loss_prior"], args.prior_steps, "prior")

# 4. Planning: beam search over codes (beam 16 x expansion 4, 15 steps), scored by the decoded
#    discounted rewards plus the last return-to-go; codes with prior probability under 0.05
#    are penalised by 500. The first planned action is executed, then the planner replans.
planner = LatentBeamPlanner(
    vqvae, prior, horizon=15, beam_width=16, expansion=4, discount=DISCOUNT,
    prob_threshold=0.05, prob_weight=500.0, score_fn=return_score(DISCOUNT, stats),
)  # fmt: skip
env = make_reward_env(TASK)
low, high = env.action_spec.space.low, env.action_spec.space.high
env.close()
policy = NormalizedPlanner(planner, stats, low, high)  # raw observations in, raw actions out
result = rollout_returns(policy, TASK, args.episodes, args.max_steps, seed=1000)
returns = torch.tensor(result["returns"])
print(f"TAP on {TASK}: return {returns.mean():.1f} +- {returns.std():.1f} over {args.episodes}")
