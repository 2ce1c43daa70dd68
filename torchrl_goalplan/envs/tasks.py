"""The task table: one :class:`TaskSpec` per supported goal-conditioned task.

Every number that defines a task (goal dimension, which observation entries are proprioceptive,
the success threshold, the default episode length) lives here and only here; the env adapters,
the goal samplers and the documentation (``docs/envs.md``) read it from this table.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import torch

__all__ = [
    "TaskSpec",
    "TASKS",
    "register_task",
    "get_task",
    "list_tasks",
    "success_fn",
    "goal_distance",
]

Family = Literal["metaworld", "fetch", "pointmaze", "antmaze", "robotics", "ogbench"]
_FAMILIES = ("metaworld", "fetch", "pointmaze", "antmaze", "robotics", "ogbench")

# Fetch observation layout (gymnasium-robotics ``fetch_env._get_obs``) for tasks with an object:
# grip_pos 0:3, object_pos 3:6, object_rel_pos 6:9, gripper_state 9:11, object_rot 11:14,
# object_velp 14:17, object_velr 17:20, grip_velp 20:23, gripper_vel 23:25.
_FETCH_OBJ_PROPRIO = (0, 1, 2, 9, 10, 20, 21, 22, 23, 24)
_MBOLD_RESETS = ("reach-v3", "push-v3", "drawer-open-v3")


@dataclass(frozen=True)
class TaskSpec:
    """Static description of one goal-conditioned task.

    A task declares here, once, which entries of its observation are proprioceptive and
    which form the achieved goal, and its success threshold; the adapters, goal samplers and
    planners read them from the spec. A new task of a known family needs only a new spec
    (:func:`register_task`), no new code.

    Attributes:
        name: the name given to :func:`~torchrl_goalplan.envs.make_env`.
        family: simulator family: ``"metaworld"`` (any Meta-World v3 task), ``"fetch"``,
            ``"pointmaze"``, ``"antmaze"`` (gymnasium-robotics mazes), or ``"robotics"``: any
            other gymnasium-robotics ``GoalEnv`` (dict observation with ``observation`` /
            ``achieved_goal`` / ``desired_goal`` and the goal in ``env.unwrapped.goal``, e.g.
            ``HandReach-v3``), or ``"ogbench"``: an OGBench (Park et al. 2024) maze or cube
            task, named by its dataset (``pointmaze-medium-navigate-v0``,
            ``cube-single-play-v0``), with OGBench's 5 evaluation tasks as test goals and its
            success rule.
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
        achieved_indices: indices into ``"observation"`` that form ``"achieved_goal"``
            (``goal_dim`` of them).
        prepend_achieved: gymnasium-robotics tasks: our ``"observation"`` is the env's
            ``achieved_goal`` followed by its ``observation`` (AntMaze, whose own observation
            leaves out the torso's xy position; OGBench does the same).
        resets: ``"mbold"``: MBOLD's randomised resets of
            :class:`~torchrl_goalplan.envs.MetaWorldResetConfig` (``reach-v3``, ``push-v3``,
            ``drawer-open-v3`` only); ``"native"``: the simulator's own reset and goal.
        test_goal_method: default ``method`` of
            :func:`~torchrl_goalplan.envs.generate_test_goals` (``"tasks"``: the env's own
            fixed evaluation tasks, OGBench only).
        make_kwargs: default keyword arguments of ``gymnasium.make`` (gymnasium-robotics
            families), as ``(name, value)`` pairs; ``make_env``'s keyword arguments override
            them.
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
    achieved_indices: tuple[int, ...] = ()
    prepend_achieved: bool = False
    resets: Literal["mbold", "native"] = "native"
    test_goal_method: Literal["random_rollout", "env", "tasks"] = "env"
    make_kwargs: tuple[tuple[str, Any], ...] = field(default=())

    def __post_init__(self) -> None:
        if self.family not in _FAMILIES:
            raise ValueError(f"{self.name}: family must be one of {_FAMILIES}, got {self.family!r}")
        for what, idx in (("proprio", self.proprio_indices), ("achieved", self.achieved_indices)):
            if any(not 0 <= i < self.obs_dim for i in idx):
                raise ValueError(
                    f"{self.name}: {what}_indices {idx} out of range of the {self.obs_dim}-d "
                    "observation"
                )
        if len(self.achieved_indices) != self.goal_dim:
            raise ValueError(
                f"{self.name}: {len(self.achieved_indices)} achieved_indices for a "
                f"{self.goal_dim}-d goal"
            )
        if self.resets == "mbold" and self.name not in _MBOLD_RESETS:
            raise ValueError(
                f"{self.name}: resets='mbold' exists for {_MBOLD_RESETS} only; use 'native'"
            )
        if self.test_goal_method == "random_rollout" and self.family != "metaworld":
            raise ValueError(f"{self.name}: test_goal_method='random_rollout' needs Meta-World")
        if (self.test_goal_method == "tasks") != (self.family == "ogbench"):
            raise ValueError(
                f"{self.name}: test_goal_method='tasks' is OGBench's protocol and OGBench tasks "
                "use it"
            )
        if not self.success_threshold > 0 or self.max_episode_steps < 1:
            raise ValueError(
                f"{self.name}: success_threshold must be > 0 and max_episode_steps >= 1, got "
                f"{self.success_threshold}, {self.max_episode_steps}"
            )

    @property
    def proprio_dim(self) -> int:
        """Number of proprioceptive entries."""
        return len(self.proprio_indices)

    @property
    def achieved_slice(self) -> slice:
        """:attr:`achieved_indices` as a slice of ``"observation"``.

        Raises:
            ValueError: if the indices are not one contiguous run.

        Examples:
            >>> get_task("push-v3").achieved_slice, get_task("AntMaze_UMaze-v5").achieved_slice
            (slice(4, 7, None), slice(0, 2, None))
        """
        idx = self.achieved_indices
        if list(idx) != list(range(idx[0], idx[0] + len(idx))):
            raise ValueError(f"{self.name}: achieved_indices {idx} are not contiguous")
        return slice(idx[0], idx[0] + len(idx))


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
        achieved_indices=(3, 4, 5) if has_object else (0, 1, 2),
        make_kwargs=(),
    )


# The mazes keep the goal fixed for the episode and run on time (``continuing_task=True``,
# ``reset_target=False``): the episode ends on time, or on success with terminate_on_success.
_MAZE_KWARGS = (("continuing_task", True), ("reset_target", False))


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
        reference="gymnasium-robotics PointMaze (0.45 m, default episode lengths)",
        achieved_indices=(0, 1),
        make_kwargs=_MAZE_KWARGS,
    )


def _antmaze(name: str, steps: int) -> TaskSpec:
    return TaskSpec(
        name=name,
        family="antmaze",
        env_id=name,
        obs_dim=29,
        goal_dim=2,
        action_dim=8,
        proprio_indices=tuple(range(29)),
        success_threshold=0.45,
        max_episode_steps=steps,
        achieved_goal="torso xy position, obs[0:2]",
        reference="gymnasium-robotics AntMaze (0.45 m, default episode lengths); "
        "observation = xy + the ant's 27-d state, as in OGBench",
        achieved_indices=(0, 1),
        prepend_achieved=True,
        make_kwargs=(*_MAZE_KWARGS, ("include_cfrc_ext_in_observation", False)),
    )


def _ogbench(name: str, env_id: str, *, ant: bool) -> TaskSpec:
    return TaskSpec(
        name=name,
        family="ogbench",
        env_id=env_id,
        obs_dim=29 if ant else 2,
        goal_dim=2,
        action_dim=8 if ant else 2,
        proprio_indices=tuple(range(29)) if ant else (0, 1),
        # OGBench's MazeEnv: success iff ||xy - goal_xy|| <= 1.0 (point) / 0.5 (ant)
        success_threshold=0.5 if ant else 1.0,
        max_episode_steps=1000,
        achieved_goal="torso xy, obs[0:2]" if ant else "point xy (the whole observation)",
        reference="OGBench (Park et al. 2024) 1.2.2: its env, its 5 evaluation tasks "
        "(noisy start and goal), success radius 1.0 (point) / 0.5 (ant), 1000-step episodes",
        achieved_indices=(0, 1),
        test_goal_method="tasks",
    )


def _ogbench_cube(name: str, env_id: str) -> TaskSpec:
    # OGBench's 28-d cube-single observation: arm joint pos / vel (6 + 6), effector xyz, cos /
    # sin of its yaw, gripper opening and contact (19 proprio entries), then the cube's xyz, quat
    # and yaw cos / sin, positions as (xyz - (0.425, 0, 0)) * 10
    return TaskSpec(
        name=name,
        family="ogbench",
        env_id=env_id,
        obs_dim=28,
        goal_dim=3,
        action_dim=5,
        proprio_indices=tuple(range(19)),
        # OGBench's CubeEnv: success iff ||cube xyz - target xyz|| <= 0.04 m; 0.4 in the
        # observation's scaled coordinates (x 10)
        success_threshold=0.4,
        max_episode_steps=200,
        achieved_goal="cube xyz, obs[19:22] ((xyz - (0.425, 0, 0)) x 10, OGBench's scaling)",
        reference="OGBench (Park et al. 2024) 1.2.2: its env, its 5 evaluation tasks, success "
        "radius 0.04 m on the cube's position, 200-step episodes",
        achieved_indices=(19, 20, 21),
        test_goal_method="tasks",
    )


def _metaworld(
    name: str,
    threshold: float,
    achieved: str,
    *,
    hand: bool = False,
    mbold: bool = True,
    reference: str = "MBOLD (Tian et al. 2021): 30-step episodes, thresholds 0.05 / 0.05 / 0.075",
) -> TaskSpec:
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
        reference=reference,
        achieved_indices=(0, 1, 2) if hand else (4, 5, 6),
        resets="mbold" if mbold else "native",
        test_goal_method="random_rollout" if mbold and name != "drawer-open-v3" else "env",
    )


def _native_metaworld(
    name: str, threshold: float, achieved: str, *, hand: bool = False
) -> TaskSpec:
    return _metaworld(
        name,
        threshold,
        achieved,
        hand=hand,
        mbold=False,
        reference=f"Meta-World v3 {name}: its own resets and goals; its success radius "
        f"{threshold} (evaluate_state), 30-step episodes as for MBOLD's tasks",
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
        _maze("PointMaze_Large-v3", 800),
        _antmaze("AntMaze_UMaze-v5", 700),
        _antmaze("AntMaze_Medium-v5", 1000),
        TaskSpec(
            name="HandReach-v3",
            family="robotics",
            env_id="HandReach-v3",
            obs_dim=63,
            goal_dim=15,
            action_dim=20,
            proprio_indices=tuple(range(48)),
            success_threshold=0.01,
            max_episode_steps=50,
            achieved_goal="the five fingertip positions, obs[48:63]",
            reference="gymnasium-robotics HandReach (distance_threshold 0.01, 50 steps)",
            achieved_indices=tuple(range(48, 63)),
        ),
        _metaworld("reach-v3", 0.05, "end-effector (hand) position, obs[0:3]", hand=True),
        _metaworld("push-v3", 0.05, "puck position, obs[4:7]"),
        _metaworld("drawer-open-v3", 0.075, "drawer handle position, obs[4:7]"),
        _native_metaworld("reach-wall-v3", 0.05, "hand position, obs[0:3]", hand=True),
        _native_metaworld("push-wall-v3", 0.07, "puck position, obs[4:7]"),
        _native_metaworld("push-back-v3", 0.07, "block position, obs[4:7]"),
        _ogbench("pointmaze-medium-navigate-v0", "pointmaze-medium-v0", ant=False),
        _ogbench("pointmaze-large-navigate-v0", "pointmaze-large-v0", ant=False),
        _ogbench("antmaze-medium-navigate-v0", "antmaze-medium-v0", ant=True),
        _ogbench_cube("cube-single-play-v0", "cube-single-v0"),
    )
}


def register_task(spec: TaskSpec, *, overwrite: bool = False) -> None:
    """Add a task to the table, so that :func:`~torchrl_goalplan.envs.make_env` takes it.

    Any Meta-World v3 task whose success is a distance between an observation slice and the
    goal, and any gymnasium-robotics ``GoalEnv`` (family ``"robotics"``), needs only its spec.

    Args:
        spec: the task's :class:`TaskSpec` (validated when it is built).

    Keyword Args:
        overwrite: replace an existing entry of the same name (refused otherwise, so that a
            built-in task is never changed by accident).

    Raises:
        ValueError: if ``spec.name`` is taken and ``overwrite`` is False.

    Examples:
        >>> spec = TaskSpec(
        ...     name="FetchReachLong-v4", family="fetch", env_id="FetchReach-v4", obs_dim=10,
        ...     goal_dim=3, action_dim=4, proprio_indices=tuple(range(10)),
        ...     success_threshold=0.05, max_episode_steps=100, achieved_goal="gripper position",
        ...     achieved_indices=(0, 1, 2))
        >>> register_task(spec)
        >>> get_task("FetchReachLong-v4").max_episode_steps
        100
        >>> del TASKS["FetchReachLong-v4"]
    """
    if spec.name in TASKS and not overwrite:
        raise ValueError(f"task {spec.name!r} is already registered (pass overwrite=True)")
    TASKS[spec.name] = spec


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
