"""MBOLD's goals: the goal mix of a distance batch and which test goals a run uses."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tensordict import TensorDict

from torchrl_goalplan._deprecation import renamed
from torchrl_goalplan.data import FutureGeometricGoals, ProprioNeighborGoals, RandomGoals
from torchrl_goalplan.envs import get_task
from torchrl_goalplan.recipes.evaluation import EvalSettings, GoalKind, run_test_goals

__all__ = ["achieved_slice", "goal_strategies", "make_test_goals", "mbold_goal_kind"]


def achieved_slice(task: str) -> slice:
    """Indices of the achieved goal inside the flat state of ``task``.

    The task spec's :attr:`~torchrl_goalplan.envs.TaskSpec.achieved_slice`.

    Raises:
        ValueError: if the task's ``achieved_indices`` are not one contiguous run.

    Examples:
        >>> achieved_slice("push-v3")
        slice(4, 7, None)
    """
    return get_task(task).achieved_slice


def goal_strategies(
    geometric_p: float,
    negative_fraction: float,
    random_fraction: float = 0.0,
    max_offset: int | None = None,
) -> dict[Any, float]:
    """MBOLD's goal mix of a distance batch: geometric future positives and negatives.

    Args:
        geometric_p: ``p`` of the geometric future offset of the positives (MBOLD: 0.3).
        negative_fraction: share of proprio nearest-neighbour negatives (MBOLD: 0.5).
        random_fraction: part of that share drawn uniformly from the dataset instead (not
            MBOLD's; 0).
        max_offset: the positives at most this many steps ahead (the geometric offset
            conditioned on it); ``None``: up to the episode's end (MBOLD). The negatives are
            not future states and are not capped.

    Returns:
        ``{strategy: weight}`` for :class:`~torchrl_goalplan.data.GoalRelabelReplayBuffer`.

    Examples:
        >>> sorted(type(s).__name__ for s in goal_strategies(0.3, 0.5, 0.2))
        ['FutureGeometricGoals', 'ProprioNeighborGoals', 'RandomGoals']
    """
    positives = FutureGeometricGoals(geometric_p, max_offset=max_offset)
    strategies: dict[Any, float] = {positives: 1.0 - negative_fraction}
    if negative_fraction - random_fraction > 0:
        strategies[ProprioNeighborGoals(1)] = negative_fraction - random_fraction
    if random_fraction > 0:
        strategies[RandomGoals()] = random_fraction
    return strategies


def mbold_goal_kind(
    task: str,
    *,
    horizon: int | None = None,
    noise_std: tuple[float, ...] | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> GoalKind:
    """Which of :func:`~torchrl_goalplan.recipes.evaluation.run_test_goals`' kinds MBOLD uses.

    Reach: the task's own goals (held-out random rollouts), or ``"rollout"`` when the rollouts'
    ``horizon``, ``noise_std`` or reset parameters are overridden. Object tasks (push):
    ``"active"``, the goals zero actions do not reach. Tasks without random-rollout goals
    (Fetch, mazes): ``"auto"``.

    Args:
        task: task id.
        horizon: the goal-making rollouts' length, when overridden.
        noise_std: their noise, when overridden.
        env_kwargs: reset overrides.

    Returns:
        The kind.

    Examples:
        >>> [mbold_goal_kind(task) for task in ("reach-v3", "push-v3", "FetchReach-v4")]
        ['auto', 'active', 'auto']
    """
    if get_task(task).test_goal_method != "random_rollout":
        return "auto"
    if achieved_slice(task).start != 0:
        return "active"
    overridden = horizon is not None or bool(env_kwargs) or noise_std is not None
    return "rollout" if overridden else "auto"


def _make_test_goals(
    run_dir: str | Path,
    task: str,
    num_goals: int,
    goal_seed: int,
    *,
    eval_steps: int = 30,
    eval_envs: int = 10,
    seed: int = 0,
    horizon: int | None = None,
    noise_std: tuple[float, ...] | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> TensorDict:
    """The former ``make_test_goals``: :func:`run_test_goals` with :func:`mbold_goal_kind`."""
    kind = mbold_goal_kind(task, horizon=horizon, noise_std=noise_std, env_kwargs=env_kwargs)
    return run_test_goals(
        run_dir, task, num_goals, goal_seed, kind=kind, horizon=horizon, noise_std=noise_std,
        env_kwargs=env_kwargs, check=EvalSettings(steps=eval_steps, num_envs=eval_envs, seed=seed),
    )  # fmt: skip


make_test_goals = renamed("torchrl_goalplan.recipes.mbold.make_test_goals", _make_test_goals)
