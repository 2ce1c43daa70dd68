"""TAP's evaluation on a reward task: batched rollouts and their returns."""

from __future__ import annotations

import time
from typing import Any

import torch
from torchrl.envs import SerialEnv

from torchrl_goalplan.data.collection.reward_tasks import make_reward_env
from torchrl_goalplan.training import mean_confidence_interval

__all__ = ["rollout_returns"]


def rollout_returns(
    policy: Any, task: str, episodes: int, max_steps: int, seed: int
) -> dict[str, Any]:
    """Run ``episodes`` episodes of a reward task as one batch of envs.

    Args:
        policy: a TorchRL policy.
        task: the gymnasium MuJoCo task
            (:func:`~torchrl_goalplan.data.collection.reward_tasks.make_reward_env`).
        episodes: envs, one episode each.
        max_steps: cap on the episode length.
        seed: seed of the envs.

    Returns:
        ``returns`` and ``lengths`` per episode (each counted up to its first ``done``),
        ``decisions_per_s`` (batched env steps per second) and ``wall_s``.
    """
    env = SerialEnv(episodes, lambda: make_reward_env(task))
    env.set_seed(seed)
    t0 = time.perf_counter()
    try:
        with torch.no_grad():
            ro = env.rollout(max_steps, policy, break_when_any_done=False, break_when_all_done=True)
    finally:
        env.close()
    wall = time.perf_counter() - t0
    done = ro["next", "done"][..., 0]  # (n, T)
    alive = (done.long().cumsum(1) - done.long()) == 0  # every step up to the first done
    return {
        "returns": (ro["next", "reward"][..., 0] * alive).sum(1).tolist(),
        "lengths": alive.sum(1).tolist(),
        "decisions_per_s": int(ro.shape[1]) / wall,
        "wall_s": wall,
    }


def _return_row(method: str, returns: list[float]) -> dict[str, Any]:
    mean, lo, hi = mean_confidence_interval(returns)
    n = len(returns)
    std = float(torch.tensor(returns).std()) if n > 1 else 0.0
    return {
        "method": method,
        "episodes": n,
        "mean_return": mean,
        "return_std": std,
        "return_ci95_low": lo,
        "return_ci95_high": hi,
    }
