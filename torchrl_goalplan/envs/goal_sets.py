"""Fixed, seeded test goals for evaluation, and their files.

Meta-World follows MBOLD (Tian et al. 2021, "Model-Based Visual Planning with Self-Supervised
Functional Distances"): each test goal is the final achieved state of a held-out random rollout
(correlated Gaussian noise, Nagabandi et al. 2020) from the episode's start state, so every goal
is reachable within the data's horizon; only rollouts whose final achieved goal lies farther than
``min_goal_distance`` (default: the task's success threshold) from the start are kept, so that no
test goal is already reached at reset (for push: the puck must have moved). Fetch and PointMaze
use the env's own seeded goal sampling. OGBench tasks use OGBench's protocol: its 5 fixed
evaluation tasks, goal ``j`` being task ``j % 5 + 1`` with its own noisy start and goal.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_goalplan._sampling import correlated_noise_step
from torchrl_goalplan.envs.adapters import make_goal_env
from torchrl_goalplan.envs.tasks import get_task

__all__ = ["generate_test_goals", "save_test_goals", "load_test_goals"]

_FORMAT = "torchrl_goalplan.test_goals.v1"
_MAX_TRIES = 200


def _correlated_noise(
    rng: np.random.Generator, steps: int, std: np.ndarray, beta: float
) -> np.ndarray:
    """MBOLD's rollout noise: PDDM's filter run from rest (``u_{-1} = 0``), in float64, clipped."""
    white = torch.from_numpy(rng.normal(0.0, std, size=(steps, std.size)))
    out = torch.empty_like(white)
    u = None
    for t in range(steps):  # step by step, so the saved test goals stay bit for bit
        u = correlated_noise_step(white[t], beta, u, start="zero")
        out[t] = u
    return out.clamp(-1.0, 1.0).numpy()


def generate_test_goals(
    name: str,
    num_goals: int,
    *,
    seed: int,
    method: Literal["auto", "random_rollout", "env", "tasks"] = "auto",
    horizon: int | None = None,
    min_goal_distance: float | None = None,
    noise_std: tuple[float, ...] | None = None,
    noise_beta: float = 0.5,
    **task_kwargs,
) -> TensorDict:
    """Generate ``num_goals`` fixed test goals of a task, deterministically from ``seed``.

    Args:
        name: task name.
        num_goals: number of goals.
        seed: master seed; goal ``j``'s reset seed is derived from it.
        method: ``"random_rollout"`` (MBOLD: final achieved goal of a correlated-noise rollout
            from the start state), ``"env"`` (the env's own goal of the seeded reset) or
            ``"tasks"`` (OGBench: goal ``j`` is evaluation task ``j % 5 + 1``, with the
            start and goal noise of its seeded reset; 250 goals give OGBench's 5 x 50
            episodes) or ``"auto"`` (the task table's ``test_goal_method``:
            ``random_rollout`` for Meta-World reach/push, ``tasks`` for OGBench, ``env``
            otherwise).
        horizon: rollout length of ``random_rollout`` (default: the task's episode length).
        min_goal_distance: ``random_rollout``: a rollout is kept only if its final achieved goal
            is farther than this from the start (m); others are redrawn with a new reset seed
            (at most 200 tries per goal). Default: the task's success threshold.
        noise_std: per-action-dim std of the noise (default MBOLD's ``[0.6, 0.6, 0.3, 0.3]``
            for 4-d actions, 0.6 otherwise).
        noise_beta: correlation coefficient of the noise (MBOLD: 0.5).
        **task_kwargs: reset parameters, as for :func:`~torchrl_goalplan.envs.make_env`; use
            the same ones as the evaluation env.

    Returns:
        TensorDict with batch size ``[num_goals]``: ``reset_seed`` (int64), ``desired_goal``
        (float32, ``(goal_dim,)``), ``start_achieved_goal`` (float32); with
        ``random_rollout`` also ``goal_qpos`` / ``goal_qvel`` (float64), the simulator state of
        the goal, used to render the goal image exactly; with ``tasks`` also ``task_id``
        (int64, ``1..5``).

    Raises:
        ValueError: unknown task or method, or no rollout moved the achieved goal enough.

    Examples:
        >>> goals = generate_test_goals("PointMaze_UMaze-v3", 2, seed=0)
        >>> goals["desired_goal"].shape
        torch.Size([2, 2])
    """
    spec = get_task(name)
    if method == "auto":
        method = spec.test_goal_method
    if method not in ("random_rollout", "env", "tasks"):
        raise ValueError(
            f"method must be 'auto', 'random_rollout', 'env' or 'tasks', got {method!r}"
        )
    if method == "random_rollout" and spec.family != "metaworld":
        raise ValueError("method='random_rollout' is implemented for Meta-World tasks only")
    if method == "tasks" and spec.family != "ogbench":
        raise ValueError("method='tasks' (fixed evaluation tasks) exists for OGBench tasks only")
    env = make_goal_env(spec, **task_kwargs)
    horizon = int(horizon or spec.max_episode_steps)
    if min_goal_distance is None:
        min_goal_distance = spec.success_threshold
    if noise_std is None:
        noise_std = (0.6, 0.6, 0.3, 0.3) if spec.action_dim == 4 else (0.6,) * spec.action_dim
    std = np.asarray(noise_std, dtype=np.float64)
    seeds = np.random.SeedSequence(seed).generate_state(num_goals * _MAX_TRIES, dtype=np.uint32)
    rows: dict[str, list[np.ndarray]] = {
        "reset_seed": [],
        "desired_goal": [],
        "start_achieved_goal": [],
    }
    if method == "random_rollout":
        rows["goal_qpos"] = []
        rows["goal_qvel"] = []
    if method == "tasks":
        rows["task_id"] = []
    cursor = 0
    for j in range(num_goals):
        for _attempt in range(_MAX_TRIES):
            reset_seed = int(seeds[cursor])
            cursor += 1
            options = {"task_id": j % env.num_tasks + 1} if method == "tasks" else None
            obs, _ = env.reset(seed=reset_seed, options=options)
            start = obs["achieved_goal"].astype(np.float64)
            if method in ("env", "tasks"):
                goal = obs["desired_goal"]
                break
            actions = _correlated_noise(np.random.default_rng(reset_seed), horizon, std, noise_beta)
            for a in actions:
                obs, *_ = env.step(a.astype(np.float32))
            goal = obs["achieved_goal"]
            moved = np.linalg.norm(goal.astype(np.float64) - start)
            if moved > min_goal_distance:
                break
        else:
            raise ValueError(
                f"no random rollout moved the achieved goal by {min_goal_distance} m in "
                f"{_MAX_TRIES} tries; check the reset parameters or the horizon"
            )
        rows["reset_seed"].append(np.int64(reset_seed))
        rows["desired_goal"].append(np.asarray(goal, dtype=np.float32))
        rows["start_achieved_goal"].append(start.astype(np.float32))
        if method == "random_rollout":
            rows["goal_qpos"].append(env.data.qpos.copy())
            rows["goal_qvel"].append(env.data.qvel.copy())
        if method == "tasks":
            rows["task_id"].append(np.int64(options["task_id"]))
    env.close()
    return TensorDict(
        {k: torch.as_tensor(np.stack(v)) for k, v in rows.items()}, batch_size=[num_goals]
    )


def save_test_goals(
    goals: TensorDict, path: str | os.PathLike, *, task: str, overwrite: bool = False
) -> Path:
    """Write test goals to a file (``torch.save`` of plain tensors and metadata).

    Args:
        goals: output of :func:`generate_test_goals`.
        path: file to write.
        task: the task name the goals belong to (checked by :func:`load_test_goals`).
        overwrite: replace an existing file.

    Returns:
        The path written.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is ``False``.

    Examples:
        >>> import tempfile, os
        >>> goals = generate_test_goals("PointMaze_UMaze-v3", 2, seed=0)
        >>> path = os.path.join(tempfile.mkdtemp(), "goals.pt")
        >>> _ = save_test_goals(goals, path, task="PointMaze_UMaze-v3")
        >>> load_test_goals(path, task="PointMaze_UMaze-v3")["reset_seed"].shape
        torch.Size([2])
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    get_task(task)
    payload = {
        "format": _FORMAT,
        "task": task,
        "num_goals": int(goals.batch_size[0]),
        "tensors": {k: v.detach().cpu() for k, v in goals.items()},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, path)
    return path


def load_test_goals(path: str | os.PathLike, *, task: str | None = None) -> TensorDict:
    """Read test goals written by :func:`save_test_goals`.

    Args:
        path: the file.
        task: if given, the file's task must match.

    Returns:
        The goals TensorDict (batch size ``[num_goals]``).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a test-goal file, is corrupt, or holds another task's goals.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"test-goal file {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling error means a corrupt file
        raise ValueError(f"{path} is not a readable test-goal file: {err}") from err
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        raise ValueError(f"{path} is not a test-goal file (format {_FORMAT} expected)")
    if task is not None and payload["task"] != task:
        raise ValueError(f"{path} holds goals of task {payload['task']!r}, not {task!r}")
    tensors = payload["tensors"]
    n = int(payload["num_goals"])
    if any(v.shape[:1] != (n,) for v in tensors.values()) or "desired_goal" not in tensors:
        raise ValueError(f"{path} is corrupt: inconsistent goal tensors")
    return TensorDict(dict(tensors), batch_size=[n])
