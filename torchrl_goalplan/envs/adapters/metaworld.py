"""Meta-World (Sawyer) adapter: MBOLD's randomised resets or Meta-World's own, goal images."""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from torchrl_goalplan.envs.adapters.base import _BIG, GoalEnvAdapter
from torchrl_goalplan.envs.tasks import TaskSpec

__all__ = [
    "METAWORLD_CAMERA",
    "MetaWorldGoalEnv",
    "MetaWorldResetConfig",
    "default_metaworld_reset_config",
    "make_metaworld_adapter",
]

#: Meta-World default view: a free camera in front of the table, looking at the workspace
#: (the arm does not hide the objects, unlike Meta-World's fixed corner cameras).
METAWORLD_CAMERA = {
    "distance": 0.9,
    "azimuth": 270.0,
    "elevation": -40.0,
    "lookat": np.array([0.0, 0.65, 0.05]),
}


@dataclass
class MetaWorldResetConfig:
    """Reset distribution of the Meta-World tasks (MBOLD's setting, not Meta-World's default).

    Meta-World's own resets start the hand 18 cm above the puck, and a random policy then
    never touches it (``shared/notes/metaworld-random-data.md``); these parameters put the hand
    near table height with the object in reach, so random data contains interaction.

    Attributes:
        hand_low: lower corner of the uniform box of initial hand positions (x, y, z), metres.
        hand_high: upper corner of that box.
        obj_offset: push: puck xy uniform within ``+-obj_offset`` of the hand's initial xy.
        obj_min_dist: push: minimum xy distance between the hand and the puck at reset (so the
            puck does not start inside the fingers).
        obj_low: push: lower xy bound of puck positions (clipped into).
        obj_high: push: upper xy bound of puck positions.
        goal_low: reach / push: lower corner of the uniform box of desired goals (x, y, z); for
            push the goal's z is the puck's height.
        goal_high: upper corner of that box.
        drawer_init_open: drawer: range of the initial opening, metres (0 = closed).
        drawer_goal_open: drawer: range of the goal opening, metres (the joint allows 0.16).
    """

    hand_low: tuple[float, float, float] = (-0.1, 0.55, 0.05)
    hand_high: tuple[float, float, float] = (0.1, 0.7, 0.05)
    obj_offset: float = 0.05
    obj_min_dist: float = 0.025
    obj_low: tuple[float, float] = (-0.25, 0.45)
    obj_high: tuple[float, float] = (0.25, 0.85)
    goal_low: tuple[float, float, float] = (-0.15, 0.5, 0.05)
    goal_high: tuple[float, float, float] = (0.15, 0.8, 0.05)
    drawer_init_open: tuple[float, float] = (0.0, 0.0)
    drawer_goal_open: tuple[float, float] = (0.08, 0.16)

    @classmethod
    def from_kwargs(
        cls, base: MetaWorldResetConfig, kwargs: dict[str, Any]
    ) -> MetaWorldResetConfig:
        """Copy of ``base`` with the fields in ``kwargs`` replaced.

        Args:
            base: the configuration to start from.
            kwargs: field names and their new values.

        Returns:
            The new configuration (``base`` is unchanged).

        Raises:
            ValueError: for names that are not fields.

        Examples:
            >>> cfg = MetaWorldResetConfig.from_kwargs(MetaWorldResetConfig(), {"obj_offset": 0.08})
            >>> cfg.obj_offset, MetaWorldResetConfig().obj_offset
            (0.08, 0.05)
        """
        names = {f.name for f in fields(cls)}
        unknown = set(kwargs) - names
        if unknown:
            raise ValueError(
                f"Unknown Meta-World reset parameters {sorted(unknown)}; known: {sorted(names)}"
            )
        values = {f.name: getattr(base, f.name) for f in fields(cls)}
        values.update(kwargs)
        return cls(**values)


def default_metaworld_reset_config(name: str) -> MetaWorldResetConfig:
    """Default reset parameters of a Meta-World task.

    Args:
        name: ``"reach-v3"``, ``"push-v3"`` or ``"drawer-open-v3"``.

    Returns:
        The task's :class:`MetaWorldResetConfig`.

    Examples:
        >>> default_metaworld_reset_config("push-v3").hand_low[2]
        0.05
    """
    if name == "reach-v3":
        return MetaWorldResetConfig(
            hand_low=(-0.15, 0.5, 0.05),
            hand_high=(0.15, 0.75, 0.25),
            goal_low=(-0.15, 0.5, 0.05),
            goal_high=(0.15, 0.75, 0.25),
        )
    if name == "drawer-open-v3":
        return MetaWorldResetConfig(hand_low=(-0.05, 0.6, 0.09), hand_high=(0.05, 0.65, 0.12))
    return MetaWorldResetConfig()


@lru_cache(maxsize=64)
def _metaworld_tasks(env_name: str, seed: int) -> tuple[Any, ...]:
    """Meta-World's MT1 task variations of ``env_name`` for ``seed`` (computed once per process).

    ``MT1(env_name, seed)`` builds an env and resets it 50 times to draw its 50 variations
    (several times the cost of the env itself, see ``docs/envs.md``, "Speed"); the result
    depends on ``(env_name, seed)`` only (MT1 seeds NumPy's global generator for the draws and
    restores it after), so every later env of the same task and seed reuses it.
    """
    import metaworld

    return tuple(metaworld.MT1(env_name, seed=seed).train_tasks)


def _make_metaworld(env_name: str, seed: int, **render: Any) -> gym.Env:
    """``gymnasium.make("Meta-World/MT1", env_name=..., seed=...)`` with the task list cached.

    Builds the same wrapper stack as Meta-World's ``make_mt_envs`` (its ``_init_each_env``:
    time limit, success termination, episode statistics, random task selection, checkpoints),
    given the cached variations of :func:`_metaworld_tasks`; falls back to ``gymnasium.make``
    where that Meta-World helper is missing (another Meta-World version).
    """
    import metaworld

    init_each_env = getattr(metaworld, "_init_each_env", None)
    if init_each_env is None:  # pragma: no cover - metaworld 3.0.0 has it
        return gym.make(
            "Meta-World/MT1", env_name=env_name, seed=seed, disable_env_checker=True, **render
        )
    env_cls = metaworld.env_dict.ALL_V3_ENVIRONMENTS[env_name]
    tasks = list(_metaworld_tasks(env_name, seed))
    return gym.wrappers.OrderEnforcing(
        init_each_env(env_cls=env_cls, tasks=tasks, seed=seed, num_tasks=1, **render)
    )


class MetaWorldGoalEnv(GoalEnvAdapter):
    """Goal-conditioned Meta-World (Sawyer) task with MBOLD-style randomised resets.

    Observation: Meta-World's 39-d vector without the goal (``obs[:36]``: hand xyz, gripper
    opening, object pos + quat, padding, then the previous frame's copy). Proprio: hand xyz +
    gripper (4-d).

    Args:
        env: ``gymnasium.make("Meta-World/MT1", env_name=...)``.
        spec: the task spec.
        reset_config: reset distribution (defaults to :func:`default_metaworld_reset_config`).
        flip_frames: flip rendered frames vertically (needed for Meta-World's named cameras).
        **kwargs: see :class:`GoalEnvAdapter`.
    """

    _goal_sites = ("goal",)

    def __init__(
        self,
        env: gym.Env,
        spec: TaskSpec,
        *,
        reset_config: MetaWorldResetConfig | None = None,
        flip_frames: bool = False,
        **kwargs: Any,
    ) -> None:
        self.flip_frames = flip_frames
        self.reset_config = reset_config or default_metaworld_reset_config(spec.name)
        super().__init__(env, spec, **kwargs)
        self.env.unwrapped.max_path_length = _BIG
        self._last_obs = np.zeros(39)

    def _reset_sim(self, seed: int | None) -> None:
        cfg = self.reset_config
        u = self.env.unwrapped
        rng = self._rng
        if self.spec_.resets == "native":
            # Meta-World's own reset: MT1 draws one of its 50 task variations (object and goal
            # positions) from the reset seed; the goal is the task's target.
            self.env.reset(seed=seed)
            self._goal = np.asarray(u._target_pos, dtype=np.float64).copy()
            self._sync_goal_to_sim()
            mujoco.mj_forward(u.model, u.data)
            curr = u._get_curr_obs_combined_no_goal()
            u._prev_obs = curr.copy()
            self._last_obs = np.concatenate([curr, curr, self._goal])
            return
        hand = rng.uniform(cfg.hand_low, cfg.hand_high)
        u.hand_init_pos = hand.copy()
        self.env.reset(seed=seed)
        name = self.spec_.name
        if name == "push-v3":
            # the puck's resting height from the task's own config (the height read after
            # ``env.reset`` is off when Meta-World's default puck spot collided with the hand)
            obj_z = float(u.init_config["obj_init_pos"][2])
            # Resample until the puck is far enough from the hand in xy *and* touches no robot
            # geom: a puck placed into the fingers is pushed away by the contact solver on the
            # first steps, so zero actions would "reach" goals (docs/envs.md, "Resets").
            for _ in range(100):
                xy = hand[:2] + rng.uniform(-cfg.obj_offset, cfg.obj_offset, size=2)
                xy = np.clip(xy, cfg.obj_low, cfg.obj_high)
                if np.linalg.norm(xy - hand[:2]) < cfg.obj_min_dist:
                    continue
                u._set_obj_xyz(np.array([xy[0], xy[1], obj_z]))
                mujoco.mj_forward(u.model, u.data)
                if not self._puck_touches_robot():
                    break
            u.obj_init_pos = np.array([xy[0], xy[1], obj_z])
            goal = rng.uniform(cfg.goal_low, cfg.goal_high)
            goal[2] = u.get_body_com("obj")[2]
        elif name == "drawer-open-v3":
            q0 = rng.uniform(*cfg.drawer_init_open)
            self._set_drawer(-q0)
            closed = self._handle_closed()
            goal = closed - np.array([0.0, rng.uniform(*cfg.drawer_goal_open), 0.0])
        else:  # reach
            goal = rng.uniform(cfg.goal_low, cfg.goal_high)
        self._goal = goal.astype(np.float64)
        self._sync_goal_to_sim()
        mujoco.mj_forward(u.model, u.data)
        curr = u._get_curr_obs_combined_no_goal()
        u._prev_obs = curr.copy()
        self._last_obs = np.concatenate([curr, curr, self._goal])

    def _puck_touches_robot(self) -> bool:
        """Whether any current contact pairs the puck with a body other than the table."""
        m, d = self.model, self.data
        obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "obj")
        passive = {0, obj, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tablelink")}
        for i in range(d.ncon):
            b1 = int(m.geom_bodyid[d.contact[i].geom1])
            b2 = int(m.geom_bodyid[d.contact[i].geom2])
            if obj in (b1, b2) and not {b1, b2} <= passive:
                return True
        return False

    def _set_drawer(self, qpos: float) -> None:
        u = self.env.unwrapped
        q = u.data.qpos.flat.copy()
        v = u.data.qvel.flat.copy()
        q[9] = np.clip(qpos, -0.16, 0.0)
        v[9] = 0.0
        u.set_state(q, v)

    def _handle_closed(self) -> np.ndarray:
        u = self.env.unwrapped
        handle = u._get_pos_objects().copy()
        handle[1] -= u.data.qpos[9]
        return handle

    def _sync_goal_to_sim(self) -> None:
        u = self.env.unwrapped
        u._target_pos = self._goal.copy()
        u._set_pos_site("goal", self._goal)

    def _inner_step(self, action: np.ndarray) -> None:
        obs, *_ = self.env.step(action)
        self._last_obs = obs

    def render(self) -> np.ndarray:
        """Render the current scene; Meta-World's named cameras give upside-down frames."""
        frame = self._render_raw()
        if self.flip_frames:
            frame = np.flipud(frame)
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def _raw_obs(self) -> np.ndarray:
        return np.asarray(self._last_obs[:36], dtype=np.float64)

    def place_achieved_goal(self, goal: np.ndarray) -> None:
        """Move the hand (via the mocap body), the object (free joint) or the drawer."""
        u = self.env.unwrapped
        goal = np.asarray(goal, dtype=np.float64)
        name = self.spec_.name
        if name == "drawer-open-v3":
            self._set_drawer(goal[1] - self._handle_closed()[1])
        elif self.spec_.achieved_indices != (0, 1, 2):
            u._set_obj_xyz(goal.copy())
        else:
            mocap_id = u.model.body_mocapid[u.data.body("mocap").id]
            ctrl = u.data.ctrl.copy()
            for _ in range(60):
                u.data.mocap_pos[mocap_id][:] = goal
                u.data.ctrl[:] = ctrl
                mujoco.mj_step(u.model, u.data, nstep=u.frame_skip)
        mujoco.mj_forward(u.model, u.data)
        curr = u._get_curr_obs_combined_no_goal()
        self._last_obs = np.concatenate([curr, curr, self._goal])


def make_metaworld_adapter(
    spec: TaskSpec,
    render: dict[str, Any],
    camera_name: str | None,
    task_kwargs: dict[str, Any],
    **adapter_kwargs: Any,
) -> MetaWorldGoalEnv:
    """Build a Meta-World task's MT1 env (task variations cached) and wrap it.

    Args:
        spec: a task of family ``"metaworld"``.
        render: gymnasium render keywords (``render_mode``, ``width``, ``height``); empty
            without pixels. A ``camera_name`` entry is added for a named camera.
        camera_name: Meta-World named camera; ``None``: :data:`METAWORLD_CAMERA`.
        task_kwargs: fields of :class:`MetaWorldResetConfig` (tasks with MBOLD resets only).
        **adapter_kwargs: :class:`~torchrl_goalplan.envs.adapters.base.GoalEnvAdapter`
            keywords (``from_pixels``, ``image_size``, ``seed``, ...).

    Returns:
        The adapter.

    Raises:
        ValueError: reset parameters for a task with Meta-World's own resets, or unknown ones.

    Examples:
        >>> from torchrl_goalplan.envs import get_task
        >>> make_metaworld_adapter(get_task("push-v3"), {}, None, {"hand_hight": (0, 0, 0)})
        Traceback (most recent call last):
        ...
        ValueError: Unknown Meta-World reset parameters ['hand_hight']; known: [...]
    """
    import metaworld  # noqa: F401  (registers Meta-World/MT1)

    if spec.resets == "native" and task_kwargs:
        raise ValueError(
            f"{spec.name} uses Meta-World's own resets; the reset parameters "
            f"{sorted(task_kwargs)} apply to the tasks with MBOLD resets only "
            "(reach-v3, push-v3, drawer-open-v3)"
        )
    reset_config = MetaWorldResetConfig.from_kwargs(
        default_metaworld_reset_config(spec.name), task_kwargs
    )
    from_pixels = bool(adapter_kwargs.get("from_pixels", False))
    seed = adapter_kwargs.get("seed")
    if from_pixels and camera_name is not None:
        render["camera_name"] = camera_name
    env = _make_metaworld(spec.env_id, 0 if seed is None else int(seed), **render)
    env.unwrapped.model.vis.quality.shadowsize = 0  # ~4x faster frames, see notes
    if from_pixels and camera_name is None:
        renderer = env.unwrapped.mujoco_renderer
        renderer.camera_id, renderer.camera_name = -1, None
        renderer.default_cam_config = dict(METAWORLD_CAMERA)
    return MetaWorldGoalEnv(
        env,
        spec,
        reset_config=reset_config,
        flip_frames=from_pixels and camera_name is not None,
        **adapter_kwargs,
    )
