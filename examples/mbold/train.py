r"""MBOLD on Meta-World ``reach-v3`` / ``push-v3`` from states: collect, train, plan, evaluate.

One script, top to bottom (MBOLD: Tian et al., ICLR 2021, https://arxiv.org/abs/2012.15373):

1. **data**: a random correlated-noise LeRobot dataset of 30-step episodes (collected once into
   ``dataset_root``; loaded when that folder exists);
2. **training**: the CQL-TD3 dynamical distance (``GCDistanceLoss``; goals: 50% geometric
   future states (p = 0.3), 50% proprio-neighbour negatives; reaching the goal is terminal)
   and the residual multi-step state predictor (Eq. 1); on request also the baselines' models
   (temporal-distance regression, MBOLD C.2; goal-conditioned BC), with tqdm, a TorchRL
   ``CSVLogger`` in the run dir and checkpoints every ``checkpoint_every`` steps (re-running
   with the same run dir resumes from the latest checkpoint);
3. **evaluation** on fixed test goals (``generate_test_goals``, saved in the run dir and reused;
   for push only goals that zero actions do not reach): CEM + learned distance, CEM + state
   MSE, the TD3 actor alone, Q-only random shooting (C.3), and optionally CEM + temporal
   regression, GCBC and random actions, batched over ``eval_envs`` envs; success rates with 95%
   Wilson intervals into ``results.md`` / ``results.csv``, a bar plot ``results.png`` and the
   distance heatmap of MBOLD's figure 6 (``distance_heatmap.png``).

Usage::

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python examples/mbold/train.py --quick
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python examples/mbold/train.py --run-dir outputs/mbold_full
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python examples/mbold/train.py --task push-v3 \
        --run-dir outputs/mbold_push --methods cem_distance cem_state_mse cem_temporal actor
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch  # before MuJoCo creates a GL context (torchrl_goalplan.envs imports it first too)
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import SerialEnv
from torchrl.objectives import SoftUpdate
from torchrl.record.loggers import CSVLogger

from torchrl_goalplan.data import (
    ExactMatchSuccess,
    FutureGeometricGoals,
    FutureUniformGoals,
    GoalRelabelReplayBuffer,
    ProprioNeighborGoals,
    RandomGoals,
    ThresholdSuccess,
    collect_dataset,
    load_lerobot_dataset,
)
from torchrl_goalplan.envs import generate_test_goals, get_task, load_test_goals, make_env
from torchrl_goalplan.envs.adapters import default_metaworld_reset_config
from torchrl_goalplan.envs.test_goals import save_test_goals
from torchrl_goalplan.modules import GCStateActor, GCStateQValue, make_gc_actor, make_gc_qvalue
from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.objectives.gcsl import GCSLLoss
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.objectives.temporal_distance import TemporalDistanceLoss
from torchrl_goalplan.planners import CallableCost, LastStateMSECost
from torchrl_goalplan.recipes.mbold import (
    ACHIEVED_SLICES,
    QShootingPolicy,
    StandardizedInputs,
    achieved_slice,
    make_cem_planner,
)
from torchrl_goalplan.training import (
    latest_checkpoint,
    progress_bar,
    rng_state,
    save_checkpoint,
    seed_everything,
    set_rng_state,
    wilson_interval,
)

METHODS = (
    "cem_distance",
    "cem_state_mse",
    "actor",
    "q_shooting",
    "cem_temporal",
    "gcbc",
    "random",
)
DEFAULT_METHODS = ("cem_distance", "cem_state_mse", "actor", "q_shooting")


@dataclass
class Config:
    """Every setting of the recipe; defaults are MBOLD's where it has one (see the README)."""

    # --- run ---
    run_dir: str = "outputs/mbold_reach"  # logs, checkpoints, test goals, results
    seed: int = 0  # seeds torch / numpy / random, the collection and the eval envs
    device: str = "cpu"  # device of the networks (envs and data stay on CPU)
    num_threads: int = 1  # torch intra-op threads (1: small nets, shared 2-core CPUs)
    # --- data ---
    task: str = "reach-v3"  # task of torchrl_goalplan.envs
    dataset_root: str = ""  # LeRobot dataset folder; "" -> <run_dir>/dataset
    num_episodes: int = 2000  # episodes collected if the dataset does not exist (MBOLD: 10,000)
    episode_steps: int = 30  # episode length (MBOLD: 30)
    collect_envs: int = 1  # envs stepped together while collecting
    # per-action-dim std of the collection policy's correlated noise, also used by the random
    # rollouts that make the test goals when set. None: CorrelatedNoisePolicy's default, 0.6 on
    # every dim, for the data (the test-goal generator then keeps its own default, MBOLD's
    # (0.6, 0.6, 0.3, 0.3) of table 4)
    noise_std: tuple[float, ...] | None = None
    # Meta-World reset overrides for collection, test goals and evaluation (None: the env
    # factory's MetaWorldResetConfig): the hand's initial height (m) and, for push, the box
    # +-reset_obj_offset (m) around the hand's initial xy in which the puck is reset
    reset_hand_z: float | None = None
    reset_obj_offset: float | None = None
    # --- distance (GCDistanceLoss, MBOLD appendix A.1) ---
    distance_cells: tuple[int, ...] = (256, 256)  # hidden widths of critic and actor (MLPs)
    distance_batch_size: int = 64  # transitions per update (MBOLD: 64)
    distance_lr: float = 3e-4  # Adam lr of critics and actor (MBOLD: 3e-4)
    alpha_lr: float = 1e-3  # Adam lr of the CQL log-alpha (MBOLD: 1e-3)
    gamma: float = 0.8  # discount (MBOLD: 0.8)
    cql_tau: float = 3.0  # Lagrangian CQL slack (MBOLD: 3.0)
    polyak: float = 0.995  # SoftUpdate eps of the target networks (MBOLD: 0.995)
    policy_delay: int = 1  # actor update every N critic updates (MBOLD's code: 1)
    geometric_p: float = 0.3  # p of the geometric future offset of positive goals
    # goal indicator of the relabelled transitions: "exact" = s_{t+1}'s hand position equals the
    # goal (MBOLD's 1[s_{t+1} = g], its code's "goal index == t + 1"); "threshold" = within the
    # task's success threshold (0.05 m: on random reach data ~97% of all relabelled goals, the
    # negatives included, count as reached, and the distance learns nothing)
    train_success: str = "exact"
    # standardise s and g (dataset mean / std) before the critic and actor MLPs: raw positions
    # differ by mm-cm, which the MLPs resolve badly (Q then ignores the goal)
    distance_input_norm: bool = True
    # also feed (g - s[0:3]) / 1 cm, the goal relative to the hand, to the critic and actor:
    # without it the critic ignores the goal (it would have to resolve mm-scale differences of
    # two inputs; measured: the same Q for goals 0-16 cm away, after 3k and 15k steps)
    distance_relative_goal: bool = True
    negative_fraction: float = 0.5  # fraction of proprio-neighbour negative goals per batch
    # fraction of goals drawn uniformly from the whole dataset, taken out of the negatives'
    # share (deviation from MBOLD, default 0: its goals are all within ~6 cm of the hand on
    # reach, so the distance to farther goals is pure extrapolation, see docs/mbold.md)
    random_goal_fraction: float = 0.0
    # --- predictor (ResidualStatePredictor + MultiStepPredictionLoss, Eq. 1) ---
    predictor_cells: tuple[int, ...] = (256, 256)  # hidden widths of the residual MLP
    predictor_batch_size: int = 64  # windows of horizon + 1 steps per update
    predictor_lr: float = 1e-3  # Adam lr of the predictor
    # per-dim divisor of the Eq. 1 errors: "delta" = std of the one-step residual s' - s (so the
    # hand's mm-scale motion is not drowned by the puck quaternion's sign flips), "none" = raw l2
    predictor_error_scale: str = "delta"
    # feed s[0:18] - s[18:36] (current minus previous frame of Meta-World's stacked observation:
    # the velocity, which the hand's lagged mocap dynamics need) to the MLP as extra inputs
    predictor_velocity_features: bool = True
    # --- schedule ---
    steps: int = 20_000  # training steps (one distance and one predictor update each)
    log_every: int = 100  # steps between logger writes
    checkpoint_every: int = 2000  # steps between checkpoints (and at the end)
    keep_checkpoints: int = 2  # newest checkpoints kept on disk
    # --- evaluation ---
    num_goals: int = 100  # fixed test goals (MBOLD: 100)
    goal_seed: int = 1234  # seed of generate_test_goals
    # steps of the random rollouts that make test goals (None: the task's episode length; object
    # tasks use 60: since the push reset fix, 30 random steps almost never move the puck 5 cm)
    test_goal_horizon: int | None = None
    eval_envs: int = 10  # envs stepped together (SerialEnv)
    eval_steps: int = 30  # steps per test episode (MBOLD: the 30-step episodes)
    methods: tuple[str, ...] = DEFAULT_METHODS  # subset of METHODS to evaluate
    # --- temporal-distance regression baseline (MBOLD C.2; trained only for "cem_temporal") ---
    temporal_maxdist: float = 10.0  # clip of the regression target (MBOLD: 10)
    temporal_cells: tuple[int, ...] = (256,) * 5  # 5 FC layers of 256 (MBOLD C.2)
    # --- CEM (MBOLD table 3) ---
    cem_candidates: int = 200  # samples per iteration
    cem_iterations: int = 3  # CEM iterations
    cem_elites: int = 10  # elites
    cem_horizon: int = 13  # planned actions = predictor horizon
    cem_replan_every: int = 6  # actions executed per plan
    cem_beta: float = 0.5  # correlated-noise coefficient
    cem_warm_start: bool = True  # start from the shifted previous mean (False: MBOLD's restart)
    cem_bf16: bool = False  # model and cost matmuls in bfloat16 (planner autocast_dtype)
    shooting_actions: int = 100  # random actions of the Q-only shooting baseline (MBOLD C.3)
    heatmap_half_width: float = 0.1  # half width (m) of the x-y grid of the distance heatmap
    extra: dict = field(default_factory=dict)  # free-form notes stored in the checkpoint

    def __post_init__(self) -> None:
        """Validates the settings."""
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown methods {bad}; choose from {METHODS}")
        if self.steps < 0 or self.checkpoint_every < 1 or self.log_every < 1:
            raise ValueError(
                f"need steps >= 0 and checkpoint_every, log_every >= 1, got {self.steps}, "
                f"{self.checkpoint_every}, {self.log_every}"
            )
        if self.train_success not in ("exact", "threshold"):
            raise ValueError(
                f"train_success must be 'exact' or 'threshold', got {self.train_success!r}"
            )
        if self.predictor_error_scale not in ("delta", "none"):
            raise ValueError(
                "predictor_error_scale must be 'delta' or 'none', got "
                f"{self.predictor_error_scale!r}"
            )
        if not 0.0 <= self.negative_fraction <= 1.0:
            raise ValueError(f"negative_fraction must be in [0, 1], got {self.negative_fraction}")
        if not 0.0 <= self.random_goal_fraction <= self.negative_fraction:
            raise ValueError(
                "random_goal_fraction must be in [0, negative_fraction], got "
                f"{self.random_goal_fraction} (negative_fraction {self.negative_fraction})"
            )
        if self.noise_std is not None and (
            len(self.noise_std) not in (1, get_task(self.task).action_dim)
            or min(self.noise_std) < 0
        ):
            raise ValueError(
                f"noise_std needs 1 or {get_task(self.task).action_dim} non-negative values, "
                f"got {self.noise_std}"
            )
        overrides = self.reset_hand_z is not None or self.reset_obj_offset is not None
        if overrides and get_task(self.task).family != "metaworld":
            raise ValueError(
                f"reset_hand_z / reset_obj_offset apply to Meta-World tasks, not {self.task}"
            )
        if self.reset_obj_offset is not None and self.reset_obj_offset <= 0:
            raise ValueError(f"reset_obj_offset must be > 0, got {self.reset_obj_offset}")
        if self.cem_horizon + 1 > self.episode_steps:
            raise ValueError(
                f"cem_horizon + 1 = {self.cem_horizon + 1} windows do not fit in "
                f"{self.episode_steps}-step episodes"
            )

    @property
    def dataset_path(self) -> Path:
        """Dataset folder."""
        return Path(self.dataset_root) if self.dataset_root else Path(self.run_dir) / "dataset"

    @property
    def env_kwargs(self) -> dict:
        """Reset parameters passed to ``make_env`` / ``generate_test_goals`` (empty: defaults)."""
        kwargs: dict = {}
        if self.reset_hand_z is not None:
            base = default_metaworld_reset_config(self.task)
            kwargs["hand_low"] = (*base.hand_low[:2], self.reset_hand_z)
            kwargs["hand_high"] = (*base.hand_high[:2], self.reset_hand_z)
        if self.reset_obj_offset is not None:
            kwargs["obj_offset"] = self.reset_obj_offset
        return kwargs

    @property
    def policy_std(self) -> float | tuple[float, ...] | None:
        """``std`` of the correlated-noise policy (None: the policy's default)."""
        if self.noise_std is None:
            return None
        return self.noise_std[0] if len(self.noise_std) == 1 else tuple(self.noise_std)


QUICK = {  # ~3-5 min on 2 CPU cores
    "run_dir": "outputs/mbold_reach_quick",
    "num_episodes": 200,
    "steps": 3000,
    "checkpoint_every": 1000,
    "num_goals": 20,
}


# ----------------------------------------------------------------------------- data
def load_or_collect(cfg: Config) -> TensorDict:
    """Loads the dataset, collecting it first if its folder does not exist."""
    root = cfg.dataset_path
    if not root.exists():
        print(f"collecting {cfg.num_episodes} random episodes of {cfg.task} into {root}")
        collect_dataset(
            cfg.task,
            "correlated_noise",
            root=root,
            num_episodes=cfg.num_episodes,
            episode_steps=cfg.episode_steps,
            num_envs=cfg.collect_envs,
            seed=cfg.seed,
            policy_kwargs={"std": cfg.policy_std},
            env_kwargs=cfg.env_kwargs,
        )
    data = load_lerobot_dataset(root)
    n_eps = int(data["episode"].unique().numel())
    print(f"dataset {root}: {n_eps} episodes, {data.shape[0]} transitions")
    return data


def make_buffers(cfg: Config, data: TensorDict) -> tuple:
    """Goal-relabelling buffer for the distance, slice buffer for the predictor."""
    n = data.shape[0]
    neg, rand = cfg.negative_fraction, cfg.random_goal_fraction
    strategies = {FutureGeometricGoals(cfg.geometric_p): 1.0 - neg}
    if neg - rand > 0:
        strategies[ProprioNeighborGoals(1)] = neg - rand
    if rand > 0:
        strategies[RandomGoals()] = rand
    distance_rb = GoalRelabelReplayBuffer(
        strategies,
        success_fn=ThresholdSuccess.for_task(cfg.task)
        if cfg.train_success == "threshold"
        else ExactMatchSuccess(),
        terminate_on_success=True,
        storage=LazyTensorStorage(n),
        batch_size=cfg.distance_batch_size,
    )
    distance_rb.extend(data)
    window = cfg.cem_horizon + 1
    predictor_rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n),
        sampler=SliceSampler(slice_len=window, traj_key="episode", strict_length=True),
        batch_size=cfg.predictor_batch_size * window,
    )
    predictor_rb.extend(data.select("observation", "action", "episode"))
    return distance_rb, predictor_rb


def make_temporal_buffer(cfg: Config, data: TensorDict) -> GoalRelabelReplayBuffer:
    """Pairs (s_t, goal of s_{t'}), t' uniform after t, with ``("goal_info", "offset")``."""
    rb = GoalRelabelReplayBuffer(
        {FutureUniformGoals(): 1.0},
        storage=LazyTensorStorage(data.shape[0]),
        batch_size=cfg.distance_batch_size,
    )
    rb.extend(data)
    return rb


# ----------------------------------------------------------------------------- models
class PairMLP(nn.Module):
    """``d(s, g) = MLP([s, g])`` with batch-norm + ReLU after each hidden layer (MBOLD C.2)."""

    default_in_keys = ("observation", "desired_goal")

    def __init__(self, obs_dim: int, goal_dim: int, cells: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim + goal_dim
        for c in cells:
            layers += [nn.Linear(width, c), nn.BatchNorm1d(c), nn.ReLU()]
            width = c
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Returns ``(*B, 1)`` distances."""
        x = torch.cat([observation, goal], -1)
        return self.net(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], 1)


def make_models(cfg: Config, data: TensorDict) -> dict:
    """Networks, losses, optimisers and the target updater."""
    spec = get_task(cfg.task)
    obs_dim, goal_dim, act_dim = spec.obs_dim, spec.goal_dim, spec.action_dim
    rel = cfg.distance_relative_goal
    in_dim = obs_dim + (goal_dim if rel else 0)
    actor_net = GCStateActor(in_dim, goal_dim, act_dim, num_cells=cfg.distance_cells)
    qvalue_net = GCStateQValue(in_dim, goal_dim, act_dim, num_cells=cfg.distance_cells)
    if cfg.distance_input_norm or rel:
        obs, goal = data["observation"], data["achieved_goal"]
        sl = achieved_slice(cfg.task)
        actor_net = StandardizedInputs(actor_net, obs, goal, relative=rel, goal_slice=sl)
        qvalue_net = StandardizedInputs(qvalue_net, obs, goal, relative=rel, goal_slice=sl)
    actor = make_gc_actor(actor_net)
    qvalue = make_gc_qvalue(qvalue_net)
    dist_loss = GCDistanceLoss(actor, qvalue, gamma=cfg.gamma, cql_tau=cfg.cql_tau).to(cfg.device)
    updater = SoftUpdate(dist_loss, eps=cfg.polyak)
    diff = None
    if cfg.predictor_velocity_features and spec.family == "metaworld":
        half = obs_dim // 2  # Meta-World: [frame t (18), frame t-1 (18)]
        diff = (range(half), range(half, obs_dim))
    predictor = ResidualStatePredictor(
        obs_dim, act_dim, num_cells=cfg.predictor_cells, difference_indices=diff
    )
    predictor.fit_normalization(data["observation"], data["next", "observation"])
    predictor = predictor.to(cfg.device)
    pred_loss = MultiStepPredictionLoss(
        predictor,
        horizon=cfg.cem_horizon,
        error_scale=predictor.delta_scale.clone() if cfg.predictor_error_scale == "delta" else None,
    ).to(cfg.device)
    optims = {
        "critic": torch.optim.Adam(
            dist_loss.qvalue_network_params.values(True, True), lr=cfg.distance_lr
        ),
        "actor": torch.optim.Adam(
            dist_loss.actor_network_params.values(True, True), lr=cfg.distance_lr
        ),
        "alpha": torch.optim.Adam([dist_loss.log_alpha], lr=cfg.alpha_lr),
        "predictor": torch.optim.Adam(predictor.parameters(), lr=cfg.predictor_lr),
    }
    out = {
        "distance_loss": dist_loss,
        "updater": updater,
        "predictor": predictor,
        "prediction_loss": pred_loss,
        "optims": optims,
    }
    if "cem_temporal" in cfg.methods:
        net = PairMLP(in_dim, goal_dim, cfg.temporal_cells)
        net = StandardizedInputs(
            net,
            data["observation"],
            data["achieved_goal"],
            relative=rel,
            goal_slice=achieved_slice(cfg.task),
        )
        module = TensorDictModule(net, ["observation", "desired_goal"], ["distance"])
        tloss = TemporalDistanceLoss(module, maxdist=cfg.temporal_maxdist).to(cfg.device)
        out["temporal_loss"] = tloss
        optims["temporal"] = torch.optim.Adam(
            tloss.distance_network_params.values(True, True), lr=cfg.distance_lr
        )
    if "gcbc" in cfg.methods:  # goal-conditioned BC on uniform future goals (GCSL relabelling)
        net = GCStateActor(in_dim, goal_dim, act_dim, num_cells=cfg.distance_cells)
        net = StandardizedInputs(
            net,
            data["observation"],
            data["achieved_goal"],
            relative=rel,
            goal_slice=achieved_slice(cfg.task),
        )
        gcbc = GCSLLoss(make_gc_actor(net)).to(cfg.device)
        out["gcbc_loss"] = gcbc
        optims["gcbc"] = torch.optim.Adam(
            gcbc.actor_network_params.values(True, True), lr=cfg.distance_lr
        )
    return out


# ----------------------------------------------------------------------------- training
def train(cfg: Config, m: dict, distance_rb, predictor_rb, run_dir: Path, temporal_rb=None) -> int:
    """Trains (or resumes) for ``cfg.steps`` steps; returns the number of steps run now."""
    ckpt_dir = run_dir / "checkpoints"
    dist_loss, pred_loss, optims = m["distance_loss"], m["prediction_loss"], m["optims"]
    start = 0
    ckpt = latest_checkpoint(ckpt_dir)
    if ckpt is not None:
        state = torch.load(ckpt, map_location=cfg.device, weights_only=False)
        dist_loss.load_state_dict(state["distance_loss"])
        m["predictor"].load_state_dict(state["predictor"])
        for name, key in (("temporal_loss", "temporal"), ("gcbc_loss", "gcbc")):
            if name in m:
                if key not in state:
                    raise ValueError(
                        f"{ckpt} has no {key} model: evaluate it only in a run dir trained with it"
                    )
                m[name].load_state_dict(state[key])
        for name, opt in optims.items():
            opt.load_state_dict(state["optims"][name])
        set_rng_state(state["rng"])
        start = int(state["step"])
        print(f"resumed from {ckpt} (step {start})")
    if start >= cfg.steps:
        print(f"training already finished ({start} >= {cfg.steps} steps)")
        return 0
    logger = CSVLogger(exp_name="logs", log_dir=str(run_dir))

    def checkpoint(step: int) -> None:
        payload = {
            "step": step,
            "config": dataclasses.asdict(cfg),
            "distance_loss": dist_loss.state_dict(),
            "predictor": m["predictor"].state_dict(),
            **({"temporal": m["temporal_loss"].state_dict()} if "temporal_loss" in m else {}),
            **({"gcbc": m["gcbc_loss"].state_dict()} if "gcbc_loss" in m else {}),
            "optims": {k: o.state_dict() for k, o in optims.items()},
            "rng": rng_state(),
        }
        save_checkpoint(ckpt_dir, step, payload, cfg.keep_checkpoints)

    dist_loss.train()
    bar = progress_bar(range(start, cfg.steps), desc="train", initial=start, total=cfg.steps)
    t0 = time.time()
    for step in bar:
        # distance: TD3 + Lagrangian CQL (MBOLD appendix A.1)
        batch = distance_rb.sample().to(cfg.device)
        out = dist_loss(batch)
        update_actor = step % cfg.policy_delay == 0
        total = out["loss_qvalue"] + out["loss_cql"] + out["loss_alpha"]
        if update_actor:
            total = total + out["loss_actor"]
        for name in ("critic", "actor", "alpha"):
            optims[name].zero_grad()
        total.backward()
        optims["critic"].step()
        optims["alpha"].step()
        if update_actor:
            optims["actor"].step()
        m["updater"].step()
        # predictor: multi-step l2 (Eq. 1) on [B, h + 1] windows
        windows = predictor_rb.sample().to(cfg.device).reshape(-1, cfg.cem_horizon + 1)
        pout = pred_loss(windows)
        optims["predictor"].zero_grad()
        pout["loss_prediction"].backward()
        optims["predictor"].step()
        if temporal_rb is not None:  # uniform-future pairs: temporal regression and GCBC
            pairs = temporal_rb.sample().to(cfg.device)
            if "temporal_loss" in m:  # temporal-distance regression baseline (MBOLD C.2)
                tout = m["temporal_loss"](pairs)
                optims["temporal"].zero_grad()
                tout["loss_distance"].backward()
                optims["temporal"].step()
            if "gcbc_loss" in m:  # goal-conditioned behaviour cloning
                bout = m["gcbc_loss"](pairs)
                optims["gcbc"].zero_grad()
                bout["loss_actor"].backward()
                optims["gcbc"].step()
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            scalars = {
                "loss_qvalue": out["loss_qvalue"],
                "loss_cql": out["loss_cql"],
                "loss_actor": out["loss_actor"],
                "alpha": out["alpha"],
                "cql_penalty": out["cql_penalty"],
                "q_data": out["pred_value"].mean(),
                "success_fraction": batch["next", "success"].float().mean(),
                "loss_prediction": pout["loss_prediction"],
                "prediction_error_first": pout["error_per_step"][0],
                "prediction_error_last": pout["error_last"],
            }
            if "temporal_loss" in m:
                scalars["loss_temporal"] = tout["loss_distance"]
            if "gcbc_loss" in m:
                scalars["loss_gcbc"] = bout["loss_actor"]
            for k, v in scalars.items():
                logger.log_scalar(k, float(v.detach()), step=done)
            logger.log_scalar("steps_per_second", (done - start) / (time.time() - t0), done)
            bar.set_postfix(
                q=f"{float(out['loss_qvalue']):.3f}",
                cql=f"{float(out['cql_penalty']):.2f}",
                pred=f"{float(pout['error_last']):.2e}",
            )
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            checkpoint(done)
    bar.close()
    return cfg.steps - start


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def passive_final_distance(cfg: Config, goals: TensorDict) -> torch.Tensor:
    """Final achieved-goal distance to each test goal when the arm does nothing (zero actions)."""
    env = make_env(
        cfg.task,
        seed=cfg.seed,
        max_episode_steps=cfg.eval_steps,
        test_goals=goals,
        **cfg.env_kwargs,
    )
    zeros = torch.zeros(env.action_spec.shape)

    def still(td):
        td["action"] = zeros
        return td

    out = []
    for _ in range(goals.shape[0]):  # resets cycle through the goals in order
        td = env.reset()
        ro = env.rollout(cfg.eval_steps, still, auto_reset=False, tensordict=td)
        out.append((ro["next", "achieved_goal"][-1] - td["desired_goal"]).norm())
    env.close()
    return torch.stack(out)


def test_goals_for(cfg: Config, run_dir: Path) -> TensorDict:
    """Loads the run's test goals, generating and saving them on first use.

    Object tasks (push): the generator keeps rollouts whose object moved more than the
    threshold, but after some resets the puck slides several cm on its own (measured: with zero
    actions it reached 1 of 2 generated goals). Such goals test nothing, so for object tasks 3x
    the goals are generated and only those that zero actions do *not* reach are kept (the
    first ``num_goals``).
    """
    obj = achieved_slice(cfg.task).start != 0
    suffix = "_active" if obj else ""
    path = run_dir / f"test_goals_{cfg.task}_n{cfg.num_goals}_seed{cfg.goal_seed}{suffix}.pt"
    if path.exists():
        return load_test_goals(path, task=cfg.task)
    goal_std = None
    if cfg.noise_std is not None:  # the same random policy as the data (MBOLD: held-out rollouts)
        act_dim = get_task(cfg.task).action_dim
        goal_std = tuple(cfg.noise_std) * (act_dim if len(cfg.noise_std) == 1 else 1)
    if not obj:
        goals = generate_test_goals(
            cfg.task,
            cfg.num_goals,
            seed=cfg.goal_seed,
            horizon=cfg.test_goal_horizon,
            noise_std=goal_std,
            **cfg.env_kwargs,
        )
    else:
        pool = generate_test_goals(
            cfg.task,
            3 * cfg.num_goals,
            seed=cfg.goal_seed,
            horizon=cfg.test_goal_horizon or 60,
            noise_std=goal_std,
            **cfg.env_kwargs,
        )
        passive = passive_final_distance(cfg, pool)
        keep = passive > get_task(cfg.task).success_threshold
        print(
            f"test goals: {int((~keep).sum())}/{pool.shape[0]} generated goals are reached with "
            f"zero actions (the object slides after the reset) and were dropped"
        )
        goals = pool[keep][: cfg.num_goals]
        if goals.shape[0] < cfg.num_goals:
            print(f"only {goals.shape[0]} active test goals (asked for {cfg.num_goals})")
    save_test_goals(goals, path, task=cfg.task)
    return goals


def make_policy(cfg: Config, method: str, m: dict, env) -> object:
    """The controller of one evaluated method."""
    dist_loss = m["distance_loss"]
    if method in ("actor", "gcbc"):
        src = dist_loss if method == "actor" else m["gcbc_loss"]
        actor = src.actor_network
        params = src.actor_network_params

        def policy(td):
            with params.to_module(actor):
                return actor(td)

        return policy
    if method == "random":  # uniform random actions: the chance level of the test goals

        def random_policy(td):
            td["action"] = env.action_spec.rand()
            return td

        return random_policy
    if method == "q_shooting":
        return QShootingPolicy(dist_loss, env.action_spec, cfg.shooting_actions)
    if method == "cem_temporal":
        tloss = m["temporal_loss"]

        def temporal(state, goal):  # regressed min(steps, maxdist) (MBOLD C.2)
            td = TensorDict(observation=state, desired_goal=goal, batch_size=state.shape[:1])
            return tloss.distance(td)

        cost = CallableCost(temporal)
    elif method == "cem_distance":

        def distance(state, goal):  # learned steps-to-goal, MBOLD Eq. 3 (min of twin Q)
            td = TensorDict(observation=state, desired_goal=goal, batch_size=state.shape[:1])
            return dist_loss.distance(td)

        cost = CallableCost(distance)
    else:
        sl = achieved_slice(cfg.task)
        cost = LastStateMSECost(indices=list(range(sl.start, sl.stop)))
    dtype = torch.bfloat16 if cfg.cem_bf16 else None
    return make_cem_planner(m["predictor"], cost, env, cfg, autocast_dtype=dtype)


@torch.no_grad()
def evaluate(cfg: Config, m: dict, goals: TensorDict) -> list[dict]:
    """Success rate of every method on the test goals (final distance <= threshold)."""
    spec = get_task(cfg.task)
    n_goals = goals.shape[0]
    n_envs = min(cfg.eval_envs, n_goals)
    rounds = math.ceil(n_goals / n_envs)
    m["distance_loss"].eval()
    m["predictor"].eval()
    for name in ("temporal_loss", "gcbc_loss"):
        if name in m:
            m[name].eval()
    rows = []
    for method in cfg.methods:
        torch.manual_seed(cfg.seed)
        env = SerialEnv(
            n_envs,
            [
                partial(
                    make_env,
                    cfg.task,
                    seed=cfg.seed + i,
                    max_episode_steps=cfg.eval_steps,
                    test_goals=goals,
                    test_goal_offset=i,
                    test_goal_stride=n_envs,
                    **cfg.env_kwargs,
                )
                for i in range(n_envs)
            ],
        )
        policy = make_policy(cfg, method, m, env)
        final_dist: dict[int, float] = {}
        t0 = time.time()
        for _ in progress_bar(range(rounds), desc=f"eval {method}", leave=False):
            ro = env.rollout(cfg.eval_steps, policy, break_when_any_done=False)
            desired = ro["desired_goal"][:, 0]
            achieved = ro["next", "achieved_goal"][:, -1]
            # which test goal each env ran (resets cycle through offset + k * stride)
            idx = torch.cdist(desired, goals["desired_goal"]).argmin(-1)
            for j, d in zip(idx.tolist(), (achieved - desired).norm(dim=-1).tolist(), strict=True):
                final_dist.setdefault(j, d)
        env.close()
        n = len(final_dist)
        succ = sum(d <= spec.success_threshold for d in final_dist.values())
        lo, hi = wilson_interval(succ, n)
        rows.append(
            {
                "method": method,
                "successes": succ,
                "episodes": n,
                "success_rate": succ / max(n, 1),
                "ci95_low": lo,
                "ci95_high": hi,
                "mean_final_distance": float(np.mean(list(final_dist.values()))),
                "eval_seconds": time.time() - t0,
            }
        )
    return rows


def write_results(rows: list[dict], run_dir: Path, cfg: Config, train_seconds: float) -> str:
    """Writes results.csv and results.md; returns the markdown table."""
    with open(run_dir / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [
        f"task {cfg.task}, {rows[0]['episodes']} test goals, seed {cfg.seed}, "
        f"{cfg.steps} training steps (this invocation trained for {train_seconds:.0f} s)",
        "",
        "| method | success | rate | 95% CI (Wilson) | mean final distance (m) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['successes']}/{r['episodes']} | {r['success_rate']:.1%} | "
            f"[{r['ci95_low']:.1%}, {r['ci95_high']:.1%}] | {r['mean_final_distance']:.3f} |"
        )
    table = "\n".join(lines) + "\n"
    (run_dir / "results.md").write_text(table)
    return table


def plot_results(rows: list[dict], path: Path, title: str) -> None:
    """Bar chart of the success rates with their 95% Wilson intervals (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["method"] for r in rows]
    rate = np.array([r["success_rate"] for r in rows])
    err = np.array(
        [
            [r["success_rate"] - r["ci95_low"] for r in rows],
            [r["ci95_high"] - r["success_rate"] for r in rows],
        ]
    ).clip(min=0.0)  # rounding: the Wilson bound of 100% can sit 1e-16 below 1
    fig, ax = plt.subplots(figsize=(1.6 * len(rows) + 1.5, 3.2))
    ax.bar(names, 100 * rate, yerr=100 * err, capsize=4, color="tab:blue")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@torch.no_grad()
def distance_heatmap(cfg: Config, m: dict, data: TensorDict, goals: TensorDict, run_dir: Path):
    """MBOLD figure 6: the distances as the end effector (reach) or object (push) moves.

    The goal is test goal 0; the state is the first dataset state with the achieved-goal part
    (hand for reach, puck for push; current and previous frame, i.e. at rest) moved to each
    point of an x-y grid at the goal's height. One panel per distance: the learned (CQL-TD3)
    distance, the temporal regression when trained, and the state MSE. Writes
    ``distance_heatmap.png`` and ``distance_heatmap.pt`` (grid, distances, goal).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = get_task(cfg.task)
    if spec.family != "metaworld":
        return None
    sl = achieved_slice(cfg.task)
    goal = goals["desired_goal"][0].to(cfg.device)
    w, n = cfg.heatmap_half_width, 41
    xs = torch.linspace(-w, w, n) + float(goal[0])
    ys = torch.linspace(-w, w, n) + float(goal[1])
    gx, gy = torch.meshgrid(xs, ys, indexing="xy")  # (n, n): rows are y, columns x
    pos = torch.stack([gx, gy, torch.full_like(gx, float(goal[2]))], -1).reshape(-1, 3)
    pos = pos.to(cfg.device)
    obs = data["observation"][0].to(cfg.device).expand(pos.shape[0], -1).clone()
    half = spec.obs_dim // 2
    obs[:, sl] = pos
    obs[:, half + sl.start : half + sl.stop] = pos
    td = TensorDict(
        observation=obs, desired_goal=goal.expand(pos.shape[0], -1), batch_size=obs.shape[:1]
    )
    m["distance_loss"].eval()
    panels = {"learned distance (CQL-TD3)": m["distance_loss"].distance(td)}
    if "temporal_loss" in m:
        m["temporal_loss"].eval()
        panels["temporal regression"] = m["temporal_loss"].distance(td)
    panels["state MSE (x 1e4)"] = 1e4 * (pos - goal).pow(2).mean(-1)
    maps = {k: v.reshape(n, n).cpu() for k, v in panels.items()}
    torch.save(
        {
            "x": xs,
            "y": ys,
            "distance": maps["learned distance (CQL-TD3)"],
            "maps": maps,
            "goal": goal.cpu(),
        },
        run_dir / "distance_heatmap.pt",
    )
    what = "hand" if sl.start == 0 else "object"
    fig, axes = plt.subplots(1, len(maps), figsize=(4.2 * len(maps), 3.6), squeeze=False)
    for ax, (name, dist) in zip(axes[0], maps.items(), strict=True):
        log = name.startswith("learned")
        im = ax.imshow(
            dist.clamp_min(1.0 if log else 0.0).numpy(),
            origin="lower",
            cmap="viridis",
            norm=matplotlib.colors.LogNorm() if log else None,
            extent=[float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1])],
        )
        ax.plot(float(goal[0]), float(goal[1]), marker="*", color="red", markersize=12)
        ax.set_xlabel(f"{what} x (m)")
        ax.set_ylabel(f"{what} y (m)")
        ax.set_title(name + (" (log)" if log else ""), fontsize=9)
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(run_dir / "distance_heatmap.png", dpi=120)
    plt.close(fig)
    return maps["learned distance (CQL-TD3)"]


# ----------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> Config:
    """Builds the config: defaults, then ``--quick``, then explicit flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small end-to-end preset (~3-5 min)")
    p.add_argument("--run-dir")
    p.add_argument("--dataset-root")
    p.add_argument("--seed", type=int)
    p.add_argument("--steps", type=int, help="training steps")
    p.add_argument("--episodes", type=int, dest="num_episodes", help="episodes to collect")
    p.add_argument("--goals", type=int, dest="num_goals", help="test goals")
    p.add_argument("--goal-seed", type=int)
    p.add_argument("--test-goal-horizon", type=int, help="steps of the goal-making rollouts")
    p.add_argument("--episode-steps", type=int, help="steps of the collected episodes")
    p.add_argument("--eval-steps", type=int, help="steps per test episode")
    p.add_argument(
        "--noise-std",
        type=float,
        nargs="+",
        help="collection noise std (1 or action-dim values; also used for the test goals)",
    )
    p.add_argument("--reset-hand-z", type=float, help="Meta-World: initial hand height (m)")
    p.add_argument("--reset-obj-offset", type=float, help="push: puck within +-this of the hand")
    p.add_argument("--eval-envs", type=int)
    p.add_argument("--checkpoint-every", type=int)
    p.add_argument("--cem-candidates", type=int)
    p.add_argument("--methods", nargs="+", choices=METHODS)
    p.add_argument("--task", choices=tuple(ACHIEVED_SLICES))
    p.add_argument("--cem-bf16", dest="cem_bf16", action="store_true", default=None)
    p.add_argument("--train-success", choices=("exact", "threshold"))
    p.add_argument("--negative-fraction", type=float)
    p.add_argument("--random-goal-fraction", type=float)
    p.add_argument("--no-relative-goal", dest="distance_relative_goal", action="store_false")
    p.set_defaults(distance_relative_goal=None)
    p.add_argument("--no-distance-input-norm", dest="distance_input_norm", action="store_false")
    p.set_defaults(distance_input_norm=None)
    args = vars(p.parse_args(argv))
    values = dict(QUICK) if args.pop("quick") else {}
    for key, value in args.items():
        if value is not None:
            values[key] = tuple(value) if isinstance(value, list) else value
    return Config(**values)


def main(argv: list[str] | None = None) -> list[dict]:
    """Runs the recipe; returns the result rows."""
    cfg = parse_args(argv)
    t_start = time.time()
    torch.set_num_threads(cfg.num_threads)
    torch.set_flush_denormal(True)  # converged CEM stds underflow; denormals are ~100x slower
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(cfg.seed)
    data = load_or_collect(cfg)
    distance_rb, predictor_rb = make_buffers(cfg, data)
    models = make_models(cfg, data)
    t0 = time.time()
    need_pairs = "temporal_loss" in models or "gcbc_loss" in models
    temporal_rb = make_temporal_buffer(cfg, data) if need_pairs else None
    train(cfg, models, distance_rb, predictor_rb, run_dir, temporal_rb)
    train_seconds = time.time() - t0
    goals = test_goals_for(cfg, run_dir)
    rows = evaluate(cfg, models, goals)
    table = write_results(rows, run_dir, cfg, train_seconds)
    plot_results(rows, run_dir / "results.png", f"{cfg.task}, seed {cfg.seed}, {cfg.steps} steps")
    distance_heatmap(cfg, models, data, goals, run_dir)
    print(table)
    print(f"results in {run_dir / 'results.md'}; total wall time {time.time() - t_start:.0f} s")
    return rows


if __name__ == "__main__":
    main()
