"""OGBench's dataset files (``.npz``) in and out of the package's TorchRL layout.

OGBench (Park et al. 2024, "OGBench: Benchmarking Offline Goal-Conditioned RL",
arXiv:2410.20092) ships its datasets as NumPy ``.npz`` files (``~/.ogbench/data/*.npz``, read by
``ogbench.utils.load_dataset``). A file holds one row per visited state, trajectories stored
one after the other:

=================  =========================  ============================================
key                dtype, shape               meaning
=================  =========================  ============================================
``observations``   float32 ``(M, obs_dim)``,  the state at each row (``visual-*`` files:
                   or uint8 ``(M, H, W, 3)``  64x64 RGB frames)
``actions``        float32 ``(M, act_dim)``   the action taken at that row
``terminals``      float32 ``(M,)``           1 on each trajectory's last row, else 0
``qpos``,          float ``(M, ...)``         MuJoCo's positions / velocities (and the
``qvel``,                                     buttons of ``scene`` / ``puzzle``) of the
``button_states``                             state, OGBench's "info" keys
=================  =========================  ============================================

The last row of a trajectory is its final state: its action starts no transition. ``ogbench.
utils.load_dataset`` turns a file into a *regular* dict (``next_observations``, the last rows
dropped, ``terminals`` moved to each trajectory's last transition) or a *compact* one
(``valids`` = 0 on the last rows). :func:`load_ogbench_dataset` reads all three: OGBench's files,
and either dict saved with ``np.savez``.

In memory the data become one flat TensorDict of transitions ``[N]`` (docs/conventions.md):
``observation`` (uint8 ``pixels`` for the visual datasets), ``achieved_goal``, ``proprio``
(where the task has one), ``action``, the same keys under ``"next"``, ``episode``, ``step``, and
``("next", "done" / "terminated" / "truncated")``. OGBench's trajectories end by a time limit,
so ``truncated`` (and ``done``) is set on each trajectory's last transition and ``terminated``
is never set. The achieved goal follows OGBench's goal representation
(``ogbench.relabel_utils.add_oracle_reps``), which is also what ``make_env``'s OGBench adapters
use: see :func:`ogbench_achieved_goal`.
"""

from __future__ import annotations

import os
import re
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = [
    "OGBENCH_INFO_KEYS",
    "OGBENCH_KEY_MAP",
    "OGBenchDatasetError",
    "convert_dataset",
    "export_ogbench_dataset",
    "load_ogbench_dataset",
    "ogbench_achieved_goal",
    "ogbench_experience_replay",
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
    from torchrl_goalplan.envs.tasks import TASKS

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


# --------------------------------------------------------------------------- reading


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        raise FileNotFoundError(f"OGBench dataset file {path} does not exist.")
    if not path.is_file():
        raise OGBenchDatasetError(f"{path} is not a file (an OGBench dataset is one .npz file).")
    try:
        npz = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise OGBenchDatasetError(
            f"{path} is not a readable .npz file (an OGBench dataset): {err}"
        ) from err
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise OGBenchDatasetError(f"{path} is a single .npy array, not an .npz dataset.")
    try:
        with npz:
            return {k: npz[k] for k in npz.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise OGBenchDatasetError(f"{path}: an array cannot be read ({err}).") from err


def _check_flags(values: np.ndarray, key: str, where: str) -> np.ndarray:
    flags = np.asarray(values).reshape(values.shape[0], -1)
    if flags.shape[1] != 1 or not np.isin(flags, (0, 1)).all():
        raise OGBenchDatasetError(
            f"{where}: key {key!r} must hold one 0/1 flag per row, got shape "
            f"{tuple(values.shape)} with values {np.unique(flags)[:5].tolist()}."
        )
    return flags[:, 0].astype(bool)


def _check_arrays(arrays: Mapping[str, np.ndarray], where: str) -> str:
    """Keys, lengths and values; returns the layout: ``raw``, ``regular`` or ``compact``."""
    missing = [k for k in ("observations", "actions", "terminals") if k not in arrays]
    if missing:
        raise OGBenchDatasetError(
            f"{where}: key {missing[0]!r} is missing (an OGBench dataset has 'observations', "
            f"'actions' and 'terminals'); keys present: {sorted(arrays)}."
        )
    if "next_observations" in arrays and "valids" in arrays:
        raise OGBenchDatasetError(
            f"{where}: both 'next_observations' (regular layout) and 'valids' (compact layout)."
        )
    layout = (
        "regular" if "next_observations" in arrays else "compact" if "valids" in arrays else "raw"
    )
    n = int(np.shape(arrays["observations"])[0]) if np.ndim(arrays["observations"]) else 0
    if n == 0:
        raise OGBenchDatasetError(f"{where}: key 'observations' is empty.")
    row_keys = ["actions", "terminals", "next_observations", "valids", *OGBENCH_INFO_KEYS]
    for key in row_keys:
        if key in arrays and (np.ndim(arrays[key]) == 0 or arrays[key].shape[0] != n):
            raise OGBenchDatasetError(
                f"{where}: key {key!r} has {np.shape(arrays[key])[:1]} rows, 'observations' "
                f"has {n}: the lengths do not match."
            )
    obs = arrays["observations"]
    if obs.ndim not in (2, 4):
        raise OGBenchDatasetError(
            f"{where}: key 'observations' has shape {tuple(obs.shape)}; expected (N, obs_dim) "
            "or (N, H, W, 3) frames."
        )
    if obs.ndim == 4 and obs.dtype != np.uint8:
        raise OGBenchDatasetError(
            f"{where}: key 'observations' holds frames of {obs.dtype}, not uint8."
        )
    if layout == "regular" and arrays["next_observations"].shape != obs.shape:
        raise OGBenchDatasetError(
            f"{where}: key 'next_observations' has shape {arrays['next_observations'].shape}, "
            f"'observations' {obs.shape}."
        )
    if arrays["actions"].ndim != 2:
        raise OGBenchDatasetError(
            f"{where}: key 'actions' has shape {arrays['actions'].shape}; expected (N, act_dim)."
        )
    for key in ("observations", "next_observations", "actions"):
        if key in arrays and arrays[key].dtype.kind == "f" and not np.isfinite(arrays[key]).all():
            row = int(np.nonzero(~np.isfinite(arrays[key].reshape(n, -1)).all(1))[0][0])
            raise OGBenchDatasetError(
                f"{where}: key {key!r} has NaN/inf values (first at row {row})."
            )
    return layout


def _ends(arrays: Mapping[str, np.ndarray], layout: str, where: str) -> np.ndarray:
    """Per row: whether it ends its trajectory (raw / compact: the final state's row)."""
    if layout == "compact":
        ends = ~_check_flags(arrays["valids"], "valids", where)
        key = "valids"
    else:
        ends = _check_flags(arrays["terminals"], "terminals", where)
        key = "terminals"
    if not ends.any() or not ends[-1]:
        raise OGBenchDatasetError(
            f"{where}: key {key!r} never ends the last trajectory (row {ends.shape[0] - 1} is "
            f"not a trajectory end; {int(ends.sum())} ends before it): the file is truncated or "
            "not an OGBench dataset."
        )
    return ends


def _tensor(x: np.ndarray, dtype: np.dtype | None = None) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x if dtype is None else x.astype(dtype)))


def load_ogbench_dataset(
    path: str | Path | Mapping[str, np.ndarray],
    *,
    task: str | None = None,
    info_keys: bool = True,
    device: torch.device | str | None = None,
) -> TensorDict:
    """Load an OGBench ``.npz`` dataset as one flat TensorDict of transitions.

    Reads OGBench's files (Park et al. 2024, "OGBench: Benchmarking Offline Goal-Conditioned
    RL", arXiv:2410.20092) and the two dicts ``ogbench.utils.load_dataset`` makes of them
    (saved with ``np.savez``): the *regular* one (``next_observations``) and the *compact* one
    (``valids``). The result is the layout of
    :func:`~torchrl_goalplan.data.load_lerobot_dataset` (docs/conventions.md), batch ``[N]``,
    trajectories contiguous in file order:

    * ``"observation"`` float32 ``(obs_dim,)``, or for the visual datasets ``"pixels"`` uint8
      ``(H, W, 3)``; ``"achieved_goal"`` float32, OGBench's goal representation
      (:func:`ogbench_achieved_goal`); ``"proprio"`` (state files whose task has one: the 19
      arm / gripper entries of the manipulation tasks, the agent's state in the mazes);
      ``"action"`` float32; the info keys ``"qpos"`` / ``"qvel"`` / ``"button_states"`` as
      stored, when present and ``info_keys``;
    * the same keys under ``"next"`` for step ``t + 1`` (the info keys only where the file has
      them for every next state: not in the regular layout, which drops the final states);
    * ``"episode"`` int64 (trajectory index, 0-based), ``"step"`` int64;
    * ``("next", "done")`` and ``("next", "truncated")`` True on each trajectory's last
      transition, ``("next", "terminated")`` always False (OGBench's trajectories end by a time
      limit), bool ``(1,)``.

    A trajectory of ``T + 1`` rows in OGBench's file gives ``T`` transitions: the final state's
    row starts none (its action is dropped), as in ``ogbench.utils.load_dataset``.

    Args:
        path: the ``.npz`` file, or a mapping of OGBench's arrays (e.g. the dict
            ``ogbench.utils.load_dataset`` returns).

    Keyword Args:
        task: the OGBench dataset name (``"pointmaze-medium-navigate-v0"``,
            ``"visual-cube-single-play-v0"``) or a task of the package's table; default: the
            file's name without ``.npz`` and ``-val``. It sets the achieved goal, and its
            dimensions are checked against the file.
        info_keys: keep ``qpos`` / ``qvel`` / ``button_states``.
        device: move the result there.

    Returns:
        The dataset (regular tensors).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        OGBenchDatasetError: (a ``ValueError``) naming the file and the key: not an ``.npz``
            file, a missing key, lengths that do not match, ``terminals`` (or ``valids``) that
            never end the last trajectory or hold other values than 0/1, NaN/inf, frames that
            are not uint8, no transition at all, an unknown task, or an observation / action
            size that is not the task's (the wrong env for the file).

    Examples:
        >>> import tempfile, numpy as np
        >>> obs = np.arange(12, dtype=np.float32).reshape(6, 2)  # 2 trajectories of 3 states
        >>> path = tempfile.mkdtemp() + "/pointmaze-medium-navigate-v0.npz"
        >>> np.savez(path, observations=obs, actions=np.zeros((6, 2), np.float32),
        ...          terminals=np.array([0, 0, 1, 0, 0, 1], np.float32))
        >>> data = load_ogbench_dataset(path)
        >>> data.batch_size, data["episode"].tolist(), data["step"].tolist()
        (torch.Size([4]), [0, 0, 1, 1], [0, 1, 0, 1])
        >>> data["next", "observation"][1].tolist(), data["next", "truncated"][:, 0].tolist()
        ([4.0, 5.0], [False, True, False, True])
        >>> data["achieved_goal"][2].tolist()  # the maze's x-y
        [6.0, 7.0]
    """
    if isinstance(path, Mapping):
        arrays, where = {k: np.asarray(v) for k, v in path.items()}, "the arrays"
        if task is None:
            raise OGBenchDatasetError("Loading arrays (not a file) needs task=... (the dataset).")
    else:
        path = Path(path).expanduser()
        where = str(path)
        if path.suffix != ".npz":
            if not path.exists():
                raise FileNotFoundError(f"OGBench dataset file {path} does not exist.")
            raise OGBenchDatasetError(f"{where} is not an .npz file (an OGBench dataset).")
        arrays = _read_npz(path)
        task = task or _dataset_name(path)
    layout = _check_arrays(arrays, where)
    conv = _convention(task, where)
    obs = arrays["observations"]
    visual = obs.ndim == 4
    if conv.visual and not visual:
        raise OGBenchDatasetError(
            f"{where}: {task} is a visual dataset, but key 'observations' holds states of shape "
            f"{tuple(obs.shape)}."
        )
    if not visual and conv.obs_dim is not None and obs.shape[1] != conv.obs_dim:
        raise OGBenchDatasetError(
            f"{where}: key 'observations' has {obs.shape[1]}-d states, the {task} env has "
            f"{conv.obs_dim}-d ones: the file is not a {task} dataset (pass the right task=)."
        )
    act_dim = arrays["actions"].shape[1]
    if conv.action_dim is not None and act_dim != conv.action_dim:
        raise OGBenchDatasetError(
            f"{where}: key 'actions' has {act_dim}-d actions, the {task} env has "
            f"{conv.action_dim}-d ones: the file is not a {task} dataset (pass the right task=)."
        )
    obs_key = "pixels" if visual else "observation"
    infos = [k for k in OGBENCH_INFO_KEYS if info_keys and k in arrays]
    achieved = _achieved(arrays, conv, where)
    if layout == "regular":
        if visual:
            raise OGBenchDatasetError(
                f"{where}: a visual dataset in the regular layout has no 'qpos' of its final "
                "states, so their achieved goals are unknown; load OGBench's own file (or the "
                "compact layout) instead."
            )
        last = _ends(arrays, "raw", where)
        cur = np.arange(obs.shape[0])
        start = np.concatenate([[True], last[:-1]])
        nxt_obs = arrays["next_observations"]
        nxt_achieved = _achieved({**arrays, "observations": nxt_obs}, conv, where)
        next_rows = None
    else:
        ends = _ends(arrays, layout, where)
        cur = np.flatnonzero(~ends)
        if cur.size == 0:
            raise OGBenchDatasetError(
                f"{where}: every trajectory is a single state: no transition."
            )
        next_rows = cur + 1
        last = ends[next_rows]
        start = np.concatenate([[True], ends[:-1]])[cur]
        nxt_obs = obs[next_rows]
        nxt_achieved = achieved[next_rows]
    n = cur.shape[0]
    episode = np.cumsum(start) - 1
    first = np.flatnonzero(start)
    step = np.arange(n) - first[episode]
    last_t = torch.from_numpy(np.ascontiguousarray(last)).reshape(n, 1)
    td = TensorDict(
        {
            obs_key: _tensor(obs[cur], None if visual else np.float32),
            "achieved_goal": _tensor(achieved[cur]),
            "action": _tensor(arrays["actions"][cur], np.float32),
            "episode": _tensor(episode, np.int64),
            "step": _tensor(step, np.int64),
            "next": {
                obs_key: _tensor(nxt_obs, None if visual else np.float32),
                "achieved_goal": _tensor(nxt_achieved),
                "done": last_t.clone(),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": last_t,
            },
        },
        batch_size=[n],
    )
    if conv.proprio_indices and not visual:
        idx = list(conv.proprio_indices)
        td.set("proprio", td.get("observation")[:, idx].contiguous())
        td.set(("next", "proprio"), td.get(("next", "observation"))[:, idx].contiguous())
    for key in infos:
        td.set(key, _tensor(arrays[key][cur]))
        if next_rows is not None:
            td.set(("next", key), _tensor(arrays[key][next_rows]))
    return td if device is None else td.to(device)


# --------------------------------------------------------------------------- writing


def _episode_ends(data: TensorDictBase) -> np.ndarray:
    """Per transition: whether it is its trajectory's last one (episode change, or done)."""
    n = data.shape[0]
    ends = np.zeros(n, dtype=bool)
    ends[-1] = True
    episode = data.get("episode", None)
    if episode is not None:
        ep = episode.reshape(n).cpu().numpy()
        ends[:-1] |= ep[1:] != ep[:-1]
    done = data.get(("next", "done"), None)
    if done is not None:
        ends |= done.reshape(n, -1)[:, 0].cpu().numpy().astype(bool)
    return ends


def _as_numpy(value: torch.Tensor) -> np.ndarray:
    return value.detach().cpu().numpy()


def export_ogbench_dataset(
    data: TensorDictBase,
    path: str | Path,
    *,
    observation_key: str | None = None,
    overwrite: bool = False,
    compress: bool = True,
) -> Path:
    """Write the package's transitions as an OGBench ``.npz`` dataset.

    The file is in OGBench's own layout (Park et al. 2024, "OGBench: Benchmarking Offline
    Goal-Conditioned RL", arXiv:2410.20092), so ``ogbench.utils.load_dataset`` reads it, both
    regular (``compact_dataset=False``) and compact, and OGBench's agents train on it: per
    trajectory of ``T`` transitions, ``T + 1`` rows of ``observations`` (the ``T`` states and the
    last next state), ``actions`` (the final row's is zeros: it starts no transition) and
    ``terminals`` (float32, 1 on the final row). ``qpos`` / ``qvel`` / ``button_states`` are
    written when ``data`` has them at the root and under ``"next"``. Goals, rewards and other
    keys are not written (OGBench's files have none); :func:`load_ogbench_dataset` rebuilds the
    achieved goal from the observation.

    Trajectories end where ``"episode"`` changes or ``("next", "done")`` is set; inside one,
    ``("next", obs)`` of a step must be the observation of the next step (the layout stores each
    state once).

    Args:
        data: flat transitions ``[N]`` (e.g. from
            :func:`~torchrl_goalplan.data.load_lerobot_dataset` or :func:`load_ogbench_dataset`)
            with ``"action"``, the observation and ``("next", observation)``.
        path: the new file; must end in ``.npz``.

    Keyword Args:
        observation_key: what becomes ``observations``; default ``"observation"``, or
            ``"pixels"`` (uint8 ``(H, W, 3)``, a visual dataset) when there is no
            ``"observation"``.
        overwrite: replace an existing file (never done otherwise).
        compress: ``np.savez_compressed`` (default) or ``np.savez``.

    Returns:
        The path written.

    Raises:
        FileExistsError: if ``path`` exists and ``overwrite`` is False.
        ValueError: a path that does not end in ``.npz``, data that are not flat, lack a key,
            or whose next observations do not continue their trajectory. Nothing is written
            on error (the file is written to a temporary name, then renamed).

    Examples:
        >>> import tempfile, numpy as np, torch
        >>> from tensordict import TensorDict
        >>> states = torch.arange(12.0).reshape(6, 2)  # 2 trajectories of 3 states
        >>> rows = torch.tensor([0, 1, 3, 4])  # the transitions start at these states
        >>> data = TensorDict({"observation": states[rows], "action": torch.ones(4, 2),
        ...                    "episode": torch.tensor([0, 0, 1, 1]),
        ...                    ("next", "observation"): states[rows + 1]}, [4])
        >>> path = export_ogbench_dataset(data, tempfile.mkdtemp() + "/maze.npz")
        >>> f = np.load(path)
        >>> f["terminals"].tolist(), bool((f["observations"] == states.numpy()).all())
        ([0.0, 0.0, 1.0, 0.0, 0.0, 1.0], True)
    """
    path = Path(path).expanduser()
    if path.suffix != ".npz":
        raise ValueError(f"{path}: an OGBench dataset file must end in .npz.")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists; pass overwrite=True to replace it.")
    if data.batch_dims != 1 or data.shape[0] == 0:
        raise ValueError(
            f"Expected flat transitions of batch size [N > 0], got {list(data.shape)}."
        )
    keys = set(data.keys(True, True))
    if observation_key is None:
        observation_key = "observation" if "observation" in keys else "pixels"
    for key in (observation_key, ("next", observation_key), "action"):
        if key not in keys:
            raise ValueError(f"The data have no {key!r}; keys present: {sorted(map(str, keys))}.")
    n = data.shape[0]
    ends = _episode_ends(data)
    obs = _as_numpy(data.get(observation_key))
    nxt = _as_numpy(data.get(("next", observation_key)))
    inner = np.flatnonzero(~ends)
    if inner.size and not np.array_equal(nxt[inner], obs[inner + 1]):
        bad = int(
            inner[np.flatnonzero((nxt[inner] != obs[inner + 1]).reshape(inner.size, -1).any(1))[0]]
        )
        raise ValueError(
            f"Transition {bad}: ('next', {observation_key!r}) is not the observation of "
            f"transition {bad + 1}, of the same trajectory: OGBench's layout stores each state "
            "once (split the trajectory with ('next', 'done') or 'episode')."
        )
    num_ends = int(ends.sum())
    before = np.concatenate([[0], np.cumsum(ends)[:-1]])  # trajectories ended before each row
    rows = np.arange(n) + before
    final_rows = rows[ends] + 1
    m = n + num_ends
    arrays: dict[str, np.ndarray] = {}

    def rows_of(cur: np.ndarray, nxt_: np.ndarray | None, dtype: Any) -> np.ndarray:
        out = np.zeros((m, *cur.shape[1:]), dtype=dtype)
        out[rows] = cur
        if nxt_ is not None:
            out[final_rows] = nxt_[ends]
        return out

    obs_dtype = np.uint8 if obs.dtype == np.uint8 and obs.ndim == 4 else np.float32
    arrays["observations"] = rows_of(obs, nxt, obs_dtype)
    arrays["actions"] = rows_of(_as_numpy(data.get("action")), None, np.float32)
    terminals = np.zeros(m, dtype=np.float32)
    terminals[final_rows] = 1.0
    arrays["terminals"] = terminals
    for key in OGBENCH_INFO_KEYS:
        if key in keys and ("next", key) in keys:
            cur = _as_numpy(data.get(key))
            arrays[key] = rows_of(cur, _as_numpy(data.get(("next", key))), cur.dtype)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            (np.savez_compressed if compress else np.savez)(f, **arrays)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} already exists; pass overwrite=True to replace it.")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# --------------------------------------------------------------------------- LeRobot <-> npz


def _write_lerobot(
    data: TensorDictBase, root: Path, *, task: str, fps: int, overwrite: bool, source: str
) -> None:
    from torchrl_goalplan.data.lerobot_schema import DEFAULT_KEY_MAP
    from torchrl_goalplan.data.lerobot_writer import LeRobotWriter, remove_dataset_root

    ends = _episode_ends(data)
    lengths = np.diff(np.concatenate([[0], np.flatnonzero(ends) + 1])).tolist()
    existed = root.exists()
    writer = LeRobotWriter(
        root,
        data[0],
        fps=fps,
        task=task,
        key_map={**DEFAULT_KEY_MAP, **OGBENCH_KEY_MAP},
        next_images=True,
        metadata={"env": task, "source": source, "converted_from": "ogbench npz"},
        overwrite=overwrite,
    )
    try:
        with writer:
            for episode in data.split(lengths):
                writer.add_episode(episode)
    except BaseException:
        if not existed or overwrite:  # the folder is ours (a replaced one is gone already)
            remove_dataset_root(root)
        raise


def convert_dataset(
    src: str | Path,
    dst: str | Path,
    *,
    task: str | None = None,
    fps: int = 10,
    overwrite: bool = False,
) -> Path:
    """Convert between an OGBench ``.npz`` dataset and a LeRobot v3.0 dataset folder.

    ``src`` ending in ``.npz``: :func:`load_ogbench_dataset`, then LeRobot's writer
    (:class:`~torchrl_goalplan.data.LeRobotWriter`, the package's schema plus
    ``observation.qpos`` / ``observation.qvel`` / ``observation.button_states`` and their
    ``next.*``; frames as PNG images, next frames included, so the round trip is exact). A
    LeRobot folder: :func:`~torchrl_goalplan.data.load_lerobot_dataset`, then
    :func:`export_ogbench_dataset`. OGBench: Park et al. 2024, "OGBench: Benchmarking Offline
    Goal-Conditioned RL", arXiv:2410.20092.

    Args:
        src: an OGBench ``.npz`` file or a LeRobot dataset folder.
        dst: a LeRobot folder (from ``.npz``) or an ``.npz`` file (from a folder).

    Keyword Args:
        task: the task of an ``.npz`` source (default: its file name), also stored as the
            LeRobot task string.
        fps: the LeRobot dataset's frames per second (OGBench's files do not say).
        overwrite: replace an existing ``dst`` (a LeRobot dataset folder or a file).

    Returns:
        ``dst``.

    Raises:
        FileNotFoundError: if ``src`` does not exist.
        FileExistsError: if ``dst`` exists and ``overwrite`` is False.
        ValueError: a pair that is not ``.npz`` <-> folder, or a bad source
            (:class:`OGBenchDatasetError`, :class:`~torchrl_goalplan.data.LeRobotDatasetError`).

    Examples:
        >>> import tempfile, numpy as np
        >>> from torchrl_goalplan.data import load_lerobot_dataset
        >>> d = tempfile.mkdtemp()
        >>> np.savez(f"{d}/pointmaze-medium-navigate-v0.npz",
        ...          observations=np.random.rand(6, 2).astype(np.float32),
        ...          actions=np.zeros((6, 2), np.float32),
        ...          terminals=np.array([0, 0, 1, 0, 0, 1], np.float32))
        >>> _ = convert_dataset(f"{d}/pointmaze-medium-navigate-v0.npz", f"{d}/lerobot")
        >>> _ = convert_dataset(f"{d}/lerobot", f"{d}/back.npz")
        >>> np.load(f"{d}/back.npz")["terminals"].tolist()
        [0.0, 0.0, 1.0, 0.0, 0.0, 1.0]
    """
    src, dst = Path(src).expanduser(), Path(dst).expanduser()
    if not src.exists():
        raise FileNotFoundError(f"{src} does not exist.")
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst} already exists; pass overwrite=True (--overwrite).")
    if src.is_file() and src.suffix == ".npz":
        if dst.suffix == ".npz":
            raise ValueError(f"{src} and {dst} are both .npz files; convert to a LeRobot folder.")
        data = load_ogbench_dataset(src, task=task)
        name = task or _dataset_name(src)
        _write_lerobot(data, dst, task=name, fps=fps, overwrite=overwrite, source=str(src))
        return dst
    if src.is_dir():
        from torchrl_goalplan.data.lerobot_reader import load_lerobot_dataset, read_info
        from torchrl_goalplan.data.lerobot_schema import DEFAULT_KEY_MAP

        if dst.suffix != ".npz":
            raise ValueError(f"{dst}: converting the LeRobot folder {src} writes an .npz file.")
        features = read_info(src)["features"]
        kmap = {f: k for f, k in {**DEFAULT_KEY_MAP, **OGBENCH_KEY_MAP}.items() if f in features}
        data = load_lerobot_dataset(src, key_map=kmap or None)
        export_ogbench_dataset(data, dst, overwrite=overwrite)
        return dst
    raise ValueError(f"{src} is neither an .npz file (OGBench) nor a LeRobot dataset folder.")


# --------------------------------------------------------------------------- dataset registry


def ogbench_experience_replay(
    dataset_id: str,
    *,
    root: str | Path | None = None,
    batch_size: int | None = None,
    task: str | None = None,
    **replay_buffer_kwargs: Any,
):
    """The ``"ogbench"`` entry of TorchRL's dataset registry: a replay buffer over a local file.

    ``torchrl.data.datasets.load_dataset("ogbench:pointmaze-medium-navigate-v0", root=DIR)``
    (or :func:`torchrl_goalplan.compat.load_dataset` where torchrl has no registry) reads
    ``DIR/pointmaze-medium-navigate-v0.npz`` with :func:`load_ogbench_dataset` and wraps it in
    :func:`~torchrl_goalplan.data.make_replay_buffer` (the data are its storage: ``rb[:]``).
    Nothing is ever downloaded (``ogbench.download_datasets`` does that, from OGBench's server).
    OGBench: Park et al. 2024, arXiv:2410.20092.

    Args:
        dataset_id: the dataset's name (``-val`` for the validation split).

    Keyword Args:
        root: the folder of the files; default OGBench's ``~/.ogbench/data``.
        batch_size: the buffer's sample size.
        task: passed to :func:`load_ogbench_dataset` (default: ``dataset_id``).
        **replay_buffer_kwargs: more :func:`~torchrl_goalplan.data.make_replay_buffer`
            arguments (``sampler``, ``slice_len``, ...).

    Returns:
        A :class:`~torchrl.data.TensorDictReplayBuffer`.

    Raises:
        FileNotFoundError: if the file is not in ``root``.
        OGBenchDatasetError: a bad file (see :func:`load_ogbench_dataset`).

    Examples:
        >>> import tempfile, numpy as np
        >>> from torchrl_goalplan import compat
        >>> d = tempfile.mkdtemp()
        >>> np.savez(f"{d}/pointmaze-large-navigate-v0.npz",
        ...          observations=np.zeros((4, 2), np.float32),
        ...          actions=np.zeros((4, 2), np.float32),
        ...          terminals=np.array([0, 0, 0, 1], np.float32))
        >>> rb = compat.load_dataset("ogbench:pointmaze-large-navigate-v0", root=d, batch_size=2)
        >>> len(rb), rb.sample().shape
        (3, torch.Size([2]))
    """
    from torchrl_goalplan.data.lerobot_reader import make_replay_buffer

    folder = Path(root if root is not None else DEFAULT_DATASET_DIR).expanduser()
    path = folder / f"{dataset_id}.npz"
    if not path.is_file():
        raise FileNotFoundError(
            f"OGBench dataset {dataset_id!r}: {path} does not exist (nothing is downloaded; "
            "put the file there, e.g. with ogbench.download_datasets, or pass root=)."
        )
    data = load_ogbench_dataset(path, task=task or _dataset_name(path))
    return make_replay_buffer(data, batch_size=batch_size, **replay_buffer_kwargs)
