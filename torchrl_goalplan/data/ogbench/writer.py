"""Write the package's transitions as an OGBench ``.npz`` dataset.

Example:
    >>> import tempfile, numpy as np, torch
    >>> from tensordict import TensorDict
    >>> data = TensorDict({"observation": torch.zeros(2, 2), "action": torch.zeros(2, 2),
    ...                    ("next", "observation"): torch.zeros(2, 2)}, [2])
    >>> np.load(export_ogbench_dataset(data, tempfile.mkdtemp() + "/d.npz"))["terminals"].shape
    (3,)
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_goalplan.data.ogbench.conventions import OGBENCH_INFO_KEYS

__all__ = ["export_ogbench_dataset"]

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
    _save_npz(path, arrays, overwrite=overwrite, compress=compress)
    return path


def _save_npz(
    path: Path, arrays: dict[str, np.ndarray], *, overwrite: bool, compress: bool
) -> None:
    """Write ``arrays`` to a temporary file beside ``path``, then rename it to ``path``."""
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
