"""Ablation of GOPlan's proposal policy for planning (the prior variants of the paper's table 2).

Starts from a finished ``examples/goplan/train.py`` run (its config, dataset, checkpoint and
test goals): the pretrained advantage-weighted CGAN (ACGAN) prior, the dynamics ensemble and
the value ``V(s, g)`` are loaded; then, on the same relabelled batches, it trains

* **CGAN**: the same conditional GAN without advantage weights (``beta = 0``, ``w = 1``);
* **Gaussian**: ``N(mu(s, g), sigma(s, g))`` by maximum likelihood (GCSL with log-probs);
* **weighted Gaussian**: the same with GOPlan's weight ``clamp(exp(beta A), 0, M)``;
* **CVAE** and **weighted CVAE**: a conditional VAE policy (``GCCVAEActor``, negative ELBO),
  without and with the same weight;

for ``cfg.pretrain_steps`` (the GAN) or ``cfg.bc_steps`` (the Gaussians and CVAEs) steps (or
``--gan-steps`` / ``--gaussian-steps``), and evaluates each one alone (CGANs and CVAEs with
``z = 0``, Gaussians with their mean) and as the proposal of the same
planner (C, copies, K, kappa of the run) on the run's test goals. No finetuning/reanalysis: this
isolates the proposal. Results: ``<run_dir>/ablation_proposals.md`` (and ``.json``)::

    python examples/goplan/ablate_proposals.py --run-dir outputs/goplan_reach_q_s0
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

import torch  # before MuJoCo
from torchrl.data import LazyTensorStorage

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train import Config, achieved_goal_slice, evaluate_policy, update  # noqa: E402

from torchrl_goalplan.data import (  # noqa: E402
    FutureUniformGoals,
    GoalRelabelReplayBuffer,
    ThresholdSuccess,
    load_lerobot_dataset,
)
from torchrl_goalplan.envs import get_task, load_test_goals, make_env  # noqa: E402
from torchrl_goalplan.modules.cgan import CGANDiscriminator, CGANGenerator  # noqa: E402
from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble  # noqa: E402
from torchrl_goalplan.modules.gc_actor import GCCVAEActor, GCGaussianActor  # noqa: E402
from torchrl_goalplan.modules.goal_value import GoalValue  # noqa: E402
from torchrl_goalplan.objectives.awcgan import AdvantageWeightedCGANLoss  # noqa: E402
from torchrl_goalplan.objectives.gcsl import GCSLLoss  # noqa: E402
from torchrl_goalplan.objectives.goal_value import GoalValueLoss  # noqa: E402
from torchrl_goalplan.planners.goplan import (  # noqa: E402
    AchievedGoalThresholdReward,
    GOPlanPlanner,
)
from torchrl_goalplan.training import (  # noqa: E402
    atomic_write_text,
    mean_confidence_interval,
    progress_bar,
    seed_everything,
)


def main(argv: list[str] | None = None) -> dict:
    """Train the proposal variants and evaluate them alone and inside the planner."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gan-steps", type=int, default=None, help="default: pretrain_steps")
    parser.add_argument(
        "--gaussian-steps",
        type=int,
        default=None,
        help="steps of the Gaussians and CVAEs (default: bc_steps)",
    )
    args = parser.parse_args(argv)
    run_dir = args.run_dir
    cfg = Config(**json.loads((run_dir / "config.json").read_text()))
    torch.set_num_threads(cfg.threads)
    seed_everything(args.seed)
    ckpt = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    task = get_task(cfg.env_name)
    data = load_lerobot_dataset(Path(cfg.dataset_root or run_dir / "dataset"))
    obs_dim, goal_dim = data["observation"].shape[-1], data["achieved_goal"].shape[-1]
    act_dim = data["action"].shape[-1]
    rb = GoalRelabelReplayBuffer(
        {FutureUniformGoals(): 1.0},
        success_fn=ThresholdSuccess(task.success_threshold),
        storage=LazyTensorStorage(data.shape[0]),
        batch_size=cfg.batch_size,
    )
    rb.extend(data)
    gan_cells = (cfg.gan_cells,) * 2

    def new_gan() -> tuple[CGANGenerator, CGANDiscriminator]:
        g = CGANGenerator(obs_dim, goal_dim, act_dim, noise_dim=cfg.noise_dim, num_cells=gan_cells)
        d = CGANDiscriminator(obs_dim, goal_dim, act_dim, num_cells=gan_cells)
        for net in (g, d):
            net.fit_normalization(data["observation"], data["achieved_goal"])
        return g, d

    acgan, _ = new_gan()
    acgan.load_state_dict(ckpt["models"]["generator"])
    dynamics = DynamicsEnsemble(
        obs_dim, act_dim, num_members=cfg.dyn_members, num_cells=(cfg.dyn_cells,) * 2
    )
    dynamics.load_state_dict(ckpt["models"]["dynamics"])
    value = GoalValue(obs_dim, goal_dim, num_cells=(cfg.value_cells,) * 2)
    value_loss = GoalValueLoss(value, gamma=cfg.gamma)
    value_loss.load_state_dict(ckpt["models"]["value_loss"])  # V as pretrained (and finetuned)
    value.eval()

    # ---- CGAN without weights (beta = 0)
    cgan, disc = new_gan()
    cgan_loss = AdvantageWeightedCGANLoss(cgan, disc, value, beta=0.0, gamma=cfg.gamma)
    opt_g = torch.optim.Adam(cgan.parameters(), lr=cfg.lr_generator)
    opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.lr_discriminator)
    gan_steps = cfg.pretrain_steps if args.gan_steps is None else args.gan_steps
    gaussian_steps = cfg.bc_steps if args.gaussian_steps is None else args.gaussian_steps
    for _ in progress_bar(range(gan_steps), desc="CGAN (w = 1)"):
        batch = rb.sample()
        update(opt_d, cgan_loss.discriminator_loss(batch)[0])
        update(opt_g, cgan_loss.generator_loss(batch)[0])

    # ---- Gaussians and CVAEs (maximum likelihood / ELBO), GOPlan's weight for the weighted ones
    likelihood_priors = {}
    for name, weighted in (
        ("Gaussian", False),
        ("weighted Gaussian", True),
        ("CVAE", False),
        ("weighted CVAE", True),
    ):
        cvae = name.endswith("CVAE")
        actor = (GCCVAEActor if cvae else GCGaussianActor)(
            obs_dim, goal_dim, act_dim, num_cells=gan_cells
        )
        actor.fit_normalization(data["observation"], data["achieved_goal"])
        loss = GCSLLoss(
            actor,
            value if weighted else None,
            likelihood="elbo" if cvae else "log_prob",
            advantage_weighting=weighted,
            beta=cfg.beta,
            max_weight=cfg.max_weight,
            gamma=cfg.gamma,
        )
        opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr_bc)
        for _ in progress_bar(range(gaussian_steps), desc=name):
            update(opt, loss(rb.sample())["loss_actor"])
        likelihood_priors[name] = actor.eval()

    # ---- evaluation: each proposal alone and inside the planner
    test_goals = load_test_goals(run_dir / "test_goals.pt", task=cfg.env_name)
    probe = make_env(cfg.env_name)
    action_spec = probe.action_spec
    probe.close()
    goal_indices = achieved_goal_slice(data["observation"], data["achieved_goal"])
    reward_fn = AchievedGoalThresholdReward(goal_indices, task.success_threshold)
    dynamics.eval()
    proposals = {"ACGAN (GOPlan prior)": acgan.eval(), "CGAN": cgan.eval(), **likelihood_priors}
    results = {}
    for name, policy in proposals.items():
        t0 = time.perf_counter()
        policy.deterministic = True
        alone = evaluate_policy(cfg, test_goals, policy)
        policy.deterministic = False  # stochastic proposals for the planner
        planner = GOPlanPlanner(
            policy,
            dynamics,
            reward_fn,
            action_spec=action_spec,
            num_candidates=cfg.num_candidates,
            num_copies=cfg.num_copies,
            horizon=cfg.horizon,
            kappa=cfg.kappa,
        )
        planned = evaluate_policy(cfg, test_goals, planner)
        results[name] = {"alone": alone, "planner": planned}
        print(f"{name}: {time.perf_counter() - t0:.0f} s")
    lines = [
        f"Proposal ablation on {cfg.env_name} from {run_dir} ({cfg.num_test_goals} test goals, "
        f"planner C={cfg.num_candidates}, copies={cfg.num_copies}, K={cfg.horizon}, "
        f"kappa={cfg.kappa}; no finetuning)",
        "",
        "| proposal | policy alone: return [95% CI] | success | planner: return [95% CI] "
        "| success |",
        "|---|---|---|---|---|",
    ]
    for name, res in results.items():
        cells = []
        for part in ("alone", "planner"):
            m, lo, hi = mean_confidence_interval(res[part]["returns"])
            s = sum(res[part]["success"]) / len(res[part]["success"])
            cells += [f"{m:.2f} [{lo:.2f}, {hi:.2f}]", f"{s:.2f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    table = "\n".join(lines) + "\n"
    atomic_write_text(table, run_dir / "ablation_proposals.md")
    atomic_write_text(json.dumps(results), run_dir / "ablation_proposals.json")
    print(table)
    return results


if __name__ == "__main__":
    main()
