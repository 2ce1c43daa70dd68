"""Load a LeRobot v3.0 dataset into one flat TensorDict of transitions (TorchRL layout).

The parquet files are read column by column with :mod:`pyarrow` (no per-frame
``LeRobotDataset.__getitem__``), PNG frames are decoded with :mod:`torchvision` and video
features with PyAV, all into uint8 ``(H, W, C)`` tensors, TorchRL's ``"pixels"`` layout
(:mod:`~torchrl_goalplan.data.lerobot.columns`); the metadata and every data file's rows are
checked first (:mod:`~torchrl_goalplan.data.lerobot.metadata`).

A LeRobot v3.0 dataset on disk (what :func:`load_lerobot_dataset` reads)::

    root/
    ├── data/chunk-000/file-000.parquet      # one row per frame, columns = features
    ├── meta/
    │   ├── info.json                        # fps, features (dtype, shape, names), paths
    │   ├── stats.json
    │   ├── tasks.parquet
    │   ├── episodes/chunk-000/file-000.parquet  # per episode: length, data/video file
    │   └── torchrl_goalplan.json            # our sidecar: env, policy, seed (optional)
    ├── images/                              # (temporary PNGs while recording)
    └── videos/observation.image/chunk-000/file-000.mp4   # "video" features only

:func:`load_lerobot_dataset` checks the dataset before it returns anything, cheaply (whole
columns at once): the metadata (no empty or repeated episode, totals as ``info.json`` says,
``meta/tasks.parquet`` present and complete), every data file read (each episode one run of rows
with ``frame_index`` 0, 1, ... in file order, as many rows as ``meta/episodes`` says, no rows of
unknown episodes), every loaded feature's shape and dtype against ``info.json``, and each video
episode's frames (matched by timestamp, as LeRobot does, and its range in ``meta/episodes``).
docs/datasets.md lists the refusals and their messages.

Example:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from torchrl_goalplan.data import LeRobotWriter
    >>> ep = TensorDict({"observation": torch.zeros(3, 2), "action": torch.zeros(3, 1)}, [3])
    >>> root = tempfile.mkdtemp() + "/ds"
    >>> with LeRobotWriter(root, ep[0], fps=10, task="demo") as w:
    ...     w.add_episode(ep)
    >>> load_lerobot_dataset(root).batch_size  # the last frame has no next observation
    torch.Size([2])
"""

from __future__ import annotations

import tempfile
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey

from torchrl_goalplan.data.lerobot.columns import (
    _column_to_numpy,
    _decode_images,
    _hwc_shape,
    _VideoCache,
)
from torchrl_goalplan.data.lerobot.metadata import (
    _check_parquet_footer,
    _check_rows,
    _check_video_ranges,
    _read_episodes,
    _read_parquet,
    read_info,
)
from torchrl_goalplan.data.lerobot.schema import (
    DEFAULT_KEY_MAP,
    DONE_KEYS,
    LEROBOT_DEFAULT_COLUMNS,
    LeRobotDatasetError,
    normalize_key_map,
)

__all__ = ["load_lerobot_dataset"]


# --------------------------------------------------------------------------- key map


def _resolve_key_map(
    key_map: Mapping[str, NestedKey] | None, features: dict[str, dict]
) -> dict[str, NestedKey]:
    available = sorted(f for f in features if f not in LEROBOT_DEFAULT_COLUMNS)
    if key_map is None:
        return {f: k for f, k in DEFAULT_KEY_MAP.items() if f in features}
    key_map = normalize_key_map(key_map)
    missing = [f for f in key_map if f not in features]
    if missing:
        raise KeyError(
            f"The key map names features {missing} that the dataset does not have; available "
            f"features: {available}."
        )
    return key_map


def _as_bool_col(t: torch.Tensor) -> torch.Tensor:
    return t.reshape(t.shape[0], -1)[:, :1].to(torch.bool)


# --------------------------------------------------------------------------- loader


def load_lerobot_dataset(
    root: str | Path,
    *,
    repo_id: str | None = None,
    key_map: Mapping[str, NestedKey] | None = None,
    storage: str = "memory",
    scratch_dir: str | Path | None = None,
    episodes: Sequence[int] | None = None,
    device: torch.device | str | None = None,
    video_backend: str = "pyav",
    missing_next: str = "shift",
    static_keys: Sequence[NestedKey] = ("desired_goal", "goal_pixels"),
    check_finite: bool = True,
) -> TensorDict:
    """Load a LeRobot v3.0 dataset as one flat TensorDict of transitions.

    The result has batch size ``[N]``, episodes stored contiguously in episode order, in TorchRL's
    layout (docs/conventions.md): the key map's root keys for step ``t``, ``("next", ...)`` keys
    for step ``t + 1``, plus ``"episode"`` (int64, LeRobot's ``episode_index``) and ``"step"``
    (int64, ``frame_index``). ``("next", "done" / "terminated" / "truncated")`` are always there,
    bool ``(1,)``. Images are uint8 ``(H, W, C)``, video frames included.

    The layout on disk and the checks made first are in this module's docstring (the refusals
    and their messages: docs/datasets.md). The dataset folder is only read, whatever happens.

    Rules for features a dataset does not have (e.g. a dataset written by another tool):

    * **next observations**: every root key mapped from an ``observation.*`` feature needs a
      ``("next", key)``. When no feature maps to it and ``missing_next="shift"`` (default), it is
      built by shifting within each episode, and each episode's **last frame is dropped** (it has
      no successor); the new last transition of the episode is marked ``truncated`` (and
      ``done``). With ``missing_next="skip"`` those ``("next", key)`` entries are left out and
      every frame is kept. ``static_keys`` (per-episode goals) never trigger a shift: their next
      value is left out when not stored. Our collector stores the low-dim next observations, so
      its state datasets load with every frame; its image datasets do too unless ``next_images``
      was off at collection time, in which case the shift applies to ``"pixels"``.
    * **done** missing: ``True`` on each episode's last frame. **terminated** missing: ``False``.
      **truncated** missing: ``done & ~terminated``.
    * **one-frame episodes**: with stored next observations, a one-frame episode is one whole
      transition ``(s_0, a_0, s_1)`` and is kept. When next observations are shifted in, it has
      no transition (its only frame is its last one, dropped like every episode's last frame),
      so it is left out with a :class:`UserWarning` naming its ``meta/episodes`` file and
      index; if every selected episode has one frame, the load is refused.

    Args:
        root: the dataset folder (``LeRobotDataset.root``). Nothing is downloaded.

    Keyword Args:
        repo_id: informational only (the data are read from ``root``).
        key_map: LeRobot feature -> TensorDict key (e.g. ``{"observation.images.cam": "pixels",
            "next.reward": ("next", "reward")}``). ``None`` uses :data:`DEFAULT_KEY_MAP`, skipping
            the features a dataset lacks; an explicit map must only name existing features.
        storage: ``"memory"`` (regular tensors) or ``"memmap"`` (memory-mapped tensors in
            ``scratch_dir``, for datasets bigger than RAM; filled one data file at a time).
        scratch_dir: folder for the memory-mapped files (created; must be empty). ``None`` with
            ``storage="memmap"`` creates a temporary folder (not removed automatically).
        episodes: episode indices to load (default: all).
        device: move the result there (``storage="memory"`` only).
        video_backend: ``"pyav"`` (decoded here, needs no system FFmpeg) or another backend name
            of lerobot's ``decode_video_frames`` (e.g. ``"torchcodec"``).
        missing_next: ``"shift"`` or ``"skip"``, see above.
        static_keys: TensorDict keys that are constant within an episode.
        check_finite: raise on NaN or inf in float features.

    Returns:
        The transitions, a :class:`~tensordict.TensorDict` of batch size ``[N]``.

    Raises:
        FileNotFoundError: ``root`` does not exist.
        LeRobotDatasetError: (a :class:`ValueError`) the dataset is not one this function can load
            faithfully; the message starts with the offending file's path, then says: not a LeRobot
            v3 dataset or a malformed ``info.json``; a missing file (``meta/tasks.parquet``,
            ``meta/episodes/*``, a data or video file); a truncated or corrupt parquet, PNG or video
            file; an episode with 0 frames or whose index appears twice (in ``meta/episodes`` or in
            a data file); totals that disagree with ``info.json``; a ``frame_index`` that does not
            run 0, 1, ... in file order (frames missing or out of order); an episode with more or
            fewer rows than ``meta/episodes`` says, or rows of an episode it does not list; a
            feature whose shape (ragged lists included) or dtype differs from ``info.json``; a video
            holding fewer frames for an episode than the episode has; NaN/inf values
            (``check_finite``); an empty selection; one-frame episodes only, with shifted next
            observations.
        KeyError: ``key_map`` names a feature the dataset lacks (the message lists the available
            features), or ``episodes`` names unknown episodes.
        ValueError: bad ``storage`` / ``missing_next`` values.

    Warns:
        UserWarning: next observations are shifted in and selected episodes have 1 frame.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.data import LeRobotWriter
        >>> ep = TensorDict({"observation": torch.randn(5, 3), "action": torch.rand(5, 2),
        ...                  ("next", "observation"): torch.randn(5, 3),
        ...                  ("next", "reward"): torch.zeros(5, 1)}, [5])
        >>> root = tempfile.mkdtemp() + "/ds"
        >>> with LeRobotWriter(root, ep[0], fps=10, task="demo") as w:
        ...     w.add_episode(ep)
        ...     w.add_episode(ep)
        >>> data = load_lerobot_dataset(root)
        >>> data.batch_size, data["episode"].tolist()[4:6], data["next", "done"][4].item()
        (torch.Size([10]), [0, 1], True)
        >>> torch.equal(data["observation"][:5], ep["observation"])
        True
    """
    if storage not in ("memory", "memmap"):
        raise ValueError(f"storage must be 'memory' or 'memmap', got {storage!r}.")
    if missing_next not in ("shift", "skip"):
        raise ValueError(f"missing_next must be 'shift' or 'skip', got {missing_next!r}.")
    plan = _plan_load(Path(root), key_map, static_keys, missing_next, episodes)
    parts = _file_transitions(plan, _VideoCache(plan.root, plan.info, video_backend), check_finite)
    if storage == "memory":
        chunks = list(parts)
        out = torch.cat(chunks) if len(chunks) > 1 else chunks[0]
        if device is not None:
            out = out.to(device)
    else:
        out = _fill_memmap(parts, plan.total, scratch_dir)
    assert out is not None and out.shape[0] == plan.total, (out.shape, plan.total)
    return out


@dataclass
class _LoadPlan:
    """What :func:`load_lerobot_dataset` reads, once the metadata are checked.

    ``episodes`` holds the selected episodes' rows of ``meta/episodes``, ``all_episodes`` every
    episode's (a data file's rows are checked against all of them); ``to_shift`` are the root
    keys whose next value is shifted in.
    """

    root: Path
    info: dict[str, Any]
    kmap: dict[str, NestedKey]
    to_shift: list[NestedKey]
    episodes: dict[str, np.ndarray]
    all_episodes: dict[str, np.ndarray]

    @property
    def features(self) -> dict[str, dict]:
        return self.info["features"]

    @property
    def drop_last(self) -> bool:
        return bool(self.to_shift)

    @property
    def total(self) -> int:
        lengths = self.episodes["length"].astype(np.int64)
        return int(lengths.sum() - (lengths.size if self.drop_last else 0))


def _plan_load(
    root: Path,
    key_map: Mapping[str, NestedKey] | None,
    static_keys: Sequence[NestedKey],
    missing_next: str,
    episodes: Sequence[int] | None,
) -> _LoadPlan:
    """Check the metadata and choose the features, next keys and episodes to load."""
    info = read_info(root)
    features: dict[str, dict] = info["features"]
    kmap = _resolve_key_map(key_map, features)
    if not kmap:
        raise LeRobotDatasetError(
            f"No feature of the default key map is in {root}; pass a key_map. Available "
            f"features: {sorted(f for f in features if f not in LEROBOT_DEFAULT_COLUMNS)}."
        )
    static = {k if isinstance(k, str) else tuple(k) for k in static_keys}
    mapped_keys = set(kmap.values())
    obs_keys = [
        k
        for f, k in kmap.items()
        if f.startswith("observation.") and isinstance(k, str) and ("next", k) not in mapped_keys
    ]
    to_shift = [k for k in obs_keys if k not in static] if missing_next == "shift" else []

    _check_parquet_footer(root / "meta" / "tasks.parquet")
    ep_meta, meta_files = _read_episodes(root, info)
    full_meta = ep_meta
    if episodes is not None:
        ep_meta = _select_episodes(ep_meta, episodes)
    lengths = ep_meta["length"].astype(np.int64)
    if lengths.size == 0 or int(lengths.sum()) == 0:
        raise LeRobotDatasetError(f"{root}: the dataset (or the selected episodes) is empty.")
    _check_video_ranges(
        root, info, ep_meta, meta_files, [f for f in kmap if features[f]["dtype"] == "video"]
    )
    if to_shift:
        _check_one_frame_episodes(root, ep_meta, meta_files, to_shift)
    return _LoadPlan(root, info, kmap, to_shift, ep_meta, full_meta)


def _select_episodes(
    ep_meta: dict[str, np.ndarray], episodes: Sequence[int]
) -> dict[str, np.ndarray]:
    """The rows of ``meta/episodes`` of the episodes ``episodes``; KeyError for unknown ones."""
    all_eps = ep_meta["episode_index"]
    wanted = np.asarray(sorted(set(int(e) for e in episodes)), dtype=np.int64)
    unknown = np.setdiff1d(wanted, all_eps)
    if unknown.size:
        raise KeyError(
            f"Episodes {unknown.tolist()} are not in the dataset (it has "
            f"{all_eps.size} episodes, indices {all_eps.min()}..{all_eps.max()})."
        )
    sel = np.isin(all_eps, wanted)
    return {c: v[sel] for c, v in ep_meta.items()}


def _check_one_frame_episodes(
    root: Path,
    ep_meta: dict[str, np.ndarray],
    meta_files: list[Path],
    to_shift: list[NestedKey],
) -> None:
    """Refuse a selection of one-frame episodes only; warn about (and so drop) some of them."""
    lengths = ep_meta["length"].astype(np.int64)
    single = np.flatnonzero(lengths < 2)
    if single.size == lengths.size:
        raise LeRobotDatasetError(
            f"{root}: every selected episode has 1 frame, so none has a transition once "
            f"the next observations of {to_shift} are shifted in (missing_next='shift'); "
            "pass missing_next='skip' or store next observations."
        )
    if single.size:
        where = sorted({str(meta_files[k]) for k in ep_meta["_file"][single]})
        warnings.warn(
            f"{', '.join(where)}: episodes {ep_meta['episode_index'][single].tolist()} have "
            f"1 frame, so no transition once the next observations of {to_shift} are "
            "shifted in (missing_next='shift'); they are left out, as every episode's last "
            "frame is.",
            stacklevel=4,  # the caller of load_lerobot_dataset (via _plan_load)
        )


def _file_transitions(
    plan: _LoadPlan, videos: _VideoCache, check_finite: bool
) -> Iterator[TensorDict]:
    """The selected transitions of each data file in turn (files without any are skipped)."""
    ep_meta, full_meta = plan.episodes, plan.all_episodes
    columns = [f for f, _ in plan.kmap.items() if plan.features[f]["dtype"] != "video"]
    columns += ["episode_index", "frame_index", "index"]
    file_ids = list(
        dict.fromkeys(zip(ep_meta["data/chunk_index"], ep_meta["data/file_index"], strict=True))
    )

    def in_file(meta: dict[str, np.ndarray], chunk: int, file: int) -> dict[str, np.ndarray]:
        mask = (meta["data/chunk_index"] == chunk) & (meta["data/file_index"] == file)
        return {c: v[mask] for c, v in meta.items()}

    for chunk_idx, file_idx in file_ids:
        path = plan.root / plan.info["data_path"].format(
            chunk_index=int(chunk_idx), file_index=int(file_idx)
        )
        td = _load_file(
            path,
            columns,
            plan.kmap,
            plan.features,
            in_file(ep_meta, chunk_idx, file_idx),
            in_file(full_meta, chunk_idx, file_idx),
            full_meta["episode_index"],
            videos,
            plan.root,
            check_finite=check_finite,
        )
        td = _complete_transitions(td, plan.to_shift, plan.drop_last)
        if td.shape[0] == 0:  # only one-frame episodes, all shifted away
            continue
        yield td


def _fill_memmap(
    parts: Iterable[TensorDict], total: int, scratch_dir: str | Path | None
) -> TensorDict | None:
    """Copy ``parts`` into memory-mapped tensors of ``total`` rows in ``scratch_dir``.

    The folder is created (a temporary one when ``None``) when the first part arrives.
    """
    out: TensorDict | None = None
    cursor = 0
    for td in parts:
        if out is None:
            if scratch_dir is None:
                scratch_dir = tempfile.mkdtemp(prefix="torchrl_goalplan_memmap_")
            scratch = Path(scratch_dir)
            if scratch.exists() and any(scratch.iterdir()):
                raise FileExistsError(f"scratch_dir {scratch} is not empty.")
            scratch.mkdir(parents=True, exist_ok=True)
            out = td[:1].expand(total).memmap_like(prefix=str(scratch))
        out[cursor : cursor + td.shape[0]] = td
        cursor += td.shape[0]
    return out


def _load_file(
    path: Path,
    columns: list[str],
    kmap: dict[str, NestedKey],
    features: dict[str, dict],
    file_eps: dict[str, np.ndarray],
    file_meta: dict[str, np.ndarray],
    all_episodes: np.ndarray,
    videos: _VideoCache,
    root: Path,
    *,
    check_finite: bool,
) -> TensorDict:
    """Read the selected episodes ``file_eps`` of one parquet data file into a TensorDict [n].

    ``file_meta`` is every episode that ``meta/episodes`` places in this file, ``all_episodes``
    every episode index of the dataset: the whole file's rows are checked against them.
    """
    table = _read_parquet(path)
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise LeRobotDatasetError(f"{path} lacks the columns {missing} declared in info.json.")
    table = table.select(columns)
    index_cols = {}
    for col in ("episode_index", "frame_index"):
        column = table.column(col)
        if column.null_count:
            raise LeRobotDatasetError(f"{path}: column {col!r} has {column.null_count} nulls.")
        index_cols[col] = column.to_numpy().astype(np.int64)
    _check_rows(
        path, index_cols["episode_index"], index_cols["frame_index"], file_meta, all_episodes
    )
    # rows checked: each episode is one run in frame order, so a stable sort by episode suffices
    rows = np.flatnonzero(np.isin(index_cols["episode_index"], file_eps["episode_index"]))
    rows = rows[np.argsort(index_cols["episode_index"][rows], kind="stable")]
    table = table.take(rows)
    n = table.num_rows
    expected = int(file_eps["length"].sum())
    if n != expected:  # guaranteed by _check_rows
        raise LeRobotDatasetError(
            f"{path} has {n} frames for episodes {file_eps['episode_index'].tolist()}, the "
            f"metadata says {expected}."
        )
    episode = torch.from_numpy(index_cols["episode_index"][rows])
    step = torch.from_numpy(index_cols["frame_index"][rows])

    def where(i: int) -> str:
        return f"row {rows[i]} (episode {int(episode[i])}, frame {int(step[i])})"

    td = TensorDict({"episode": episode, "step": step}, batch_size=[n])
    for feature, key in kmap.items():
        ft = features[feature]
        if ft["dtype"] == "video":
            value = torch.cat(
                [
                    videos.frames(feature, {c: v[i] for c, v in file_eps.items()}, int(length))
                    for i, length in enumerate(file_eps["length"])
                ]
            )
            h, w, c = _hwc_shape(ft)
            if tuple(value.shape[1:]) != (h, w, c):
                raise LeRobotDatasetError(
                    f"{root}: video feature {feature!r} decodes to {list(value.shape[1:])} (HWC), "
                    f"info.json says {[h, w, c]}."
                )
        elif ft["dtype"] == "image":
            value = _decode_images(table.column(feature), n, ft, feature, root, path, where)
        elif ft["dtype"] == "string":
            raise LeRobotDatasetError(f"Feature {feature!r} holds strings; drop it from key_map.")
        else:
            value = torch.from_numpy(
                _column_to_numpy(table.column(feature), n, ft, feature, path, where)
            )
            if check_finite and value.is_floating_point() and not bool(torch.isfinite(value).all()):
                bad = (~torch.isfinite(value.reshape(n, -1))).any(-1).nonzero()[0].item()
                raise LeRobotDatasetError(
                    f"{path}: feature {feature!r} has NaN/inf values (first at {where(bad)})."
                )
        if key in DONE_KEYS:
            value = _as_bool_col(value)
        td.set(key, value)
    return td


def _complete_transitions(td: TensorDict, to_shift: list[NestedKey], drop_last: bool) -> TensorDict:
    """Fill in done flags and shifted next observations for whole episodes in ``td``."""
    episode = td.get("episode")
    n = episode.shape[0]
    is_last = torch.ones(n, dtype=torch.bool)
    is_last[:-1] = episode[1:] != episode[:-1]
    nxt = ("next",)
    if ("next", "done") not in td.keys(True):
        td.set(nxt + ("done",), is_last.unsqueeze(-1).clone())
    if ("next", "terminated") not in td.keys(True):
        td.set(nxt + ("terminated",), torch.zeros(n, 1, dtype=torch.bool))
    if ("next", "truncated") not in td.keys(True):
        td.set(nxt + ("truncated",), td.get(nxt + ("done",)) & ~td.get(nxt + ("terminated",)))
    if not drop_last:
        return td
    keep = ~is_last
    new_last = torch.zeros(n, dtype=torch.bool)
    new_last[:-1] = is_last[1:]
    new_last &= keep
    for key in to_shift:
        value = td.get(key)
        shifted = torch.empty_like(value)
        shifted[:-1] = value[1:]
        shifted[-1] = value[-1]
        td.set(("next", key), shifted)
    td = td[keep]
    new_last = new_last[keep].unsqueeze(-1)
    td.set(("next", "truncated"), td.get(("next", "truncated")) | new_last)
    td.set(("next", "done"), td.get(("next", "done")) | new_last)
    return td
