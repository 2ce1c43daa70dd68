"""OGBench's conventions per task: where the achieved goal and the proprio are in its arrays.

The achieved goal follows OGBench's goal representation (``ogbench.relabel_utils.
add_oracle_reps``), which ``make_env``'s OGBench adapters also use.

Example:
    >>> import numpy as np
    >>> obs = np.zeros((3, 2), np.float32)
    >>> ogbench_achieved_goal({"observations": obs}, "pointmaze-medium-navigate-v0").shape
    (3, 2)
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_goalplan.envs.tasks import TASKS

__all__ = [
    "DEFAULT_DATASET_DIR",
    "OGBENCH_INFO_KEYS",
    "OGBENCH_KEY_MAP",
    "OGBenchDatasetError",
    "ogbench_achieved_goal",
]

#: OGBench's per-state "info" keys (``load_dataset(..., add_info=True)``).
OGBENCH_INFO_KEYS: tuple[str, ...] = ("qpos", "qvel", "button_states")

#: LeRobot features for the info keys, on top of ``DEFAULT_KEY_MAP`` (``convert``).
OGBENCH_KEY_MAP: dict[str, Any] = {
    **{f"observation.{k}": k for k in OGBENCH_INFO_KEYS},
    **{f"next.observation.{k}": ("next", k) for k in OGBENCH_INFO_KEYS},
}

#: OGBench's default dataset folder (``ogbench.utils.DEFAULT_DATASET_DIR``).
DEFAULT_DATASET_DIR = "~/.ogbench/data"

# OGBench's manipulation observation: 19 arm / gripper entries, 9 per cube (xyz, quaternion,
# yaw cos / sin), 4 per button (one-hot state of 2, position, velocity), then the scene's
# drawer and window (position, velocity each); positions as (xyz - (0.425, 0, 0)) * 10.
_MANIP_PROPRIO = 19
_CUBE_OBS = 9
_BUTTON_OBS = 4
_XYZ_CENTER = np.array([0.425, 0.0, 0.0])
_XYZ_SCALE = 10.0
_DRAWER_SCALE = 18.0
_WINDOW_SCALE = 15.0
# MuJoCo's qpos of the manipulation envs: 14 arm / gripper entries, 7 per cube (xyz, quat),
# one per button, then the drawer and the window.
_QPOS_OBJ = 14
_QPOS_CUBE = 7
_NUM_CUBES = {"single": 1, "double": 2, "triple": 3, "quadruple": 4, "octuple": 8}
_MAZE_OBS_DIM = {"pointmaze": 2, "antmaze": 29, "humanoidmaze": 69}


class OGBenchDatasetError(ValueError):
    """A file is not a readable OGBench dataset, or does not fit the task named for it."""


# --------------------------------------------------------------------------- task conventions


@dataclass(frozen=True)
class _Convention:
    """How one task's achieved goal and proprio come out of OGBench's arrays."""

    name: str
    kind: str  # "maze", "soccer", "cube", "scene", "puzzle", "spec"
    visual: bool
    num_cubes: int = 0
    num_buttons: int = 0
    obs_dim: int | None = None
    action_dim: int | None = None
    achieved_indices: tuple[int, ...] = ()
    proprio_indices: tuple[int, ...] = ()


def _dataset_name(path: Path) -> str:
    name = path.name
    name = name[: -len(".npz")] if name.endswith(".npz") else name
    return name[: -len("-val")] if name.endswith("-val") else name


def _convention(name: str, where: str) -> _Convention:
    """The conventions of the task ``name`` (an OGBench dataset name or a package task)."""
    spec = TASKS.get(name)
    if spec is not None and spec.family != "ogbench":
        # a task of the package's table (e.g. a regenerated Fetch dataset): its own indices
        return _Convention(
            name=name,
            kind="spec",
            visual=False,
            obs_dim=spec.obs_dim,
            action_dim=spec.action_dim,
            achieved_indices=tuple(spec.achieved_indices),
            proprio_indices=tuple(spec.proprio_indices),
        )
    words = name.split("-")
    visual = words[0] == "visual"
    words = words[1:] if visual else words
    base = words[0] if words else ""
    if base == "powderworld":
        raise OGBenchDatasetError(
            f"{where}: OGBench's powderworld datasets (discrete actions, no goal "
            "representation) are not supported."
        )
    common: dict[str, Any] = {"name": name, "visual": visual}
    if spec is not None:
        common.update(obs_dim=spec.obs_dim, action_dim=spec.action_dim)
    if base in _MAZE_OBS_DIM:
        common.setdefault("obs_dim", _MAZE_OBS_DIM[base])
        proprio = tuple(range(2)) if base == "pointmaze" else tuple(range(common["obs_dim"]))
        return _Convention(kind="maze", achieved_indices=(0, 1), proprio_indices=proprio, **common)
    if base == "antsoccer":
        return _Convention(kind="soccer", **common)
    proprio = tuple(range(_MANIP_PROPRIO))
    if base == "cube" and len(words) > 1 and words[1] in _NUM_CUBES:
        k = _NUM_CUBES[words[1]]
        idx = tuple(j for i in range(k) for j in range(19 + 9 * i, 22 + 9 * i))
        common.setdefault("obs_dim", _MANIP_PROPRIO + _CUBE_OBS * k)
        return _Convention(
            kind="cube", num_cubes=k, achieved_indices=idx, proprio_indices=proprio, **common
        )
    if base == "scene":
        common.setdefault("obs_dim", _MANIP_PROPRIO + _CUBE_OBS + 2 * _BUTTON_OBS + 4)
        return _Convention(
            kind="scene", num_cubes=1, num_buttons=2, proprio_indices=proprio, **common
        )
    match = re.fullmatch(r"(\d+)x(\d+)", words[1]) if base == "puzzle" and len(words) > 1 else None
    if match:
        n = int(match[1]) * int(match[2])
        common.setdefault("obs_dim", _MANIP_PROPRIO + _BUTTON_OBS * n)
        return _Convention(kind="puzzle", num_buttons=n, proprio_indices=proprio, **common)
    raise OGBenchDatasetError(
        f"{where}: cannot tell the task of {name!r} (its achieved goal depends on it). Name an "
        "OGBench dataset (e.g. task='pointmaze-medium-navigate-v0', 'cube-double-play-v0', "
        "'visual-scene-play-v0') or a task of the package's table."
    )


def _need(arrays: Mapping[str, np.ndarray], key: str, width: int, where: str, why: str):
    if key not in arrays:
        raise OGBenchDatasetError(f"{where}: key {key!r} is missing; it is needed for {why}.")
    value = arrays[key]
    if value.ndim != 2 or value.shape[1] < width:
        raise OGBenchDatasetError(
            f"{where}: key {key!r} has shape {tuple(value.shape)}; {why} needs (N, >= {width})."
        )
    return value


def ogbench_achieved_goal(
    arrays: Mapping[str, np.ndarray], task: str, *, where: str = "arrays"
) -> np.ndarray:
    """The achieved goal of every row, by OGBench's goal representation for ``task``.

    OGBench's goal representation (``ogbench.relabel_utils.add_oracle_reps`` and the envs'
    ``compute_oracle_observation``; Park et al. 2024, arXiv:2410.20092), the same one
    ``make_env``'s OGBench adapters use as ``achieved_goal``:

    * mazes (``pointmaze``, ``antmaze``, ``humanoidmaze``): the agent's x-y position,
      ``observations[:, :2]`` (``qpos[:, :2]`` for the visual datasets);
    * ``antsoccer``: the ball's x-y, ``qpos[:, 15:17]``;
    * ``cube-*``: every cube's position as ``(xyz - (0.425, 0, 0)) * 10``,
      ``observations[:, 19 + 9 i : 22 + 9 i]`` (from ``qpos[:, 14 + 7 i : 17 + 7 i]`` for the
      visual datasets);
    * ``scene``: the cube as above, the 2 button states, the drawer's position x 18 and the
      window's x 15;
    * ``puzzle-RxC``: the ``R * C`` button states.

    State files read it from the observation (as the env adapters do); visual files from the
    info keys ``qpos`` / ``button_states``. A task of the package's own table that is not an
    OGBench task (e.g. ``FetchReach-v4``) uses its spec's ``achieved_indices``.

    Args:
        arrays: OGBench's arrays: ``observations`` and, for visual datasets, ``qpos`` /
            ``button_states``.
        task: an OGBench dataset name (``visual-`` prefix included) or a package task.

    Keyword Args:
        where: names the source in error messages (the file).

    Returns:
        float32 ``(M, goal_dim)``.

    Raises:
        OGBenchDatasetError: unknown task, or a key it needs missing or too narrow.

    Examples:
        >>> import numpy as np
        >>> obs = np.arange(6, dtype=np.float32).reshape(3, 2)
        >>> ogbench_achieved_goal({"observations": obs}, "pointmaze-medium-navigate-v0")[2]
        array([4., 5.], dtype=float32)
    """
    conv = _convention(task, where)
    return _achieved(arrays, conv, where)


def _achieved(arrays: Mapping[str, np.ndarray], conv: _Convention, where: str) -> np.ndarray:
    obs = arrays["observations"]
    state = not conv.visual and obs.ndim == 2
    why = f"the achieved goal of {conv.name}"
    if conv.kind in ("spec", "maze", "cube") and state:
        out = obs[:, list(conv.achieved_indices)]
    elif conv.kind == "maze":
        out = _need(arrays, "qpos", 2, where, why)[:, :2]
    elif conv.kind == "soccer":
        out = _need(arrays, "qpos", 17, where, why)[:, 15:17]
    elif conv.kind in ("cube", "scene") and not state:
        k = conv.num_cubes
        width = _QPOS_OBJ + _QPOS_CUBE * k + (conv.num_buttons + 2 if conv.kind == "scene" else 0)
        qpos = _need(arrays, "qpos", width, where, why)
        cubes = np.concatenate(
            [
                (qpos[:, _QPOS_OBJ + _QPOS_CUBE * i : _QPOS_OBJ + _QPOS_CUBE * i + 3] - _XYZ_CENTER)
                * _XYZ_SCALE
                for i in range(k)
            ],
            axis=1,
        )
        if conv.kind == "cube":
            out = cubes
        else:
            buttons = _need(arrays, "button_states", conv.num_buttons, where, why)
            drawer = _QPOS_OBJ + _QPOS_CUBE * k + conv.num_buttons
            out = np.concatenate(
                [
                    cubes,
                    buttons[:, : conv.num_buttons],
                    qpos[:, drawer : drawer + 1] * _DRAWER_SCALE,
                    qpos[:, drawer + 1 : drawer + 2] * _WINDOW_SCALE,
                ],
                axis=1,
            )
    elif conv.kind == "scene":  # state: cube, button one-hots, drawer and window positions
        b0 = _MANIP_PROPRIO + _CUBE_OBS
        onehot = [obs[:, b0 + _BUTTON_OBS * j : b0 + _BUTTON_OBS * j + 2] for j in range(2)]
        tail = b0 + _BUTTON_OBS * 2
        out = np.concatenate(
            [
                obs[:, 19:22],
                *[np.argmax(h, axis=1)[:, None].astype(obs.dtype) for h in onehot],
                obs[:, tail : tail + 1],
                obs[:, tail + 2 : tail + 3],
            ],
            axis=1,
        )
    elif conv.kind == "puzzle" and state:
        onehot = obs[:, _MANIP_PROPRIO:].reshape(obs.shape[0], conv.num_buttons, _BUTTON_OBS)
        out = np.argmax(onehot[:, :, :2], axis=2).astype(np.float32)
    elif conv.kind == "puzzle":
        out = _need(arrays, "button_states", conv.num_buttons, where, why)[:, : conv.num_buttons]
    else:  # pragma: no cover - every kind is handled above
        raise OGBenchDatasetError(f"{where}: no achieved goal for {conv.name}.")
    return np.ascontiguousarray(out, dtype=np.float32)
