"""Gymnasium-level goal-conditioned adapters, one per simulator family.

Each adapter wraps a raw simulator env and exposes the same Dict observation (the keys of
``docs/conventions.md``): float32 ``observation`` (goal excluded), ``achieved_goal``,
``desired_goal``, ``proprio`` and, with pixels, uint8 ``pixels`` and ``goal_pixels``. The reward
is 1.0 when the goal is reached and 0.0 otherwise, ``info["is_success"]`` says the same, and the
adapter owns the episode length (inner time limits are lifted).

The goal image is rendered once per episode: the simulator state is saved with
``mujoco.mj_getState`` (``mjSTATE_INTEGRATION``), the scene is put into the goal configuration
(object / ball moved to the goal, or the arm driven there through its mocap body), one frame is
rendered, and the saved state is written back with ``mj_setState`` followed by ``mj_forward``,
so the episode continues bit-for-bit as if nothing happened.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from torchrl_goalplan.envs.tasks import TaskSpec

__all__ = [
    "GoalEnvAdapter",
    "MetaWorldGoalEnv",
    "FetchGoalEnv",
    "PointMazeGoalEnv",
    "AntMazeGoalEnv",
    "RoboticsGoalEnv",
    "OGBenchMazeGoalEnv",
    "MetaWorldResetConfig",
    "default_metaworld_reset_config",
    "make_goal_env",
]

_BIG = 10**9
#: Meta-World default view: a free camera in front of the table, looking at the workspace
#: (the arm does not hide the objects, unlike Meta-World's fixed corner cameras).
METAWORLD_CAMERA = {
    "distance": 0.9,
    "azimuth": 270.0,
    "elevation": -40.0,
    "lookat": np.array([0.0, 0.65, 0.05]),
}
#: Closer view than gymnasium-robotics' default, so the block is visible at 64x64.
FETCH_CAMERA = {
    "distance": 1.2,
    "azimuth": 180.0,
    "elevation": -35.0,
    "lookat": np.array([1.3, 0.75, 0.45]),
}
_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def _lift_time_limits(env: gym.Env) -> None:
    """Set every inner ``TimeLimit`` out of the way: the adapter owns the episode length."""
    w = env
    while isinstance(w, gym.Wrapper):
        if isinstance(w, gym.wrappers.TimeLimit):
            w._max_episode_steps = _BIG
        w = w.env


class GoalEnvAdapter(gym.Wrapper):
    """Base class: goal-conditioned Dict observations, 0/1 reward, goal images, test goals.

    Subclasses implement :meth:`_reset_sim`, :meth:`_raw_obs` and :meth:`place_achieved_goal`
    for their simulator; the achieved goal is the spec's ``achieved_indices`` of the
    observation.

    Args:
        env: the raw gymnasium env (created by :func:`make_goal_env`).
        spec: the task's :class:`~torchrl_goalplan.envs.TaskSpec`.
        from_pixels: add ``pixels`` and ``goal_pixels``.
        image_size: side of the square images.
        max_episode_steps: episode length (defaults to ``spec.max_episode_steps``).
        terminate_on_success: terminate the episode when the goal is reached.
        seed: seed of the first reset (later resets continue the random stream).
        hide_goal_marker: make the simulator's goal marker site invisible in images, so that
            ``pixels`` do not show the goal (it is in ``goal_pixels``).
    """

    def __init__(
        self,
        env: gym.Env,
        spec: TaskSpec,
        *,
        from_pixels: bool = False,
        image_size: int = 64,
        max_episode_steps: int | None = None,
        terminate_on_success: bool = False,
        seed: int | None = None,
        hide_goal_marker: bool = True,
    ) -> None:
        super().__init__(env)
        _lift_time_limits(env)
        self.spec_ = spec
        self.from_pixels = from_pixels
        self.image_size = image_size
        self.max_episode_steps = int(max_episode_steps or spec.max_episode_steps)
        self.terminate_on_success = terminate_on_success
        self._pending_seed = seed
        self._rng = np.random.default_rng(seed)
        self._elapsed = 0
        self._goal = np.zeros(spec.goal_dim)
        self._goal_image: np.ndarray | None = None
        self._goal_state: Mapping[str, np.ndarray] | None = None
        self._test_goals: dict[str, np.ndarray] | None = None
        self._test_offset = 0
        self._test_stride = 1
        self._num_resets = 0
        self._reset_options: dict[str, Any] = {}
        box = {
            "observation": spec.obs_dim,
            "achieved_goal": spec.goal_dim,
            "desired_goal": spec.goal_dim,
            "proprio": spec.proprio_dim,
        }
        spaces: dict[str, gym.Space] = {
            k: gym.spaces.Box(-np.inf, np.inf, (d,), np.float32) for k, d in box.items()
        }
        if from_pixels:
            img = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
            spaces["pixels"] = img
            spaces["goal_pixels"] = img
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (spec.action_dim,), np.float32)
        if hide_goal_marker:
            self._hide_goal_marker()
        # No multisample anti-aliasing in the offscreen buffer: 3x faster frames on a CPU
        # (llvmpipe) renderer, invisible at 64x64. Must be set before the first render.
        self.model.vis.quality.offsamples = 0

    # ------------------------------------------------------------------ simulator access
    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model."""
        return self.env.unwrapped.model

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data."""
        return self.env.unwrapped.data

    def get_sim_state(self) -> np.ndarray:
        """Full integration state of the simulator (``mj_getState``, ``mjSTATE_INTEGRATION``)."""
        state = np.empty(mujoco.mj_stateSize(self.model, _STATE_SPEC))
        mujoco.mj_getState(self.model, self.data, state, _STATE_SPEC)
        return state

    def set_sim_state(self, state: np.ndarray) -> None:
        """Write back a state from :meth:`get_sim_state` and recompute derived quantities."""
        mujoco.mj_setState(self.model, self.data, state, _STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)

    def _site_id(self, name: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)

    def _hide_goal_marker(self) -> None:
        for name in self._goal_sites:
            sid = self._site_id(name)
            if sid >= 0:
                self.model.site_rgba[sid, 3] = 0.0

    _goal_sites: tuple[str, ...] = ()

    # ------------------------------------------------------------------ hooks
    def _reset_sim(self, seed: int | None) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _raw_obs(self) -> np.ndarray:  # pragma: no cover - abstract
        """Flat observation, goal excluded (``spec.obs_dim`` entries)."""
        raise NotImplementedError

    def _achieved(self, raw_obs: np.ndarray) -> np.ndarray:
        """The achieved goal: the task table's ``achieved_indices`` of the observation."""
        return raw_obs[list(self.spec_.achieved_indices)].copy()

    def place_achieved_goal(self, goal: np.ndarray) -> None:  # pragma: no cover - abstract
        """Put the simulator so that the achieved goal is (close to) ``goal``.

        Used to render goal images (inside a save/restore of the state) and by tests.
        """
        raise NotImplementedError

    def set_desired_goal(self, goal: np.ndarray) -> None:
        """Replace the current episode's desired goal (the goal image is re-rendered)."""
        self._goal = np.asarray(goal, dtype=np.float64).copy()
        self._sync_goal_to_sim()
        self._goal_state = None
        if self.from_pixels:
            self._goal_image = self._render_goal_image()

    def _sync_goal_to_sim(self) -> None:
        """Tell the inner env about the goal (marker site, its own reward bookkeeping)."""

    # ------------------------------------------------------------------ test goals
    def set_test_goals(
        self, goals: Mapping[str, np.ndarray] | None, offset: int = 0, stride: int = 1
    ) -> None:
        """Make reset ``k`` use test goal ``offset + k * stride`` (wrapping around).

        Args:
            goals: mapping with at least ``reset_seed`` ``(N,)`` and ``desired_goal``
                ``(N, goal_dim)``; optional ``goal_qpos`` / ``goal_qvel`` give the exact goal
                state for the goal image. ``None`` switches test goals off.
            offset: index of the first goal.
            stride: step between the goals of consecutive resets.
        """
        if goals is not None:
            goals = {k: np.asarray(v) for k, v in goals.items()}
            n = len(goals["reset_seed"])
            if n == 0:
                raise ValueError("test_goals is empty")
            if goals["desired_goal"].shape[-1] != self.spec_.goal_dim:
                raise ValueError(
                    f"test goals have goal dim {goals['desired_goal'].shape[-1]}, task "
                    f"{self.spec_.name} has {self.spec_.goal_dim}"
                )
        if stride < 1:
            raise ValueError(f"test_goal_stride must be >= 1, got {stride}")
        self._test_goals = goals
        self._test_offset = int(offset)
        self._test_stride = int(stride)
        self._num_resets = 0

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset; ``options`` may carry ``desired_goal`` (and ``goal_qpos``/``goal_qvel``)."""
        options = dict(options or {})
        if seed is None and self._pending_seed is not None:
            seed = self._pending_seed
        self._pending_seed = None
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._num_resets = 0
        if self._test_goals is not None and "desired_goal" not in options:
            n = len(self._test_goals["reset_seed"])
            idx = (self._test_offset + self._num_resets * self._test_stride) % n
            seed = int(self._test_goals["reset_seed"][idx])
            self._rng = np.random.default_rng(seed)
            for key, value in self._test_goals.items():
                if key != "reset_seed":
                    options[key] = value[idx]
            options["test_goal_index"] = idx
        self._num_resets += 1
        self._elapsed = 0
        self._reset_options = options  # for adapters whose reset takes more than a seed
        self._reset_sim(seed)
        if "desired_goal" in options:
            self._goal = np.asarray(options["desired_goal"], dtype=np.float64).copy()
            self._sync_goal_to_sim()
        if "goal_qpos" in options:
            self._goal_state = {"qpos": options["goal_qpos"], "qvel": options["goal_qvel"]}
        else:
            self._goal_state = None
        if self.from_pixels:
            self._goal_image = self._render_goal_image()
        obs, success = self._make_obs()
        info = {"is_success": success}
        if "test_goal_index" in options:
            info["test_goal_index"] = options["test_goal_index"]
        return obs, info

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Step with an action in ``[-1, 1]``; reward 1.0 iff the goal is reached."""
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        self._inner_step(action)
        self._elapsed += 1
        obs, success = self._make_obs()
        terminated = bool(success and self.terminate_on_success)
        truncated = self._elapsed >= self.max_episode_steps
        return obs, float(success), terminated, truncated, {"is_success": success}

    def _inner_step(self, action: np.ndarray) -> None:
        self.env.step(action)

    def _make_gl_current(self) -> None:
        """Make this env's OpenGL context current before rendering.

        gymnasium's ``MujocoRenderer`` makes its context current only when it is created, so
        with several pixel envs in one process (``SerialEnv``), or after another renderer was
        freed (its ``eglReleaseThread`` drops the current context), frames come out black or
        from the wrong scene. Re-binding the context on every render avoids both.
        """
        u = self.env.unwrapped
        renderer = getattr(getattr(u, "point_env", u), "mujoco_renderer", None)
        if renderer is not None:
            renderer._get_viewer(render_mode="rgb_array").make_context_current()

    def _render_raw(self) -> np.ndarray:
        self._make_gl_current()
        frame = self.env.render()
        if not frame.any():
            # No scene of these tasks renders all black (table, floor, maze, sky): the frame was
            # read from a released or lost OpenGL context (seen once in a CI run, 2026-12-17,
            # pixels and goal image both black). Bind the context again and render once more.
            self._make_gl_current()
            frame = self.env.render()
            if not frame.any():
                raise RuntimeError(
                    f"{self.spec_.name}: the renderer returned an all-black frame twice; the "
                    "OpenGL context is not usable (MUJOCO_GL=egl needs a working EGL, e.g. "
                    "Mesa's libEGL, see docs/envs.md)"
                )
        return frame

    def render(self) -> np.ndarray:
        """Render the current scene (``rgb_array``)."""
        return np.ascontiguousarray(self._render_raw(), dtype=np.uint8)

    def close(self) -> None:
        """Free this env's MuJoCo render context inside its own OpenGL context, then close.

        gymnasium's ``OffScreenViewer.close`` destroys the OpenGL context but keeps its
        ``MjrContext``; when that is garbage-collected later, MuJoCo frees its GL objects by id
        in whatever context is current then, i.e. another live env's, whose frames turn black
        for good (measured: 1 to 5 black-frame failures in 12 to 30 repeated pixel evaluations
        in one process; ``make_env(...).close()`` then a new pixel env failed at once). Freeing
        it here, with the right context current, removes that.
        """
        u = self.env.unwrapped
        renderer = getattr(getattr(u, "point_env", u), "mujoco_renderer", None)
        for viewer in getattr(renderer, "_viewers", {}).values():
            con = getattr(viewer, "con", None)
            if con is not None:
                viewer.make_context_current()
                con.free()
        super().close()

    # ------------------------------------------------------------------ helpers
    def _make_obs(self) -> tuple[dict[str, np.ndarray], bool]:
        raw = self._raw_obs()
        achieved = self._achieved(raw)
        success = bool(np.linalg.norm(achieved - self._goal) <= self.spec_.success_threshold)
        obs = {
            "observation": raw.astype(np.float32),
            "achieved_goal": achieved.astype(np.float32),
            "desired_goal": self._goal.astype(np.float32),
            "proprio": raw[list(self.spec_.proprio_indices)].astype(np.float32),
        }
        if self.from_pixels:
            obs["pixels"] = self.render()
            obs["goal_pixels"] = self._goal_image.copy()
        return obs, success

    def _render_goal_image(self) -> np.ndarray:
        saved = self.get_sim_state()
        try:
            if self._goal_state is not None:
                qpos = np.asarray(self._goal_state["qpos"], dtype=np.float64)
                qvel = np.asarray(self._goal_state["qvel"], dtype=np.float64)
                self.data.qpos[:] = qpos
                self.data.qvel[:] = qvel
                mujoco.mj_forward(self.model, self.data)
            else:
                self.place_achieved_goal(self._goal)
            image = self.render()
        finally:
            self.set_sim_state(saved)
        return image

    def achieved_goal(self) -> np.ndarray:
        """Achieved goal of the current simulator state."""
        return self._achieved(self._raw_obs())

    @property
    def desired_goal(self) -> np.ndarray:
        """The current episode's desired goal."""
        return self._goal.copy()


# ====================================================================== Meta-World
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
        """Copy of ``base`` with the fields in ``kwargs`` replaced (unknown names raise)."""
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

    ``MT1(env_name, seed)`` builds an env and resets it 50 times to draw its 50 variations (7.6
    s on a loaded 2-vCPU Zen 1, against 1.0-1.5 s for the env itself); the result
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
            # first steps, so zero actions would "reach" goals (measured: ~1/3 of resets with
            # the xy check alone moved the puck 0.5-7 cm under zero actions).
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


# ============================================================ gymnasium-robotics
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
    refused by :func:`make_goal_env`.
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


# ====================================================================== OGBench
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


# ====================================================================== construction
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
            :data:`METAWORLD_CAMERA` in front of the table. Ignored by other families.
        hide_goal_marker: hide the goal marker site in the images.
        **task_kwargs: Meta-World (tasks with MBOLD resets): fields of
            :class:`MetaWorldResetConfig`; gymnasium-robotics families:
            passed to ``gymnasium.make``.

    Returns:
        The adapter (a ``gymnasium.Wrapper``).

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
        if from_pixels:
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
            return OGBenchCubeGoalEnv(env, spec, **common)
        return OGBenchMazeGoalEnv(env, spec, dataset_type=dataset_type, **common)
    if spec.family == "metaworld":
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
            **common,
        )
    import gymnasium_robotics  # noqa: F401  (registers its envs)

    gym.register_envs(gymnasium_robotics)
    kwargs = {**dict(spec.make_kwargs), **task_kwargs}
    if spec.family == "fetch" and from_pixels:
        render["default_camera_config"] = dict(FETCH_CAMERA)
    env = gym.make(spec.env_id, disable_env_checker=True, **render, **kwargs)
    adapter = {
        "fetch": FetchGoalEnv,
        "pointmaze": PointMazeGoalEnv,
        "antmaze": AntMazeGoalEnv,
        "robotics": RoboticsGoalEnv,
    }[spec.family]
    return adapter(env, spec, **common)
