"""Relabelled samples per second: our GoalRelabelReplayBuffer vs TorchRL's HERReplayBuffer.

Both buffers hold the same 1M-transition storage (Fetch-push-like shapes, 50-step episodes)
and sample batches of 4096 with goal relabelling applied to every transition.

Run: ``python benchmarks/bench_goal_sampling.py [--size 1000000] [--batch 4096] [--iters 50]``
"""

from __future__ import annotations

import argparse
import sys
import time

import torch
from tensordict import TensorDict
from torchrl.data import HERReplayBuffer, LazyTensorStorage

from torchrl_goalplan.data import (
    FutureGeometricGoals,
    FutureUniformGoals,
    GoalRelabelReplayBuffer,
    ProprioNeighborGoals,
    ThresholdSuccess,
)


def make_data(n: int, episode_len: int = 50) -> TensorDict:
    g = torch.Generator().manual_seed(0)

    def r(*shape):
        return torch.randn(*shape, generator=g)

    ep = torch.arange(n) // episode_len
    step = torch.arange(n) % episode_len
    last = (step == episode_len - 1)[:, None]
    return TensorDict(
        {
            "observation": r(n, 25),
            "achieved_goal": r(n, 3),
            "desired_goal": r(n, 3),
            "proprio": r(n, 10),
            "action": r(n, 4).clamp(-1, 1),
            "episode": ep,
            "step": step,
            "next": {
                "observation": r(n, 25),
                "achieved_goal": r(n, 3),
                "desired_goal": r(n, 3),
                "proprio": r(n, 10),
                "reward": torch.zeros(n, 1),
                "success": torch.zeros(n, 1, dtype=torch.bool),
                "done": last.clone(),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": last.clone(),
            },
        },
        [n],
    )


def bench(rb, batch: int, iters: int) -> float:
    rb.sample(batch)
    t0 = time.perf_counter()
    for _ in range(iters):
        rb.sample(batch)
    return batch * iters / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=1_000_000)
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--iters", type=int, default=20, help="batches per timing")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats (best kept)")
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="tiny: 2,000 transitions, batch 64, 2 batches, 1 repeat",
    )
    args = parser.parse_args(argv)
    if args.smoke:
        args.size, args.batch, args.iters, args.repeats = 2000, 64, 2, 1
    torch.manual_seed(0)
    data = make_data(args.size)
    success = ThresholdSuccess(0.05)

    def her_reward(td):
        return success(td).float()

    buffers = []
    her = HERReplayBuffer(
        reward_fn=her_reward,
        her_ratio=1.0,
        strategy="future",
        storage=LazyTensorStorage(args.size),
    )
    her.extend(data)
    t0 = time.perf_counter()
    her.sample(args.batch)  # builds its episode cache
    buffers.append(("torchrl HERReplayBuffer (future)", her, time.perf_counter() - t0))

    configs = [
        ("ours: future-uniform", {FutureUniformGoals(): 1.0}),
        ("ours: future-geometric(0.3)", {FutureGeometricGoals(0.3): 1.0}),
        (
            "ours: MBOLD mix (0.5 geometric + 0.5 proprio negatives)",
            {FutureGeometricGoals(0.3): 0.5, ProprioNeighborGoals(1, backend="faiss"): 0.5},
        ),
    ]
    for name, strategies in configs:
        rb = GoalRelabelReplayBuffer(
            strategies, success_fn=success, storage=LazyTensorStorage(args.size)
        )
        rb.extend(data)
        t0 = time.perf_counter()
        rb.sample(args.batch)  # builds bounds, packed copy (and the neighbour table)
        buffers.append((name, rb, time.perf_counter() - t0))

    best = [0.0] * len(buffers)
    for _ in range(args.repeats):
        for i, (_, rb, _) in enumerate(buffers):
            best[i] = max(best[i], bench(rb, args.batch, args.iters))
    her_rate = best[0]
    rows = [(name, rate, build) for (name, _, build), rate in zip(buffers, best, strict=True)]

    print(
        f"storage {args.size:,} transitions, batch {args.batch}, best of {args.repeats} x "
        f"{args.iters} batches, "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    print("| sampler | samples/s | x TorchRL HER | first-sample set-up (s) |")
    print("|---|---|---|---|")
    for name, rate, build in rows:
        print(f"| {name} | {rate:,.0f} | {rate / her_rate:.1f} | {build:.2f} |")

    return 0


if __name__ == "__main__":
    sys.exit(main())
