"""``make_env``: the one entry point that builds a goal-conditioned TorchRL env for any task."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader
from torchrl.envs.libs.gym import GymWrapper

from torchrl_goalplan.envs.adapters import make_goal_env
from torchrl_goalplan.envs.tasks import get_task

__all__ = ["make_env", "SuccessInfoReader"]


class SuccessInfoReader(BaseInfoDictReader):
    """Reads the adapters' ``info["is_success"]`` into a bool ``"success"`` entry of shape (1,).

    TorchRL writes it at the root on reset and under ``"next"`` on step.

    Args:
        device: device of the spec and of the written tensors.
    """

    def __init__(self, device: torch.device | str | None = None) -> None:
        self._device = device
        self._spec = Composite(
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=device),
            shape=(),
            device=device,
        )

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``"success"`` into ``tensordict``."""
        value = bool(info_dict.get("is_success", False))
        tensordict.set("success", torch.tensor([value], dtype=torch.bool, device=tensordict.device))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        """Spec of the entries written."""
        return self._spec


def make_env(
    name: str,
    *,
    from_pixels: bool = False,
    image_size: int = 64,
    seed: int | None = None,
    device: torch.device | str | None = None,
    max_episode_steps: int | None = None,
    terminate_on_success: bool = False,
    test_goals: TensorDictBase | None = None,
    test_goal_offset: int = 0,
    test_goal_stride: int = 1,
    camera_name: str | None = None,
    hide_goal_marker: bool = True,
    **task_kwargs: Any,
) -> EnvBase:
    """Build a goal-conditioned TorchRL env with the keys of ``docs/conventions.md``.

    The env is ``TransformedEnv(GymWrapper(adapter), Compose(InitTracker(), StepCounter()))``
    where the adapter (:mod:`torchrl_goalplan.envs.adapters`) produces ``"observation"``,
    ``"achieved_goal"``, ``"desired_goal"``, ``"proprio"`` (+ ``"pixels"``,
    ``"goal_pixels"``), a 0/1 reward and ``("next", "success")``. ``"is_init"`` and
    ``"step_count"`` come from the transforms.

    Args:
        name: task name, one of :func:`~torchrl_goalplan.envs.list_tasks`.
        from_pixels: add uint8 ``(image_size, image_size, 3)`` ``"pixels"`` and
            ``"goal_pixels"`` (the scene rendered in the goal configuration).
        image_size: image side in pixels.
        seed: seed of the first reset; episodes are reproducible for a given seed.
        device: device of the TorchRL env.
        max_episode_steps: episode length (default: the task table's; 30 for Meta-World as
            in MBOLD, 50 for Fetch, 300/600 for PointMaze).
        terminate_on_success: end the episode (``terminated=True``) once the goal is reached.
        test_goals: fixed goals from :func:`~torchrl_goalplan.envs.generate_test_goals`;
            reset ``k`` then uses goal ``test_goal_offset + k * test_goal_stride`` (wrapping
            around), its reset seed and its desired goal.
        test_goal_offset: index of the first test goal (env ``i`` of a batch of ``M``: ``i``).
        test_goal_stride: step between test goals of consecutive resets (batch size ``M``).
        camera_name: Meta-World named camera (e.g. ``"corner3"``); default: a free camera in
            front of the table (``adapters.METAWORLD_CAMERA``).
        hide_goal_marker: hide the simulator's goal marker in the images.
        **task_kwargs: Meta-World reset parameters (fields of
            :class:`~torchrl_goalplan.envs.MetaWorldResetConfig`, e.g. ``hand_low``,
            ``obj_offset``; tasks with MBOLD resets only); gymnasium-robotics tasks: keyword
            arguments of ``gymnasium.make`` (over the task table's ``make_kwargs``).

    Returns:
        A TorchRL :class:`~torchrl.envs.EnvBase`.

    Raises:
        ValueError: unknown task name (the message lists the known ones) or unknown reset
            parameter.

    Examples:
        >>> env = make_env("PointMaze_UMaze-v3", seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "success"].shape, td["observation"].dtype
        (torch.Size([3, 1]), torch.float32)
    """
    spec = get_task(name)
    adapter = make_goal_env(
        spec,
        from_pixels=from_pixels,
        image_size=image_size,
        seed=seed,
        max_episode_steps=max_episode_steps,
        terminate_on_success=terminate_on_success,
        camera_name=camera_name,
        hide_goal_marker=hide_goal_marker,
        **task_kwargs,
    )
    if test_goals is not None:
        adapter.set_test_goals(
            {k: v.cpu().numpy() for k, v in test_goals.items()},
            offset=test_goal_offset,
            stride=test_goal_stride,
        )
    base = GymWrapper(adapter, device=device)
    base.set_info_dict_reader(SuccessInfoReader(device=base.device))
    return TransformedEnv(base, Compose(InitTracker(), StepCounter()))
