"""Load a LeRobot v3.0 dataset into one flat TensorDict of transitions (TorchRL layout).

The parquet files are read column by column with :mod:`pyarrow` (no per-frame
``LeRobotDataset.__getitem__``), PNG frames are decoded with :mod:`torchvision` and video
features with PyAV, all into uint8 ``(H, W, C)`` tensors, TorchRL's ``"pixels"`` layout.
"""

from __future__ import annotations

import json
import math
import tempfile
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_goalplan import compat
from torchrl_goalplan.data.lerobot_schema import (
    DEFAULT_KEY_MAP,
    DONE_KEYS,
    LEROBOT_DEFAULT_COLUMNS,
    SIDECAR_PATH,
    LeRobotDatasetError,
    normalize_key_map,
)

__all__ = ["load_lerobot_dataset", "make_replay_buffer", "read_sidecar", "read_info"]

_IMAGE_DTYPES = ("image", "video")


# --------------------------------------------------------------------------- metadata


def read_info(root: str | Path) -> dict[str, Any]:
    """Read and check ``meta/info.json`` of a LeRobot v3.x dataset.

    Args:
        root: dataset root.

    Returns:
        The parsed ``info`` dict.

    Raises:
        FileNotFoundError: if ``root`` does not exist.
        LeRobotDatasetError: if ``root`` is not a LeRobot dataset, ``info.json`` is malformed or
            its codebase version is not 3.x.
    """
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"Dataset root {root} does not exist.")
    if not root.is_dir():
        raise LeRobotDatasetError(f"Dataset root {root} is not a directory.")
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise LeRobotDatasetError(f"{root} is not a LeRobot dataset: {path} is missing.")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise LeRobotDatasetError(f"{path} is not valid JSON ({err}).") from err
    if not isinstance(info, dict):
        raise LeRobotDatasetError(f"{path} does not hold a JSON object.")
    missing = [k for k in ("codebase_version", "fps", "features", "data_path") if k not in info]
    if missing:
        raise LeRobotDatasetError(f"{path} lacks the fields {missing}.")
    version = str(info["codebase_version"])
    if not version.startswith("v3"):
        raise LeRobotDatasetError(
            f"{root} is a LeRobot {version} dataset; only v3.x is supported (convert it with "
            "lerobot's convert_dataset_v21_to_v30)."
        )
    if not isinstance(info["features"], dict):
        raise LeRobotDatasetError(f"{path}: 'features' is not an object.")
    for name, ft in info["features"].items():
        if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
            raise LeRobotDatasetError(f"{path}: feature {name!r} lacks 'dtype' or 'shape'.")
    return info


def read_sidecar(root: str | Path) -> dict[str, Any] | None:
    """Return our ``meta/torchrl_goalplan.json`` (env, policy, seed, ...) or ``None``.

    Args:
        root: dataset root.

    Returns:
        The parsed sidecar, or ``None`` for datasets written by other tools.

    Raises:
        LeRobotDatasetError: if the file exists but is not valid JSON.
    """
    path = Path(root) / SIDECAR_PATH
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise LeRobotDatasetError(f"{path} is not valid JSON ({err}).") from err


def _read_parquet(path: Path, columns: Sequence[str] | None = None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise LeRobotDatasetError(f"{path} is missing (the dataset is incomplete).")
    try:
        return pq.read_table(path, columns=list(columns) if columns is not None else None)
    except (pa.ArrowException, OSError, ValueError) as err:
        raise LeRobotDatasetError(
            f"{path} is truncated or not a parquet file ({err}). A LeRobot file is complete "
            "only once LeRobotDataset.finalize() has written its parquet footer."
        ) from err


def _check_parquet_footer(path: Path) -> None:
    """Check that ``path`` is a complete parquet file, reading only its footer."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise LeRobotDatasetError(f"{path} is missing (the dataset is incomplete).")
    try:
        pq.read_metadata(path)
    except (pa.ArrowException, OSError, ValueError) as err:
        raise LeRobotDatasetError(
            f"{path} is truncated or not a parquet file ({err}). A LeRobot file is complete "
            "only once LeRobotDataset.finalize() has written its parquet footer."
        ) from err


def _first_duplicate(values: np.ndarray) -> tuple[int, int] | None:
    """Positions ``(i, j)``, ``i < j``, of the first value of ``values`` that appears twice."""
    order = np.argsort(values, kind="stable")
    same = np.flatnonzero(values[order][1:] == values[order][:-1])
    if not same.size:
        return None
    pair = order[same]
    k = int(np.argmin(order[same + 1]))  # the duplicate whose second occurrence comes first
    return int(pair[k]), int(order[same[k] + 1])


_EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index")


def _read_episodes(root: Path, info: dict[str, Any]) -> tuple[dict[str, np.ndarray], list[Path]]:
    """Read and check ``meta/episodes``: one row per episode, sorted by episode index.

    Besides the metadata columns, ``"_file"`` (index into the returned file list) and
    ``"_row"`` (row in that file) say where each episode's row came from.
    """
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    expected_eps = info.get("total_episodes")
    if not files:
        if isinstance(expected_eps, int) and expected_eps > 0:
            raise LeRobotDatasetError(
                f"{root / 'meta' / 'episodes'} holds no parquet file, but {root / 'meta'}"
                f"/info.json says the dataset has {expected_eps} episodes (the dataset is "
                "incomplete)."
            )
        raise LeRobotDatasetError(
            f"{root} has no episodes (no meta/episodes/*/*.parquet): the dataset is empty or "
            "was not finalized."
        )
    import pyarrow as pa

    tables = [_read_parquet(f) for f in files]
    for f, t in zip(files, tables, strict=True):
        lacking = [c for c in _EPISODE_COLUMNS if c not in t.column_names]
        if lacking:
            raise LeRobotDatasetError(f"{f} lacks the episode metadata columns {lacking}.")
    names = set(tables[0].column_names)
    for t in tables[1:]:
        names &= set(t.column_names)
    wanted = [
        c
        for c in tables[0].column_names
        if c in names and (c in _EPISODE_COLUMNS or c.startswith(("data/", "videos/")))
    ]
    table = pa.concat_tables([t.select(wanted) for t in tables])
    for c in wanted:
        if table.column(c).null_count:
            raise LeRobotDatasetError(f"{root / 'meta' / 'episodes'}: column {c!r} has nulls.")
    out = {c: table.column(c).to_numpy() for c in wanted}
    out["_file"] = np.concatenate([np.full(t.num_rows, k) for k, t in enumerate(tables)])
    out["_row"] = np.concatenate([np.arange(t.num_rows) for t in tables])
    episode = out["episode_index"]
    dup = _first_duplicate(episode)
    if dup is not None:
        (fa, ra), (fb, rb) = ((files[out["_file"][i]], out["_row"][i]) for i in dup)
        where = f"rows {ra} and {rb}" if fa == fb else f"row {ra}, and row {rb} of {fb}"
        raise LeRobotDatasetError(f"{fa}: episode index {episode[dup[0]]} appears twice ({where}).")
    lengths = out["length"]
    empty = np.flatnonzero(lengths <= 0)
    if empty.size:
        i = int(empty[0])
        raise LeRobotDatasetError(
            f"{files[out['_file'][i]]}: episode {episode[i]} has {lengths[i]} frames (row "
            f"{out['_row'][i]}); LeRobot never writes an empty episode."
        )
    info_path = root / "meta" / "info.json"
    for key, value, what in (
        ("total_episodes", episode.size, "episodes"),
        ("total_frames", int(lengths.sum()), "frames"),
    ):
        declared = info.get(key)
        if isinstance(declared, int) and declared != value:
            raise LeRobotDatasetError(
                f"{root / 'meta' / 'episodes'} lists {value} {what}, but {info_path} says "
                f"{key} = {declared} (a metadata file is missing or stale: the dataset is "
                "incomplete)."
            )
    order = np.argsort(episode, kind="stable")
    return {c: v[order] for c, v in out.items()}, files


def _check_video_ranges(
    root: Path,
    info: dict[str, Any],
    ep_meta: dict[str, np.ndarray],
    meta_files: list[Path],
    video_features: Sequence[str],
) -> None:
    """Refuse an episode whose video range in ``meta/episodes`` is shorter than the episode."""
    fps = float(info["fps"])
    lengths = ep_meta["length"]
    for key in video_features:
        cols = [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
        missing = [c for c in cols if c not in ep_meta]
        if missing:
            raise LeRobotDatasetError(
                f"{root / 'meta' / 'episodes'}: video feature {key!r} lacks the columns {missing}."
            )
        to_col = f"videos/{key}/to_timestamp"
        if to_col not in ep_meta:
            continue
        span = (ep_meta[to_col] - ep_meta[cols[2]]) * fps
        short = np.flatnonzero(span < lengths - 0.5)
        if not short.size:
            continue
        i = int(short[0])
        path = root / info["video_path"].format(
            video_key=key,
            chunk_index=int(ep_meta[cols[0]][i]),
            file_index=int(ep_meta[cols[1]][i]),
        )
        raise LeRobotDatasetError(
            f"{path} holds {max(round(float(span[i])), 0)} frames for episode "
            f"{ep_meta['episode_index'][i]} but the episode has {lengths[i]} "
            f"({meta_files[ep_meta['_file'][i]]} gives {key!r} the range "
            f"{float(ep_meta[cols[2]][i]):g} s to {float(ep_meta[to_col][i]):g} s at "
            f"{fps:g} fps)."
        )


def _check_rows(
    path: Path,
    episode: np.ndarray,
    frame: np.ndarray,
    file_meta: dict[str, np.ndarray],
    all_episodes: np.ndarray,
) -> None:
    """Check a data file's ``episode_index`` / ``frame_index`` columns (in file order).

    Every episode must be one contiguous run of rows with ``frame_index`` 0, 1, ..., as many
    rows as ``meta/episodes`` says, in the file that ``meta/episodes`` names.
    """
    n = episode.size
    idx = np.arange(n)
    new_episode = np.ones(n, dtype=bool)
    new_episode[1:] = episode[1:] != episode[:-1]
    run_first = np.maximum.accumulate(np.where(new_episode, idx, 0)) if n else idx
    # frame_index back to 0 inside a run that started at 0: the same index written again
    restart = ~new_episode & (frame == 0) & (frame[run_first] == 0)
    starts = np.flatnonzero(new_episode | restart)
    ends = np.append(starts[1:], n)
    run_episode = episode[starts]
    unknown = np.flatnonzero(~np.isin(run_episode, all_episodes))
    if unknown.size:
        k = int(unknown[0])
        raise LeRobotDatasetError(
            f"{path}: rows {starts[k]}-{ends[k] - 1} hold episode {run_episode[k]}, which "
            "meta/episodes does not list."
        )
    dup = _first_duplicate(run_episode)
    if dup is not None:
        a, b = dup
        raise LeRobotDatasetError(
            f"{path}: episode index {run_episode[a]} appears twice (rows {starts[a]}-"
            f"{ends[a] - 1} and {starts[b]}-{ends[b] - 1})."
        )
    elsewhere = np.flatnonzero(~np.isin(run_episode, file_meta["episode_index"]))
    if elsewhere.size:
        k = int(elsewhere[0])
        raise LeRobotDatasetError(
            f"{path}: rows {starts[k]}-{ends[k] - 1} hold episode {run_episode[k]}, which "
            "meta/episodes places in another data file."
        )
    expected = idx - np.repeat(starts, ends - starts)
    bad = np.flatnonzero(frame != expected)
    if bad.size:
        i = int(bad[0])
        if new_episode[i]:
            what = f"starts at {frame[i]} (row {i}) instead of 0"
        else:
            what = f"jumps from {frame[i - 1]} to {frame[i]} at row {i}"
        raise LeRobotDatasetError(
            f"{path}: frame_index of episode {episode[i]} {what}: frames missing or out of order."
        )
    meta_episode, meta_length = file_meta["episode_index"], file_meta["length"]
    sorter = np.argsort(run_episode, kind="stable")
    pos = np.minimum(np.searchsorted(run_episode, meta_episode, sorter=sorter), starts.size - 1)
    found = (
        run_episode[sorter[pos]] == meta_episode
        if starts.size
        else np.zeros(meta_episode.size, dtype=bool)
    )
    absent = np.flatnonzero(~found)
    if absent.size:
        k = int(absent[0])
        raise LeRobotDatasetError(
            f"{path} has no rows of episode {meta_episode[k]} (meta/episodes says it has "
            f"{meta_length[k]} frames there)."
        )
    counts = (ends - starts)[sorter[pos]]
    wrong = np.flatnonzero(counts != meta_length)
    if wrong.size:
        k = int(wrong[0])
        raise LeRobotDatasetError(
            f"{path} holds {counts[k]} frames of episode {meta_episode[k]}, meta/episodes "
            f"says {meta_length[k]}."
        )


# --------------------------------------------------------------------------- columns


def _column_to_numpy(
    column, n: int, ft: dict, name: str, path: Path, where: Callable[[int], str]
) -> np.ndarray:
    """One numeric feature column as an ``(n, *shape)`` array, its shape and dtype checked.

    Lists are unnested level by level; every list of a level must have the same length (a
    ragged column would otherwise shift values between frames), the dims must have as many
    values as ``info.json``'s shape, and the values must have its dtype.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    shape = [int(s) for s in ft["shape"]]
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if isinstance(arr.type, pa.ExtensionType):  # e.g. Hugging Face's Array2D
        arr = arr.storage
    dims: list[int] = []
    while True:
        if arr.null_count:
            first = int(np.flatnonzero(~arr.is_valid().to_numpy(zero_copy_only=False))[0])
            at = where(first) if not dims else f"value {first}"
            raise LeRobotDatasetError(
                f"{path}: feature {name!r} has {arr.null_count} missing values (first at {at})."
            )
        if pa.types.is_fixed_size_list(arr.type):
            dims.append(arr.type.list_size)
        elif pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
            lens = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
            usual = np.bincount(lens).argmax() if lens.size else 0
            odd = np.flatnonzero(lens != usual)
            if odd.size:
                at = where(int(odd[0])) if not dims else f"list {int(odd[0])}"
                raise LeRobotDatasetError(
                    f"{path}: feature {name!r} has lists of {lens.min()} to {lens.max()} values "
                    f"(the first odd one: {at}), info.json says shape {shape}."
                )
            dims.append(int(lens[0]) if lens.size else 0)
        else:
            break
        arr = arr.flatten()
    if math.prod(dims) != math.prod(shape) or (len(dims) == len(shape) and dims != shape):
        raise LeRobotDatasetError(
            f"{path}: feature {name!r} has shape {dims}"
            f"{'' if dims else ' (one value per frame)'}, info.json says {shape}."
        )
    try:
        declared = np.dtype(ft["dtype"])
    except TypeError:
        declared = None
    try:
        stored = np.dtype(arr.type.to_pandas_dtype())
    except (NotImplementedError, TypeError):
        stored = None
    if declared is not None and stored != declared:
        raise LeRobotDatasetError(
            f"{path}: feature {name!r} is {stored if stored is not None else arr.type}, "
            f"info.json says {ft['dtype']}."
        )
    values = arr.to_numpy(zero_copy_only=False)
    if not values.flags.writeable:
        values = values.copy()
    return values.reshape(n, *shape)


def _hwc_shape(ft: dict) -> tuple[int, int, int]:
    shape = tuple(int(s) for s in ft["shape"])
    names = ft.get("names") or []
    if len(shape) != 3:
        raise LeRobotDatasetError(f"An image feature has shape {list(shape)}; expected 3 dims.")
    if list(names)[:1] == ["channels"] or (shape[0] in (1, 3, 4) and shape[-1] not in (1, 3, 4)):
        return shape[1], shape[2], shape[0]
    return shape


def _decode_images(
    column, n: int, ft: dict, name: str, root: Path, path: Path, where: Callable[[int], str]
) -> torch.Tensor:
    from torchvision.io import ImageReadMode, decode_image

    h, w, c = _hwc_shape(ft)
    mode = {1: ImageReadMode.GRAY, 3: ImageReadMode.RGB}.get(c, ImageReadMode.UNCHANGED)
    arr = column.combine_chunks()
    blobs = arr.field("bytes").to_pylist()
    paths = arr.field("path").to_pylist() if arr.type.get_field_index("path") >= 0 else [None] * n
    out = torch.empty((n, h, w, c), dtype=torch.uint8)
    for i, (blob, rel) in enumerate(zip(blobs, paths, strict=True)):
        if blob is None:
            if not rel:
                raise LeRobotDatasetError(
                    f"{path}: image feature {name!r} has no data at {where(i)}."
                )
            p = Path(rel) if Path(rel).is_absolute() else root / rel
            if not p.is_file():
                raise LeRobotDatasetError(
                    f"{p} is missing (image feature {name!r}, {where(i)} of {path})."
                )
            blob = p.read_bytes()
        try:
            img = decode_image(torch.frombuffer(bytearray(blob), dtype=torch.uint8), mode=mode)
        except RuntimeError as err:
            raise LeRobotDatasetError(
                f"{path}: image feature {name!r} at {where(i)} is not a decodable image ({err})."
            ) from err
        img = img.permute(1, 2, 0)
        if tuple(img.shape) != (h, w, c):
            raise LeRobotDatasetError(
                f"{path}: image feature {name!r} at {where(i)} has shape "
                f"{list(img.shape)} (HWC), info.json says {[h, w, c]}."
            )
        out[i] = img
    return out


class _VideoCache:
    """Decode whole mp4 files once (PyAV) and hand out episodes' frames, uint8 HWC.

    Frames are matched to an episode by their timestamps (as LeRobot does): the frames of
    episode ``e`` are those at ``from_timestamp + k / fps``, ``k < length``, within half a
    frame. A file that lacks some of them is refused, wherever the frames are missing.
    """

    def __init__(self, root: Path, info: dict, backend: str) -> None:
        self.root = root
        self.info = info
        self.fps = float(info["fps"])
        self.backend = backend
        self._cache: dict[str, tuple[Path, torch.Tensor, np.ndarray]] = {}

    def _decode_file(self, path: Path) -> tuple[torch.Tensor, np.ndarray]:
        import av

        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                frames = [
                    (
                        frame.time if frame.time is not None else i / self.fps,
                        frame.to_ndarray(format="rgb24"),
                    )
                    for i, frame in enumerate(container.decode(stream))
                ]
        except (av.error.FFmpegError, IndexError, OSError) as err:
            raise LeRobotDatasetError(f"{path} is not a decodable video ({err}).") from err
        if not frames:
            raise LeRobotDatasetError(f"{path} holds no video frames.")
        frames.sort(key=lambda x: x[0])
        times = np.array([t for t, _ in frames], dtype=np.float64)
        return torch.from_numpy(np.stack([f for _, f in frames])), times

    def frames(self, key: str, episode: dict[str, Any], length: int) -> torch.Tensor:
        chunk = int(episode[f"videos/{key}/chunk_index"])
        file = int(episode[f"videos/{key}/file_index"])
        path = self.root / self.info["video_path"].format(
            video_key=key, chunk_index=chunk, file_index=file
        )
        if not path.is_file():
            raise LeRobotDatasetError(
                f"{path} is missing (the dataset is incomplete): video feature {key!r} of "
                f"episode {episode['episode_index']}."
            )
        from_ts = float(episode[f"videos/{key}/from_timestamp"])
        if self.backend != "pyav":
            from lerobot.datasets.video_utils import decode_video_frames  # same API in 0.4-0.7

            ts = [from_ts + k / self.fps for k in range(length)]
            out = decode_video_frames(path, ts, 1e-4, self.backend)
            return (out * 255).round().to(torch.uint8).permute(0, 2, 3, 1)
        cached = self._cache.get(key)
        if cached is None or cached[0] != path:
            self._cache[key] = cached = (path, *self._decode_file(path))
        _, video, times = cached
        wanted = from_ts + np.arange(length) / self.fps
        tol = 0.5 / self.fps
        idx = np.searchsorted(times, wanted - tol)
        near = np.minimum(idx, times.size - 1)
        found = (idx < times.size) & (np.abs(times[near] - wanted) <= tol)
        if not found.all():
            raise LeRobotDatasetError(
                f"{path} holds {int(found.sum())} frames for episode "
                f"{episode['episode_index']} but the episode has {length} (video feature "
                f"{key!r}: frames from {from_ts:g} s at {self.fps:g} fps; its last frame is "
                f"at {times[-1]:g} s)."
            )
        return video[torch.from_numpy(near)]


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

    A LeRobot v3.0 dataset on disk (what this function reads)::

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

    Rules for features a dataset does not have (e.g. one written with lerobot's API by another
    tool):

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

    The dataset is checked before anything is returned, cheaply (whole columns at once): the
    metadata (no empty or repeated episode, totals as ``info.json`` says, ``meta/tasks.parquet``
    present and complete), every data file read (each episode one run of rows with
    ``frame_index`` 0, 1, ... in file order, as many rows as ``meta/episodes`` says, no rows of
    unknown episodes), every loaded feature's shape and dtype against ``info.json``, and each
    video episode's frames (matched by timestamp, as LeRobot does, and its range in
    ``meta/episodes``). The dataset folder is only read, whether the load succeeds or not.
    docs/datasets.md lists the refusals and their messages.

    Why this loader and not TorchRL's (0.14+): ``lerobot_columns_to_tensordict`` maps columns
    that are already decoded to keys, the one-line ``td.set`` step here; the work of this
    function (episode order across files, shape and NaN checks, PNG and video decoding, the
    next-step completion above) is not in it, and ``LeRobotExperienceReplay`` reads from the hub
    or a memmap it converted itself. Videos are decoded eagerly, once: TorchRL's lazy
    ``VideoClipRef`` + ``DecodeVideoTransform`` (torchcodec, which also needs the system FFmpeg
    libraries) was measured by ``benchmarks/bench_video_loading.py`` on 40 episodes x 50 frames of
    64x64 AV1 (AMD EPYC, 1 thread, torchrl 0.15): eager load 0.32 s and 23 MiB of pixels, then
    4-6 ms per uniform batch of 256 and 8-12 ms per batch of 8 slices of 32; lazy holds 31 KiB
    but takes 41-60 ms and 52-60 ms for the same batches. Lazy decoding pays only when the
    decoded frames fit neither in memory nor on disk (``storage="memmap"``).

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
        LeRobotDatasetError: (a :class:`ValueError`) the dataset is not one this function can
            load faithfully. The message starts with the offending file's path and says what is
            wrong: not a LeRobot v3 dataset or a malformed ``info.json``; a missing file
            (``meta/tasks.parquet``, ``meta/episodes/*``, a data or video file); a truncated or
            corrupt parquet, PNG or video file; an episode with 0 frames or whose index appears
            twice (in ``meta/episodes`` or in a data file); totals that disagree with
            ``info.json``; a ``frame_index`` that does not run 0, 1, ... in file order (frames
            missing or out of order); an episode with more or fewer rows than
            ``meta/episodes`` says, or rows of an episode it does not list; a feature whose
            shape (ragged lists included) or dtype differs from ``info.json``; a video holding
            fewer frames for an episode than the episode has; NaN/inf values
            (``check_finite``); an empty selection; one-frame episodes only, with shifted next
            observations.
        KeyError: ``key_map`` names a feature the dataset lacks (the message lists the available
            features), or ``episodes`` names unknown episodes.
        ValueError: bad ``storage`` / ``missing_next`` values.

    Warns:
        UserWarning: when next observations are shifted in and some selected episodes have
            one frame (left out, see above).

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
    root = Path(root)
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
    drop_last = bool(to_shift)

    _check_parquet_footer(root / "meta" / "tasks.parquet")
    ep_meta, meta_files = _read_episodes(root, info)
    full_meta = ep_meta
    all_eps = ep_meta["episode_index"]
    if episodes is not None:
        wanted = np.asarray(sorted(set(int(e) for e in episodes)), dtype=np.int64)
        unknown = np.setdiff1d(wanted, all_eps)
        if unknown.size:
            raise KeyError(
                f"Episodes {unknown.tolist()} are not in the dataset (it has "
                f"{all_eps.size} episodes, indices {all_eps.min()}..{all_eps.max()})."
            )
        sel = np.isin(all_eps, wanted)
        ep_meta = {c: v[sel] for c, v in ep_meta.items()}
    lengths = ep_meta["length"].astype(np.int64)
    if lengths.size == 0 or int(lengths.sum()) == 0:
        raise LeRobotDatasetError(f"{root}: the dataset (or the selected episodes) is empty.")
    _check_video_ranges(
        root, info, ep_meta, meta_files, [f for f in kmap if features[f]["dtype"] == "video"]
    )
    if drop_last:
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
                stacklevel=2,
            )
    total = int(lengths.sum() - (lengths.size if drop_last else 0))

    videos = _VideoCache(root, info, video_backend)
    columns = [f for f, _ in kmap.items() if features[f]["dtype"] != "video"]
    columns += ["episode_index", "frame_index", "index"]

    out: TensorDict | None = None
    chunks: list[TensorDict] = []
    cursor = 0
    file_ids = list(
        dict.fromkeys(zip(ep_meta["data/chunk_index"], ep_meta["data/file_index"], strict=True))
    )

    def in_file(meta: dict[str, np.ndarray], chunk: int, file: int) -> dict[str, np.ndarray]:
        mask = (meta["data/chunk_index"] == chunk) & (meta["data/file_index"] == file)
        return {c: v[mask] for c, v in meta.items()}

    for chunk_idx, file_idx in file_ids:
        path = root / info["data_path"].format(chunk_index=int(chunk_idx), file_index=int(file_idx))
        td = _load_file(
            path,
            columns,
            kmap,
            features,
            in_file(ep_meta, chunk_idx, file_idx),
            in_file(full_meta, chunk_idx, file_idx),
            all_eps,
            videos,
            root,
            check_finite=check_finite,
        )
        td = _complete_transitions(td, to_shift, drop_last)
        if td.shape[0] == 0:  # only one-frame episodes, all shifted away
            continue
        if storage == "memory":
            chunks.append(td)
            continue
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
    if storage == "memory":
        out = torch.cat(chunks) if len(chunks) > 1 else chunks[0]
        if device is not None:
            out = out.to(device)
    assert out is not None and out.shape[0] == total, (out.shape, total)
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


# --------------------------------------------------------------------------- replay buffer


def _check_episode_lengths(data: TensorDictBase, slice_len: int) -> None:
    """Raise when no episode can hold a slice; warn about the episodes that will be skipped."""
    episode = data.get("episode", None)
    if episode is None:
        raise KeyError(
            "Sequence sampling needs the 'episode' key (episode index per transition); keys are "
            f"{sorted(map(str, data.keys(True, True)))}."
        )
    _, lengths = torch.unique_consecutive(episode.reshape(-1), return_counts=True)
    short = lengths < slice_len
    if bool(short.all()):
        raise ValueError(
            f"Every episode is shorter than slice_len={slice_len} (longest: "
            f"{int(lengths.max())} transitions): no slice can be sampled. Use a shorter "
            "slice_len or strict_length=False (padded slices)."
        )
    if bool(short.any()):
        warnings.warn(
            f"{int(short.sum())} of {lengths.numel()} episodes are shorter than "
            f"slice_len={slice_len} and will never be sampled (strict_length=True).",
            stacklevel=3,
        )


def make_replay_buffer(
    data: TensorDictBase,
    *,
    batch_size: int,
    sampler: Any = None,
    slice_len: int | None = None,
    num_slices: int | None = None,
    strict_length: bool = True,
    prioritized: bool = False,
    alpha: float = 0.6,
    beta: float = 0.4,
    transform: Any = None,
    prefetch: int | None = None,
):
    """Wrap a loaded dataset in a :class:`~torchrl.data.TensorDictReplayBuffer`, without copying.

    The data become the buffer's :class:`~torchrl.data.TensorStorage` as they are (regular or
    memory-mapped tensors), already full. Transitions are sampled uniformly unless ``sampler``
    is given or ``slice_len`` / ``num_slices`` ask for a
    :class:`~torchrl.data.SliceSampler` over ``"episode"`` (sub-trajectories of consecutive steps,
    for sequence models such as TAP). ``prioritized=True`` gives TorchRL's
    :class:`~torchrl.data.PrioritizedSampler` (or :class:`~torchrl.data.PrioritizedSliceSampler`
    with slices); update priorities with ``rb.update_priority(batch["index"], priority)``.

    Args:
        data: a TensorDict of batch size ``[N]`` (e.g. from :func:`load_lerobot_dataset`).

    Keyword Args:
        batch_size: transitions per sample.
        sampler: any TorchRL sampler; overrides ``slice_len`` / ``num_slices``. For a
            prioritized one, TorchRL's C++ extension is checked first (see
            :func:`torchrl_goalplan.compat.check_prioritized_sampling`).
        slice_len: length of the slices of a :class:`~torchrl.data.SliceSampler`.
        num_slices: number of slices per batch (alternative to ``slice_len``).
        strict_length: passed to :class:`~torchrl.data.SliceSampler`.
        prioritized: sample in proportion to priorities (Schaul et al., 2016).
        alpha: priority exponent of the prioritized sampler.
        beta: importance-sampling exponent of the prioritized sampler.
        transform: optional replay-buffer transform.
        prefetch: number of batches to prefetch in background threads.

    Returns:
        The replay buffer.

    Raises:
        ValueError: if ``data`` is not flat, or (with ``strict_length``) every episode is
            shorter than ``slice_len``; a warning names how many episodes are too short.
        PrioritizedSamplingUnavailableError: if prioritized sampling is asked for and TorchRL's
            C++ extension does not load with the installed torch.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> data = TensorDict({"observation": torch.randn(20, 3),
        ...                    "episode": torch.arange(20) // 10}, [20])
        >>> rb = make_replay_buffer(data, batch_size=8)
        >>> len(rb), rb.sample().shape
        (20, torch.Size([8]))
        >>> rb = make_replay_buffer(data, batch_size=8, slice_len=4)
        >>> rb.sample()["episode"].view(2, 4).unique(dim=1).shape[1]
        1
    """
    from torchrl.data import (
        PrioritizedSampler,
        PrioritizedSliceSampler,
        RandomSampler,
        SliceSampler,
        TensorDictReplayBuffer,
        TensorStorage,
    )

    if data.batch_dims != 1:
        raise ValueError(f"Expected a flat dataset of batch size [N], got {list(data.batch_size)}.")
    if prioritized and sampler is not None:
        raise ValueError("Pass either `sampler` or `prioritized=True`, not both.")
    if prioritized or compat.is_prioritized_sampler(sampler):
        compat.check_prioritized_sampling()
    if sampler is None:
        if slice_len is not None and strict_length:
            _check_episode_lengths(data, slice_len)
        if slice_len is not None or num_slices is not None:
            slices = dict(
                slice_len=slice_len,
                num_slices=num_slices,
                traj_key="episode",
                strict_length=strict_length,
            )
            if prioritized:
                sampler = PrioritizedSliceSampler(data.shape[0], alpha, beta, **slices)
            else:
                sampler = SliceSampler(**slices)
        elif prioritized:
            sampler = PrioritizedSampler(data.shape[0], alpha, beta)
        else:
            sampler = RandomSampler()
    storage = TensorStorage(data, device="auto")
    return TensorDictReplayBuffer(
        storage=storage,
        sampler=sampler,
        batch_size=batch_size,
        transform=transform,
        prefetch=prefetch,
    )
