"""How well does each CEM cost rank the planner's candidates? Measured against the simulator.

CEM keeps the candidates whose *predicted* last frame has the lowest cost. This script takes
an ``mbold-images`` run (:func:`~torchrl_goalplan.recipes.load_run`), and for each of its first
``--goals`` test goals, at the start of the episode:

1. (with ``--near CM``) moves the hand or object to ``CM`` cm from the goal, in a random
   horizontal direction at the goal's height (:meth:`place_achieved_goal`), so that the ranking
   is measured where the episode's success is decided;
2. draws ``--candidates`` action sequences (default: the run's ``cem_candidates``) from the
   first-iteration distribution of the evaluation's own planner
   (:meth:`MBOLDImagesRecipe.make_policy`: zero mean, the run's ``cem_init_std`` or MBOLD's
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

With ``--cem``, it also runs the run's whole CEM optimisation (all ``cem_iterations``, the
same noise for every cost) from each start, in batches of ``eval_envs`` goals as the
evaluation does, with the learned distance in eval mode, with batch statistics, and with the
pixel MSE, and replays each plan's ``cem_horizon`` actions in the simulator: the true distance
after the plan and the fraction of plans that end within the task's success threshold.

Run from the folder the run was trained from::

    python diagnostics/diagnose_image_planning.py outputs/mbi/reach-v3_cpu2_s1 --goals 20 --near 4
"""

from __future__ import annotations

import argparse
import copy
import time
from types import SimpleNamespace

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_goalplan.envs import get_task
from torchrl_goalplan.envs.adapters import make_goal_env
from torchrl_goalplan.planners import LastStateMSECost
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


def replay(env, start: tuple, actions: np.ndarray, goal: np.ndarray) -> tuple[torch.Tensor, float]:
    """Steps ``actions`` from the saved ``start``: the last frame and the true distance (cm)."""
    state, path_length = start
    env.set_sim_state(state)
    env.env.unwrapped.curr_path_length = path_length  # Meta-World refuses steps past its limit
    for a in actions:
        obs, *_ = env.step(a)
    return torch.as_tensor(obs[PIXELS]), 100.0 * float(np.linalg.norm(env.achieved_goal() - goal))


def planners(recipe, loss, batch_stats, action_dim: int) -> dict:
    """The evaluation's own CEM planners (:meth:`MBOLDImagesRecipe.make_policy`), per cost."""
    spec = Bounded(-1.0, 1.0, shape=(action_dim,))
    specs = SimpleNamespace(action_spec=spec, full_action_spec=spec)  # all a planner reads
    predictor = recipe.predictor
    return {
        "CEM + learned distance, eval mode": recipe.make_policy(
            "cem_distance", specs, loss, predictor
        ),
        "CEM + learned distance, batch statistics (the former evaluation)": recipe.make_policy(
            "cem_distance", specs, batch_stats, predictor
        ),
        "CEM + pixel MSE": recipe.make_policy("cem_pixel_mse", specs, loss, predictor),
    }


def plan_with_cem(cems: dict, batch: int, env, starts: list, seed: int) -> dict:
    """Each planner of ``cems`` from each start, ``batch`` starts at a time; plans replayed."""
    out = {name: {"plan_cm": []} for name in cems}
    for name, planner in cems.items():
        gen = torch.Generator().manual_seed(seed + 1)  # the same noise for every cost
        for lo in range(0, len(starts), batch):
            chunk = starts[lo : lo + batch]
            frames = torch.stack([c[0] for c in chunk])
            goal_images = torch.stack([c[1] for c in chunk])
            plan = planner.plan(frames, goal_images, generator=gen).actions  # (B, h, A)
            for (_, _, start, goal), seq in zip(chunk, plan.numpy(), strict=True):
                out[name]["plan_cm"].append(replay(env, start, seq, goal)[1])
    return out


def candidate_actions(planner, num: int, generator: torch.Generator) -> torch.Tensor:
    """``(num, horizon, A)`` action sequences from ``planner``'s first-iteration distribution."""
    h, a = planner.horizon, planner.action_dim
    filt = correlated_noise_filter_matrix(h, planner.sampler.beta, dtype=torch.float32)
    eps = torch.randn(num, h, a, generator=generator)
    noise = torch.matmul(filt, eps * planner.init_std.float())
    return torch.maximum(torch.minimum(planner.init_mean + noise, planner.high), planner.low)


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
    cem: bool = False,
) -> dict:
    """Per goal: each cost's rank correlation, top-1 and elite true distances (cm).

    Returns:
        ``{"run", "step", "task", "what", "near_cm", "num_candidates", "horizon", "elites",
        "start_cm", "mean_cm", "floor_cm", "costs": {name: {"rho", "top1_cm", "elites_cm"}},
        "cem": {name: {"plan_cm"}}}``, lists with one entry per goal (``"cem"`` empty unless
        ``cem``).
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
    cems = planners(recipe, loss, batch_stats, env.action_space.shape[-1])
    first_planner = cems["CEM + pixel MSE"]  # every planner samples the same distribution
    names = COSTS
    out = {n: {"rho": [], "top1_cm": [], "elites_cm": []} for n in names}
    start_cm, mean_all, floor, kept, starts = [], [], [], [], []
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
            actions = candidate_actions(first_planner, num_candidates, gen)
            if getattr(predictor, "accepts_candidates", False):
                pred = predictor(frame[None], actions[None], last_only=True)[0, :, -1]
            else:
                reps = frame[None].expand(num_candidates, *frame.shape)
                pred = predictor(reps, actions)[:, -1]
            replays = [replay(env, (start, path_length), seq, goal) for seq in actions.numpy()]
            true_frames = torch.stack([r[0] for r in replays])
            true_cm = torch.tensor([r[1] for r in replays])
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
            starts.append((frame, goal_image, (start, path_length), goal))
            mean_all.append(float(true_cm.mean()))
            floor.append(float(true_cm.sort().values[:k].mean()))
        plans = plan_with_cem(cems, cfg.eval_envs, env, starts, seed) if cem else {}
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
        "cem": plans,
        "threshold_cm": 100.0 * get_task(cfg.task).success_threshold,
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
    if r["cem"]:
        t = r["threshold_cm"]
        lines += ["", f"| whole CEM plan | true distance after it, cm | plans within {t:g} cm |"]
        lines.append("|---|---|---|")
        for name, m in r["cem"].items():
            cm = np.asarray(m["plan_cm"])
            lines.append(f"| {name} | {cm.mean():.2f} | {int((cm < t).sum())}/{len(cm)} |")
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
    parser.add_argument("--cem", action="store_true", help="also run and replay whole CEM plans")
    args = parser.parse_args()
    torch.set_num_threads(args.num_threads)
    for run_dir in args.run_dirs:
        start = time.perf_counter()
        result = measure(
            run_dir, args.goals, args.candidates, args.seed, args.step, args.near, args.cem
        )
        print(table(result))
        print(f"({time.perf_counter() - start:.1f} s)\n")


if __name__ == "__main__":
    main()
