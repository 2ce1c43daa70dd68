"""TAP on a gymnasium MuJoCo reward task, end to end: data, VQ-VAE, prior, BC, planning.

The Trajectory Autoencoding Planner (Jiang et al. 2022, "Efficient Planning in a Compact Latent
Action Space", https://arxiv.org/abs/2208.10291) in one script that reads top to bottom:

1. load (or make, if its folder does not exist) a LeRobot dataset of mixed quality: the replay
   of a short TorchRL SAC run plus random episodes (:mod:`torchrl_goalplan.data.reward_tasks`,
   run in a subprocess);
2. compute discounted returns-to-go (termination penalty -100 on terminal transitions, as the
   original code), standardise the tokens ``(s, a, r, R)`` with the dataset's mean and std, and
   sample 24-step chunks (chunks may run past a *terminal* step into an absorbing padding:
   terminal state repeated, zero action, reward and return);
3. train the trajectory VQ-VAE, then the latent prior on its frozen codes;
4. train a behaviour-cloning baseline on the same transitions (:class:`GCSLLoss` with
   ``goal_key=None``, a deterministic tanh MLP);
5. evaluate the planner (beam search, and the ablations: prior random shooting, uniform
   sampling, no out-of-distribution penalty) and BC for ``eval_episodes`` episodes each, and
   write ``results.md`` / ``results.csv`` (mean return, std, 95% interval, decisions per second;
   the dataset's own average return for reference) and ``training.png`` (losses and codebook
   usage / perplexity).

Every stage checkpoints (models, optimisers, stage, step, RNG) and a re-run with the same
``--run-dir`` resumes from the latest checkpoint. ``--quick`` runs everything in a few minutes
on this CPU::

    MUJOCO_GL=egl python examples/tap/train.py --quick --run-dir outputs/tap_quick

The latent-step ablation (L = 1) is a second run with ``--latent-step 1``.
"""

from __future__ import annotations

import os

# One thread for every OpenMP / BLAS pool (set before numpy and torch load them): on a small
# shared CPU the idle threads of extra pools spin against torch's and slow a run down ~10-50x.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import contextlib
import csv
import dataclasses
import json
import math
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch  # import torch before MuJoCo creates a GL context
from tensordict import TensorDictBase
from torchrl.record.loggers import CSVLogger

from torchrl_goalplan.data.lerobot_reader import load_lerobot_dataset, read_sidecar
from torchrl_goalplan.data.reward_tasks import make_reward_env
from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.objectives.gcsl import GCSLLoss
from torchrl_goalplan.objectives.latent_prior import LatentPriorLoss
from torchrl_goalplan.objectives.vqvae import TrajectoryVQVAELoss
from torchrl_goalplan.recipes.tap import (
    ChunkSampler,
    NormalizedPlanner,
    add_return_tokens,
    build_tap_models,
    make_tap_planner,
    rollout_returns,
)
from torchrl_goalplan.recipes.tap import transformer_adamw as make_optimizer
from torchrl_goalplan.training import (
    atomic_write_text,
    latest_checkpoint,
    mean_confidence_interval,
    progress_bar,
    rng_state,
    save_checkpoint,
    seed_everything,
    set_rng_state,
)

CHECKPOINT_FORMAT = "torchrl_goalplan/examples/tap/train.py v1"
STAGES = ("vqvae", "prior", "bc", "eval", "done")


@dataclass
class Config:
    """Every setting of the recipe; defaults are the original code's where it has one."""

    # --- run
    run_dir: str = "outputs/tap_hopper"  # checkpoints, logs, results
    seed: int = 0  # training / evaluation seed
    threads: int = 1  # torch threads
    checkpoint_every: int = 500  # gradient steps between checkpoints
    quick: bool = False  # the --quick preset (applied before the other flags)
    # --- data (a LeRobot dataset; made by torchrl_goalplan.data.reward_tasks when missing)
    env_name: str = "Hopper-v5"  # gymnasium MuJoCo reward task
    dataset_root: str = ""  # default: outputs/tap_<env>_sac<steps>_random<episodes>_s<seed>
    data_seed: int = 0  # seed of the SAC run that makes the dataset
    sac_steps: int = 30_000  # env steps of the SAC run (its whole replay is kept)
    sac_init_random_steps: int = 5_000  # random warm-up steps of SAC
    random_episodes: int = 100  # uniformly random episodes added to the replay
    discount: float = 0.99  # returns-to-go and planning discount (TAP: 0.99)
    termination_penalty: float = -100.0  # added to terminal rewards (TAP locomotion: -100)
    # --- trajectory VQ-VAE (TAP config/vqvae.py)
    horizon: int = 24  # chunk length T (sequence length 25 -> 24 steps)
    latent_step: int = 3  # L: steps per code
    num_codes: int = 512  # K
    code_dim: int = 512  # D ("trajectory embedding")
    embed_dim: int = 128  # transformer width
    num_layers: int = 4  # blocks in the encoder, decoder and prior (each)
    num_heads: int = 4
    dropout: float = 0.1
    action_weight: float = 5.0  # action reconstruction weight
    batch_size: int = 512  # chunks per step (TAP: 512)
    lr: float = 2e-4  # AdamW (TAP: 2e-4)
    weight_decay: float = 0.1  # on weight matrices only (as the original's per-parameter groups)
    train_bf16: bool = False  # bfloat16 autocast for the VQ-VAE and prior updates (not TAP's)
    vqvae_steps: int = 20_000  # gradient steps of the VQ-VAE
    prior_steps: int = 20_000  # gradient steps of the prior
    # --- behaviour cloning baseline
    bc_steps: int = 20_000
    bc_batch_size: int = 256
    bc_lr: float = 3e-4
    bc_cells: int = 256  # two hidden layers
    # --- planner (TAP: horizon 15 = 5 codes, beam 64, expansion 4, beta 0.05, alpha 500)
    plan_horizon: int = 15
    beam_width: int = 64
    expansion: int = 4
    prob_threshold: float = 0.05
    prob_weight: float = 500.0
    no_ood_threshold: float = 1e-5  # beta of the "no OOD penalty" ablation (paper: 1e-5)
    bf16: bool = False  # plan under bfloat16 autocast (faster on AMX CPUs)
    methods: str = "TAP,BC"  # comma-separated; also TAP-prior-shooting, TAP-uniform, TAP-no-OOD
    # --- evaluation
    eval_episodes: int = 10  # episodes per method, run as one batch of envs
    eval_max_steps: int = 1000  # cap on episode length (the env's limit is 1000)
    eval_seed: int = 1000  # seed of the evaluation envs

    def __post_init__(self) -> None:
        """Validates the values that would fail late."""
        if self.horizon % self.latent_step or self.plan_horizon % self.latent_step:
            raise ValueError(
                f"horizon={self.horizon} and plan_horizon={self.plan_horizon} must be multiples "
                f"of latent_step={self.latent_step}"
            )
        if self.plan_horizon > self.horizon:
            raise ValueError(f"plan_horizon={self.plan_horizon} > horizon={self.horizon}")
        unknown = set(self.method_list) - set(METHODS)
        if unknown:
            raise ValueError(f"unknown methods {sorted(unknown)}; choose from {METHODS}")
        for name in ("batch_size", "eval_episodes", "beam_width", "expansion", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def method_list(self) -> list[str]:
        """The methods to evaluate, in order."""
        return [m.strip() for m in self.methods.split(",") if m.strip()]


METHODS = ("TAP", "TAP-prior-shooting", "TAP-uniform", "TAP-no-OOD", "BC")

# The --quick preset: small models and a short SAC run; a few minutes on this CPU.
QUICK = dict(
    sac_steps=3000,
    sac_init_random_steps=1000,
    random_episodes=20,
    num_codes=64,
    code_dim=32,
    embed_dim=32,
    num_layers=2,
    num_heads=2,
    batch_size=64,
    lr=1e-3,
    vqvae_steps=400,
    prior_steps=300,
    bc_steps=500,
    beam_width=16,
    expansion=4,
    eval_episodes=4,
    eval_max_steps=150,
    checkpoint_every=200,
)


def parse_config(argv: list[str] | None = None) -> Config:
    """Command line -> Config: one ``--flag`` per field; ``--quick`` first, then the flags."""
    return parse_dataclass_args(Config, QUICK, argv, __doc__.split("\n")[0])


def parse_dataclass_args(config_cls, quick: dict, argv: list[str] | None, description: str):
    """Parses one ``--flag`` per field of the dataclass ``config_cls`` (bool, int, float, str).

    The ``quick`` preset is applied first when ``--quick`` is given, then the explicit flags.
    """
    parser = argparse.ArgumentParser(description=description)
    for f in dataclasses.fields(config_cls):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None)
        else:
            kind = {"int": int, "float": float, "str": str}[str(f.type)]
            parser.add_argument(flag, type=kind, default=None, help=f"default {f.default}")
    args = vars(parser.parse_args(argv))
    values = dict(quick) if args.get("quick") else {}
    values.update({k: v for k, v in args.items() if v is not None})
    return config_cls(**values)


# ----------------------------------------------------------------------------------- data
# ----------------------------------------------------------------------------------- helpers
def update(optimizer: torch.optim.Optimizer, loss: torch.Tensor, params, clip: float = 1.0):
    """One gradient step with norm clipping (the original code clips at 1)."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, clip)
    optimizer.step()


def open_run(cfg, checkpoint_format: str) -> dict | None:
    """Opens ``cfg.run_dir``: its latest checkpoint of this script, or a new run.

    A checkpoint of another format exits (nothing is touched); a config that differs from the
    checkpoint's is reported. A new run writes ``config.json`` and seeds everything.
    """
    run_dir = Path(cfg.run_dir)
    ckpt = None
    latest = latest_checkpoint(run_dir / "checkpoints")
    if latest is not None:
        ckpt = torch.load(latest, map_location="cpu", weights_only=False)
        if not isinstance(ckpt, dict) or ckpt.get("format") != checkpoint_format:
            sys.exit(f"{latest} is not a checkpoint of this script; refusing to touch it")
        print(f"resuming from {latest}: stage {ckpt['stage']!r}, step {ckpt['step']}")
        saved = ckpt["config"]
        changed = {k: (saved.get(k), v) for k, v in dataclasses.asdict(cfg).items()}
        changed = {k: ab for k, ab in changed.items() if ab[0] != ab[1]}
        if changed:
            print(f"warning: config differs from the checkpoint's: {changed}")
    run_dir.mkdir(parents=True, exist_ok=True)
    if ckpt is None:
        atomic_write_text(json.dumps(dataclasses.asdict(cfg), indent=2), run_dir / "config.json")
        seed_everything(cfg.seed)
    return ckpt


def make_saver(
    cfg,
    checkpoint_format: str,
    models: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    state: dict,
    stats: dict,
    ckpt: dict | None,
) -> Callable[[str, int], None]:
    """Restores ``ckpt`` (models, optimisers, ``state`` in place, RNG) and returns ``save``.

    ``save(stage, step)`` checkpoints everything (the last two are kept) so that a re-run
    resumes at ``stage``, ``step``.
    """
    if ckpt is not None:
        for k, m in models.items():
            m.load_state_dict(ckpt["models"][k])
        for k, o in optimizers.items():
            o.load_state_dict(ckpt["optimizers"][k])
        state.clear()
        state.update(ckpt["state"])
        set_rng_state(ckpt["rng"])
    saves = [0 if ckpt is None else ckpt["save_index"]]
    ckpt_dir = Path(cfg.run_dir) / "checkpoints"

    def save(stage: str, step: int) -> None:
        state["stage"], state["step"] = stage, step
        saves[0] += 1
        payload = {
            "format": checkpoint_format,
            "config": dataclasses.asdict(cfg),
            "stage": stage,
            "step": step,
            "save_index": saves[0],
            "models": {k: m.state_dict() for k, m in models.items()},
            "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
            "state": state,
            "stats": stats,
            "rng": rng_state(),
        }
        save_checkpoint(ckpt_dir, saves[0], payload, keep=2)

    return save


@dataclass
class StageContext:
    """What the training stages share: checkpointing, timing, logging, the autocast context."""

    state: dict  # "stage", "step", "curves", "timings" (checkpointed)
    save: Callable[[str, int], None]  # save(stage, step): checkpoint, resume there
    logger: CSVLogger
    checkpoint_every: int
    autocast: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext


def _run_stage(ctx: StageContext, stage: str, next_stage: str, steps: int, step_fn) -> None:
    """Runs (or resumes) ``step_fn(step, log) -> (row | None, postfix)`` for ``steps`` steps.

    ``log`` is true every 50 steps and at the last one; the ``row`` returned then (a dict with
    ``"step"``) goes to the stage's curve and the logger, ``postfix`` to the progress bar.
    Checkpoints every ``checkpoint_every`` steps, then ``save(next_stage, 0)``.
    """
    start, t0 = ctx.state["step"], time.perf_counter()
    curve = ctx.state["curves"].setdefault(stage, [])
    timings = ctx.state["timings"]
    bar = progress_bar(range(start, steps), desc=stage, initial=start, total=steps)
    for step in bar:
        row, postfix = step_fn(step, step % 50 == 0 or step == steps - 1)
        if row is not None:
            curve.append(row)
            for k, v in row.items():
                if k != "step":
                    ctx.logger.log_scalar(f"{stage}/{k}", v, step=step)
            bar.set_postfix(postfix)
        if (step + 1) % ctx.checkpoint_every == 0 and step + 1 < steps:
            timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0
            t0 = time.perf_counter()
            ctx.save(stage, step + 1)
    bar.close()
    timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0
    ctx.save(next_stage, 0)


def train_vqvae_stage(
    ctx: StageContext,
    loss: TrajectoryVQVAELoss,
    optimizer: torch.optim.Optimizer,
    batch_fn: Callable[[], TensorDictBase],
    steps: int,
    next_stage: str,
) -> None:
    """The VQ-VAE stage: reconstruction + commitment, codebook usage and perplexity logged."""
    model = loss.vqvae
    model.train()

    def step_fn(step: int, log: bool):
        with ctx.autocast():
            out = loss(batch_fn())
            recon = sum(v for k, v in out.items() if k.startswith("loss_reconstruction"))
        update(optimizer, recon + out["loss_commitment"], model.parameters())
        if not log:
            return None, None
        row = {
            "step": step,
            "recon": float(recon.detach()),
            "commit": float(out["loss_commitment"].detach()),
            "usage": float(out["codebook_usage"]),
            "perplexity": float(out["codebook_perplexity"]),
        }
        return row, {"recon": f"{row['recon']:.3g}", "ppl": f"{row['perplexity']:.0f}"}

    _run_stage(ctx, "vqvae", next_stage, steps, step_fn)


def train_prior_stage(
    ctx: StageContext,
    loss: LatentPriorLoss,
    optimizer: torch.optim.Optimizer,
    batch_fn: Callable[[], TensorDictBase],
    steps: int,
    next_stage: str,
) -> None:
    """The prior stage: cross-entropy on the frozen VQ-VAE's codes, accuracy logged."""
    loss.train()

    def step_fn(step: int, log: bool):
        with ctx.autocast():
            out = loss(batch_fn())
        update(optimizer, out["loss_prior"], loss.prior.parameters())
        if not log:
            return None, None
        row = {
            "step": step,
            "loss": float(out["loss_prior"].detach()),
            "accuracy": float(out["prior_accuracy"]),
        }
        return row, {"ce": f"{row['loss']:.3f}", "acc": f"{row['accuracy']:.2f}"}

    _run_stage(ctx, "prior", next_stage, steps, step_fn)


def evaluate(policy, cfg: Config, n_eval: int) -> dict:
    """Runs ``n_eval`` episodes in one batch of envs; returns per-episode returns and lengths."""
    return rollout_returns(policy, cfg.env_name, n_eval, cfg.eval_max_steps, cfg.eval_seed)


def plot_training(curves: dict, path: Path) -> None:
    """Losses, codebook usage and perplexity, prior loss against steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.5))
    v = curves.get("vqvae", [])
    p = curves.get("prior", [])
    if v:
        steps = [r["step"] for r in v]
        axes[0].plot(steps, [r["recon"] for r in v], label="reconstruction")
        axes[0].plot(steps, [r["commit"] for r in v], label="commitment")
        axes[0].set_yscale("log")
        axes[0].legend()
        axes[0].set_title("VQ-VAE losses")
        axes[1].plot(steps, [r["usage"] for r in v])
        axes[1].set_title("codebook usage (fraction of codes in a batch)")
        axes[2].plot(steps, [r["perplexity"] for r in v])
        axes[2].set_title("codebook perplexity")
    if p:
        axes[3].plot([r["step"] for r in p], [r["loss"] for r in p])
        axes[3].set_title("prior cross-entropy")
    for ax in axes:
        ax.set_xlabel("gradient step")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> list[dict]:
    """Runs (or resumes) the recipe; returns the results rows."""
    cfg = parse_config(argv)
    torch.set_num_threads(cfg.threads)
    torch.set_flush_denormal(True)
    warnings.filterwarnings("ignore", message="The value of the smallest subnormal")
    run_dir = Path(cfg.run_dir)
    t_start = time.perf_counter()

    ckpt = open_run(cfg, CHECKPOINT_FORMAT)
    logger = CSVLogger(exp_name="logs", log_dir=str(run_dir))

    # ---------------------------------------------------------------- 1. dataset (LeRobot)
    default_root = (
        f"outputs/tap_{cfg.env_name}_sac{cfg.sac_steps}_random{cfg.random_episodes}"
        f"_s{cfg.data_seed}"
    )
    root = Path(cfg.dataset_root or default_root)
    if root.exists():
        sidecar = read_sidecar(root) or {}
        if sidecar.get("complete") is False:
            sys.exit(f"{root} is an interrupted collection; remove it or pass another root")
        print(f"data: loading the existing dataset {root}")
    else:
        # In a subprocess: torch ran ~50x slower in a process that had collected (docs/tap.md).
        cmd = [
            sys.executable, "-m", "torchrl_goalplan.data.reward_tasks", "--env", cfg.env_name,
            "--root", str(root), "--sac-steps", str(cfg.sac_steps), "--init-random-steps",
            str(cfg.sac_init_random_steps), "--random-episodes", str(cfg.random_episodes),
            "--seed", str(cfg.data_seed),
        ]  # fmt: skip
        print("data: " + " ".join(cmd))
        subprocess.run(cmd, check=True)
    data = load_lerobot_dataset(root)
    add_return_tokens(data, cfg.discount, cfg.termination_penalty)
    reward = data["next", "reward"]
    ep_ids = data["episode"] - data["episode"].min()
    ep_returns = torch.zeros(int(ep_ids.max()) + 1).index_add_(0, ep_ids, reward[:, 0])
    # the dataset's returns with episodes cut at eval_max_steps (same budget as the evaluation)
    capped = torch.zeros_like(ep_returns).index_add_(
        0, ep_ids, reward[:, 0] * (data["step"] < cfg.eval_max_steps)
    )
    stats = {}
    for key, value in (
        ("obs", data["observation"]),
        ("act", data["action"]),
        ("rew", data["reward_tok"]),
        ("rtg", data["return_to_go"]),
    ):
        stats[key + "_mean"] = value.mean(0)
        stats[key + "_std"] = value.std(0).clamp_min(1e-6)
    obs_dim, act_dim = data["observation"].shape[-1], data["action"].shape[-1]
    sampler = ChunkSampler(data, cfg.horizon, stats)
    print(
        f"dataset: {data.shape[0]} transitions, {ep_returns.numel()} episodes, obs {obs_dim}, "
        f"action {act_dim}; episode return mean {ep_returns.mean():.1f} (max "
        f"{ep_returns.max():.1f}); {sampler.starts.numel()} chunk starts"
    )

    # ---------------------------------------------------------------- models, losses, optimisers
    vqvae, prior = build_tap_models(obs_dim, act_dim, cfg)
    bc_actor = GCActor(obs_dim, 0, act_dim, num_cells=(cfg.bc_cells, cfg.bc_cells))
    bc_actor.fit_normalization(data["observation"])  # input standardisation (buffers)
    vq_loss = TrajectoryVQVAELoss(vqvae, action_weight=cfg.action_weight)
    prior_loss = LatentPriorLoss(prior, vqvae)
    bc_loss = GCSLLoss(bc_actor, goal_key=None)
    optimizers = {
        "vqvae": make_optimizer(vqvae, cfg.lr, cfg.weight_decay),
        "prior": make_optimizer(prior, cfg.lr, cfg.weight_decay),
        "bc": torch.optim.Adam(bc_actor.parameters(), lr=cfg.bc_lr),
    }
    models = {"vqvae": vqvae, "prior": prior, "bc": bc_actor}
    state = {"stage": STAGES[0], "step": 0, "results": {}, "curves": {}, "timings": {}}
    save = make_saver(cfg, CHECKPOINT_FORMAT, models, optimizers, state, stats, ckpt)

    def autocast() -> torch.autocast:
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.train_bf16)

    def stage_done(stage: str) -> bool:
        return STAGES.index(state["stage"]) > STAGES.index(stage)

    def timed(stage: str, t0: float) -> None:
        state["timings"][stage] = state["timings"].get(stage, 0.0) + time.perf_counter() - t0

    ctx = StageContext(state, save, logger, cfg.checkpoint_every, autocast)

    # ---------------------------------------------------------------- 2. VQ-VAE
    if not stage_done("vqvae"):
        batch = lambda: sampler.sample(cfg.batch_size)  # noqa: E731
        train_vqvae_stage(ctx, vq_loss, optimizers["vqvae"], batch, cfg.vqvae_steps, "prior")

    # ---------------------------------------------------------------- 3. prior
    if not stage_done("prior"):
        batch = lambda: sampler.sample(cfg.batch_size)  # noqa: E731
        train_prior_stage(ctx, prior_loss, optimizers["prior"], batch, cfg.prior_steps, "bc")

    # ---------------------------------------------------------------- 4. behaviour cloning
    if not stage_done("bc"):
        start, t0 = state["step"], time.perf_counter()
        bc_actor.train()
        transitions = data.select("observation", "action")
        bar = progress_bar(range(start, cfg.bc_steps), desc="bc", initial=start, total=cfg.bc_steps)
        for step in bar:
            batch = transitions[torch.randint(0, data.shape[0], (cfg.bc_batch_size,))]
            out = bc_loss(batch)
            update(optimizers["bc"], out["loss_actor"], bc_actor.parameters(), clip=math.inf)
            if step % 100 == 0 or step == cfg.bc_steps - 1:
                bc_value = float(out["loss_actor"].detach())
                logger.log_scalar("bc/loss", bc_value, step=step)
                bar.set_postfix(loss=f"{bc_value:.3g}")
            if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.bc_steps:
                timed("bc", t0)
                t0 = time.perf_counter()
                save("bc", step + 1)
        bar.close()
        timed("bc", t0)
        save("eval", 0)

    # ---------------------------------------------------------------- 5. evaluation
    vqvae.eval()
    prior.eval()
    bc_actor.eval()
    env0 = make_reward_env(cfg.env_name)
    low, high = env0.action_spec.space.low, env0.action_spec.space.high
    env0.close()

    def make_planner(method: str) -> NormalizedPlanner:
        dtype = torch.bfloat16 if cfg.bf16 else None
        return make_tap_planner(method, vqvae, prior, stats, cfg, low, high, dtype)

    if not stage_done("eval"):
        t0 = time.perf_counter()
        for method in progress_bar(cfg.method_list, desc="evaluate"):
            if method in state["results"]:
                print(f"evaluate {method}: done (checkpoint), skipping")
                continue
            policy = bc_actor if method == "BC" else make_planner(method)
            torch.manual_seed(cfg.eval_seed)
            state["results"][method] = evaluate(policy, cfg, cfg.eval_episodes)
            res = state["results"][method]
            print(
                f"evaluate {method}: return {sum(res['returns']) / len(res['returns']):.1f}, "
                f"{res['decisions_per_s']:.1f} decisions/s"
            )
            save("eval", 0)
        timed("eval", t0)
        save("done", 0)

    # ---------------------------------------------------------------- results
    rows = [
        {
            "method": "dataset (all episodes)",
            "episodes": ep_returns.numel(),
            "return_mean": float(ep_returns.mean()),
            "return_std": float(ep_returns.std()),
            "return_ci95_low": mean_confidence_interval(ep_returns.tolist())[1],
            "return_ci95_high": mean_confidence_interval(ep_returns.tolist())[2],
            "mean_length": float(torch.bincount(ep_ids).float().mean()),
            "decisions_per_s": float("nan"),
        },
        {
            "method": f"dataset (cut at {cfg.eval_max_steps} steps)",
            "episodes": capped.numel(),
            "return_mean": float(capped.mean()),
            "return_std": float(capped.std()),
            "return_ci95_low": mean_confidence_interval(capped.tolist())[1],
            "return_ci95_high": mean_confidence_interval(capped.tolist())[2],
            "mean_length": float(
                torch.bincount(ep_ids).clamp_max(cfg.eval_max_steps).float().mean()
            ),
            "decisions_per_s": float("nan"),
        },
    ]
    for method in cfg.method_list:
        res = state["results"][method]
        mean, lo, hi = mean_confidence_interval(res["returns"])
        n = len(res["returns"])
        rows.append(
            {
                "method": method,
                "episodes": n,
                "return_mean": mean,
                "return_std": float(torch.tensor(res["returns"]).std()) if n > 1 else 0.0,
                "return_ci95_low": lo,
                "return_ci95_high": hi,
                "mean_length": sum(res["lengths"]) / n,
                "decisions_per_s": res["decisions_per_s"],
            }
        )
    with open(run_dir / "results.csv.tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(run_dir / "results.csv.tmp", run_dir / "results.csv")
    vq_curve = state["curves"].get("vqvae") or [{}]
    lines = [
        f"{cfg.env_name}, dataset {root} ({data.shape[0]} transitions, {ep_returns.numel()} "
        f"episodes), seed {cfg.seed}, L = {cfg.latent_step}, K = {cfg.num_codes}, "
        f"E = {cfg.embed_dim} x {cfg.num_layers} layers, beam {cfg.beam_width} x "
        f"{cfg.expansion}, plan horizon {cfg.plan_horizon}, {cfg.eval_episodes} episodes of at "
        f"most {cfg.eval_max_steps} steps per method",
        f"final codebook usage {vq_curve[-1].get('usage', float('nan')):.2f}, perplexity "
        f"{vq_curve[-1].get('perplexity', float('nan')):.1f}",
        "",
        "| method | episodes | return | std | 95% CI of the mean | mean length | decisions/s "
        "(batch of envs) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['episodes']} | {r['return_mean']:.1f} | {r['return_std']:.1f} "
            f"| [{r['return_ci95_low']:.1f}, {r['return_ci95_high']:.1f}] "
            f"| {r['mean_length']:.0f} | {r['decisions_per_s']:.1f} |"
        )
    table = "\n".join(lines) + "\n"
    atomic_write_text(table, run_dir / "results.md")
    plot_training(state["curves"], run_dir / "training.png")
    print(table)
    print(
        f"timings (s): {json.dumps({k: round(v, 1) for k, v in state['timings'].items()})}; "
        f"this invocation {time.perf_counter() - t_start:.1f}"
    )
    return rows


if __name__ == "__main__":
    main()
