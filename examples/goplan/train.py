"""GOPlan on FetchReach-v4, end to end: data, pretraining, reanalysis + finetuning, evaluation.

GOPlan (Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with
Learned Models", TMLR 2024, https://arxiv.org/abs/2310.20025) in one script that reads top to
bottom:

1. collect (or load, if its folder exists) a LeRobot dataset of 50-step FetchReach episodes;
2. pretrain the dynamics ensemble, the goal value ``V(s, g)`` and the advantage-weighted CGAN
   prior on hindsight-relabelled batches (uniform future goals, probability 1, 0/1 rewards,
   discount 0.98), plus the GCSL and WGCSL baselines on the same relabelled batches;
3. finetune: rounds of intra/inter-trajectory reanalysis with the planner into the reanalysis
   buffer, then value / discriminator / generator steps on that buffer;
4. evaluate GCSL, WGCSL, the prior policy, the finetuned policy (GOPlan) and the planner with
   the finetuned policy as proposal (GOPlan2) on fixed test goals: average undiscounted 0/1
   return over 50-step episodes (max 50) and the final success rate, mean / std / 95% CI; the
   finetuned policy is also evaluated after every finetuning round (``learning_curve.png``).

Every stage checkpoints (models, optimisers, stage, step, RNG; temp file then rename) and a re-run
with the same ``--run-dir`` resumes from the latest checkpoint. ``--quick`` runs everything in a
few minutes on a CPU::

    MUJOCO_GL=egl python examples/goplan/train.py --quick --run-dir outputs/goplan_quick
"""

from __future__ import annotations

import os

# One thread for every OpenMP / BLAS pool (set before numpy and torch load them): with more, the
# pools' idle threads spin against torch's on a small shared CPU and the run slows down ~10x.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import copy
import csv
import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch  # import torch before MuJoCo creates a GL context
from torchrl.data import LazyTensorStorage
from torchrl.envs import SerialEnv
from torchrl.objectives import SoftUpdate
from torchrl.record.loggers import CSVLogger

from torchrl_goalplan.data import (
    FutureUniformGoals,
    GoalRelabelReplayBuffer,
    ThresholdSuccess,
    load_lerobot_dataset,
    read_sidecar,
)
from torchrl_goalplan.envs import (
    generate_test_goals,
    get_task,
    load_test_goals,
    make_env,
    save_test_goals,
)
from torchrl_goalplan.modules.cgan import CGANDiscriminator, CGANGenerator
from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble
from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.modules.goal_value import GoalValue
from torchrl_goalplan.objectives.awcgan import AdvantageWeightedCGANLoss
from torchrl_goalplan.objectives.dynamics import DynamicsEnsembleLoss
from torchrl_goalplan.objectives.gcsl import GCSLLoss, WGCSLLoss
from torchrl_goalplan.objectives.goal_value import GoalValueLoss
from torchrl_goalplan.planners.goplan import AchievedGoalThresholdReward, GOPlanPlanner
from torchrl_goalplan.reanalysis import GOPlanReanalysis, make_reanalysis_buffer
from torchrl_goalplan.recipes.goplan import achieved_goal_slice
from torchrl_goalplan.training import (
    atomic_save,
    atomic_write_text,
    mean_confidence_interval,
    progress_bar,
    rng_state,
    seed_everything,
    set_rng_state,
    wilson_interval,
)

CHECKPOINT_FORMAT = "torchrl_goalplan.examples.goplan.checkpoint.v2"
STAGES = ("pretrain", "bc", "finetune", "eval", "done")
METHODS = ("GCSL", "WGCSL", "prior (AW-CGAN)", "GOPlan", "GOPlan2")
# What this script writes before its first checkpoint (a run stopped that early may be re-run).
OWN_FILES = ("dataset", "config.json", "logs")


# ----------------------------------------------------------------------------------- config
@dataclass
class Config:
    """Every setting of the recipe; the defaults follow GOPlan's code where a CPU allows it."""

    # --- run
    run_dir: str = "outputs/goplan_fetchreach"  # checkpoints, logs, test goals, results
    seed: int = 0  # seeds torch / numpy / random and the data collection
    threads: int = 1  # torch intra-op threads (1: no spinning when the CPU is shared)
    checkpoint_every: int = 500  # gradient steps between checkpoints inside a stage
    # --- data
    env_name: str = "FetchReach-v4"  # task of torchrl_goalplan.envs
    dataset_root: str = ""  # LeRobot dataset folder; "" = <run_dir>/dataset; loaded if present
    policy: str = "correlated_noise"  # behaviour policy: correlated_noise, uniform or scripted
    noise_std: float = -1.0  # behaviour noise std (scripted expert: 0.2); < 0: policy default
    num_episodes: int = 400  # episodes collected (paper: 1e5 transitions = 2000 episodes)
    episode_steps: int = 50  # episode length, as in the paper and WGCSL's data
    collect_envs: int = 2  # envs stepped together while collecting
    # --- networks (GOPlan code: 512x512 GAN and value, 256x256 x N dynamics, 64-d noise)
    gan_cells: int = 512  # hidden width of the generator and discriminator (2 layers)
    value_cells: int = 512  # hidden width of V(s, g) (2 layers)
    dyn_cells: int = 256  # hidden width of each dynamics member (2 layers)
    dyn_members: int = 5  # ensemble size N (paper default 5)
    noise_dim: int = 64  # CGAN noise z dimension
    bc_cells: int = 256  # hidden width of the GCSL / WGCSL actors (2 layers)
    # --- pretraining (paper: 500k steps, batch 512)
    pretrain_steps: int = 20_000  # gradient steps of dynamics, value, D and G
    bc_steps: int = 10_000  # gradient steps of the GCSL and WGCSL baselines
    batch_size: int = 512  # relabelled transitions per step
    lr_generator: float = 1e-4  # Adam lr of the generator
    lr_discriminator: float = 1e-4  # Adam lr of the discriminator
    lr_value: float = 1e-3  # Adam lr of V(s, g)
    lr_dynamics: float = 1e-3  # Adam lr of the dynamics ensemble
    lr_bc: float = 5e-4  # Adam lr of the GCSL / WGCSL actors (WGCSL's code: 5e-4)
    # WGCSL's exp(A) uses returns of -1/0 rewards (scale ~1 / (1 - gamma) = 50); our V is in
    # [0, 1], so A is multiplied by 50 to give the same weights (see docs/goplan_example.md).
    wgcsl_beta: float = 50.0
    gamma: float = 0.98  # discount of V and of the advantage
    tau: float = 0.005  # polyak rate of the target value network
    target_update_every: int = 2  # steps between target updates
    beta: float = 60.0  # advantage temperature, w = clamp(exp(beta * A), 0, M)
    max_weight: float = 10.0  # clip M of the advantage weight
    # "none": Eq. 7 (fake term unweighted); "mean": the original code (fake term times the batch
    # mean of w, so real and fake terms stay balanced whatever the scale of the weights).
    fake_weighting: str = "none"
    # --- finetuning (paper: 40 rounds x (1000 intra + 1000 inter reanalyses, 1000 steps))
    finetune_rounds: int = 10  # reanalysis + finetuning rounds
    num_intra: int = 200  # intra-trajectory reanalyses per round
    num_inter: int = 200  # inter-trajectory reanalyses per round
    finetune_steps: int = 500  # gradient steps on the reanalysis buffer per round
    # Fraction of each finetuning batch drawn from the relabelled dataset instead of the
    # reanalysis buffer (0: the paper / code, reanalysis buffer only). A deviation: the reanalysis
    # trajectories stop when the goal is reached, so without dataset transitions the policy never
    # sees a state already at its goal during finetuning (see docs/goplan_example.md).
    finetune_data_fraction: float = 0.0
    reanalysis_actor: str = "planner"  # "planner" (paper) or "policy" (the policy alone, cheaper)
    reanalysis: str = "both"  # which reanalysis runs: "both" (paper), "intra" or "inter"
    reanalysis_capacity: int = 2_000_000  # reanalysis buffer size (paper: 2M)
    uncertainty_threshold: float = 0.1  # truncate imagination above this disagreement (u)
    # --- planner (paper: C = 20 candidates x 10 copies, K = 20 steps, kappa = 2)
    num_candidates: int = 20  # C, candidate first actions
    num_copies: int = 10  # copies rolled out per candidate
    horizon: int = 20  # K, rollout steps
    kappa: float = 2.0  # softmax temperature over candidate returns
    # --- evaluation (paper: 25 episodes x 50 steps per seed)
    num_test_goals: int = 50  # test episodes, one fixed goal each
    test_goal_seed: int = 1000  # seed of generate_test_goals (saved in the run dir, reused)
    eval_envs: int = 5  # envs evaluated together (SerialEnv)
    eval_deterministic: bool = True  # CGAN policies act with z = 0 (the original code)
    curve: bool = True  # evaluate the finetuned policy after every round (learning curve)
    # "" (run everything) or a stage after which to checkpoint and exit ("pretrain" or "bc"):
    # copies of the run dir can then resume with different finetuning flags on the same prior.
    stop_after: str = ""
    quick: bool = False  # the --quick preset (set before the other flags apply)

    def __post_init__(self) -> None:
        """Validate the values that would fail late."""
        if self.policy not in ("correlated_noise", "uniform", "scripted"):
            raise ValueError(f"policy must be correlated_noise, uniform or scripted: {self.policy}")
        if self.reanalysis not in ("both", "intra", "inter"):
            raise ValueError(f"reanalysis must be both, intra or inter: {self.reanalysis}")
        if self.stop_after not in ("", "pretrain", "bc"):
            raise ValueError(f"stop_after must be '', pretrain or bc: {self.stop_after}")
        if self.fake_weighting not in ("none", "mean"):
            raise ValueError(f"fake_weighting must be none or mean: {self.fake_weighting}")
        if not 0.0 <= self.finetune_data_fraction < 1.0:
            raise ValueError(
                f"finetune_data_fraction must be in [0, 1): {self.finetune_data_fraction}"
            )
        if self.reanalysis_actor not in ("planner", "policy"):
            raise ValueError(f"reanalysis_actor must be planner or policy: {self.reanalysis_actor}")
        for name in ("num_episodes", "batch_size", "eval_envs", "num_test_goals", "episode_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_test_goals % self.eval_envs:
            raise ValueError(
                f"num_test_goals ({self.num_test_goals}) must be a multiple of eval_envs "
                f"({self.eval_envs})"
            )


# The --quick preset: every stage on, about 4.5 minutes alone on 2 CPU cores (7.5 when shared).
QUICK = dict(
    num_episodes=200,
    gan_cells=128,
    value_cells=128,
    dyn_cells=128,
    bc_cells=128,
    noise_dim=16,
    pretrain_steps=6000,
    bc_steps=3000,
    batch_size=256,
    finetune_rounds=5,
    num_intra=100,
    num_inter=100,
    finetune_steps=400,
    num_candidates=10,
    num_copies=5,
    horizon=10,
    num_test_goals=10,
    checkpoint_every=1000,
)


def parse_config(argv: list[str] | None = None) -> Config:
    """Command line -> Config: one ``--flag`` per field; ``--quick`` first, then the flags."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Config):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None)
        else:
            kind = {"int": int, "float": float, "str": str}[str(f.type)]
            parser.add_argument(flag, type=kind, default=None, help=f"default {f.default}")
    args = vars(parser.parse_args(argv))
    values = dict(QUICK) if args.get("quick") else {}
    values.update({k: v for k, v in args.items() if v is not None})
    return Config(**values)


# ----------------------------------------------------------------------------------- helpers
def update(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One gradient step."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def evaluate_policy(cfg: Config, test_goals, policy) -> dict:
    """Run every test goal once with ``policy`` in ``cfg.eval_envs`` batched envs.

    Returns:
        ``{"returns": [...], "success": [...], "decisions_per_s": float}``: per-episode
        undiscounted 0/1 returns, final-step successes and env decisions per second.
    """
    m = cfg.eval_envs
    env = SerialEnv(
        m,
        [
            lambda i=i: make_env(
                cfg.env_name,
                max_episode_steps=cfg.episode_steps,
                test_goals=test_goals,
                test_goal_offset=i,
                test_goal_stride=m,
            )
            for i in range(m)
        ],
    )
    returns, success, t0 = [], [], time.perf_counter()
    with torch.no_grad():
        for k in range(cfg.num_test_goals // m):  # rollout k uses goals k*m ... k*m + m - 1
            td = env.rollout(cfg.episode_steps, policy, break_when_any_done=False)
            expected = test_goals["desired_goal"][k * m : (k + 1) * m]
            assert torch.allclose(td["desired_goal"][:, 0], expected), "goal order"
            returns.append(td["next", "reward"].sum((1, 2)))
            success.append(td["next", "success"][:, -1, 0].float())
    env.close()
    seconds = time.perf_counter() - t0
    return {
        "returns": torch.cat(returns).tolist(),
        "success": torch.cat(success).tolist(),
        "decisions_per_s": cfg.num_test_goals * cfg.episode_steps / seconds,
    }


# ----------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> dict:
    """Run (or resume) the recipe; returns the results rows."""
    cfg = parse_config(argv)
    torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    t_start = time.perf_counter()

    # Resume or start. A run dir that holds files but no checkpoint of ours is not touched.
    ckpt = None
    if ckpt_path.exists():
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            sys.exit(f"{ckpt_path} is not a checkpoint of this script; refusing to touch it")
        print(f"resuming from {ckpt_path}: stage {ckpt['stage']!r}, step {ckpt['step']}")
        saved = ckpt["config"]
        changed = {k: (saved[k], v) for k, v in dataclasses.asdict(cfg).items() if saved[k] != v}
        if changed:
            print(f"warning: config differs from the checkpoint's: {changed}")
            # e.g. a copy of a `--stop-after bc` run resumed with other finetuning flags
            config_text = json.dumps(dataclasses.asdict(cfg), indent=2)
            atomic_write_text(config_text, run_dir / "config.json")
            change = {"stage": ckpt["stage"], "step": ckpt["step"], **changed}
            with open(run_dir / "config_changes.jsonl", "a") as f:
                f.write(json.dumps(change) + "\n")
    elif run_dir.exists() and any(p.name not in OWN_FILES for p in run_dir.iterdir()):
        sys.exit(f"{run_dir} holds files but no checkpoint of this script; choose a new --run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    if ckpt is None:
        atomic_write_text(json.dumps(dataclasses.asdict(cfg), indent=2), run_dir / "config.json")
        seed_everything(cfg.seed)
    logger = CSVLogger(exp_name="logs", log_dir=str(run_dir))
    task = get_task(cfg.env_name)

    # ---------------------------------------------------------------- 1. dataset (LeRobot)
    root = Path(cfg.dataset_root or run_dir / "dataset")
    if root.exists():
        sidecar = read_sidecar(root) or {}
        if sidecar.get("complete") is False:
            sys.exit(f"{root} is an interrupted collection; remove it or pass another root")
        print(f"stage data: loading the existing dataset {root}")
    else:
        # The collector's own command line, in a subprocess: training in the process that
        # collected ran ~50x slower on this CPU (see docs/goplan_example.md).
        cmd = [
            sys.executable, "-m", "torchrl_goalplan.data.collect", "--env", cfg.env_name,
            "--episodes", str(cfg.num_episodes), "--episode-steps", str(cfg.episode_steps),
            "--policy", cfg.policy, "--num-envs", str(cfg.collect_envs), "--root", str(root),
            "--seed", str(cfg.seed),
        ]  # fmt: skip
        if cfg.noise_std >= 0:
            cmd += ["--noise-std", str(cfg.noise_std)]
        print("stage data: " + " ".join(cmd))
        subprocess.run(cmd, check=True)
    data = load_lerobot_dataset(root)
    lengths = torch.bincount(data["episode"] - data["episode"].min())
    lengths = lengths[lengths > 0]
    if not bool((lengths == lengths[0]).all()):
        sys.exit("reanalysis needs episodes of equal length; collect with a fixed episode length")
    episode_len = int(lengths[0])
    trajectories = data.reshape(-1, episode_len)  # [num_episodes, T] for the reanalysis
    obs_dim = data["observation"].shape[-1]
    goal_dim = data["achieved_goal"].shape[-1]
    act_dim = data["action"].shape[-1]
    # phi of the paper: the achieved goal is a slice of the observation (FetchReach: the gripper
    # position, observation[0:3]; FetchPush: the object position, observation[3:6]).
    goal_indices = achieved_goal_slice(data["observation"], data["achieved_goal"])
    if goal_indices is None:
        sys.exit("this recipe needs achieved_goal to be a slice of the observation (Fetch tasks)")
    print(
        f"dataset: {data.shape[0]} transitions, {trajectories.shape[0]} episodes of "
        f"{episode_len} steps, obs {obs_dim}, goal {goal_dim}, action {act_dim}; "
        f"stored-goal success {data['next', 'success'].float().mean():.3f}"
    )
    success_fn = ThresholdSuccess(task.success_threshold)
    rb = GoalRelabelReplayBuffer(
        {FutureUniformGoals(): 1.0},  # GOPlan / WGCSL: relabel every goal to a future state
        success_fn=success_fn,  # 0/1 reward = success at the task's threshold
        storage=LazyTensorStorage(data.shape[0]),
        batch_size=cfg.batch_size,
    )
    rb.extend(data)

    # ---------------------------------------------------------------- models and losses
    generator = CGANGenerator(
        obs_dim, goal_dim, act_dim, noise_dim=cfg.noise_dim, num_cells=(cfg.gan_cells,) * 2
    )
    discriminator = CGANDiscriminator(obs_dim, goal_dim, act_dim, num_cells=(cfg.gan_cells,) * 2)
    value = GoalValue(obs_dim, goal_dim, num_cells=(cfg.value_cells,) * 2)
    dynamics = DynamicsEnsemble(
        obs_dim, act_dim, num_members=cfg.dyn_members, num_cells=(cfg.dyn_cells,) * 2
    )
    gcsl_actor = GCActor(obs_dim, goal_dim, act_dim, num_cells=(cfg.bc_cells,) * 2)
    wgcsl_actor = GCActor(obs_dim, goal_dim, act_dim, num_cells=(cfg.bc_cells,) * 2)
    for net in (generator, discriminator, value):  # goals are achieved goals after relabelling
        net.fit_normalization(data["observation"], data["achieved_goal"])
    dynamics.fit_normalization(data["observation"], data["next", "observation"])
    for actor in (gcsl_actor, wgcsl_actor):
        actor.fit_normalization(data["observation"], data["achieved_goal"])
    finetuned = copy.deepcopy(generator)  # GOPlan's policy; overwritten after pretraining

    value_loss = GoalValueLoss(value, gamma=cfg.gamma)
    target_updater = SoftUpdate(value_loss, tau=cfg.tau)
    gan_kwargs = dict(
        beta=cfg.beta,
        max_weight=cfg.max_weight,
        gamma=cfg.gamma,
        fake_weighting=cfg.fake_weighting,
    )
    prior_loss = AdvantageWeightedCGANLoss(generator, discriminator, value, **gan_kwargs)
    finetune_loss = AdvantageWeightedCGANLoss(finetuned, discriminator, value, **gan_kwargs)
    dynamics_loss = DynamicsEnsembleLoss(dynamics)
    gcsl_loss = GCSLLoss(gcsl_actor)  # GCSL (= GCBC offline): relabelled regression
    wgcsl_loss = WGCSLLoss(wgcsl_actor, value, gamma=cfg.gamma, beta=cfg.wgcsl_beta)
    optimizers = {
        "generator": torch.optim.Adam(generator.parameters(), lr=cfg.lr_generator),
        "discriminator": torch.optim.Adam(discriminator.parameters(), lr=cfg.lr_discriminator),
        "value": torch.optim.Adam(value.parameters(), lr=cfg.lr_value),
        "dynamics": torch.optim.Adam(dynamics.parameters(), lr=cfg.lr_dynamics),
        "gcsl": torch.optim.Adam(gcsl_actor.parameters(), lr=cfg.lr_bc),
        "wgcsl": torch.optim.Adam(wgcsl_actor.parameters(), lr=cfg.lr_bc),
        "finetuned": torch.optim.Adam(finetuned.parameters(), lr=cfg.lr_generator),
    }
    models = {
        "generator": generator,
        "finetuned": finetuned,
        "discriminator": discriminator,
        "dynamics": dynamics,
        "gcsl": gcsl_actor,
        "wgcsl_loss": wgcsl_loss,  # the WGCSL actor and its filter schedule
        "value_loss": value_loss,  # V and its target network
    }
    reward_fn = AchievedGoalThresholdReward(goal_indices, task.success_threshold)
    reanalysis_buffer = make_reanalysis_buffer(cfg.reanalysis_capacity, batch_size=cfg.batch_size)

    state = {"stage": STAGES[0], "step": 0, "results": {}, "timings": {}, "curve": []}
    if ckpt is not None:
        for name, module in models.items():
            module.load_state_dict(ckpt["models"][name])
        for name, opt in optimizers.items():
            opt.load_state_dict(ckpt["optimizers"][name])
        if ckpt.get("reanalysis") is not None:
            reanalysis_buffer.extend(ckpt["reanalysis"])
        set_rng_state(ckpt["rng"])
        state = {k: ckpt[k] for k in ("stage", "step", "results", "timings", "curve")}
        rounds_done = ckpt["config"]["finetune_rounds"]
        if state["stage"] in ("eval", "done") and cfg.finetune_rounds > rounds_done:
            # More rounds than the finished run: continue finetuning, then evaluate again.
            print(
                f"extending finetuning from {rounds_done} to {cfg.finetune_rounds} rounds; "
                "the evaluation stage runs again"
            )
            state.update(stage="finetune", step=rounds_done, results={})

    def save(stage: str, step: int) -> None:
        """Checkpoint everything; ``stage``/``step`` say where to resume."""
        state.update(stage=stage, step=step)
        n = len(reanalysis_buffer)
        atomic_save(
            {
                "format": CHECKPOINT_FORMAT,
                "config": dataclasses.asdict(cfg),
                **state,
                "models": {k: m.state_dict() for k, m in models.items()},
                "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
                "reanalysis": reanalysis_buffer[:n].clone() if n else None,
                "rng": rng_state(),
            },
            ckpt_path,
        )

    def stage_done(stage: str) -> bool:
        done = STAGES.index(state["stage"]) > STAGES.index(stage)
        if done:
            print(f"stage {stage}: done (checkpoint), skipping")
        return done

    # ---------------------------------------------------------------- 2a. pretraining
    if not stage_done("pretrain"):
        start = state["step"] if state["stage"] == "pretrain" else 0
        t0 = time.perf_counter()
        for m in (generator, discriminator, value, dynamics):
            m.train()
        bar = progress_bar(range(start, cfg.pretrain_steps), desc="pretrain", initial=start,
                   total=cfg.pretrain_steps)  # fmt: skip
        for step in bar:
            batch = rb.sample()  # relabelled goals, 0/1 rewards
            dyn_out = dynamics_loss(batch)
            update(optimizers["dynamics"], dyn_out["loss_dynamics"])
            loss_d, info_d = prior_loss.discriminator_loss(batch)
            update(optimizers["discriminator"], loss_d)
            loss_g, _ = prior_loss.generator_loss(batch)  # with the updated D, as the code
            update(optimizers["generator"], loss_g)
            val_out = value_loss(batch)
            update(optimizers["value"], val_out["loss_value"])
            if step % cfg.target_update_every == 0:
                target_updater.step()
            if step % 100 == 0 or step == cfg.pretrain_steps - 1:
                scalars = {
                    "pretrain/loss_dynamics": dyn_out["loss_dynamics"],
                    "pretrain/loss_discriminator": loss_d,
                    "pretrain/loss_generator": loss_g,
                    "pretrain/loss_value": val_out["loss_value"],
                    "pretrain/value": val_out["value"].mean(),
                    "pretrain/weight": info_d["weight"].mean(),
                    "pretrain/relabelled_reward": batch["next", "reward"].mean(),
                }
                for k, v in scalars.items():
                    logger.log_scalar(k, float(torch.as_tensor(v).detach()), step=step)
                bar.set_postfix(v=f"{float(val_out['value'].mean()):.2f}",
                                dyn=f"{float(dyn_out['loss_dynamics']):.3g}")  # fmt: skip
            if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.pretrain_steps:
                save("pretrain", step + 1)
        bar.close()
        # GOPlan's policy starts from the prior (and its optimiser state).
        finetuned.load_state_dict(generator.state_dict())
        optimizers["finetuned"].load_state_dict(optimizers["generator"].state_dict())
        state["timings"]["pretrain_s"] = state["timings"].get("pretrain_s", 0.0) + (
            time.perf_counter() - t0
        )
        save("bc", 0)
    if cfg.stop_after == "pretrain":
        print(f"stop_after pretrain: checkpoint in {ckpt_path}")
        return {}

    # ---------------------------------------------------------------- 2b. GCSL and WGCSL
    if not stage_done("bc"):
        start = state["step"] if state["stage"] == "bc" else 0
        gcsl_actor.train()
        wgcsl_loss.train()
        value.eval()  # WGCSL's advantage comes from the pretrained V (not trained here)
        bar = progress_bar(range(start, cfg.bc_steps), desc="gcsl+wgcsl", initial=start,
                   total=cfg.bc_steps)  # fmt: skip
        for step in bar:
            batch = rb.sample()  # the same relabelled batch for both baselines
            out_gcsl = gcsl_loss(batch)
            update(optimizers["gcsl"], out_gcsl["loss_actor"])
            out_wgcsl = wgcsl_loss(batch)
            update(optimizers["wgcsl"], out_wgcsl["loss_actor"])
            if step % 100 == 0:
                logger.log_scalar("bc/loss_gcsl", float(out_gcsl["loss_actor"]), step=step)
                logger.log_scalar("bc/loss_wgcsl", float(out_wgcsl["loss_actor"]), step=step)
                logger.log_scalar("bc/wgcsl_weight", float(out_wgcsl["weight"]), step=step)
                bar.set_postfix(gcsl=f"{float(out_gcsl['loss_actor']):.3g}",
                                wgcsl=f"{float(out_wgcsl['loss_actor']):.3g}")  # fmt: skip
            if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.bc_steps:
                save("bc", step + 1)
        bar.close()
        save("finetune", 0)
    if cfg.stop_after == "bc":
        print(f"stop_after bc: checkpoint in {ckpt_path}")
        return {}

    # ---------------------------------------------------------------- test goals, evaluation
    probe_env = make_env(cfg.env_name)
    action_spec = probe_env.action_spec  # [-1, 1]^4, shared by every env
    probe_env.close()
    goals_path = run_dir / "test_goals.pt"
    if goals_path.exists():
        test_goals = load_test_goals(goals_path, task=cfg.env_name)
        if test_goals.shape[0] != cfg.num_test_goals:
            sys.exit(f"{goals_path} holds {test_goals.shape[0]} goals, not {cfg.num_test_goals}")
    else:
        test_goals = generate_test_goals(cfg.env_name, cfg.num_test_goals, seed=cfg.test_goal_seed)
        save_test_goals(test_goals, goals_path, task=cfg.env_name)

    def evaluate(policy) -> dict:
        """Run every test goal once: per-episode 0/1 returns and final successes."""
        return evaluate_policy(cfg, test_goals, policy)

    def curve_point(rnd: int) -> None:
        """Learning curve: the finetuned policy (z = 0) on the test goals after round ``rnd``."""
        if not cfg.curve or any(p["round"] == rnd for p in state["curve"]):
            return
        was_training = finetuned.training
        finetuned.eval()
        finetuned.deterministic = cfg.eval_deterministic
        res = evaluate(finetuned)
        finetuned.deterministic = False
        finetuned.train(was_training)
        point = {
            "round": rnd,
            "return": sum(res["returns"]) / len(res["returns"]),
            "success": sum(res["success"]) / len(res["success"]),
        }
        state["curve"].append(point)
        logger.log_scalar("curve/return", point["return"], step=rnd)
        logger.log_scalar("curve/success", point["success"], step=rnd)

    # ---------------------------------------------------------------- 3. reanalysis + finetuning
    def make_planner(policy: CGANGenerator) -> GOPlanPlanner:
        return GOPlanPlanner(
            policy,
            dynamics,
            reward_fn,
            action_spec=action_spec,
            num_candidates=cfg.num_candidates,
            num_copies=cfg.num_copies,
            horizon=cfg.horizon,
            kappa=cfg.kappa,
        )

    # Keys shared by the reanalysis buffer's and the relabelled dataset's transitions.
    mix_keys = [
        "observation", "achieved_goal", "action", "desired_goal", ("next", "observation"),
        ("next", "achieved_goal"), ("next", "reward"), ("next", "success"),
    ]  # fmt: skip
    n_data = round(cfg.batch_size * cfg.finetune_data_fraction)

    def finetune_batch():
        """A reanalysis batch (no relabelling, authors' her_prob = 0), optionally mixed."""
        if n_data == 0:
            return reanalysis_buffer.sample()
        re = reanalysis_buffer.sample(batch_size=cfg.batch_size - n_data).select(*mix_keys)
        ds = rb.sample(batch_size=n_data).select(*mix_keys)
        ds["next", "success"] = ds["next", "success"].to(re["next", "success"].dtype)
        ds["next", "reward"] = ds["next", "reward"].to(re["next", "reward"].dtype)
        return torch.cat([re, ds], 0)

    if not stage_done("finetune"):
        start = state["step"] if state["stage"] == "finetune" else 0  # rounds done
        planner = make_planner(finetuned)  # proposals from the policy being finetuned
        reanalysis = GOPlanReanalysis(
            planner if cfg.reanalysis_actor == "planner" else finetuned,
            dynamics,
            reward_fn,
            uncertainty_fn=dynamics.disagreement,  # Eq. 4 on standardised states (code's u)
            uncertainty_threshold=cfg.uncertainty_threshold,
            buffer=reanalysis_buffer,
        )
        dynamics.eval()
        curve_point(0)  # the pretrained prior = round 0
        t0 = time.perf_counter()
        bar = progress_bar(range(start, cfg.finetune_rounds), desc="finetune rounds", initial=start,
                   total=cfg.finetune_rounds)  # fmt: skip
        for rnd in bar:
            finetuned.eval()  # batch norm: evaluation statistics while planning
            finetuned.deterministic = False
            dynamics.eval()
            with torch.no_grad():
                counts = reanalysis.reanalyse(
                    trajectories,
                    cfg.num_intra if cfg.reanalysis in ("both", "intra") else 0,
                    cfg.num_inter if cfg.reanalysis in ("both", "inter") else 0,
                )
            for k, v in counts.items():
                logger.log_scalar(f"reanalysis/{k}", float(v), step=rnd)
            finetuned.train()
            for step in range(cfg.finetune_steps):
                batch = finetune_batch()
                val_out = value_loss(batch)
                update(optimizers["value"], val_out["loss_value"])
                loss_d, info_d = finetune_loss.discriminator_loss(batch)
                update(optimizers["discriminator"], loss_d)
                loss_g, _ = finetune_loss.generator_loss(batch)
                update(optimizers["finetuned"], loss_g)
                if step % cfg.target_update_every == 0:
                    target_updater.step()
            scalars = {
                "finetune/loss_value": val_out["loss_value"],
                "finetune/loss_discriminator": loss_d,
                "finetune/loss_generator": loss_g,
                "finetune/weight": info_d["weight"].mean(),
                "finetune/buffer_size": len(reanalysis_buffer),
            }
            for k, v in scalars.items():
                logger.log_scalar(k, float(torch.as_tensor(v).detach()), step=rnd)
            curve_point(rnd + 1)
            last = state["curve"][-1]["return"] if state["curve"] else float("nan")
            bar.set_postfix(buffer=len(reanalysis_buffer), a1=counts.get("a-1", 0),
                            b1=counts.get("b-1", 0), ret=f"{last:.1f}")  # fmt: skip
            state["timings"]["finetune_s"] = state["timings"].get("finetune_s", 0.0) + (
                time.perf_counter() - t0
            )
            t0 = time.perf_counter()
            save("finetune" if rnd + 1 < cfg.finetune_rounds else "eval", rnd + 1)
        bar.close()
        if start >= cfg.finetune_rounds:  # nothing left to do in this stage
            save("eval", 0)

    # ---------------------------------------------------------------- 4. evaluation
    if not stage_done("eval"):
        for m in (generator, finetuned, dynamics, gcsl_actor, wgcsl_actor):
            m.eval()
        for method in progress_bar(METHODS, desc="evaluate"):
            if method in state["results"]:
                print(f"evaluate {method}: done (checkpoint), skipping")
                continue
            if method == "GCSL":
                policy = gcsl_actor
            elif method == "WGCSL":
                policy = wgcsl_actor
            elif method == "GOPlan2":
                finetuned.deterministic = False  # stochastic proposals for the planner
                policy = make_planner(finetuned)
            else:
                policy = generator if method.startswith("prior") else finetuned
                policy.deterministic = cfg.eval_deterministic
            state["results"][method] = evaluate(policy)
            save("eval", 0)
        save("done", 0)

    # ---------------------------------------------------------------- results table, curve
    rows = []
    for method in METHODS:
        res = state["results"][method]
        n = len(res["returns"])
        ret_mean, ret_lo, ret_hi = mean_confidence_interval(res["returns"])
        succ = round(sum(res["success"]))
        succ_lo, succ_hi = wilson_interval(succ, n)
        rows.append(
            {
                "method": method,
                "episodes": n,
                "return_mean": ret_mean,
                "return_std": float(torch.tensor(res["returns"]).std()) if n > 1 else 0.0,
                "return_ci95_low": ret_lo,
                "return_ci95_high": ret_hi,
                "success_mean": succ / n,
                "success_ci95_low": succ_lo,
                "success_ci95_high": succ_hi,
                "decisions_per_s": res["decisions_per_s"],
            }
        )
    with open(run_dir / "results.csv.tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(run_dir / "results.csv.tmp", run_dir / "results.csv")
    lines = [
        f"{cfg.env_name}, {cfg.num_test_goals} test goals (seed {cfg.test_goal_seed}), "
        f"{cfg.episode_steps}-step episodes, dataset {root} ({data.shape[0]} transitions), "
        f"seed {cfg.seed}",
        "",
        "| method | episodes | return (max 50) | std | 95% CI of the mean | final success "
        "| 95% CI (Wilson) | decisions/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['episodes']} | {r['return_mean']:.2f} | {r['return_std']:.2f} "
            f"| [{r['return_ci95_low']:.2f}, {r['return_ci95_high']:.2f}] "
            f"| {r['success_mean']:.2f} | [{r['success_ci95_low']:.2f}, "
            f"{r['success_ci95_high']:.2f}] | {r['decisions_per_s']:.0f} |"
        )
    table = "\n".join(lines) + "\n"
    atomic_write_text(table, run_dir / "results.md")
    atomic_write_text(json.dumps(state["curve"], indent=1), run_dir / "learning_curve.json")
    plot_learning_curve(state["curve"], rows, run_dir / "learning_curve.png")
    print(table)
    print(
        f"timings: {json.dumps({k: round(v, 1) for k, v in state['timings'].items()})}; "
        f"this invocation {time.perf_counter() - t_start:.1f} s; results in {run_dir}"
    )
    return {r["method"]: r for r in rows}


def plot_learning_curve(curve: list[dict], rows: list[dict], path: Path) -> None:
    """GOPlan's policy return per finetuning round, with the baselines as horizontal lines."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # matplotlib is in the dev extra
        print("matplotlib is not installed: no learning-curve plot")
        return
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    if curve:
        pts = sorted(curve, key=lambda p: p["round"])
        ax.plot([p["round"] for p in pts], [p["return"] for p in pts], "o-", label="GOPlan policy")
    styles = {"GCSL": "C1", "WGCSL": "C2", "GOPlan2": "C3"}
    for r in rows:
        if r["method"] in styles:
            ax.axhline(r["return_mean"], ls="--", color=styles[r["method"]], label=r["method"])
    ax.set_xlabel("finetuning round (0 = pretrained prior)")
    ax.set_ylabel("return (max 50)")
    ax.set_ylim(0, 50)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


if __name__ == "__main__":
    main()
