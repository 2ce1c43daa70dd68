"""LeRobot v3.0 metadata and file checks: ``info.json``, the sidecar, ``meta/episodes``, rows.

Everything here reads whole columns at once and refuses a dataset with a
:class:`~torchrl_goalplan.data.LeRobotDatasetError` whose message starts with the offending
file's path.

Example:
    >>> import tempfile
    >>> try:
    ...     read_info(tempfile.mkdtemp())
    ... except LeRobotDatasetError as err:
    ...     print(str(err).endswith("meta/info.json is missing."))
    True
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from torchrl_goalplan.data.lerobot.schema import SIDECAR_PATH, LeRobotDatasetError

__all__ = ["read_info", "read_sidecar"]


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
