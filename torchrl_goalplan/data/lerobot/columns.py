"""Decode LeRobot feature columns: numeric lists, PNG images and video frames, all checked.

Images and video frames come out as uint8 ``(H, W, C)`` tensors, TorchRL's ``"pixels"`` layout.

Example:
    >>> import pyarrow as pa
    >>> column = pa.array([[1.0, 2.0], [3.0, 4.0]], pa.list_(pa.float32()))
    >>> _column_to_numpy(column, 2, {"dtype": "float32", "shape": [2]}, "x", None, str).tolist()
    [[1.0, 2.0], [3.0, 4.0]]
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch

from torchrl_goalplan.data.lerobot.schema import LeRobotDatasetError

__all__: list[str] = []


def _column_to_numpy(
    column, n: int, ft: dict, name: str, path: Path, where: Callable[[int], str]
) -> np.ndarray:
    """One numeric feature column as an ``(n, *shape)`` array, its shape and dtype checked.

    Lists are unnested level by level; every list of a level must have the same length (a
    ragged column would otherwise shift values between frames), the dims must have as many
    values as ``info.json``'s shape, and the values must have its dtype.
    """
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
    from torchvision.io import ImageReadMode, decode_image  # lazy: start-up time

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
        import av  # lazy: optional, only video features need PyAV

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
            # lazy: seconds of start-up, only this backend needs it (same API in lerobot 0.4-0.7)
            from lerobot.datasets.video_utils import decode_video_frames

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
