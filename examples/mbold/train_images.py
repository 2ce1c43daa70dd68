r"""MBOLD from 64x64 images: conv CQL-TD3 distance, conv frame predictor, CEM on predicted frames.

The image version of ``train.py`` (MBOLD: Tian et al., ICLR 2021,
https://arxiv.org/abs/2012.15373, the setting of its table 1):

1. **data**: a random correlated-noise LeRobot dataset with 64x64 renders (``pixels``) and goal
   renders (``goal_pixels``), collected once into ``dataset_root``;
2. **training**: :class:`~torchrl_goalplan.objectives.GCDistanceLoss` with the paper's conv
   critic and actor (:class:`~torchrl_goalplan.modules.GCImageQValue`,
   :class:`~torchrl_goalplan.modules.GCImageActor`: encoder [8, 16, 32, 64] on the stacked
   6-channel pair, 6 x 128 Q head, 10 x 128 actor), goals = future frames (geometric, p 0.3) and
   proprio-neighbour negatives, success = the next frame equals the goal frame; and the
   deterministic action-conditioned frame predictor
   (:class:`~torchrl_goalplan.modules.image_predictor.ConvActionConditionedPredictor`) with the
   Eq. 1 loss on 14-frame windows; tqdm, ``CSVLogger``, checkpoints / resume;
3. **evaluation** on the fixed test goals rendered as goal images: CEM (200 x 3, 10 elites,
   h 13, replan every 6) on predicted frames with the learned distance (MBOLD), with the pixel
   MSE (Visual Foresight), and the conv actor alone; success rates with Wilson intervals.

Usage::

    # tiny smoke run (a few minutes on a CPU)
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python examples/mbold/train_images.py --tiny
    # full scale (MBOLD: 10,000 episodes, 300 distance epochs; see docs/mbold.md for the cost)
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python examples/mbold/train_images.py \\
        --run-dir outputs/mbold_reach_images --episodes 10000 --steps 200000 --goals 100
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import torch  # before MuJoCo creates a GL context
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import SerialEnv
from torchrl.objectives import SoftUpdate
from torchrl.record.loggers import CSVLogger
from train import plot_results, test_goals_for, write_results  # same folder

from torchrl_goalplan.data import (
    ExactMatchSuccess,
    FutureGeometricGoals,
    GoalRelabelReplayBuffer,
    ProprioNeighborGoals,
    collect_dataset,
    load_lerobot_dataset,
)
from torchrl_goalplan.envs import get_task, make_env
from torchrl_goalplan.modules import GCImageActor, GCImageQValue, make_gc_actor, make_gc_qvalue
from torchrl_goalplan.modules.image_predictor import ConvActionConditionedPredictor
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.planners import CallableCost, LastStateMSECost
from torchrl_goalplan.recipes.mbold import make_cem_planner
from torchrl_goalplan.training import (
    latest_checkpoint,
    progress_bar,
    rng_state,
    save_checkpoint,
    seed_everything,
    set_rng_state,
    wilson_interval,
)

METHODS = ("cem_distance", "cem_pixel_mse", "actor")


@dataclass
class ImageConfig:
    """Settings of the image recipe; defaults are MBOLD's where it has one."""

    run_dir: str = "outputs/mbold_reach_images"  # logs, checkpoints, test goals, results
    seed: int = 0  # seeds torch / numpy / random, the collection and the eval envs
    num_threads: int = 1  # torch intra-op threads
    task: str = "reach-v3"  # Meta-World task
    dataset_root: str = ""  # LeRobot dataset folder; "" -> <run_dir>/dataset
    num_episodes: int = 2000  # episodes collected (MBOLD: 10,000)
    episode_steps: int = 30  # episode length (MBOLD: 30)
    image_size: int = 64  # render side (MBOLD: 64)
    q_layers: int = 6  # linear layers of the Q head (MBOLD A.1: 6 x 128)
    actor_layers: int = 10  # linear layers of the actor (MBOLD A.1: 10 x 128)
    head_width: int = 128  # width of both heads (MBOLD: 128)
    batch_size: int = 32  # distance batch (MBOLD: 32-64)
    distance_lr: float = 3e-4  # Adam lr (MBOLD: 3e-4)
    gamma: float = 0.8  # discount (MBOLD: 0.8)
    cql_tau: float = 3.0  # Lagrangian CQL slack (MBOLD: 3.0)
    negative_fraction: float = 0.5  # proprio-neighbour negative goals per batch
    predictor_filters: tuple[int, ...] = (32, 64, 128)  # frame-predictor encoder widths
    predictor_batch_size: int = 16  # windows of horizon + 1 frames per update
    predictor_lr: float = 1e-3  # Adam lr of the predictor
    steps: int = 20_000  # training steps (one distance and one predictor update each)
    log_every: int = 100  # steps between logger writes
    checkpoint_every: int = 1000  # steps between checkpoints
    num_goals: int = 100  # test goals (MBOLD: 100)
    goal_seed: int = 1234  # seed of generate_test_goals
    eval_envs: int = 10  # envs stepped together
    eval_steps: int = 30  # steps per test episode
    methods: tuple[str, ...] = METHODS  # evaluated methods
    cem_candidates: int = 200  # MBOLD: 200
    cem_iterations: int = 3  # MBOLD: 3
    cem_elites: int = 10  # MBOLD: 10
    cem_horizon: int = 13  # MBOLD: 13
    cem_replan_every: int = 6  # MBOLD: 6
    cem_bf16: bool = False  # model and cost matmuls in bfloat16

    @property
    def dataset_path(self) -> Path:
        """Dataset folder."""
        return Path(self.dataset_root) if self.dataset_root else Path(self.run_dir) / "dataset"


TINY = {  # end-to-end smoke run: every stage at toy size
    "run_dir": "outputs/mbold_reach_images_tiny",
    "num_episodes": 10,
    "steps": 20,
    "checkpoint_every": 10,
    "log_every": 10,
    "num_goals": 2,
    "eval_envs": 2,
    "eval_steps": 6,
    "q_layers": 2,
    "actor_layers": 2,
    "predictor_filters": (8, 16, 32),
    "batch_size": 8,
    "predictor_batch_size": 2,
    "cem_candidates": 20,
    "cem_elites": 4,
    "cem_iterations": 2,
}


def build(cfg: ImageConfig, data: TensorDict) -> dict:
    """Networks, losses, buffers, optimisers."""
    spec = get_task(cfg.task)
    actor = make_gc_actor(
        GCImageActor(spec.action_dim, num_layers=cfg.actor_layers, width=cfg.head_width)
    )
    qvalue = make_gc_qvalue(
        GCImageQValue(spec.action_dim, num_layers=cfg.q_layers, width=cfg.head_width)
    )
    dist_loss = GCDistanceLoss(actor, qvalue, gamma=cfg.gamma, cql_tau=cfg.cql_tau)
    predictor = ConvActionConditionedPredictor(
        spec.action_dim, image_size=cfg.image_size, filters=cfg.predictor_filters
    )
    pred_loss = MultiStepPredictionLoss(
        predictor, horizon=cfg.cem_horizon, error_scale=torch.tensor(255.0)
    )
    pred_loss.set_keys(observation="pixels")
    neg = cfg.negative_fraction
    n = data.shape[0]
    distance_rb = GoalRelabelReplayBuffer(
        {FutureGeometricGoals(0.3): 1.0 - neg, ProprioNeighborGoals(1): neg},
        goal_keys={"desired_goal": "achieved_goal", "goal_pixels": "pixels"},
        success_fn=ExactMatchSuccess(achieved_key=("next", "pixels"), goal_key="goal_pixels"),
        terminate_on_success=True,
        storage=LazyTensorStorage(n),
        batch_size=cfg.batch_size,
    )
    distance_rb.extend(data)
    window = cfg.cem_horizon + 1
    predictor_rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n),
        sampler=SliceSampler(slice_len=window, traj_key="episode", strict_length=True),
        batch_size=cfg.predictor_batch_size * window,
    )
    predictor_rb.extend(data.select("pixels", "action", "episode"))
    optims = {
        "critic": torch.optim.Adam(
            dist_loss.qvalue_network_params.values(True, True), lr=cfg.distance_lr
        ),
        "actor": torch.optim.Adam(
            dist_loss.actor_network_params.values(True, True), lr=cfg.distance_lr
        ),
        "alpha": torch.optim.Adam([dist_loss.log_alpha], lr=1e-3),
        "predictor": torch.optim.Adam(predictor.parameters(), lr=cfg.predictor_lr),
    }
    return {
        "distance_loss": dist_loss,
        "updater": SoftUpdate(dist_loss, eps=0.995),
        "predictor": predictor,
        "prediction_loss": pred_loss,
        "distance_rb": distance_rb,
        "predictor_rb": predictor_rb,
        "optims": optims,
    }


def train(cfg: ImageConfig, m: dict, run_dir: Path) -> None:
    """Trains (or resumes) the distance and the predictor for ``cfg.steps`` steps."""
    ckpt_dir = run_dir / "checkpoints"
    dist_loss, pred_loss, optims = m["distance_loss"], m["prediction_loss"], m["optims"]
    start = 0
    ckpt = latest_checkpoint(ckpt_dir)
    if ckpt is not None:
        state = torch.load(ckpt, weights_only=False)
        dist_loss.load_state_dict(state["distance_loss"])
        m["predictor"].load_state_dict(state["predictor"])
        for name, opt in optims.items():
            opt.load_state_dict(state["optims"][name])
        set_rng_state(state["rng"])
        start = int(state["step"])
        print(f"resumed from {ckpt} (step {start})")
    logger = CSVLogger(exp_name="logs", log_dir=str(run_dir))
    dist_loss.train()
    m["predictor"].train()
    t0 = time.time()
    for step in progress_bar(range(start, cfg.steps), desc="train", initial=start, total=cfg.steps):
        out = dist_loss(m["distance_rb"].sample())
        total = out["loss_qvalue"] + out["loss_cql"] + out["loss_alpha"] + out["loss_actor"]
        for name in ("critic", "actor", "alpha"):
            optims[name].zero_grad()
        total.backward()
        for name in ("critic", "actor", "alpha"):
            optims[name].step()
        m["updater"].step()
        pout = pred_loss(m["predictor_rb"].sample().reshape(-1, cfg.cem_horizon + 1))
        optims["predictor"].zero_grad()
        pout["loss_prediction"].backward()
        optims["predictor"].step()
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            for k in ("loss_qvalue", "loss_cql", "loss_actor", "cql_penalty"):
                logger.log_scalar(k, float(out[k].detach()), step=done)
            logger.log_scalar("loss_prediction", float(pout["loss_prediction"].detach()), done)
            logger.log_scalar("steps_per_second", (done - start) / (time.time() - t0), done)
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            payload = {
                "step": done,
                "config": dataclasses.asdict(cfg),
                "distance_loss": dist_loss.state_dict(),
                "predictor": m["predictor"].state_dict(),
                "optims": {k: o.state_dict() for k, o in optims.items()},
                "rng": rng_state(),
            }
            save_checkpoint(ckpt_dir, done, payload, keep=2)


def _actor_policy(dist_loss: GCDistanceLoss):
    """The conv actor alone (the "Q-function only" policy of MBOLD's table 1)."""
    actor, params = dist_loss.actor_network, dist_loss.actor_network_params

    def policy(td):
        with params.to_module(actor):
            return actor(td)

    return policy


@torch.no_grad()
def evaluate(cfg: ImageConfig, m: dict, goals: TensorDict) -> list[dict]:
    """Success rates on the test goals (final achieved-goal distance <= the task threshold)."""
    spec = get_task(cfg.task)
    n_envs = min(cfg.eval_envs, goals.shape[0])
    m["distance_loss"].eval()
    m["predictor"].eval()
    dist_loss = m["distance_loss"]
    rows = []
    for method in cfg.methods:
        torch.manual_seed(cfg.seed)
        env = SerialEnv(
            n_envs,
            [
                partial(
                    make_env,
                    cfg.task,
                    from_pixels=True,
                    image_size=cfg.image_size,
                    seed=cfg.seed + i,
                    max_episode_steps=cfg.eval_steps,
                    test_goals=goals,
                    test_goal_offset=i,
                    test_goal_stride=n_envs,
                )
                for i in range(n_envs)
            ],
        )
        if method == "actor":
            policy = _actor_policy(dist_loss)
        else:
            if method == "cem_distance":

                def distance(frame, goal):  # MBOLD Eq. 3 on the last predicted frame
                    td = TensorDict(pixels=frame, goal_pixels=goal, batch_size=frame.shape[:1])
                    return dist_loss.distance(td)

                cost = CallableCost(distance)
            else:
                cost = LastStateMSECost()  # pixel MSE, Visual Foresight
            policy = make_cem_planner(
                m["predictor"],
                cost,
                env,
                cfg,
                observation_key="pixels",
                goal_key="goal_pixels",
                autocast_dtype=torch.bfloat16 if cfg.cem_bf16 else None,
            )
        final: dict[int, float] = {}
        t0 = time.time()
        for _ in progress_bar(range(math.ceil(goals.shape[0] / n_envs)), desc=f"eval {method}"):
            ro = env.rollout(cfg.eval_steps, policy, break_when_any_done=False)
            desired = ro["desired_goal"][:, 0]
            achieved = ro["next", "achieved_goal"][:, -1]
            idx = torch.cdist(desired, goals["desired_goal"]).argmin(-1)
            for j, d in zip(idx.tolist(), (achieved - desired).norm(dim=-1).tolist(), strict=True):
                final.setdefault(j, d)
        env.close()
        succ = sum(d <= spec.success_threshold for d in final.values())
        lo, hi = wilson_interval(succ, len(final))
        rows.append(
            {
                "method": method,
                "successes": succ,
                "episodes": len(final),
                "success_rate": succ / max(len(final), 1),
                "ci95_low": lo,
                "ci95_high": hi,
                "mean_final_distance": sum(final.values()) / max(len(final), 1),
                "eval_seconds": time.time() - t0,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    """Runs the image recipe; returns the result rows."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="toy-size end-to-end run")
    p.add_argument("--run-dir")
    p.add_argument("--dataset-root")
    p.add_argument("--seed", type=int)
    p.add_argument("--steps", type=int)
    p.add_argument("--episodes", type=int, dest="num_episodes")
    p.add_argument("--goals", type=int, dest="num_goals")
    p.add_argument("--cem-bf16", dest="cem_bf16", action="store_true", default=None)
    args = vars(p.parse_args(argv))
    values = dict(TINY) if args.pop("tiny") else {}
    values.update({k: v for k, v in args.items() if v is not None})
    cfg = ImageConfig(**values)
    torch.set_num_threads(cfg.num_threads)
    torch.set_flush_denormal(True)
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(cfg.seed)
    t_start = time.time()
    if not cfg.dataset_path.exists():
        collect_dataset(
            cfg.task,
            "correlated_noise",
            root=cfg.dataset_path,
            num_episodes=cfg.num_episodes,
            episode_steps=cfg.episode_steps,
            seed=cfg.seed,
            from_pixels=True,
            image_size=cfg.image_size,
        )
    data = load_lerobot_dataset(cfg.dataset_path)
    t_data = time.time() - t_start
    m = build(cfg, data)
    t0 = time.time()
    train(cfg, m, run_dir)
    t_train = time.time() - t0
    goals = test_goals_for(cfg, run_dir)
    rows = evaluate(cfg, m, goals)
    table = write_results(rows, run_dir, cfg, t_train)
    plot_results(rows, run_dir / "results.png", f"{cfg.task} images, seed {cfg.seed}")
    print(table)
    print(
        f"data {t_data:.0f} s, training {t_train:.0f} s, evaluation "
        f"{sum(r['eval_seconds'] for r in rows):.0f} s, total {time.time() - t_start:.0f} s"
    )
    return rows


if __name__ == "__main__":
    main()
