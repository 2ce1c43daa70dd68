"""TAP in goal-conditioned mode on PointMaze_Medium-v3, against GCBC on the same data.

The Trajectory Autoencoding Planner (Jiang et al. 2022, "Efficient Planning in a Compact Latent
Action Space", https://arxiv.org/abs/2208.10291) on a goal-reaching task, as the original code's
AntMaze variant: the goal is appended to the state, and plans are scored by the predicted return
of the sparse 0/1 goal reward. One script that reads top to bottom:

1. load (or collect, in a subprocess, if its folder does not exist) a LeRobot dataset of long
   PointMaze_Medium-v3 episodes driven by a noisy waypoint controller
   (:class:`~torchrl_goalplan.data.maze_expert.MazeWaypointPolicy`, D4RL maze2d-style: shortest
   cell path to a random target cell, PD control, Gaussian action noise, a new target when
   reached);
2. sample 15-step chunks with one hindsight goal each
   (:class:`~torchrl_goalplan.data.goal_chunks.GoalChunkSampler`: goal = an achieved goal of the
   chunk's own future, drawn by a goal strategy; reward = 1 when the next achieved goal is within
   the task's 0.45 m of it; discounted returns-to-go on that reward, gamma 0.998), standardise the
   tokens ``(s ++ g, a, r, R)``;
3. train the trajectory VQ-VAE, then the latent prior on its frozen codes;
4. train GCBC (:class:`~torchrl_goalplan.objectives.gcsl.GCSLLoss` on relabelled transitions with
   the same goal strategy, a deterministic tanh MLP);
5. evaluate TAP (:class:`~torchrl_goalplan.planners.latent_beam.LatentBeamPlanner` with
   ``goal_key``, the default :class:`DiscountedReturnScore` on the decoded relabelled rewards and
   returns) and GCBC on fixed test goals (``test_goals.pt`` in the run dir: for each seeded reset,
   the centre of a free cell 2-4 cells along the maze from the start cell), success = the goal
   reached at any step within ``eval_max_steps``; write ``results.md`` / ``results.csv``
   (success rate with a Wilson 95% interval, mean steps to success, decisions per second) and
   ``training.png``.

Optional variant (``--methods TAP,TAP-distance,GCBC``): ``TAP-distance`` replaces the score by
minus the distance of the decoded final position to the goal (a pluggable score, not TAP's).

Every stage checkpoints and a re-run with the same ``--run-dir`` resumes; a finished run re-run
with more ``--methods`` evaluates only the new ones (same models). Training seeds (same data,
same test goals) are pooled by ``--aggregate run1,run2,... --run-dir OUT`` (``OUT/aggregate.md``).
``--quick`` runs the
whole pipeline in a few minutes on this CPU::

    MUJOCO_GL=egl python examples/tap/train_goal.py --quick    # run dir outputs/tapgc_quick
"""

from __future__ import annotations

import os

# One thread for every OpenMP / BLAS pool (set before numpy and torch load them).
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import csv
import importlib.util
import json
import math
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch  # import torch before MuJoCo creates a GL context
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import SerialEnv
from torchrl.envs.utils import step_mdp
from torchrl.record.loggers import CSVLogger

from torchrl_goalplan.data.goal_chunks import GoalChunkSampler
from torchrl_goalplan.data.goal_strategies import FutureGeometricGoals, FutureUniformGoals
from torchrl_goalplan.data.lerobot_reader import load_lerobot_dataset, read_sidecar
from torchrl_goalplan.data.maze_expert import MazeGeometry, MazeWaypointPolicy
from torchrl_goalplan.envs import get_task, make_env
from torchrl_goalplan.envs.adapters import make_goal_env
from torchrl_goalplan.envs.test_goals import load_test_goals, save_test_goals
from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.objectives.gcsl import GCSLLoss
from torchrl_goalplan.objectives.latent_prior import LatentPriorLoss
from torchrl_goalplan.objectives.vqvae import TrajectoryVQVAELoss
from torchrl_goalplan.planners.latent_beam import LatentBeamPlanner
from torchrl_goalplan.recipes.tap import build_tap_models, return_score, tap_beam_planner
from torchrl_goalplan.training import (
    atomic_write_text,
    latest_checkpoint,
    progress_bar,
    wilson_interval,
)


def _load_sibling(name: str):
    """Imports ``examples/tap/<name>.py`` under a private module name.

    No ``sys.path`` edit, so it cannot be confused with another folder's ``train.py`` in the same
    process.
    """
    path = Path(__file__).with_name(f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"_tap_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


_tap_train = _load_sibling("train")  # examples/tap/train.py: the same optimiser, stages, plot
StageContext, make_optimizer, plot_training = (
    _tap_train.StageContext,
    _tap_train.make_optimizer,
    _tap_train.plot_training,
)
make_saver, open_run = _tap_train.make_saver, _tap_train.open_run
parse_dataclass_args, train_prior_stage, train_vqvae_stage, update = (
    _tap_train.parse_dataclass_args,
    _tap_train.train_prior_stage,
    _tap_train.train_vqvae_stage,
    _tap_train.update,
)

CHECKPOINT_FORMAT = "torchrl_goalplan/examples/tap/train_goal.py v1"
STAGES = ("vqvae", "prior", "gcbc", "eval", "done")
METHODS = ("TAP", "TAP-distance", "GCBC")


@dataclass
class Config:
    """Every setting of the recipe; defaults follow TAP's AntMaze variant where it has one."""

    # --- run
    run_dir: str = "outputs/tapgc_pointmaze"  # checkpoints, logs, results
    seed: int = 0  # training / evaluation seed
    threads: int = 1  # torch threads
    checkpoint_every: int = 500  # gradient steps between checkpoints
    quick: bool = False  # the --quick preset (applied before the other flags)
    collect_only: bool = False  # internal: collect the dataset and exit (run in a subprocess)
    aggregate: str = ""  # comma-separated finished run dirs: write <run_dir>/aggregate.md, exit
    # --- data (a LeRobot dataset of the waypoint controller; collected when missing)
    env_name: str = "PointMaze_Medium-v3"
    dataset_root: str = ""  # default: outputs/tapgc_data_<env>_<episodes>x<steps>_s<seed>
    data_seed: int = 0
    num_episodes: int = 100
    episode_steps: int = 500
    expert_noise: float = 0.3  # std of the Gaussian action noise of the controller
    # --- hindsight goals and returns
    goal_strategy: str = "future_uniform"  # or "future_geometric"
    geometric_p: float = 0.01  # p of future_geometric
    discount: float = 0.998  # TAP AntMaze: 0.998
    return_mode: str = "first_hit"  # or "cumulative" (every visit of the goal counts)
    max_return_steps: int = 0  # 0: returns to the episode's end
    # --- trajectory VQ-VAE (smaller than TAP's to fit the shared CPU)
    horizon: int = 15  # chunk length (TAP AntMaze: sequence 16)
    latent_step: int = 3
    num_codes: int = 512  # K (TAP AntMaze: 8192)
    code_dim: int = 128
    embed_dim: int = 128
    num_layers: int = 2
    num_heads: int = 4
    dropout: float = 0.1
    action_weight: float = 5.0
    batch_size: int = 256
    lr: float = 5e-4
    weight_decay: float = 0.1
    vqvae_steps: int = 3000
    prior_steps: int = 3000
    # --- GCBC baseline
    bc_steps: int = 10_000
    bc_batch_size: int = 256
    bc_lr: float = 3e-4
    bc_cells: int = 256
    # --- planner (TAP: 15 steps = 5 codes, beam 64, expansion 4, beta 0.05, alpha 500)
    plan_horizon: int = 15
    beam_width: int = 32
    expansion: int = 4
    prob_threshold: float = 0.05
    prob_weight: float = 500.0
    methods: str = "TAP,GCBC"
    # --- evaluation on fixed test goals
    num_test_goals: int = 50
    test_goal_seed: int = 1000
    test_goal_min_cells: int = 2  # goal cell at least this many cells along the maze away
    test_goal_max_cells: int = 4
    eval_max_steps: int = 200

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
        if self.goal_strategy not in ("future_uniform", "future_geometric"):
            raise ValueError(f"unknown goal_strategy {self.goal_strategy!r}")
        if not 0 < self.test_goal_min_cells <= self.test_goal_max_cells:
            raise ValueError("need 0 < test_goal_min_cells <= test_goal_max_cells")
        if self.episode_steps < self.horizon:
            raise ValueError(f"episode_steps={self.episode_steps} < horizon={self.horizon}")

    @property
    def method_list(self) -> list[str]:
        """The methods to evaluate, in order."""
        return [m.strip() for m in self.methods.split(",") if m.strip()]


# The --quick preset (README command 1): ~3 min on 2 CPU cores, data collection included (~1 min).
# A smoke run: 20 goals cannot rank the methods (docs/tap.md has the 3-seed comparison).
QUICK = dict(
    run_dir="outputs/tapgc_quick",
    num_episodes=50,
    episode_steps=400,
    discount=0.99,  # not TAP's 0.998: measured better on this task (docs/tap.md)
    num_codes=64,
    code_dim=64,
    embed_dim=64,
    num_layers=2,
    num_heads=2,
    batch_size=64,
    lr=1e-3,
    vqvae_steps=800,
    prior_steps=500,
    bc_steps=2000,
    beam_width=8,
    expansion=2,
    num_test_goals=20,
    eval_max_steps=150,
    checkpoint_every=200,
)


def parse_config(argv: list[str] | None = None) -> Config:
    """Command line -> Config: one ``--flag`` per field; ``--quick`` first, then the flags."""
    return parse_dataclass_args(Config, QUICK, argv, __doc__.split("\n")[0])


def dataset_root(cfg: Config) -> Path:
    """The dataset folder of a config."""
    default = (
        f"outputs/tapgc_data_{cfg.env_name}_{cfg.num_episodes}x{cfg.episode_steps}"
        f"_noise{cfg.expert_noise}_s{cfg.data_seed}"
    )
    return Path(cfg.dataset_root or default)


def collect(cfg: Config) -> None:
    """Collects the waypoint-controller dataset (called in a subprocess by :func:`main`)."""
    from torchrl_goalplan.data.collect import collect_dataset

    probe = make_env(cfg.env_name)
    geometry = MazeGeometry.from_env(probe)
    probe.close()
    policy = MazeWaypointPolicy(geometry, noise_std=cfg.expert_noise, seed=cfg.data_seed)
    res = collect_dataset(
        cfg.env_name,
        policy,
        root=dataset_root(cfg),
        num_episodes=cfg.num_episodes,
        episode_steps=cfg.episode_steps,
        seed=cfg.data_seed,
    )
    print(res.summary())
    print(f"waypoint controller: {policy.targets_reached} targets reached")


# ----------------------------------------------------------------------------------- test goals
def make_test_goals(cfg: Config, geometry: MazeGeometry) -> TensorDict:
    """Seeded resets, each with a goal at the centre of a free cell 2-4 cells from the start.

    The start is the env's own seeded reset; the goal cell is drawn (with a generator seeded by
    the reset seed) among the free cells whose shortest path from the start cell has between
    ``test_goal_min_cells`` and ``test_goal_max_cells`` cells.
    """
    env = make_goal_env(get_task(cfg.env_name))
    seeds = np.random.SeedSequence(cfg.test_goal_seed).generate_state(
        cfg.num_test_goals * 20, dtype=np.uint32
    )
    rows: dict[str, list] = {"reset_seed": [], "desired_goal": [], "start_achieved_goal": []}
    for s in seeds:
        obs, _ = env.reset(seed=int(s))
        start = torch.as_tensor(obs["achieved_goal"], dtype=torch.float32)
        dist = geometry.distance[:, int(geometry.cell_index(start))]
        ok = ((dist >= cfg.test_goal_min_cells) & (dist <= cfg.test_goal_max_cells)).nonzero()
        if ok.numel() == 0:
            continue
        pick = int(ok[np.random.default_rng(int(s)).integers(ok.shape[0]), 0])
        rows["reset_seed"].append(int(s))
        rows["desired_goal"].append(geometry.centers[pick])
        rows["start_achieved_goal"].append(start)
        if len(rows["reset_seed"]) == cfg.num_test_goals:
            break
    env.close()
    if len(rows["reset_seed"]) < cfg.num_test_goals:
        raise RuntimeError("could not draw enough test goals")
    return TensorDict(
        {
            "reset_seed": torch.tensor(rows["reset_seed"], dtype=torch.int64),
            "desired_goal": torch.stack(rows["desired_goal"]),
            "start_achieved_goal": torch.stack(rows["start_achieved_goal"]),
        },
        batch_size=[cfg.num_test_goals],
    )


def evaluate(policy, cfg: Config, goals: TensorDict) -> dict:
    """Runs every test goal once, in one batch of envs; success = reached at any step.

    Envs that have reached their goal stop asking the policy for actions (they get zero
    actions until the batch ends), and the batch stops when every env has succeeded.
    """
    n = goals.shape[0]

    def factory(i: int):
        return lambda: make_env(
            cfg.env_name,
            test_goals=goals,
            test_goal_offset=i,
            test_goal_stride=n,
            max_episode_steps=cfg.eval_max_steps,
        )

    env = SerialEnv(n, [factory(i) for i in range(n)])
    success = torch.zeros(n, dtype=torch.bool)
    first = torch.full((n,), -1, dtype=torch.long)
    decisions, t_policy = 0, 0.0
    t0 = time.perf_counter()
    with torch.no_grad():
        td = env.reset()
        for t in range(cfg.eval_max_steps):
            active = ~success
            action = torch.zeros(n, *env.action_spec.shape[1:])
            t1 = time.perf_counter()
            sub = policy(td[active].clone())
            t_policy += time.perf_counter() - t1
            decisions += int(active.sum())
            action[active] = sub["action"]
            td["action"] = action
            td = env.step(td)
            hit = td["next", "success"].reshape(n).bool() & ~success
            first[hit] = t + 1
            success |= hit
            td = step_mdp(td)
            if bool(success.all()):
                break
    wall = time.perf_counter() - t0
    env.close()
    return {
        "success": success.tolist(),
        "steps_to_success": first.tolist(),
        "decisions_per_s": decisions / max(t_policy, 1e-9),
        "wall_s": wall,
    }


# ----------------------------------------------------------------------------------- planning
class GoalNormalizedPlanner(TensorDictModuleBase):
    """The goal-conditioned latent planner as a TorchRL policy on raw observations and goals.

    Standardises ``"observation"`` and ``"desired_goal"`` with the dataset statistics, plans
    (the planner appends the goal to the observation), and writes the first planned action,
    de-standardised and clipped to ``[-1, 1]``.
    """

    def __init__(self, planner: LatentBeamPlanner, stats: dict):
        super().__init__()
        self.planner = planner
        self.stats = stats
        self.in_keys, self.out_keys = ["observation", "desired_goal"], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plans for every env of ``tensordict``."""
        st = self.stats
        obs = (tensordict["observation"] - st["obs_mean"]) / st["obs_std"]
        goal = (tensordict["desired_goal"] - st["goal_mean"]) / st["goal_std"]
        act = self.planner.plan(obs, goal)["action"] * st["act_std"] + st["act_mean"]
        tensordict.set("action", act.clamp(-1.0, 1.0))
        return tensordict


class DecodedDistanceScore(torch.nn.Module):
    """Variant score (not TAP's): minus the distance of the decoded final position to the goal.

    Reads the planner's decoded trajectory, whose ``"observation"`` (goal removed) and
    ``"goal"`` are standardised; de-standardises both and takes the achieved goal as
    ``observation[..., :goal_dim]`` (PointMaze: the ball's x, y).
    """

    def __init__(self, stats: dict):
        super().__init__()
        self.stats = stats

    def forward(self, trajectory: TensorDictBase) -> torch.Tensor:
        """``(M,)`` scores of ``[M, T]`` decoded trajectories."""
        st = self.stats
        g = st["goal_mean"].numel()
        pos = trajectory["observation"][:, -1] * st["obs_std"] + st["obs_mean"]
        goal = trajectory["goal"][:, -1] * st["goal_std"] + st["goal_mean"]
        return -(pos[..., :g] - goal).norm(dim=-1)


# ----------------------------------------------------------------------------------- seeds
def aggregate(run_dirs: list[str], out: Path) -> str:
    """Pools finished runs (e.g. training seeds on the same test goals) into one table.

    Reads each run's latest checkpoint (per-goal successes of every method); per method: the
    pooled success rate over all runs' goals with a Wilson 95% interval, the per-run rates, and,
    against GCBC, the paired counts (goals where only one of the two succeeded).
    """
    per_run = []
    for d in run_dirs:
        ckpt = latest_checkpoint(Path(d) / "checkpoints")
        if ckpt is None:
            raise FileNotFoundError(f"{d} has no checkpoint")
        state = torch.load(ckpt, map_location="cpu", weights_only=False)["state"]
        per_run.append({m: r["success"] for m, r in state["results"].items()})
    methods = [m for m in METHODS if all(m in r for r in per_run)]
    lines = [
        f"runs: {', '.join(run_dirs)}",
        "",
        "| method | runs | successes / goals | pooled success rate | Wilson 95% CI | per-run rates "
        "| paired vs GCBC (only this / only GCBC) |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in methods:
        k = sum(sum(r[m]) for r in per_run)
        n = sum(len(r[m]) for r in per_run)
        lo, hi = wilson_interval(k, n)
        rates = ", ".join(f"{sum(r[m]) / len(r[m]):.2f}" for r in per_run)
        paired = "-"
        if m != "GCBC" and all("GCBC" in r for r in per_run):
            only_m = sum(a and not b for r in per_run for a, b in zip(r[m], r["GCBC"], strict=True))
            only_g = sum(b and not a for r in per_run for a, b in zip(r[m], r["GCBC"], strict=True))
            paired = f"{only_m} / {only_g}"
        lines.append(
            f"| {m} | {len(per_run)} | {k} / {n} | {k / n:.3f} | [{lo:.3f}, {hi:.3f}] | {rates} "
            f"| {paired} |"
        )
    table = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(table, out / "aggregate.md")
    return table


# ----------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> list[dict]:
    """Runs (or resumes) the recipe; returns the results rows."""
    cfg = parse_config(argv)
    torch.set_num_threads(cfg.threads)
    torch.set_flush_denormal(True)
    warnings.filterwarnings("ignore", message="The value of the smallest subnormal")
    if cfg.collect_only:
        collect(cfg)
        return []
    if cfg.aggregate:
        print(aggregate([d for d in cfg.aggregate.split(",") if d], Path(cfg.run_dir)))
        return []
    run_dir = Path(cfg.run_dir)
    t_start = time.perf_counter()

    ckpt = open_run(cfg, CHECKPOINT_FORMAT)
    logger = CSVLogger(exp_name="logs", log_dir=str(run_dir))
    task = get_task(cfg.env_name)

    # ---------------------------------------------------------------- 1. dataset (LeRobot)
    root = dataset_root(cfg)
    if root.exists():
        sidecar = read_sidecar(root) or {}
        if sidecar.get("complete") is False:
            sys.exit(f"{root} is an interrupted collection; remove it or pass another root")
        print(f"data: loading the existing dataset {root}")
    else:
        # In a subprocess: torch ran ~50x slower in a process that had collected (docs/tap.md).
        cmd = [
            sys.executable, str(Path(__file__).resolve()), "--collect-only",
            "--env-name", cfg.env_name, "--dataset-root", str(root),
            "--num-episodes", str(cfg.num_episodes), "--episode-steps", str(cfg.episode_steps),
            "--expert-noise", str(cfg.expert_noise), "--data-seed", str(cfg.data_seed),
        ]  # fmt: skip
        print("data: " + " ".join(cmd))
        subprocess.run(cmd, check=True)
    data = load_lerobot_dataset(root)
    strategy = (
        FutureUniformGoals()
        if cfg.goal_strategy == "future_uniform"
        else FutureGeometricGoals(cfg.geometric_p)
    )
    sampler = GoalChunkSampler(
        data,
        cfg.horizon,
        strategy,
        success_threshold=task.success_threshold,
        discount=cfg.discount,
        return_mode=cfg.return_mode,
        max_return_steps=cfg.max_return_steps or None,
    )
    obs_dim, act_dim = data["observation"].shape[-1], data["action"].shape[-1]
    goal_dim = sampler.goal_dim
    # standardisation statistics: states and actions from the data, relabelled rewards and
    # returns from a large sample of chunks (they depend on the goal distribution)
    probe = sampler.sample(20_000)
    stats = {
        "obs_mean": data["observation"].mean(0),
        "obs_std": data["observation"].std(0).clamp_min(1e-6),
        "goal_mean": data["achieved_goal"].mean(0),
        "goal_std": data["achieved_goal"].std(0).clamp_min(1e-6),
        "act_mean": data["action"].mean(0),
        "act_std": data["action"].std(0).clamp_min(1e-6),
        "rew_mean": probe["next", "reward"].mean(),
        "rew_std": probe["next", "reward"].std().clamp_min(1e-6),
        "rtg_mean": probe["return_to_go"].mean(),
        "rtg_std": probe["return_to_go"].std().clamp_min(1e-6),
    }
    state_mean = torch.cat([stats["obs_mean"], stats["goal_mean"]])
    state_std = torch.cat([stats["obs_std"], stats["goal_std"]])
    del probe

    def chunk_batch(batch_size: int) -> TensorDict:
        c = sampler.sample(batch_size)
        return TensorDict(
            {
                "observation": (c["observation"] - state_mean) / state_std,
                "action": (c["action"] - stats["act_mean"]) / stats["act_std"],
                ("next", "reward"): (c["next", "reward"] - stats["rew_mean"]) / stats["rew_std"],
                "return_to_go": (c["return_to_go"] - stats["rtg_mean"]) / stats["rtg_std"],
            },
            batch_size=c.batch_size,
        )

    n_eps = int(data["episode"].unique().numel())
    print(
        f"dataset: {data.shape[0]} transitions, {n_eps} episodes; obs {obs_dim}, goal "
        f"{goal_dim}, action {act_dim}; {sampler.starts.numel()} chunk starts; relabelled "
        f"reward mean {float(stats['rew_mean']):.4f}, return mean {float(stats['rtg_mean']):.3f}"
    )

    # ---------------------------------------------------------------- models, losses, optimisers
    vqvae, prior = build_tap_models(obs_dim + goal_dim, act_dim, cfg)
    gcbc = GCActor(obs_dim, goal_dim, act_dim, num_cells=(cfg.bc_cells, cfg.bc_cells))
    gcbc.fit_normalization(data["observation"], data["achieved_goal"])
    vq_loss = TrajectoryVQVAELoss(vqvae, action_weight=cfg.action_weight)
    prior_loss = LatentPriorLoss(prior, vqvae)
    gcbc_loss = GCSLLoss(gcbc)  # goal "desired_goal", MSE on the deterministic action
    optimizers = {
        "vqvae": make_optimizer(vqvae, cfg.lr, cfg.weight_decay),
        "prior": make_optimizer(prior, cfg.lr, cfg.weight_decay),
        "gcbc": torch.optim.Adam(gcbc.parameters(), lr=cfg.bc_lr),
    }
    models = {"vqvae": vqvae, "prior": prior, "gcbc": gcbc}
    state = {"stage": STAGES[0], "step": 0, "results": {}, "curves": {}, "timings": {}}
    if ckpt is not None:  # the checkpoint's statistics (the probe sample is random)
        stats = ckpt["stats"]
        state_mean = torch.cat([stats["obs_mean"], stats["goal_mean"]])
        state_std = torch.cat([stats["obs_std"], stats["goal_std"]])
    save = make_saver(cfg, CHECKPOINT_FORMAT, models, optimizers, state, stats, ckpt)

    def stage_done(stage: str) -> bool:
        return STAGES.index(state["stage"]) > STAGES.index(stage)

    def timed(stage: str, t0: float) -> None:
        state["timings"][stage] = state["timings"].get(stage, 0.0) + time.perf_counter() - t0

    ctx = StageContext(state, save, logger, cfg.checkpoint_every)

    # ---------------------------------------------------------------- 2. VQ-VAE
    if not stage_done("vqvae"):
        batch = lambda: chunk_batch(cfg.batch_size)  # noqa: E731
        train_vqvae_stage(ctx, vq_loss, optimizers["vqvae"], batch, cfg.vqvae_steps, "prior")

    # ---------------------------------------------------------------- 3. prior
    if not stage_done("prior"):
        batch = lambda: chunk_batch(cfg.batch_size)  # noqa: E731
        train_prior_stage(ctx, prior_loss, optimizers["prior"], batch, cfg.prior_steps, "gcbc")

    # ---------------------------------------------------------------- 4. GCBC
    if not stage_done("gcbc"):
        start, t0 = state["step"], time.perf_counter()
        gcbc.train()
        bar = progress_bar(
            range(start, cfg.bc_steps), desc="gcbc", initial=start, total=cfg.bc_steps
        )
        for step in bar:
            out = gcbc_loss(sampler.sample_transitions(cfg.bc_batch_size))
            update(optimizers["gcbc"], out["loss_actor"], gcbc.parameters(), clip=math.inf)
            if step % 100 == 0 or step == cfg.bc_steps - 1:
                value = float(out["loss_actor"].detach())
                logger.log_scalar("gcbc/loss", value, step=step)
                bar.set_postfix(loss=f"{value:.3g}")
            if (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.bc_steps:
                timed("gcbc", t0)
                t0 = time.perf_counter()
                save("gcbc", step + 1)
        bar.close()
        timed("gcbc", t0)
        save("eval", 0)

    # ---------------------------------------------------------------- 5. evaluation
    vqvae.eval()
    prior.eval()
    gcbc.eval()
    goals_path = run_dir / "test_goals.pt"
    probe_env = make_env(cfg.env_name)
    geometry = MazeGeometry.from_env(probe_env)
    probe_env.close()
    if goals_path.exists():
        test_goals = load_test_goals(goals_path, task=cfg.env_name)
    else:
        test_goals = make_test_goals(cfg, geometry)
        save_test_goals(test_goals, goals_path, task=cfg.env_name)
    score = return_score(cfg.discount, stats)

    def make_planner(method: str) -> GoalNormalizedPlanner:
        score_fn = DecodedDistanceScore(stats) if method == "TAP-distance" else score
        planner = tap_beam_planner("TAP", vqvae, prior, cfg, score_fn, goal_key="desired_goal")
        return GoalNormalizedPlanner(planner, stats)

    # a finished run re-evaluates only the methods it has no results for (added later)
    if not stage_done("eval") or set(cfg.method_list) - set(state["results"]):
        t0 = time.perf_counter()
        for method in progress_bar(cfg.method_list, desc="evaluate"):
            if method in state["results"]:
                print(f"evaluate {method}: done (checkpoint), skipping")
                continue
            policy = gcbc if method == "GCBC" else make_planner(method)
            torch.manual_seed(cfg.seed)
            res = evaluate(policy, cfg, test_goals)
            state["results"][method] = res
            print(
                f"evaluate {method}: success {sum(res['success'])}/{len(res['success'])}, "
                f"{res['decisions_per_s']:.1f} decisions/s, {res['wall_s']:.0f} s"
            )
            save("eval", 0)
        timed("eval", t0)
        save("done", 0)

    # ---------------------------------------------------------------- results
    rows = []
    for method in cfg.method_list:
        res = state["results"][method]
        n, k = len(res["success"]), sum(res["success"])
        lo, hi = wilson_interval(k, n)
        steps = [s for s in res["steps_to_success"] if s > 0]
        rows.append(
            {
                "method": method,
                "goals": n,
                "successes": k,
                "success_rate": k / n,
                "ci95_low": lo,
                "ci95_high": hi,
                "mean_steps_to_success": sum(steps) / len(steps) if steps else float("nan"),
                "decisions_per_s": res["decisions_per_s"],
                "eval_wall_s": res["wall_s"],
            }
        )
    with open(run_dir / "results.csv.tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(run_dir / "results.csv.tmp", run_dir / "results.csv")
    vq_curve = state["curves"].get("vqvae") or [{}]
    lines = [
        f"{cfg.env_name}, dataset {root} ({data.shape[0]} transitions, {n_eps} episodes of the "
        f"waypoint controller, noise {cfg.expert_noise}), seed {cfg.seed}; goals "
        f"{cfg.goal_strategy}, returns {cfg.return_mode}, discount {cfg.discount}; "
        f"L = {cfg.latent_step}, K = "
        f"{cfg.num_codes}, E = {cfg.embed_dim} x {cfg.num_layers} layers, horizon {cfg.horizon}, "
        f"beam {cfg.beam_width} x {cfg.expansion}, plan horizon {cfg.plan_horizon}; "
        f"{cfg.num_test_goals} test goals {cfg.test_goal_min_cells}-{cfg.test_goal_max_cells} "
        f"cells away, at most {cfg.eval_max_steps} steps",
        f"final codebook usage {vq_curve[-1].get('usage', float('nan')):.2f}, perplexity "
        f"{vq_curve[-1].get('perplexity', float('nan')):.1f}; timings (s) "
        f"{json.dumps({k: round(v) for k, v in state['timings'].items()})}",
        "",
        "| method | goals | success rate | Wilson 95% CI | mean steps to success | decisions/s |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['goals']} | {r['success_rate']:.2f} ({r['successes']}) "
            f"| [{r['ci95_low']:.2f}, {r['ci95_high']:.2f}] | "
            f"{r['mean_steps_to_success']:.0f} | {r['decisions_per_s']:.1f} |"
        )
    table = "\n".join(lines) + "\n"
    atomic_write_text(table, run_dir / "results.md")
    plot_training(state["curves"], run_dir / "training.png")
    print(table)
    print(f"this invocation {time.perf_counter() - t_start:.1f} s")
    return rows


if __name__ == "__main__":
    main()
