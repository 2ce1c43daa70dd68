"""gymnasium-robotics adapters: Fetch, PointMaze, AntMaze and any declared ``GoalEnv``."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from torchrl_goalplan.envs.adapters.base import GoalEnvAdapter
from torchrl_goalplan.envs.tasks import TaskSpec

__all__ = [
    "FETCH_CAMERA",
    "AntMazeGoalEnv",
    "FetchGoalEnv",
    "PointMazeGoalEnv",
    "RoboticsGoalEnv",
    "make_robotics_adapter",
]

#: Closer view than gymnasium-robotics' default, so the block is visible at 64x64.
FETCH_CAMERA = {
    "distance": 1.2,
    "azimuth": 180.0,
    "elevation": -35.0,
    "lookat": np.array([1.3, 0.75, 0.45]),
}


class _RoboticsGoalEnv(GoalEnvAdapter):
    """Shared plumbing of the gymnasium-robotics families (Fetch, PointMaze).

    Their envs return a dict observation and keep the goal in ``env.unwrapped.goal``.
    """

    def __init__(self, env: gym.Env, spec: TaskSpec, **kwargs: Any) -> None:
        super().__init__(env, spec, **kwargs)
        self._last = None

    def _reset_sim(self, seed: int | None) -> None:
        obs, _ = self.env.reset(seed=seed)
        self._last = obs
        self._goal = np.asarray(self.env.unwrapped.goal, dtype=np.float64).copy()

    def _inner_step(self, action: np.ndarray) -> None:
        obs, *_ = self.env.step(action)
        self._last = obs

    def _raw_obs(self) -> np.ndarray:
        obs = np.asarray(self._last["observation"], dtype=np.float64)
        if self.spec_.prepend_achieved:
            obs = np.concatenate([np.asarray(self._last["achieved_goal"], np.float64), obs])
        return obs

    def _sync_goal_to_sim(self) -> None:
        u = self.env.unwrapped
        u.goal = self._goal.copy()
        if hasattr(u, "update_target_site_pos"):
            u.update_target_site_pos()


class RoboticsGoalEnv(_RoboticsGoalEnv):
    """Any gymnasium-robotics ``GoalEnv`` declared in the task table (family ``"robotics"``).

    The env's dict observation gives ``observation`` (the task's ``achieved_indices`` of it
    are the achieved goal) and the goal lives in ``env.unwrapped.goal``; e.g. ``HandReach-v3``
    (63-d observation, the 5 fingertip positions as a 15-d goal). Such an env has no generic
    way to put the scene into a goal configuration, so no goal images: ``from_pixels`` is
    refused by :func:`~torchrl_goalplan.envs.make_goal_env`.
    """

    def place_achieved_goal(self, goal: np.ndarray) -> None:
        """Not available for a generic ``GoalEnv`` (no way to set the achieved goal)."""
        raise NotImplementedError(
            f"{self.spec_.name}: a generic gymnasium-robotics GoalEnv has no way to place its "
            "achieved goal (needed for goal images); subclass RoboticsGoalEnv to add one"
        )


# ====================================================================== Fetch
class FetchGoalEnv(_RoboticsGoalEnv):
    """Goal-conditioned Fetch task (``FetchReach/Push/PickAndPlace/Slide-v4``).

    Observation: the env's own ``observation`` (10-d reach, 25-d with an object); proprio:
    gripper position, finger state, gripper velocity, finger velocity (10-d). Start and goal are
    the env's own samples from its seeded ``np_random``.
    """

    _goal_sites = ("target0",)

    def _sync_goal_to_sim(self) -> None:
        self.env.unwrapped.goal = self._goal.copy()

    def place_achieved_goal(self, goal: np.ndarray) -> None:
        """Move the block to ``goal`` (object tasks) or drive the gripper there (reach)."""
        u = self.env.unwrapped
        goal = np.asarray(goal, dtype=np.float64)
        if self.spec_.name == "FetchReach-v4":
            u._utils.set_mocap_pos(u.model, u.data, "robot0:mocap", goal)
            for _ in range(10):
                mujoco.mj_step(u.model, u.data, nstep=u.n_substeps)
        else:
            q = u._utils.get_joint_qpos(u.model, u.data, "object0:joint").copy()
            q[:3] = goal
            u._utils.set_joint_qpos(u.model, u.data, "object0:joint", q)
            u._utils.set_joint_qvel(u.model, u.data, "object0:joint", np.zeros(6))
        mujoco.mj_forward(u.model, u.data)
        self._last = u._get_obs()


# ====================================================================== mazes
class _MazeGoalEnv(_RoboticsGoalEnv):
    """The gymnasium-robotics mazes: a body (ball or ant) whose xy is the achieved goal."""

    _goal_sites = ("target",)

    def place_achieved_goal(self, goal: np.ndarray) -> None:
        """Put the body's xy at ``goal`` (same pose otherwise), at rest."""
        u = self.env.unwrapped
        body = getattr(u, "point_env", None) or u.ant_env
        d = body.data
        d.qpos[:2] = np.asarray(goal, dtype=np.float64)
        d.qvel[:] = 0.0
        mujoco.mj_forward(body.model, d)
        obs = body._get_obs()  # the point env returns (obs, info), the ant env obs
        self._last = u._get_obs(obs[0] if isinstance(obs, tuple) else obs)


class PointMazeGoalEnv(_MazeGoalEnv):
    """Goal-conditioned PointMaze (``PointMaze_UMaze-v3``, ``_Medium-v3``, ``_Large-v3``).

    Observation and proprio: the ball's 4-d (x, y, vx, vy). The env is created with
    ``continuing_task=True, reset_target=False``: the goal stays fixed for the episode and the
    episode ends on time (or on success with ``terminate_on_success``).
    """


class AntMazeGoalEnv(_MazeGoalEnv):
    """Goal-conditioned AntMaze (``AntMaze_UMaze-v5``, ``AntMaze_Medium-v5``).

    Observation: the torso's xy position followed by the ant's own 27-d state (torso height
    and orientation, joint angles, velocities; contact forces off), 29-d as in OGBench; the
    achieved goal is ``obs[0:2]`` and proprio is all of it. Created with
    ``continuing_task=True, reset_target=False`` like PointMaze.
    """


def make_robotics_adapter(
    spec: TaskSpec, render: dict[str, Any], task_kwargs: dict[str, Any], **adapter_kwargs: Any
) -> GoalEnvAdapter:
    """Build a gymnasium-robotics task's env with ``gymnasium.make`` and wrap it.

    Args:
        spec: a task of family ``"fetch"``, ``"pointmaze"``, ``"antmaze"`` or ``"robotics"``.
        render: gymnasium render keywords (``render_mode``, ``width``, ``height``); empty
            without pixels. Fetch with pixels adds :data:`FETCH_CAMERA`.
        task_kwargs: passed to ``gymnasium.make`` (over the task table's ``make_kwargs``).
        **adapter_kwargs: :class:`~torchrl_goalplan.envs.adapters.base.GoalEnvAdapter`
            keywords (``from_pixels``, ``image_size``, ``seed``, ...).

    Returns:
        The family's adapter.

    Raises:
        KeyError: ``spec.family`` is none of these families.

    Examples:
        >>> from torchrl_goalplan.envs import get_task
        >>> env = make_robotics_adapter(get_task("PointMaze_UMaze-v3"), {}, {}, seed=0)
        >>> type(env).__name__, env.observation_space["observation"].shape
        ('PointMazeGoalEnv', (4,))
    """
    import gymnasium_robotics  # noqa: F401  (registers its envs)

    gym.register_envs(gymnasium_robotics)
    kwargs = {**dict(spec.make_kwargs), **task_kwargs}
    if spec.family == "fetch" and adapter_kwargs.get("from_pixels", False):
        render["default_camera_config"] = dict(FETCH_CAMERA)
    env = gym.make(spec.env_id, disable_env_checker=True, **render, **kwargs)
    adapter = {
        "fetch": FetchGoalEnv,
        "pointmaze": PointMazeGoalEnv,
        "antmaze": AntMazeGoalEnv,
        "robotics": RoboticsGoalEnv,
    }[spec.family]
    return adapter(env, spec, **adapter_kwargs)
