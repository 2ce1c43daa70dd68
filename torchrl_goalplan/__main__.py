"""The package's main job on a small built-in default: ``python -m torchrl_goalplan``.

It collects a small dataset from a real simulator into LeRobot format, loads it back into a
TorchRL replay buffer, samples MBOLD-style relabelled goals (geometric positives and proprio
nearest-neighbour negatives) and prints a summary.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

import torch  # noqa: F401  (import before MuJoCo creates a GL context)


def build_parser() -> argparse.ArgumentParser:
    """Command-line options of the demo."""
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_goalplan",
        description="Collect -> LeRobot -> replay buffer -> relabelled goals, on a small default.",
    )
    parser.add_argument("--env", default="FetchReach-v4", help="task name (see the envs docs)")
    parser.add_argument("--episodes", type=int, default=40, help="episodes to collect")
    parser.add_argument("--episode-steps", type=int, default=None, help="steps per episode")
    parser.add_argument("--num-envs", type=int, default=2, help="envs stepped in one batch")
    parser.add_argument("--root", default=None, help="dataset folder (default: a new folder)")
    parser.add_argument("--batch-size", type=int, default=1024, help="relabelled batch size")
    parser.add_argument("--seed", type=int, default=0)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the demo; returns the exit code."""
    args = build_parser().parse_args(argv)
    from torchrl.data import LazyTensorStorage

    from torchrl_goalplan.data import (
        FutureGeometricGoals,
        GoalRelabelReplayBuffer,
        ProprioNeighborGoals,
        ThresholdSuccess,
        collect_dataset,
        load_lerobot_dataset,
    )
    from torchrl_goalplan.envs import get_task

    torch.manual_seed(args.seed)
    task = get_task(args.env)
    root = Path(args.root or f"outputs/demo-{args.env}-{time.strftime('%Y%m%d-%H%M%S')}")
    t0 = time.perf_counter()
    result = collect_dataset(
        args.env,
        "correlated_noise",
        root=root,
        num_episodes=args.episodes,
        episode_steps=args.episode_steps,
        num_envs=args.num_envs,
        seed=args.seed,
    )
    print(result.summary())

    data = load_lerobot_dataset(root)
    print(
        f"loaded {data.shape[0]} transitions from {int(data['episode'].unique().numel())} "
        f"episodes; keys: {sorted(str(k) for k in data.keys(True, True))}"
    )
    rb = GoalRelabelReplayBuffer(
        {FutureGeometricGoals(0.3): 0.5, ProprioNeighborGoals(1): 0.5},
        success_fn=ThresholdSuccess(task.success_threshold),
        terminate_on_success=True,
        storage=LazyTensorStorage(data.shape[0]),
        batch_size=args.batch_size,
    )
    rb.extend(data)
    batch = rb.sample()
    sid = batch["goal_info", "strategy"]
    pos, neg = sid == 0, sid == 1
    prop = batch["proprio"]
    goal_prop = data["proprio"][batch["goal_info", "index"].clamp_min(0)]
    neg_dist = (prop[neg] - goal_prop[neg]).norm(dim=-1).mean()
    rand_dist = (prop - prop[torch.randperm(prop.shape[0])]).norm(dim=-1).mean()
    success = batch["next", "success"].squeeze(-1).float()
    print(f"relabelled batch of {batch.shape[0]} ({args.env}, threshold {task.success_threshold}):")
    print(
        f"  positives (geometric p=0.3): {int(pos.sum())}, mean offset "
        f"{batch['goal_info', 'offset'][pos].float().mean():.2f} steps, "
        f"reached {success[pos].mean():.1%}"
    )
    print(
        f"  negatives (proprio neighbours, other episodes): {int(neg.sum())}, proprio distance "
        f"{neg_dist:.4f} (random pairs: {rand_dist:.4f}), reached {success[neg].mean():.1%}"
    )
    print(f"dataset: {root}; total {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
