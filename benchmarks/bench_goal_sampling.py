"""Relabelled samples per second: our GoalRelabelReplayBuffer vs TorchRL's HERReplayBuffer.

Both buffers hold the same 1M-transition storage (Fetch-push-like shapes, 50-step episodes)
and sample batches of 4096 with goal relabelling applied to every transition.

Run: ``python benchmarks/bench_goal_sampling.py [--size 1000000] [--batch 4096] [--iters 50]``
"""

from __future__ import annotations

import argparse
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
    for _ in range(3):
        rb.sample(batch)
    t0 = time.perf_counter()
    for _ in range(iters):
        rb.sample(batch)
    return batch * iters / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=1_000_000)
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--iters", type=int, default=50)
    args = parser.parse_args()
    torch.manual_seed(0)
    data = make_data(args.size)
    success = ThresholdSuccess(0.05)

    def her_reward(td):
        return success(td).float()

    rows = []
    her = HERReplayBuffer(
        reward_fn=her_reward,
        her_ratio=1.0,
        strategy="future",
        storage=LazyTensorStorage(args.size),
    )
    her.extend(data)
    t0 = time.perf_counter()
    her.sample(args.batch)  # builds its episode cache
    her_build = time.perf_counter() - t0
    her_rate = bench(her, args.batch, args.iters)
    rows.append(("torchrl HERReplayBuffer (future)", her_rate, her_build))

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
        rb.sample(args.batch)  # builds bounds (and the neighbour table)
        build = time.perf_counter() - t0
        rows.append((name, bench(rb, args.batch, args.iters), build))

    print(
        f"storage {args.size:,} transitions, batch {args.batch}, {args.iters} batches, "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    print("| sampler | samples/s | x TorchRL HER | first-sample set-up (s) |")
    print("|---|---|---|---|")
    for name, rate, build in rows:
        print(f"| {name} | {rate:,.0f} | {rate / her_rate:.1f} | {build:.2f} |")


if __name__ == "__main__":
    main()
