"""How well does each CEM cost rank the planner's candidates? Measured against the simulator.

CEM keeps the candidates whose *predicted* last frame has the lowest cost. This script takes
an ``mbold-images`` run (:func:`~torchrl_goalplan.recipes.load_run`), and for each of its first
``--goals`` test goals, at the start of the episode:

1. (with ``--near CM``) moves the hand or object to ``CM`` cm from the goal, in a random
   horizontal direction at the goal's height (:meth:`place_achieved_goal`), so that the ranking
   is measured where the episode's success is decided;
2. draws ``--candidates`` action sequences (default: the run's ``cem_candidates``) from CEM's
   first-iteration distribution (zero mean, the run's ``cem_init_std`` or MBOLD's
   per-dimension std, correlated noise with the run's ``cem_beta``, clamped to the action
   bounds), ``cem_horizon`` steps each;
3. predicts each one's last frame with the run's predictor (eval mode);
4. replays each one in the simulator from the same state, and records the true last frame
   and the true distance from where the hand (reach) or object got to, to the goal;
5. scores the candidates with each cost and reports, averaged over the goals:

   * ``rho``: Spearman correlation, over the candidates, of the cost with the true distance
     (1: the cost ranks the candidates as the simulator does);
   * ``top-1 cm``: the true distance of the candidate with the lowest cost;
   * ``elites cm``: the mean true distance of the ``cem_elites`` lowest-cost candidates (what
     CEM refits its distribution to), against the same for all candidates and for the best
     ``cem_elites`` by the true distance (the floor).

The costs: the learned image distance (:meth:`GCDistanceLoss.distance`, twin-critic minimum)
in eval mode on the predicted and on the true last frames; the same on the predicted frames
with batch-norm in training mode (on a copy of the loss), normalised over the candidates of
one goal, or over those of ``eval_envs`` goals in one batch as every evaluation before the
2026-12-21 fix did (CEM scores all its envs' candidates in one call); the pixel MSE to the
goal image on the predicted and on the true frames.
Comparing the predicted-frame rows with the true-frame rows separates the predictor's part
from the cost's.

Run from the folder the run was trained from::

    python benchmarks/diagnose_image_planning.py outputs/mbi/reach-v3_cpu2_s1 --goals 20 --near 4
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_goalplan.envs import get_task
from torchrl_goalplan.envs.adapters import make_goal_env
from torchrl_goalplan.planners import MBOLD_INIT_STD, LastStateMSECost
from torchrl_goalplan.planners.common import correlated_noise_filter_matrix
from torchrl_goalplan.recipes import load_run
from torchrl_goalplan.recipes.mbold import achieved_slice

PIXELS, GOAL_PIXELS = "pixels", "goal_pixels"


def spearman(x: torch.Tensor, y: torch.Tensor) -> float:
    """Spearman rank correlation of two 1-d tensors (ties broken by order)."""
    rx = x.argsort().argsort().double()
    ry = y.argsort().argsort().double()
    rx, ry = rx - rx.mean(), ry - ry.mean()
    return float((rx * ry).sum() / (rx.square().sum() * ry.square().sum()).sqrt())


def pairs(frames: torch.Tensor, goal_images: torch.Tensor) -> TensorDict:
    """The critic's input: ``(N, H, W, C)`` frames with their goal images."""
    return TensorDict({PIXELS: frames, GOAL_PIXELS: goal_images}, [frames.shape[0]])


def candidate_actions(cfg, num: int, action_dim: int, generator: torch.Generator) -> torch.Tensor:
    """``(num, horizon, A)`` action sequences from CEM's first-iteration distribution."""
    h = cfg.cem_horizon
    init_std = getattr(cfg, "cem_init_std", None)
    if init_std is None:
        init_std = MBOLD_INIT_STD if action_dim == len(MBOLD_INIT_STD) else (0.6,)
    std = torch.as_tensor(init_std, dtype=torch.float32).expand(action_dim)
    filt = correlated_noise_filter_matrix(h, cfg.cem_beta, dtype=torch.float32)
    eps = torch.randn(num, h, action_dim, generator=generator)
    return torch.matmul(filt, eps * std).clamp(-1.0, 1.0)


COSTS = (
    "learned distance, predicted frame, eval mode",
    "learned distance, predicted frame, batch statistics over one goal's candidates",
    "learned distance, predicted frame, batch statistics over eval_envs goals' candidates",
    "learned distance, true frame, eval mode",
    "pixel MSE, predicted frame",
    "pixel MSE, true frame",
)


@torch.no_grad()
def measure(
    run_dir: str,
    num_goals: int,
    num_candidates: int | None = None,
    seed: int = 0,
    step: int | None = None,
    near_cm: float = 0.0,
) -> dict:
    """Per goal: each cost's rank correlation, top-1 and elite true distances (cm).

    Returns:
        ``{"run", "step", "task", "what", "near_cm", "num_candidates", "horizon", "elites",
        "start_cm", "mean_cm", "floor_cm", "costs": {name: {"rho", "top1_cm", "elites_cm"}}}``,
        lists with one entry per goal.
    """
    recipe = load_run(run_dir, step)
    cfg = recipe.cfg
    num_candidates = num_candidates or cfg.cem_candidates
    loss = recipe.distance_loss.eval()
    batch_stats = copy.deepcopy(recipe.distance_loss).train()  # normalises over the candidates
    predictor = recipe.predictor.eval()
    goals = recipe.test_goals()
    num_goals = min(num_goals, goals.shape[0])
    env = make_goal_env(get_task(cfg.task), from_pixels=True, image_size=cfg.image_size)
    sim = env.env.unwrapped
    mse = LastStateMSECost()
    gen = torch.Generator().manual_seed(seed)
    k = cfg.cem_elites
    names = COSTS
    out = {n: {"rho": [], "top1_cm": [], "elites_cm": []} for n in names}
    start_cm, mean_all, floor, kept = [], [], [], []
    try:
        for g in range(num_goals):
            keys = ("desired_goal", "goal_qpos", "goal_qvel")
            opts = {key: goals[key][g].numpy() for key in keys}
            obs, _ = env.reset(seed=int(goals["reset_seed"][g]), options=opts)
            frame, goal_image = torch.as_tensor(obs[PIXELS]), torch.as_tensor(obs[GOAL_PIXELS])
            goal = np.asarray(goals["desired_goal"][g].numpy(), dtype=np.float64)
            if near_cm > 0:
                angle = 2.0 * np.pi * float(torch.rand((), generator=gen))
                offset = np.array([np.cos(angle), np.sin(angle), 0.0]) * near_cm / 100.0
                env.place_achieved_goal(goal + offset)
                frame = torch.as_tensor(env.render())
            start_cm.append(100.0 * float(np.linalg.norm(env.achieved_goal() - goal)))
            start, path_length = env.get_sim_state(), sim.curr_path_length
            actions = candidate_actions(cfg, num_candidates, env.action_space.shape[-1], gen)
            if getattr(predictor, "accepts_candidates", False):
                pred = predictor(frame[None], actions[None], last_only=True)[0, :, -1]
            else:
                reps = frame[None].expand(num_candidates, *frame.shape)
                pred = predictor(reps, actions)[:, -1]
            true_frames, true_cm = [], []
            for seq in actions.numpy():
                env.set_sim_state(start)
                sim.curr_path_length = path_length  # Meta-World refuses steps past its limit
                for a in seq:
                    obs, *_ = env.step(a)
                true_frames.append(torch.as_tensor(obs[PIXELS]))
                true_cm.append(100.0 * float(np.linalg.norm(env.achieved_goal() - goal)))
            true_frames, true_cm = torch.stack(true_frames), torch.tensor(true_cm)
            goals_rep = goal_image.expand(num_candidates, *goal_image.shape)

            costs = dict(
                zip(
                    names,
                    (
                        loss.distance(pairs(pred, goals_rep)),
                        batch_stats.distance(pairs(pred, goals_rep)),
                        torch.zeros(num_candidates),  # filled in below, over several goals
                        loss.distance(pairs(true_frames, goals_rep)),
                        mse(pred.unsqueeze(1), goals_rep),
                        mse(true_frames.unsqueeze(1), goals_rep),
                    ),
                    strict=True,
                )
            )
            kept.append((costs, pairs(pred, goals_rep), true_cm))
            mean_all.append(float(true_cm.mean()))
            floor.append(float(true_cm.sort().values[:k].mean()))
    finally:
        env.close()
    several = names[2]
    for lo in range(0, num_goals, cfg.eval_envs):
        chunk = kept[lo : lo + cfg.eval_envs]
        joint = batch_stats.distance(torch.cat([c[1] for c in chunk]))
        for (costs, _, _), cost in zip(chunk, joint.split(num_candidates), strict=True):
            costs[several] = cost
    for costs, _, true_cm in kept:
        for name, cost in costs.items():
            cost = cost.double()
            order = cost.argsort()
            out[name]["rho"].append(spearman(cost, true_cm))
            out[name]["top1_cm"].append(float(true_cm[order[0]]))
            out[name]["elites_cm"].append(float(true_cm[order[:k]].mean()))
    return {
        "run": run_dir,
        "step": recipe.step,
        "task": cfg.task,
        "what": "hand" if achieved_slice(cfg.task).start == 0 else "object",
        "near_cm": near_cm,
        "num_candidates": num_candidates,
        "horizon": cfg.cem_horizon,
        "elites": k,
        "start_cm": start_cm,
        "mean_cm": mean_all,
        "floor_cm": floor,
        "costs": out,
    }


def table(result: dict) -> str:
    """The markdown table of one :func:`measure` result (means over the goals)."""
    r, k, what = result, result["elites"], result["what"]
    near = f", the {what} placed {r['near_cm']:g} cm from the goal first" if r["near_cm"] else ""
    lines = [
        f"run {r['run']} (step {r['step']}, task {r['task']}): {len(r['mean_cm'])} test goals, "
        f"{r['num_candidates']} candidates of {r['horizon']} steps each{near}; true distance "
        f"of the {what} to the goal, cm",
        f"start: {np.mean(r['start_cm']):.2f} cm; after the candidates: {np.mean(r['mean_cm']):.2f}"
        f" cm (mean over all), {np.mean(r['floor_cm']):.2f} cm (the best {k} by the true "
        "distance)",
        f"| cost | rho with the true distance | top-1 cm | mean of the {k} elites, cm |",
        "|---|---|---|---|",
    ]
    for name, m in r["costs"].items():
        lines.append(
            f"| {name} | {np.mean(m['rho']):.3f} (+- {np.std(m['rho']):.3f}) | "
            f"{np.mean(m['top1_cm']):.2f} | {np.mean(m['elites_cm']):.2f} |"
        )
    return "\n".join(lines)


def main() -> None:
    """Print the table of each run given."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", help="mbold-images run folders")
    parser.add_argument("--goals", type=int, default=20, help="test goals (the run's first)")
    parser.add_argument(
        "--candidates", type=int, default=None, help="per goal (default: the run's cem_candidates)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the candidates")
    parser.add_argument("--num-threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--step", type=int, default=None, help="a kept checkpoint's step")
    parser.add_argument(
        "--near", type=float, default=0.0, help="start CM cm from the goal (0: the reset state)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.num_threads)
    for run_dir in args.run_dirs:
        start = time.perf_counter()
        result = measure(run_dir, args.goals, args.candidates, args.seed, args.step, args.near)
        print(table(result))
        print(f"({time.perf_counter() - start:.1f} s)\n")


if __name__ == "__main__":
    main()
