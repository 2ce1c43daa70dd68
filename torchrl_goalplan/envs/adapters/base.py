"""The base of every adapter: Dict observations, the 0/1 reward, goal images, test goals.

The goal image is rendered once per episode: the simulator state is saved with
``mujoco.mj_getState`` (``mjSTATE_INTEGRATION``), the scene is put into the goal configuration
(object / ball moved to the goal, or the arm driven there through its mocap body), one frame is
rendered, and the saved state is written back with ``mj_setState`` followed by ``mj_forward``,
so the episode continues bit-for-bit as if nothing happened.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from torchrl_goalplan.envs.tasks import TaskSpec

__all__ = ["GoalEnvAdapter"]

#: an episode length no inner ``TimeLimit`` reaches: the adapter owns the episode length
_BIG = 10**9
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
        env: the raw gymnasium env (created by :func:`~torchrl_goalplan.envs.make_goal_env`).
        spec: the task's :class:`~torchrl_goalplan.envs.TaskSpec`.
        from_pixels: add ``pixels`` and ``goal_pixels``.
        image_size: side of the square images.
        max_episode_steps: episode length (defaults to ``spec.max_episode_steps``).
        terminate_on_success: terminate the episode when the goal is reached.
        seed: seed of the first reset (later resets continue the random stream).
        hide_goal_marker: make the simulator's goal marker site invisible in images, so that
            ``pixels`` do not show the goal (it is in ``goal_pixels``).

    Examples:
        >>> import numpy as np
        >>> from torchrl_goalplan.envs import get_task, make_goal_env
        >>> env = make_goal_env(get_task("PointMaze_UMaze-v3"), seed=0)
        >>> obs, info = env.reset(options={"desired_goal": np.array([1.0, 1.0])})
        >>> obs["desired_goal"], obs["observation"].dtype
        (array([1., 1.], dtype=float32), dtype('float32'))
        >>> env.place_achieved_goal(np.array([1.0, 1.0]))
        >>> bool(np.allclose(env.achieved_goal(), [1.0, 1.0]))
        True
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
            # No scene of these tasks renders all black: the frame came from a released or lost
            # OpenGL context (docs/envs.md, "Goal images"). Bind it again and render once more.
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
        for good. Freeing it here, with the right context current, removes that.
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
