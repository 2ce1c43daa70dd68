"""Which proposal policy should GOPlan plan with? The prior variants of the paper's table 2.

Wang et al., "GOPlan", 2023 (arXiv 2310.20025), table 2. Starts from a finished
``torchrl-goalplan train goplan`` run: its advantage-weighted CGAN prior (ACGAN), dynamics
ensemble, value ``V(s, g)``, relabelling buffer and test goals come from the run's checkpoint
(:func:`torchrl_goalplan.recipes.load_run`). On the same relabelled batches it trains

* **CGAN**: the same conditional GAN without advantage weights (``beta = 0``, ``w = 1``);
* **Gaussian** / **weighted Gaussian**: ``N(mu(s, g), sigma(s, g))`` by maximum likelihood,
  without and with GOPlan's weight ``clamp(exp(beta A), 0, M)``;
* **CVAE** / **weighted CVAE**: a conditional VAE policy (negative ELBO), without and with it;

then evaluates each alone (CGANs and CVAEs with ``z = 0``, Gaussians with their mean) and as the
proposal of the run's planner (no finetuning: this isolates the proposal). Writes
``<run_dir>/ablation_proposals.md``::

    torchrl-goalplan train goplan --preset quick --run-dir outputs/goplan_quick
    python examples/goplan/ablate_proposals.py outputs/goplan_quick
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch  # import torch before MuJoCo creates a GL context

from torchrl_goalplan.modules.cgan import CGANDiscriminator, CGANGenerator
from torchrl_goalplan.modules.gc_actor import GCCVAEActor, GCGaussianActor
from torchrl_goalplan.objectives.awcgan import AdvantageWeightedCGANLoss
from torchrl_goalplan.objectives.gcsl import GCSLLoss
from torchrl_goalplan.recipes import load_run
from torchrl_goalplan.recipes.evaluation import evaluate_on_goals, run_test_goals, success_row
from torchrl_goalplan.training import atomic_write_text, progress_bar

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("run_dir", type=Path, help="a finished run of `torchrl-goalplan train goplan`")
parser.add_argument("--gan-steps", type=int, default=None, help="default: the run's pretrain_steps")
parser.add_argument("--mle-steps", type=int, default=None, help="Gaussians, CVAEs (bc_steps)")
args = parser.parse_args()
recipe = load_run(args.run_dir)  # config, data, networks and RNGs as the run left them
cfg, rb = recipe.cfg, recipe.rb
data = recipe.trajectories.reshape(-1)  # the run's dataset, [episodes * T]
obs, ag = data["observation"], data["achieved_goal"]  # for the input normalisation
obs_dim, goal_dim, act_dim = obs.shape[-1], ag.shape[-1], data["action"].shape[-1]
cells = (cfg.gan_cells,) * 2
recipe.value.eval()  # V as pretrained (and finetuned): the weights of the weighted variants


def fit(loss_terms, optimizers, steps: int, desc: str) -> None:
    """``steps`` updates, each loss term with its optimiser, on the run's relabelled batches."""
    for _ in progress_bar(range(steps), desc=desc):
        batch = rb.sample()
        for loss_fn, opt in zip(loss_terms, optimizers, strict=True):
            loss = loss_fn(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()


# CGAN without advantage weights: discriminator, then generator, as in pretraining.
cgan = CGANGenerator(obs_dim, goal_dim, act_dim, noise_dim=cfg.noise_dim, num_cells=cells)
disc = CGANDiscriminator(obs_dim, goal_dim, act_dim, num_cells=cells)
for net in (cgan, disc):
    net.fit_normalization(obs, ag)
cgan_loss = AdvantageWeightedCGANLoss(cgan, disc, recipe.value, beta=0.0, gamma=cfg.gamma)
fit(
    [lambda b: cgan_loss.discriminator_loss(b)[0], lambda b: cgan_loss.generator_loss(b)[0]],
    [torch.optim.Adam(disc.parameters(), cfg.discriminator_lr),
     torch.optim.Adam(cgan.parameters(), cfg.generator_lr)],
    cfg.pretrain_steps if args.gan_steps is None else args.gan_steps,
    "CGAN (w = 1)",
)  # fmt: skip

# Gaussians and CVAEs by likelihood, GOPlan's weight on the weighted ones.
proposals = {"ACGAN (GOPlan prior)": recipe.generator, "CGAN": cgan}
for name, weighted in (
    ("Gaussian", False), ("weighted Gaussian", True), ("CVAE", False), ("weighted CVAE", True),
):  # fmt: skip
    cvae = name.endswith("CVAE")
    actor = (GCCVAEActor if cvae else GCGaussianActor)(obs_dim, goal_dim, act_dim, num_cells=cells)
    actor.fit_normalization(obs, ag)
    loss = GCSLLoss(
        actor, recipe.value if weighted else None, likelihood="elbo" if cvae else "log_prob",
        advantage_weighting=weighted, beta=cfg.beta, max_weight=cfg.max_weight, gamma=cfg.gamma,
    )  # fmt: skip
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.bc_lr)
    mle_steps = cfg.bc_steps if args.mle_steps is None else args.mle_steps
    fit([lambda b, loss=loss: loss(b)["loss_actor"]], [opt], mle_steps, name)
    proposals[name] = actor

# Each proposal alone (deterministic) and as the planner's proposal (stochastic), same goals.
goals = run_test_goals(recipe.run_dir, cfg.task, cfg.num_goals, cfg.goal_seed)
recipe.dynamics.eval()
rows = []
for name, policy in proposals.items():
    policy.eval()
    for mode in ("alone", "planner"):
        policy.deterministic = mode == "alone"
        actor = policy if mode == "alone" else recipe.make_planner(policy)
        torch.manual_seed(cfg.seed)
        with torch.no_grad():
            result = evaluate_on_goals(
                cfg.task, goals, actor, num_envs=cfg.eval_envs, steps=cfg.episode_steps,
                seed=cfg.seed,
            )  # fmt: skip
        rows.append(success_row(f"{name}, {mode}", result))
table = recipe.results_table(rows)
atomic_write_text(table + "\n", recipe.run_dir / "ablation_proposals.md")
atomic_write_text(json.dumps(rows, indent=2) + "\n", recipe.run_dir / "ablation_proposals.json")
print(table)
