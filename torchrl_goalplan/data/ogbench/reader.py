"""Read OGBench's ``.npz`` files (and ``ogbench.utils.load_dataset``'s dicts) as transitions.

Example:
    >>> import tempfile, numpy as np
    >>> path = tempfile.mkdtemp() + "/pointmaze-medium-navigate-v0.npz"
    >>> np.savez(path, observations=np.zeros((3, 2), np.float32),
    ...          actions=np.zeros((3, 2), np.float32), terminals=np.array([0, 0, 1], np.float32))
    >>> load_ogbench_dataset(path).batch_size
    torch.Size([2])
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_goalplan.data.ogbench.conventions import (
    OGBENCH_INFO_KEYS,
    OGBenchDatasetError,
    _achieved,
    _Convention,
    _convention,
    _dataset_name,
)

__all__ = ["load_ogbench_dataset"]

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
    arrays, where, task = _source(path, task)
    layout = _check_arrays(arrays, where)
    conv = _convention(task, where)
    visual = _check_task(arrays, conv, task, where)
    obs_key = "pixels" if visual else "observation"
    infos = [k for k in OGBENCH_INFO_KEYS if info_keys and k in arrays]
    achieved = _achieved(arrays, conv, where)
    rows = _transition_rows(arrays, layout, conv, achieved, visual, where)
    n = rows.cur.shape[0]
    episode = np.cumsum(rows.start) - 1
    first = np.flatnonzero(rows.start)
    step = np.arange(n) - first[episode]
    last_t = torch.from_numpy(np.ascontiguousarray(rows.last)).reshape(n, 1)
    obs_dtype = None if visual else np.float32
    td = TensorDict(
        {
            obs_key: _tensor(arrays["observations"][rows.cur], obs_dtype),
            "achieved_goal": _tensor(achieved[rows.cur]),
            "action": _tensor(arrays["actions"][rows.cur], np.float32),
            "episode": _tensor(episode, np.int64),
            "step": _tensor(step, np.int64),
            "next": {
                obs_key: _tensor(rows.next_obs, obs_dtype),
                "achieved_goal": _tensor(rows.next_achieved),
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
        td.set(key, _tensor(arrays[key][rows.cur]))
        if rows.next_rows is not None:
            td.set(("next", key), _tensor(arrays[key][rows.next_rows]))
    return td if device is None else td.to(device)


def _source(
    path: str | Path | Mapping[str, np.ndarray], task: str | None
) -> tuple[dict[str, np.ndarray], str, str]:
    """``(arrays, where, task)`` of a file or a mapping; ``where`` names it in messages."""
    if isinstance(path, Mapping):
        arrays, where = {k: np.asarray(v) for k, v in path.items()}, "the arrays"
        if task is None:
            raise OGBenchDatasetError("Loading arrays (not a file) needs task=... (the dataset).")
        return arrays, where, task
    path = Path(path).expanduser()
    where = str(path)
    if path.suffix != ".npz":
        if not path.exists():
            raise FileNotFoundError(f"OGBench dataset file {path} does not exist.")
        raise OGBenchDatasetError(f"{where} is not an .npz file (an OGBench dataset).")
    arrays = _read_npz(path)
    return arrays, where, task or _dataset_name(path)


def _check_task(arrays: Mapping[str, np.ndarray], conv: _Convention, task: str, where: str) -> bool:
    """Refuse observations / actions that are not ``task``'s; returns whether they are frames."""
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
    return visual


class _Rows(NamedTuple):
    """Where the transitions are in the file's rows.

    ``cur``: the row of each transition's state; ``next_rows``: the row of its next state
    (``None`` in the regular layout, whose next states are ``next_observations``); ``last``: it
    ends its trajectory; ``start``: it starts one; ``next_obs`` / ``next_achieved``: the next
    observations and achieved goals.
    """

    cur: np.ndarray
    next_rows: np.ndarray | None
    last: np.ndarray
    start: np.ndarray
    next_obs: np.ndarray
    next_achieved: np.ndarray


def _transition_rows(
    arrays: Mapping[str, np.ndarray],
    layout: str,
    conv: _Convention,
    achieved: np.ndarray,
    visual: bool,
    where: str,
) -> _Rows:
    """The transitions of a file in the ``layout`` :func:`_check_arrays` found."""
    obs = arrays["observations"]
    if layout == "regular":
        if visual:
            raise OGBenchDatasetError(
                f"{where}: a visual dataset in the regular layout has no 'qpos' of its final "
                "states, so their achieved goals are unknown; load OGBench's own file (or the "
                "compact layout) instead."
            )
        last = _ends(arrays, "raw", where)
        nxt_obs = arrays["next_observations"]
        return _Rows(
            cur=np.arange(obs.shape[0]),
            next_rows=None,
            last=last,
            start=np.concatenate([[True], last[:-1]]),
            next_obs=nxt_obs,
            next_achieved=_achieved({**arrays, "observations": nxt_obs}, conv, where),
        )
    ends = _ends(arrays, layout, where)
    cur = np.flatnonzero(~ends)
    if cur.size == 0:
        raise OGBenchDatasetError(f"{where}: every trajectory is a single state: no transition.")
    next_rows = cur + 1
    return _Rows(
        cur=cur,
        next_rows=next_rows,
        last=ends[next_rows],
        start=np.concatenate([[True], ends[:-1]])[cur],
        next_obs=obs[next_rows],
        next_achieved=achieved[next_rows],
    )
