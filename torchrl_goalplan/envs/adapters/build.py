"""``make_goal_env``: the raw simulator of a task, wrapped in its family's adapter."""

from __future__ import annotations

from typing import Any

from torchrl_goalplan.envs.adapters.base import GoalEnvAdapter
from torchrl_goalplan.envs.adapters.metaworld import make_metaworld_adapter
from torchrl_goalplan.envs.adapters.ogbench import make_ogbench_adapter
from torchrl_goalplan.envs.adapters.robotics import make_robotics_adapter
from torchrl_goalplan.envs.tasks import TaskSpec

__all__ = ["make_goal_env"]


def make_goal_env(
    spec: TaskSpec,
    *,
    from_pixels: bool = False,
    image_size: int = 64,
    seed: int | None = None,
    max_episode_steps: int | None = None,
    terminate_on_success: bool = False,
    camera_name: str | None = None,
    hide_goal_marker: bool = True,
    **task_kwargs: Any,
) -> GoalEnvAdapter:
    """Build the raw simulator and wrap it in its family's adapter (gymnasium level).

    Args:
        spec: task spec from :func:`~torchrl_goalplan.envs.get_task`.
        from_pixels: add ``pixels`` / ``goal_pixels``.
        image_size: image side.
        seed: seed of the first reset.
        max_episode_steps: episode length (default: the task table's).
        terminate_on_success: terminate when the goal is reached.
        camera_name: Meta-World named camera (e.g. ``"corner3"``); default: the free camera
            :data:`~torchrl_goalplan.envs.adapters.metaworld.METAWORLD_CAMERA` in front of the
            table. Ignored by other families.
        hide_goal_marker: hide the goal marker site in the images.
        **task_kwargs: Meta-World (tasks with MBOLD resets): fields of
            :class:`~torchrl_goalplan.envs.MetaWorldResetConfig`; OGBench: ``dataset_type``
            (the mazes), the rest to ``gymnasium.make``; gymnasium-robotics families: passed
            to ``gymnasium.make``.

    Returns:
        The adapter (a ``gymnasium.Wrapper``).

    Raises:
        ValueError: ``from_pixels`` for a family without goal images (``"robotics"``,
            ``"ogbench"``), or task keywords the family does not take.
        ModuleNotFoundError: an OGBench task where OGBench cannot be imported.

    Examples:
        >>> from torchrl_goalplan.envs import get_task
        >>> env = make_goal_env(get_task("PointMaze_UMaze-v3"), seed=0)
        >>> obs, info = env.reset()
        >>> sorted(obs)
        ['achieved_goal', 'desired_goal', 'observation', 'proprio']
    """
    common = dict(
        from_pixels=from_pixels,
        image_size=image_size,
        max_episode_steps=max_episode_steps,
        terminate_on_success=terminate_on_success,
        seed=seed,
        hide_goal_marker=hide_goal_marker,
    )
    render = (
        dict(render_mode="rgb_array", width=image_size, height=image_size) if from_pixels else {}
    )
    if from_pixels and spec.family == "robotics":
        raise ValueError(
            f"{spec.name}: from_pixels needs goal images, and a generic gymnasium-robotics "
            "GoalEnv (family 'robotics') has no way to render its goal configuration"
        )
    if spec.family == "ogbench":
        return make_ogbench_adapter(spec, task_kwargs, **common)
    if spec.family == "metaworld":
        return make_metaworld_adapter(spec, render, camera_name, task_kwargs, **common)
    return make_robotics_adapter(spec, render, task_kwargs, **common)
