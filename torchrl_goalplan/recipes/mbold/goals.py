"""MBOLD's goals: the goal mix of a distance batch and the run's fixed test goals."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tensordict import TensorDict, TensorDictBase

from torchrl_goalplan.data import FutureGeometricGoals, ProprioNeighborGoals, RandomGoals
from torchrl_goalplan.envs import generate_test_goals, get_task, load_test_goals, save_test_goals
from torchrl_goalplan.recipes.common import evaluate_on_goals, fixed_test_goals

__all__ = ["achieved_slice", "goal_strategies", "make_test_goals"]


def achieved_slice(task: str) -> slice:
    """Indices of the achieved goal inside the flat state of ``task`` (the task table's).

    Raises:
        ValueError: if the task's ``achieved_indices`` are not one contiguous run.

    Examples:
        >>> achieved_slice("push-v3")
        slice(4, 7, None)
        >>> achieved_slice("AntMaze_UMaze-v5")
        slice(0, 2, None)
    """
    idx = get_task(task).achieved_indices
    if list(idx) != list(range(idx[0], idx[0] + len(idx))):
        raise ValueError(f"{task}: achieved_indices {idx} are not contiguous")
    return slice(idx[0], idx[0] + len(idx))


def goal_strategies(
    geometric_p: float, negative_fraction: float, random_fraction: float = 0.0
) -> dict[Any, float]:
    """MBOLD's goal mix of a distance batch: geometric future positives and negatives.

    Args:
        geometric_p: ``p`` of the geometric future offset of the positives (MBOLD: 0.3).
        negative_fraction: share of proprio nearest-neighbour negatives (MBOLD: 0.5).
        random_fraction: part of that share drawn uniformly from the dataset instead (not
            MBOLD's; 0).

    Returns:
        ``{strategy: weight}`` for :class:`~torchrl_goalplan.data.GoalRelabelReplayBuffer`.

    Examples:
        >>> sorted(type(s).__name__ for s in goal_strategies(0.3, 0.5, 0.2))
        ['FutureGeometricGoals', 'ProprioNeighborGoals', 'RandomGoals']
    """
    strategies: dict[Any, float] = {FutureGeometricGoals(geometric_p): 1.0 - negative_fraction}
    if negative_fraction - random_fraction > 0:
        strategies[ProprioNeighborGoals(1)] = negative_fraction - random_fraction
    if random_fraction > 0:
        strategies[RandomGoals()] = random_fraction
    return strategies


def make_test_goals(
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
    """MBOLD's fixed test goals of a run: loaded from ``run_dir``, made and saved the first time.

    Reach: the final achieved goals of held-out random rollouts
    (:func:`~torchrl_goalplan.recipes.common.fixed_test_goals` when nothing is overridden).
    Object tasks (push): after some resets the object slides several cm on its own, so a goal
    could be reached with zero actions; 3x the goals are generated (60-step rollouts unless
    ``horizon`` says otherwise) and the first ``num_goals`` that zero actions (over
    ``eval_steps``) do *not* reach are kept, so fewer may come back.

    Args:
        run_dir: the run folder.
        task: a Meta-World task id.
        num_goals: how many goals.
        goal_seed: seed of the generator (held out from the data's seed).
        eval_steps: steps of the zero-action check (the test episodes' length).
        eval_envs: envs stepped together for that check.
        seed: seed of those envs.
        horizon: steps of the goal-making rollouts (``None``: the episode length; object
            tasks 60).
        noise_std: std of the rollouts' correlated noise (``None``: the generator's default).
        env_kwargs: reset overrides of :func:`~torchrl_goalplan.envs.make_env`.

    Returns:
        The goals, with the simulator states they were taken from (``goal_qpos`` /
        ``goal_qvel``), which pixel envs render as goal images.
    """
    spec = get_task(task)
    if spec.test_goal_method != "random_rollout":  # the env's own goals (Fetch, mazes, ...)
        return fixed_test_goals(run_dir, task, num_goals, goal_seed)
    obj = achieved_slice(task).start != 0
    if not obj and horizon is None and not env_kwargs and noise_std is None:
        return fixed_test_goals(run_dir, task, num_goals, goal_seed)
    suffix = "_active" if obj else ""
    path = Path(run_dir) / f"test_goals_{task}_n{num_goals}_seed{goal_seed}{suffix}.pt"
    if path.exists():
        return load_test_goals(path, task=task)
    kwargs = dict(seed=goal_seed, noise_std=noise_std, **(env_kwargs or {}))
    if not obj:
        goals = generate_test_goals(task, num_goals, horizon=horizon, **kwargs)
    else:
        pool = generate_test_goals(task, 3 * num_goals, horizon=horizon or 60, **kwargs)
        passive = evaluate_on_goals(
            task, pool, _zero_actions, num_envs=eval_envs, steps=eval_steps, seed=seed,
            policy_needs_env=True, env_kwargs=env_kwargs,
        )["final_distance"]  # fmt: skip
        goals = pool[passive > get_task(task).success_threshold][:num_goals]
    save_test_goals(goals, path, task=task)
    return goals


def _zero_actions(env: Any) -> Any:
    """A policy doing nothing (zero actions) in the batched ``env``."""
    zeros = env.action_spec.zero()

    def policy(td: TensorDictBase) -> TensorDictBase:
        td["action"] = zeros.clone()
        return td

    return policy
