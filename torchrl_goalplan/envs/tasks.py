"""The task table: one :class:`TaskSpec` per supported goal-conditioned task.

Every number that defines a task (goal dimension, which observation entries are proprioceptive,
the success threshold, the default episode length) lives here and only here; the env adapters,
the goal samplers and the documentation (``docs/envs.md``) read it from this table.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

__all__ = [
    "TaskSpec",
    "TASKS",
    "get_task",
    "list_tasks",
    "success_fn",
    "goal_distance",
]

Family = Literal["metaworld", "fetch", "pointmaze"]

# Fetch observation layout (gymnasium-robotics ``fetch_env._get_obs``) for tasks with an object:
# grip_pos 0:3, object_pos 3:6, object_rel_pos 6:9, gripper_state 9:11, object_rot 11:14,
# object_velp 14:17, object_velr 17:20, grip_velp 20:23, gripper_vel 23:25.
_FETCH_OBJ_PROPRIO = (0, 1, 2, 9, 10, 20, 21, 22, 23, 24)


@dataclass(frozen=True)
class TaskSpec:
    """Static description of one goal-conditioned task.

    Attributes:
        name: the name given to :func:`~torchrl_goalplan.envs.make_env`.
        family: simulator family, one of ``"metaworld"``, ``"fetch"``, ``"pointmaze"``.
        env_id: the id of the underlying simulator environment (gymnasium id or Meta-World
            task name).
        obs_dim: size of the ``"observation"`` entry (goal excluded).
        goal_dim: size of ``"achieved_goal"`` / ``"desired_goal"``.
        action_dim: size of ``"action"`` (always in ``[-1, 1]``).
        proprio_indices: indices into ``"observation"`` that form ``"proprio"`` (arm, end
            effector, gripper; never object positions).
        success_threshold: Euclidean distance between achieved and desired goal at or below
            which the goal counts as reached.
        max_episode_steps: default episode length.
        achieved_goal: what ``"achieved_goal"`` is, in words.
        reference: where the threshold / setting comes from.
    """

    name: str
    family: Family
    env_id: str
    obs_dim: int
    goal_dim: int
    action_dim: int
    proprio_indices: tuple[int, ...]
    success_threshold: float
    max_episode_steps: int
    achieved_goal: str
    reference: str = ""

    @property
    def proprio_dim(self) -> int:
        """Number of proprioceptive entries."""
        return len(self.proprio_indices)


def _fetch(name: str, has_object: bool) -> TaskSpec:
    return TaskSpec(
        name=name,
        family="fetch",
        env_id=name,
        obs_dim=25 if has_object else 10,
        goal_dim=3,
        action_dim=4,
        proprio_indices=_FETCH_OBJ_PROPRIO if has_object else tuple(range(10)),
        success_threshold=0.05,
        max_episode_steps=50,
        achieved_goal="block position" if has_object else "gripper position",
        reference="gymnasium-robotics distance_threshold; GOPlan (Wang et al. 2023)",
    )


def _maze(name: str, steps: int) -> TaskSpec:
    return TaskSpec(
        name=name,
        family="pointmaze",
        env_id=name,
        obs_dim=4,
        goal_dim=2,
        action_dim=2,
        proprio_indices=(0, 1, 2, 3),
        success_threshold=0.45,
        max_episode_steps=steps,
        achieved_goal="ball xy position",
        reference="gymnasium-robotics PointMaze (0.45 m)",
    )


def _metaworld(name: str, threshold: float, achieved: str) -> TaskSpec:
    return TaskSpec(
        name=name,
        family="metaworld",
        env_id=name,
        obs_dim=36,
        goal_dim=3,
        action_dim=4,
        proprio_indices=(0, 1, 2, 3),
        success_threshold=threshold,
        max_episode_steps=30,
        achieved_goal=achieved,
        reference="MBOLD (Tian et al. 2021): 30-step episodes, thresholds 0.05 / 0.05 / 0.075",
    )


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        _fetch("FetchReach-v4", has_object=False),
        _fetch("FetchPush-v4", has_object=True),
        _fetch("FetchPickAndPlace-v4", has_object=True),
        _fetch("FetchSlide-v4", has_object=True),
        _maze("PointMaze_UMaze-v3", 300),
        _maze("PointMaze_Medium-v3", 600),
        _metaworld("reach-v3", 0.05, "end-effector (hand) position, obs[0:3]"),
        _metaworld("push-v3", 0.05, "puck position, obs[4:7]"),
        _metaworld("drawer-open-v3", 0.075, "drawer handle position, obs[4:7]"),
    )
}


def list_tasks() -> list[str]:
    """Names of all supported tasks.

    Returns:
        The keys of :data:`TASKS`, in table order.

    Examples:
        >>> "push-v3" in list_tasks()
        True
    """
    return list(TASKS)


def get_task(name: str) -> TaskSpec:
    """Look a task up in the table.

    Args:
        name: task name, e.g. ``"FetchPush-v4"`` or ``"push-v3"``.

    Returns:
        The task's :class:`TaskSpec`.

    Raises:
        ValueError: if ``name`` is not a known task; the message lists the known ones.

    Examples:
        >>> get_task("push-v3").success_threshold
        0.05
    """
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(
            f"Unknown env id {name!r}. Known ids: {', '.join(list_tasks())}."
        ) from None


def goal_distance(achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
    """Euclidean distance over the last dimension.

    Args:
        achieved_goal: tensor ``(*batch, goal_dim)``.
        desired_goal: tensor ``(*batch, goal_dim)``, broadcastable with ``achieved_goal``.

    Returns:
        Tensor ``(*batch,)`` of distances.

    Examples:
        >>> goal_distance(torch.zeros(2, 3), torch.ones(2, 3)).shape
        torch.Size([2])
    """
    return torch.linalg.vector_norm(achieved_goal - desired_goal, dim=-1)


def success_fn(name: str, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
    """Vectorised success test of a task, as the env computes it.

    Goal samplers use it to recompute ``("next", "success")`` / the 0/1 reward after
    relabelling ``desired_goal``.

    Args:
        name: task name.
        achieved_goal: tensor ``(*batch, goal_dim)``.
        desired_goal: tensor ``(*batch, goal_dim)``.

    Returns:
        Bool tensor ``(*batch, 1)``: distance <= the task's ``success_threshold``.

    Raises:
        ValueError: for an unknown task.

    Examples:
        >>> ag = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        >>> dg = torch.tensor([[0.04, 0.0, 0.0], [0.06, 0.0, 0.0]])
        >>> success_fn("push-v3", ag, dg).squeeze(-1).tolist()
        [True, False]
    """
    threshold = get_task(name).success_threshold
    return (goal_distance(achieved_goal, desired_goal) <= threshold).unsqueeze(-1)
