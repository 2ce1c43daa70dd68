"""Bad datasets, tried systematically (issue #29).

Each test writes a small valid dataset with the package's writer (once per module), copies it,
breaks the copy in exactly one way, and checks that :func:`load_lerobot_dataset` refuses it with
a :class:`LeRobotDatasetError` whose message names the offending file and what is wrong, and that
the load wrote, created or deleted nothing in the dataset folder.
"""

import json
import re
import shutil
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from torchrl_goalplan.data import DEFAULT_KEY_MAP, LeRobotDatasetError, load_lerobot_dataset

sys.path.insert(0, str(Path(__file__).parent))
from test_lerobot_io import _tiny_episode, _write  # noqa: E402

DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
INFO = "meta/info.json"
TASKS = "meta/tasks.parquet"
VIDEO = "videos/observation.image/chunk-000/file-000.mp4"
FPS = 10  # _write's
STEPS = 4  # frames per episode of the module datasets (3 episodes, rows 0-3, 4-7, 8-11)


# ----------------------------------------------------------------- helpers


def _snapshot(root: Path) -> dict[str, tuple[bool, int, int]]:
    """Every path under ``root``: is it a folder, its size and its mtime_ns."""
    entries = [root, *root.rglob("*")]
    return {
        str(p.relative_to(root)): (p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns)
        for p in entries
    }


def _refused(root: Path, path: str | Path, what: str, **kwargs) -> LeRobotDatasetError:
    """Load ``root``: it must raise naming ``path`` then ``what``, and leave ``root`` as it was."""
    before = _snapshot(root)
    pattern = re.escape(str(path)) + ".*" + re.escape(what)
    with pytest.raises(LeRobotDatasetError, match=pattern) as err:
        load_lerobot_dataset(root, **kwargs)
    assert _snapshot(root) == before, "the failed load changed the dataset folder"
    return err.value


def _edit_parquet(path: Path, edit) -> None:
    pq.write_table(edit(pq.read_table(path)), path)


def _edit_json(path: Path, edit) -> None:
    info = json.loads(path.read_text())
    edit(info)
    path.write_text(json.dumps(info, indent=4))


def _set(table: pa.Table, name: str, values) -> pa.Table:
    array = values if isinstance(values, (pa.Array, pa.ChunkedArray)) else pa.array(values)
    return table.set_column(table.column_names.index(name), name, array)


def _take(table: pa.Table, rows) -> pa.Table:
    return table.take(pa.array(np.asarray(rows, dtype=np.int64)))


def _encode_video(path: Path, frames: np.ndarray, pts) -> None:
    """Write ``frames`` (uint8 T, H, W, 3) to ``path`` with the given pts (units of 1 / FPS)."""
    import av

    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=FPS)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        for image, p in zip(frames, pts, strict=True):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts, frame.time_base = int(p), Fraction(1, FPS)
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def _decode_video(path: Path) -> np.ndarray:
    import av

    with av.open(str(path)) as container:
        return np.stack(
            [f.to_ndarray(format="rgb24") for f in container.decode(container.streams.video[0])]
        )


# ----------------------------------------------------------------- datasets (once per module)


def _pixel_episodes(size: int) -> list:
    episodes = []
    for i in range(3):
        ep = _tiny_episode(steps=STEPS, seed=i)
        g = torch.Generator().manual_seed(100 + i)
        ep["pixels"] = torch.randint(0, 255, (STEPS, size, size, 3), dtype=torch.uint8, generator=g)
        episodes.append(ep)
    return episodes


@pytest.fixture(scope="module")
def originals(tmp_path_factory) -> dict[str, Path]:
    """Valid datasets: states (next observations stored), PNG images, AV1 video."""
    base = tmp_path_factory.mktemp("valid")
    roots = {"state": base / "state", "image": base / "image", "video": base / "video"}
    _write(roots["state"], [_tiny_episode(steps=STEPS, seed=i) for i in range(3)])
    _write(roots["image"], _pixel_episodes(8))
    _write(roots["video"], _pixel_episodes(32), image_mode="video")  # AV1 needs >= 32x32
    # one-frame episodes (episode 1): next observations stored, and shifted in
    one = [_tiny_episode(steps=STEPS, seed=0), _tiny_episode(steps=1, seed=1)]
    one.append(_tiny_episode(steps=STEPS, seed=2))
    _write(base / "one_frame", one)
    no_next = {f: k for f, k in DEFAULT_KEY_MAP.items() if not f.startswith("next.observation")}
    _write(base / "one_frame_shift", one, key_map=no_next)
    roots["one_frame"], roots["one_frame_shift"] = base / "one_frame", base / "one_frame_shift"
    return roots


@pytest.fixture
def copy_of(originals, tmp_path):
    """``copy_of(kind)``: a fresh copy of one of the module's valid datasets."""

    def make(kind: str) -> Path:
        return Path(shutil.copytree(originals[kind], tmp_path / kind))

    return make


@pytest.mark.parametrize("kind", ["state", "image", "video"])
def test_the_unbroken_copies_load(copy_of, kind):
    root = copy_of(kind)
    before = _snapshot(root)
    data = load_lerobot_dataset(root)
    assert _snapshot(root) == before
    # no next images stored: ("next", "pixels") is shifted in, each episode's last frame dropped
    steps = STEPS if kind == "state" else STEPS - 1
    assert data["episode"].tolist() == [0] * steps + [1] * steps + [2] * steps
    if kind == "image":  # PNG: exact
        pixels = torch.cat([ep["pixels"][:steps] for ep in _pixel_episodes(8)])
        assert torch.equal(data["pixels"], pixels)


# ----------------------------------------------------------------- episodes and frames


def test_empty_episode(copy_of):
    """Episode 1 keeps its metadata row but has 0 frames; every other number is consistent."""
    root = copy_of("state")
    keep = [r for r in range(3 * STEPS) if not STEPS <= r < 2 * STEPS]
    _edit_parquet(
        root / DATA, lambda t: _set(_take(t, keep), "index", np.arange(len(keep), dtype=np.int64))
    )

    def empty_episode_1(t):
        t = _set(t, "length", np.array([STEPS, 0, STEPS], dtype=np.int64))
        t = _set(t, "dataset_from_index", np.array([0, STEPS, STEPS], dtype=np.int64))
        return _set(t, "dataset_to_index", np.array([STEPS, STEPS, 2 * STEPS], dtype=np.int64))

    _edit_parquet(root / EPISODES, empty_episode_1)
    _edit_json(root / INFO, lambda info: info.update(total_frames=2 * STEPS))
    _refused(root, root / EPISODES, "episode 1 has 0 frames")


def test_one_frame_episode_with_next_observations_loads(originals, copy_of):
    """With next observations stored, a one-frame episode is one whole transition: kept."""
    root = copy_of("one_frame")
    before = _snapshot(root)
    data = load_lerobot_dataset(root)
    assert _snapshot(root) == before
    assert data["episode"].tolist() == [0] * STEPS + [1] + [2] * STEPS
    one = _tiny_episode(steps=1, seed=1)
    assert torch.equal(data["next", "observation"][STEPS], one["next", "observation"][0])
    assert bool(data["next", "done"][STEPS])


def test_one_frame_episode_is_dropped_when_next_observations_are_shifted(copy_of):
    """Shifted in, a one-frame episode has no transition: left out with a warning, as every
    episode's last frame is; if every selected episode has one frame, the load is refused."""
    root = copy_of("one_frame_shift")
    before = _snapshot(root)
    match = re.escape(f"{root / EPISODES}: episodes [1] have 1 frame")
    with pytest.warns(UserWarning, match=match):
        data = load_lerobot_dataset(root)
    assert data["episode"].tolist() == [0] * (STEPS - 1) + [2] * (STEPS - 1)
    assert data["next", "truncated"].squeeze(-1).tolist() == ([False] * (STEPS - 2) + [True]) * 2
    with pytest.warns(UserWarning, match=match):
        mm = load_lerobot_dataset(root, storage="memmap", scratch_dir=root.parent / "scratch")
    assert (mm == data).all()
    assert load_lerobot_dataset(root, missing_next="skip").shape == (2 * STEPS + 1,)
    assert _snapshot(root) == before
    _refused(root, root, "every selected episode has 1 frame", episodes=[1])


def _swap_rows(a: int, b: int):
    def edit(t: pa.Table) -> pa.Table:
        rows = list(range(t.num_rows))
        rows[a], rows[b] = rows[b], rows[a]
        return _take(t, rows)

    return edit


@pytest.mark.parametrize(
    "edit, what",
    [
        # frame 2 of episode 1 (row 6) lost; the metadata still says 4 frames
        (lambda t: _take(t, [r for r in range(t.num_rows) if r != 6]), "jumps from 1 to 3"),
        # rows 5 and 6 (frames 1 and 2 of episode 1) stored the wrong way round
        (_swap_rows(5, 6), "jumps from 0 to 2 at row 5"),
        # frame_index counted from 1 in episode 2
        (
            lambda t: _set(t, "frame_index", np.r_[np.arange(8) % 4, np.arange(1, 5)]),
            "frame_index of episode 2 starts at 1 (row 8) instead of 0",
        ),
    ],
    ids=["gap", "out-of-order", "starts-at-1"],
)
def test_frames_out_of_order_or_missing(copy_of, edit, what):
    root = copy_of("state")
    _edit_parquet(root / DATA, edit)
    err = _refused(root, root / DATA, what)
    assert "frames missing or out of order" in str(err)


def test_episode_index_twice_in_metadata_and_data(copy_of):
    """A resumed collection wrote episode 1 again where episode 2 belonged."""
    root = copy_of("state")
    episode = np.repeat(np.array([0, 1, 1], dtype=np.int64), STEPS)
    _edit_parquet(root / DATA, lambda t: _set(t, "episode_index", episode))
    _edit_parquet(
        root / EPISODES, lambda t: _set(t, "episode_index", np.array([0, 1, 1], dtype=np.int64))
    )
    _refused(root, root / EPISODES, "episode index 1 appears twice (rows 1 and 2)")


def test_episode_index_twice_in_data(copy_of):
    """The data file holds episode 1's rows twice, the metadata is intact."""
    root = copy_of("state")
    episode = np.repeat(np.array([0, 1, 1], dtype=np.int64), STEPS)
    _edit_parquet(root / DATA, lambda t: _set(t, "episode_index", episode))
    _refused(root, root / DATA, "episode index 1 appears twice (rows 4-7 and 8-11)")


def test_data_rows_of_an_episode_the_metadata_lacks(copy_of):
    root = copy_of("state")
    episode = np.repeat(np.array([0, 1, 7], dtype=np.int64), STEPS)
    _edit_parquet(root / DATA, lambda t: _set(t, "episode_index", episode))
    _refused(root, root / DATA, "rows 8-11 hold episode 7, which meta/episodes does not list")


def test_fewer_rows_than_the_metadata_says(copy_of):
    """Episode 2's last frame is gone (frame_index still 0, 1, 2): 3 rows, metadata says 4."""
    root = copy_of("state")
    _edit_parquet(root / DATA, lambda t: t.slice(0, t.num_rows - 1))
    _refused(root, root / DATA, "holds 3 frames of episode 2, meta/episodes says 4")


# ----------------------------------------------------------------- features


def _state_with(values_per_frame):
    """observation.state rebuilt as lists of the given lengths (frame k: values 0.5 * k...)."""

    def edit(t: pa.Table) -> pa.Table:
        lists = [[0.5 * k] * n for k, n in enumerate(values_per_frame)]
        return _set(t, "observation.state", pa.array(lists, type=pa.list_(pa.float32())))

    return edit


@pytest.mark.parametrize(
    "edit_data, edit_info, what",
    [
        (
            _state_with([4] * 12),
            None,
            "feature 'observation.state' has shape [4], info.json says [3]",
        ),
        (
            None,
            lambda info: info["features"]["observation.state"].update(shape=[4]),
            "feature 'observation.state' has shape [3], info.json says [4]",
        ),
        # 36 values in all, as 12 frames of 3 would have: only the row lengths tell
        (
            _state_with([2, 4] + [3] * 10),
            None,
            "feature 'observation.state' has lists of 2 to 4 values (the first odd one: row 0 "
            "(episode 0, frame 0))",
        ),
        # a tool stored rounded actions as integers, info.json still says float32
        (
            lambda t: _set(
                t, "action", t.column("action").cast(pa.list_(pa.int64(), 2), safe=False)
            ),
            None,
            "feature 'action' is int64, info.json says float32",
        ),
        (
            None,
            lambda info: info["features"]["next.reward"].update(dtype="float64"),
            "feature 'next.reward' is float32, info.json says float64",
        ),
    ],
    ids=["data-wider", "info-wider", "ragged", "int-data", "float64-info"],
)
def test_feature_shape_or_dtype_differs_from_info(copy_of, edit_data, edit_info, what):
    root = copy_of("state")
    if edit_data is not None:
        _edit_parquet(root / DATA, edit_data)
    if edit_info is not None:
        _edit_json(root / INFO, edit_info)
    _refused(root, root / DATA, what)


def test_corrupt_png_frame(copy_of):
    root = copy_of("image")

    def corrupt_row_5(t: pa.Table) -> pa.Table:
        images = t.column("observation.image").combine_chunks()
        blobs = images.field("bytes").to_pylist()
        blobs[5] = blobs[5][: len(blobs[5]) // 2]
        new = pa.StructArray.from_arrays(
            [pa.array(blobs, type=pa.binary()), images.field("path")], names=["bytes", "path"]
        )
        return _set(t, "observation.image", new)

    _edit_parquet(root / DATA, corrupt_row_5)
    _refused(
        root,
        root / DATA,
        "image feature 'observation.image' at row 5 (episode 1, frame 1) is not a decodable image",
    )


def test_image_shape_differs_from_info(copy_of):
    root = copy_of("image")
    _edit_json(
        root / INFO, lambda info: info["features"]["observation.image"].update(shape=[16, 16, 3])
    )
    _refused(root, root / DATA, "has shape [8, 8, 3] (HWC), info.json says [16, 16, 3]")


# ----------------------------------------------------------------- files


@pytest.mark.parametrize(
    "missing, what",
    [
        (TASKS, "is missing (the dataset is incomplete)"),
        (DATA, "is missing (the dataset is incomplete)"),
        (INFO, "is missing"),
    ],
    ids=["tasks", "data", "info"],
)
def test_missing_file(copy_of, missing, what):
    root = copy_of("state")
    (root / missing).unlink()
    _refused(root, root / missing, what)


def test_missing_episodes_metadata(copy_of):
    root = copy_of("state")
    (root / EPISODES).unlink()
    _refused(root, root / "meta" / "episodes", "holds no parquet file, but")


def test_episodes_metadata_lost_in_part(copy_of):
    """meta/episodes lost its last row (as when one of several episodes files is gone)."""
    root = copy_of("state")
    _edit_parquet(root / EPISODES, lambda t: t.slice(0, 2))
    err = _refused(root, root / "meta" / "episodes", "lists 2 episodes")
    assert "total_episodes = 3" in str(err)


@pytest.mark.parametrize("name", [DATA, EPISODES, TASKS], ids=["data", "episodes", "tasks"])
def test_truncated_parquet(copy_of, name):
    root = copy_of("state")
    raw = (root / name).read_bytes()
    (root / name).write_bytes(raw[: len(raw) // 2])
    _refused(root, root / name, "is truncated or not a parquet file")


# ----------------------------------------------------------------- videos


def test_video_file_lost_its_last_frames(copy_of):
    """The mp4 holds 10 of its 12 frames: episode 2 (frames 8-11) gets only 2."""
    root = copy_of("video")
    frames = _decode_video(root / VIDEO)
    _encode_video(root / VIDEO, frames[:10], range(10))
    _refused(root, root / VIDEO, "holds 2 frames for episode 2 but the episode has 4")


def test_video_file_lost_a_frame_inside_an_episode(copy_of):
    """Frame 5 (episode 1) is gone, the timestamps of the others are kept."""
    root = copy_of("video")
    frames = _decode_video(root / VIDEO)
    keep = [k for k in range(len(frames)) if k != 5]
    _encode_video(root / VIDEO, frames[keep], keep)
    _refused(root, root / VIDEO, "holds 3 frames for episode 1 but the episode has 4")


def test_video_of_an_episode_shorter_than_the_episode(copy_of):
    """Episode 1's video came out 2 frames long: the file and the metadata ranges follow it, as
    LeRobot lays them out (each range from the encoded video's duration), so nothing is missing
    at the end of the file and episode 1 would silently get 2 frames of episode 2."""
    root = copy_of("video")
    frames = _decode_video(root / VIDEO)
    kept = np.r_[0:6, 8:12]
    _encode_video(root / VIDEO, frames[kept], range(len(kept)))
    key = "videos/observation.image"

    def short_episode_1(t):
        t = _set(t, f"{key}/from_timestamp", np.array([0.0, 0.4, 0.6]))
        return _set(t, f"{key}/to_timestamp", np.array([0.4, 0.6, 1.0]))

    _edit_parquet(root / EPISODES, short_episode_1)
    err = _refused(root, root / VIDEO, "holds 2 frames for episode 1 but the episode has 4")
    assert str(root / EPISODES) in str(err)


def test_missing_video_file(copy_of):
    root = copy_of("video")
    (root / VIDEO).unlink()
    _refused(root, root / VIDEO, "is missing (the dataset is incomplete)")


def test_truncated_video_file(copy_of):
    root = copy_of("video")
    raw = (root / VIDEO).read_bytes()
    (root / VIDEO).write_bytes(raw[: len(raw) // 2])
    _refused(root, root / VIDEO, "")
