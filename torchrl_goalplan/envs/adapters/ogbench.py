"""OGBench adapters: the point / ant mazes and ``cube-single``, with OGBench's evaluation tasks."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from torchrl_goalplan.envs.adapters.base import GoalEnvAdapter
from torchrl_goalplan.envs.tasks import TaskSpec

__all__ = ["OGBenchCubeGoalEnv", "OGBenchMazeGoalEnv", "make_ogbench_adapter"]


@contextmanager
def _global_numpy_seed(seed: int) -> Iterator[None]:
    """Seed NumPy's global generator inside the block and restore the caller's state after.

    OGBench's mazes draw their start / goal noise from ``np.random`` (the global generator);
    seeding it here makes every reset reproducible without touching the user's stream.
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _import_ogbench() -> None:
    """Import OGBench's maze envs (registers ``pointmaze-medium-v0`` etc.), or say why not."""
    from torchrl_goalplan.compat import ogbench_error

    reason = ogbench_error()
    if reason is not None:
        raise ModuleNotFoundError(reason)


class _OGBenchGoalEnv(GoalEnvAdapter):
    """What OGBench's envs share here: OGBench's observation kept as is, its evaluation tasks."""

    num_tasks: int
    task_id: int | None
    _last: np.ndarray | None

    def _choose_task(self) -> int:
        """The reset's evaluation task: ``options["task_id"]`` (checked) or a random one."""
        task_id = self._reset_options.get("task_id")
        if task_id is None:
            task_id = int(self._rng.integers(1, self.num_tasks + 1))
        if not 1 <= int(task_id) <= self.num_tasks:
            raise ValueError(f"task_id must be in 1..{self.num_tasks}, got {task_id}")
        self.task_id = int(task_id)
        return self.task_id

    def _inner_step(self, action: np.ndarray) -> None:
        obs, *_ = self.env.step(action)
        self._last = np.asarray(obs, dtype=np.float64)

    def _raw_obs(self) -> np.ndarray:
        return self._last


class OGBenchMazeGoalEnv(_OGBenchGoalEnv):
    """An OGBench maze (Park et al. 2024, "OGBench: Benchmarking Offline Goal-Conditioned RL").

    ``pointmaze-{medium,large}-navigate-v0`` and ``antmaze-medium-navigate-v0``: OGBench's own
    env (``ogbench.locomaze``), with our keys. The observation is OGBench's: the point's xy
    (2-d), or the ant's qpos and qvel (29-d, xy first); the achieved goal is the xy, the desired
    goal OGBench's ``cur_goal_xy`` and success OGBench's rule, ``||xy - goal|| <= 1.0`` (point)
    or ``0.5`` (ant). The episode does not end at the goal unless ``terminate_on_success``
    (OGBench's evaluation ends it there, so "reached at any step" is its success).

    Resets, reproducible from the reset seed (OGBench draws its noise from NumPy's global
    generator; it is seeded from the adapter's generator inside each reset and restored after):

    - evaluation (default): one of OGBench's 5 evaluation tasks, ``options["task_id"]`` in
      ``1..5`` (test goals carry it) or a random one, with OGBench's noise of up to a quarter
      cell on the start and the goal;
    - ``dataset_type="navigate"`` (data collection, OGBench's ``navigate`` datasets): the start
      in a random free cell, the goal in a random non-corridor ("vertex") cell, and a new such
      goal as soon as the current one is reached. The step that reaches a goal reports reward
      1 (for the goal it reached) and its next observation already carries the new goal, which
      the next action pursues, as in OGBench's generator; on those steps only, the reward is not
      the success test of the next observation's own goals (relabelling recomputes it anyway).

    Args:
        env: the OGBench env (``gymnasium.make("pointmaze-medium-v0", terminate_at_goal=False)``).
        spec: the task's spec.
        dataset_type: ``None`` (evaluation tasks) or ``"navigate"``.
        **kwargs: :class:`GoalEnvAdapter` arguments.
    """

    def __init__(
        self, env: gym.Env, spec: TaskSpec, *, dataset_type: str | None = None, **kwargs: Any
    ) -> None:
        if dataset_type not in (None, "navigate"):
            raise ValueError(f"dataset_type must be None or 'navigate', got {dataset_type!r}")
        super().__init__(env, spec, **kwargs)
        self.dataset_type = dataset_type
        u = env.unwrapped
        self.maze_map = np.asarray(u.maze_map)
        self.num_tasks = int(u.num_tasks)
        m = self.maze_map
        self.all_cells = [(i, j) for i, j in zip(*np.nonzero(m == 0), strict=True)]
        # OGBench's navigate goals: free cells that are not the middle of a straight corridor
        self.vertex_cells = [
            (i, j)
            for i, j in self.all_cells
            if not (m[i - 1, j] == 0 and m[i + 1, j] == 0 and m[i, j - 1] == 1 and m[i, j + 1] == 1)
            and not (
                m[i, j - 1] == 0 and m[i, j + 1] == 0 and m[i - 1, j] == 1 and m[i + 1, j] == 1
            )
        ]
        self.task_id: int | None = None
        self._last: np.ndarray | None = None

    def _seed(self) -> int:
        return int(self._rng.integers(2**31))

    def _reset_sim(self, seed: int | None) -> None:
        u = self.env.unwrapped
        with _global_numpy_seed(self._seed()):
            self.env.action_space.seed(self._seed())  # OGBench's 5 settling random steps
            if self.dataset_type == "navigate":
                init = self.all_cells[int(self._rng.integers(len(self.all_cells)))]
                goal = self.vertex_cells[int(self._rng.integers(len(self.vertex_cells)))]
                options = {"task_info": {"init_ij": init, "goal_ij": goal}}
                self.task_id = None
            else:
                options = {"task_id": self._choose_task()}
            obs, _ = self.env.reset(seed=self._seed(), options=options)
        self._last = np.asarray(obs, dtype=np.float64)
        self._goal = np.asarray(u.cur_goal_xy, dtype=np.float64).copy()

    def _sync_goal_to_sim(self) -> None:
        self.env.unwrapped.set_goal(goal_xy=tuple(float(v) for v in self._goal))

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Step; in ``navigate`` mode a reached goal is replaced for the next step."""
        obs, reward, terminated, truncated, info = super().step(action)
        if self.dataset_type == "navigate" and info["is_success"]:
            goal = self.vertex_cells[int(self._rng.integers(len(self.vertex_cells)))]
            with _global_numpy_seed(self._seed()):
                self.env.unwrapped.set_goal(goal_ij=goal)  # OGBench adds its goal noise
            self._goal = np.asarray(self.env.unwrapped.cur_goal_xy, dtype=np.float64).copy()
            obs["desired_goal"] = self._goal.astype(np.float32)  # the next action's goal
        return obs, reward, terminated, truncated, info

    def place_achieved_goal(self, goal: np.ndarray) -> None:
        """Put the point / the ant's torso at the xy ``goal``, at rest."""
        u = self.env.unwrapped
        qpos = u.data.qpos.copy()
        qpos[:2] = np.asarray(goal, dtype=np.float64)
        u.set_state(qpos, np.zeros_like(u.data.qvel))
        self._last = np.asarray(u.get_ob(), dtype=np.float64)


class OGBenchCubeGoalEnv(_OGBenchGoalEnv):
    """OGBench's ``cube-single`` manipulation task (Park et al. 2024, ``ogbench.manipspace``).

    ``cube-single-play-v0``: OGBench's own UR5e + Robotiq env (``CubeEnv``, ``env_type=
    "single"``), with our keys. The observation is OGBench's 28-d one (19 arm / gripper entries,
    which are ``proprio``, then the cube's position, quaternion and yaw); positions in it are
    OGBench's ``(xyz - (0.425, 0, 0)) * 10``. The achieved goal is the cube's position in those
    coordinates (``obs[19:22]``), the desired goal the task's target position in the same
    coordinates, and success OGBench's rule, the cube within 0.04 m of the target (0.4 here).

    Resets are OGBench's evaluation tasks: ``options["task_id"]`` in ``1..5`` (test goals carry
    it) or a random one, the cube's start jittered by OGBench (up to 1 cm, a random yaw) from
    the reset seed. OGBench's ``play`` dataset comes from its scripted oracles in
    ``data_collection`` mode; that mode (random cube and target placements) is not wired in.

    Args:
        env: the OGBench env (``gymnasium.make("cube-single-v0", terminate_at_goal=False)``).
        spec: the task's spec.
        **kwargs: :class:`GoalEnvAdapter` arguments.
    """

    #: OGBench's ``compute_observation``: positions are ``(xyz - center) * scale``
    _CENTER = np.array([0.425, 0.0, 0.0])
    _SCALE = 10.0

    def __init__(self, env: gym.Env, spec: TaskSpec, **kwargs: Any) -> None:
        env.reset(seed=0, options={"task_id": 1})  # OGBench builds its MuJoCo model on reset
        super().__init__(env, spec, **kwargs)
        u = env.unwrapped
        self.num_tasks = int(u.num_tasks)
        self._target_mocap = int(u._cube_target_mocap_ids[0])
        self.task_id: int | None = None
        self._last: np.ndarray | None = None

    def _to_obs_coords(self, xyz: np.ndarray) -> np.ndarray:
        return (np.asarray(xyz, dtype=np.float64) - self._CENTER) * self._SCALE

    def _reset_sim(self, seed: int | None) -> None:
        task_id = self._choose_task()
        # OGBench's start jitter comes from the env's own generator, seeded here. (It settles
        # its goal scene with two actions of a fresh, unseeded action space, but restores the
        # state afterwards; they only shape its goal observation, which is not used.)
        obs, _ = self.env.reset(seed=int(self._rng.integers(2**31)), options={"task_id": task_id})
        self._last = np.asarray(obs, dtype=np.float64)
        target = self.env.unwrapped.data.mocap_pos[self._target_mocap]
        self._goal = self._to_obs_coords(target).copy()

    def _sync_goal_to_sim(self) -> None:
        xyz = np.asarray(self._goal, dtype=np.float64) / self._SCALE + self._CENTER
        self.env.unwrapped.data.mocap_pos[self._target_mocap] = xyz  # OGBench's own success

    def place_achieved_goal(self, goal: np.ndarray) -> None:
        """Put the cube at ``goal`` (observation coordinates), upright and at rest."""
        u = self.env.unwrapped
        joint = u.data.joint("object_joint_0")
        joint.qpos[:3] = np.asarray(goal, dtype=np.float64) / self._SCALE + self._CENTER
        joint.qpos[3:] = (1.0, 0.0, 0.0, 0.0)
        joint.qvel[:] = 0.0
        mujoco.mj_forward(u.model, u.data)
        self._last = np.asarray(u.compute_observation(), dtype=np.float64)


def make_ogbench_adapter(
    spec: TaskSpec, task_kwargs: dict[str, Any], **adapter_kwargs: Any
) -> OGBenchMazeGoalEnv | OGBenchCubeGoalEnv:
    """Build an OGBench task's env (state-based, the episode not ended at the goal) and wrap it.

    Args:
        spec: a task of family ``"ogbench"``.
        task_kwargs: ``dataset_type`` (mazes: ``None`` or ``"navigate"``, see
            :class:`OGBenchMazeGoalEnv`); the rest goes to ``gymnasium.make`` over the task
            table's ``make_kwargs``. ``dataset_type`` is removed from it.
        **adapter_kwargs: :class:`~torchrl_goalplan.envs.adapters.base.GoalEnvAdapter`
            keywords (``from_pixels``, ``image_size``, ``seed``, ...).

    Returns:
        :class:`OGBenchCubeGoalEnv` for ``cube-*`` envs, else :class:`OGBenchMazeGoalEnv`.

    Raises:
        ValueError: ``from_pixels`` (not wired in), or ``dataset_type`` for the cube task.
        ModuleNotFoundError: OGBench cannot be imported here (the message says why).

    Examples:
        >>> from torchrl_goalplan.envs import get_task
        >>> make_ogbench_adapter(get_task("pointmaze-medium-navigate-v0"), {}, from_pixels=True)
        Traceback (most recent call last):
        ...
        ValueError: pointmaze-medium-navigate-v0: the OGBench tasks are state-based here ...
    """
    if adapter_kwargs.get("from_pixels", False):
        raise ValueError(
            f"{spec.name}: the OGBench tasks are state-based here (OGBench's pixel tasks "
            "are its visual-* datasets, not wired in)"
        )
    _import_ogbench()
    dataset_type = task_kwargs.pop("dataset_type", None)
    env = gym.make(
        spec.env_id,
        terminate_at_goal=False,
        disable_env_checker=True,
        **{**dict(spec.make_kwargs), **task_kwargs},
    )
    if spec.env_id.startswith("cube-"):
        if dataset_type is not None:
            raise ValueError(
                f"{spec.name}: dataset_type applies to the mazes; OGBench's cube data "
                "collection mode is not wired in"
            )
        return OGBenchCubeGoalEnv(env, spec, **adapter_kwargs)
    return OGBenchMazeGoalEnv(env, spec, dataset_type=dataset_type, **adapter_kwargs)
