"""TAP's evaluation on a reward task: batched episodes and their returns."""

from __future__ import annotations

import time
from typing import Any

import torch
from torchrl.envs import SerialEnv

from torchrl_goalplan.data.collection.reward_tasks import make_reward_env
from torchrl_goalplan.recipes.evaluation import run_episodes
from torchrl_goalplan.training import mean_confidence_interval

__all__ = ["rollout_returns"]


def rollout_returns(
    policy: Any, task: str, episodes: int, max_steps: int, seed: int
) -> dict[str, Any]:
    """Run ``episodes`` episodes of a reward task as one batch of envs.

    The episodes go through the evaluation's one step loop
    (:func:`~torchrl_goalplan.recipes.evaluation.run_episodes`), which ends once every env has
    been done once.

    Args:
        policy: a TorchRL policy.
        task: the gymnasium MuJoCo task
            (:func:`~torchrl_goalplan.data.collection.reward_tasks.make_reward_env`).
        episodes: envs, one episode each.
        max_steps: cap on the episode length.
        seed: seed of the envs.

    Returns:
        ``returns`` and ``lengths`` per episode (each counted up to its first ``done``),
        ``decisions_per_s`` (policy decisions per second of policy time) and ``wall_s``.

    Examples:
        >>> still = lambda td: td.set("action", torch.zeros(*td.batch_size, 3))  # Hopper: 3-d
        >>> out = rollout_returns(still, "Hopper-v5", 2, 5, seed=0)
        >>> len(out["returns"]), max(out["lengths"]) <= 5
        (2, True)
    """
    env = SerialEnv(episodes, lambda: make_reward_env(task))
    env.set_seed(seed)
    t0 = time.perf_counter()
    try:
        with torch.no_grad():
            out = run_episodes(env, policy, max_steps, stop_when_all_done=True)
    finally:
        env.close()
    return {
        "returns": out["return"].tolist(),
        "lengths": out["length"].tolist(),
        "decisions_per_s": out["decisions"] / max(out["policy_seconds"], 1e-9),
        "wall_s": time.perf_counter() - t0,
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
