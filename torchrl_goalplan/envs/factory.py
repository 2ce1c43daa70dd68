"""``make_env``: the one entry point that builds a goal-conditioned TorchRL env for any task."""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import numpy as np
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

    TorchRL writes it at the root on reset and under ``"next"`` on step. A batched env (a
    gymnasium vector env, ``info["is_success"]`` of shape ``(N,)``) gets ``(N, 1)``; a sub-env
    whose info lacks the entry (not reset by a partial reset) reads False.

    Args:
        device: device of the spec and of the written tensors.
        batch_size: the env's batch size (``(N,)`` for a vector env of ``N`` sub-envs).
    """

    def __init__(
        self, device: torch.device | str | None = None, batch_size: tuple[int, ...] = ()
    ) -> None:
        self._device = device
        batch_size = tuple(batch_size)
        self._spec = Composite(
            success=Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=device),
            shape=batch_size,
            device=device,
        )

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``"success"`` into ``tensordict``."""
        value = np.asarray(info_dict.get("is_success", False), dtype=bool)
        shape = (*tensordict.batch_size, 1)
        success = torch.as_tensor(value, device=tensordict.device)
        tensordict.set("success", success.reshape(shape) if value.ndim else success.expand(shape))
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
    num_envs: int | None = None,
    **task_kwargs: Any,
) -> EnvBase:
    """Build a goal-conditioned TorchRL env with the keys of ``docs/conventions.md``.

    The env is ``TransformedEnv(GymWrapper(adapter), Compose(InitTracker(), StepCounter()))``
    (with ``num_envs``, ``GymWrapper`` around a gymnasium ``SyncVectorEnv`` of adapters: one
    TorchRL env of batch size ``[num_envs]``, see below) where the adapter
    (:mod:`torchrl_goalplan.envs.adapters`) produces ``"observation"``, ``"achieved_goal"``,
    ``"desired_goal"``, ``"proprio"`` (+ ``"pixels"``, ``"goal_pixels"``), a 0/1 reward and
    ``("next", "success")``. ``"is_init"`` and ``"step_count"`` come from the transforms.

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
        num_envs: ``None``: one env, batch size ``[]``. An int: that many sub-envs stepped
            together in one process, batch size ``[num_envs]``, one TensorDict per step.
            Sub-env ``i`` is seeded ``seed + i`` and, with ``test_goals``, starts at test goal
            ``test_goal_offset + i * test_goal_stride`` with stride ``num_envs *
            test_goal_stride``: the episodes are those of a :class:`~torchrl.envs.SerialEnv`
            of ``make_env(name, seed=seed + i, test_goal_offset=i, test_goal_stride=num_envs)``
            (tested), without its per-sub-env TensorDict work (several times the SerialEnv's
            steps per second: ``benchmarks/bench_collection.py``, ``docs/ogbench.md``). Gymnasium's
            auto-reset is off (``AutoresetMode.DISABLED``): TorchRL resets the finished
            sub-envs, e.g. in :meth:`~torchrl.envs.EnvBase.step_and_maybe_reset`.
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
        >>> batched = make_env("PointMaze_UMaze-v3", seed=0, num_envs=4)
        >>> batched.batch_size, batched.rollout(3)["next", "success"].shape
        (torch.Size([4]), torch.Size([4, 3, 1]))
    """
    if num_envs is not None and (not isinstance(num_envs, int) or num_envs < 1):
        raise ValueError(f"num_envs must be None or an int >= 1, got {num_envs!r}")
    spec = get_task(name)
    goals = None if test_goals is None else {k: v.cpu().numpy() for k, v in test_goals.items()}
    build = functools.partial(
        _make_adapter,
        spec,
        goals,
        from_pixels=from_pixels,
        image_size=image_size,
        max_episode_steps=max_episode_steps,
        terminate_on_success=terminate_on_success,
        camera_name=camera_name,
        hide_goal_marker=hide_goal_marker,
        **task_kwargs,
    )
    if num_envs is None:
        gym_env: gymnasium.Env = build(seed, test_goal_offset, test_goal_stride)
    else:
        gym_env = gymnasium.vector.SyncVectorEnv(
            [
                functools.partial(
                    build,
                    None if seed is None else seed + i,
                    test_goal_offset + i * test_goal_stride,
                    num_envs * test_goal_stride,
                )
                for i in range(num_envs)
            ],
            autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED,
        )
    base = GymWrapper(gym_env, device=device)
    base.set_info_dict_reader(SuccessInfoReader(device=base.device, batch_size=base.batch_size))
    return TransformedEnv(base, Compose(InitTracker(), StepCounter()))


def _make_adapter(
    spec: Any,
    test_goals: dict[str, np.ndarray] | None,
    seed: int | None,
    offset: int,
    stride: int,
    **kwargs: Any,
) -> gymnasium.Env:
    """One adapter of :func:`make_env` (a sub-env of its vector env when batched)."""
    adapter = make_goal_env(spec, seed=seed, **kwargs)
    if test_goals is not None:
        adapter.set_test_goals(test_goals, offset=offset, stride=stride)
    return adapter
