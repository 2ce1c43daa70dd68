"""Write TorchRL episode TensorDicts into a LeRobot v3.0 dataset.

:class:`LeRobotWriter` wraps LeRobot's own writer (``LeRobotDataset.create`` / ``add_frame`` /
``save_episode`` / ``finalize``), so the result is a regular LeRobot dataset that lerobot's tools
read; it adds the TensorDict -> feature mapping of :data:`DEFAULT_KEY_MAP` and a
``meta/torchrl_goalplan.json`` sidecar saying which env and policy produced the data.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_goalplan import compat
from torchrl_goalplan.data.lerobot.schema import (
    DEFAULT_KEY_MAP,
    SIDECAR_PATH,
    LeRobotDatasetError,
    normalize_key_map,
)

__all__ = ["LeRobotWriter", "features_from_tensordict", "remove_dataset_root"]

#: SVT-AV1 (LeRobot's default video codec) dies with SIGFPE on frames smaller than this.
MIN_VIDEO_SIZE = 32

_NUMPY_DTYPES = {
    torch.float16: "float16",
    torch.float32: "float32",
    torch.float64: "float64",
    torch.int8: "int8",
    torch.int16: "int16",
    torch.int32: "int32",
    torch.int64: "int64",
    torch.uint8: "uint8",
    torch.bool: "bool",
}


def _is_image(tensor: torch.Tensor, batch_dims: int) -> bool:
    shape = tensor.shape[batch_dims:]
    return tensor.dtype == torch.uint8 and len(shape) == 3 and shape[-1] in (1, 3)


def features_from_tensordict(
    example: TensorDictBase,
    *,
    key_map: Mapping[str, NestedKey] | None = None,
    image_mode: str = "image",
    next_images: bool = False,
) -> tuple[dict[str, dict], dict[str, NestedKey]]:
    """Derive LeRobot features from one transition (or a batch of them).

    Every feature of ``key_map`` whose TensorDict key is in ``example`` becomes a feature; uint8
    ``(H, W, C)`` tensors become ``image`` (or ``video``) features stored channel-last, with names
    ``["height", "width", "channels"]``. Images under ``"next"`` are skipped unless
    ``next_images=True`` (the loader rebuilds them by shifting, see
    :func:`~torchrl_goalplan.data.load_lerobot_dataset`).

    Args:
        example: a TensorDict in TorchRL layout (e.g. ``env.fake_tensordict()`` or a rollout);
            the trailing dimensions of each entry, after ``example.batch_dims``, are its shape.

    Keyword Args:
        key_map: LeRobot feature -> TensorDict key. Defaults to :data:`DEFAULT_KEY_MAP`.
        image_mode: ``"image"`` (PNG frames inside the parquet files) or ``"video"`` (mp4 per
            episode chunk, lossy).
        next_images: also write next-step images (``next.observation.image``).

    Returns:
        ``(features, used_key_map)``: the LeRobot ``features`` dict and the subset of the key map
        that is written.

    Raises:
        ValueError: for an unknown ``image_mode``, an unsupported dtype or too small video frames.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.zeros(3), "action": torch.zeros(2),
        ...                  ("next", "reward"): torch.zeros(1)}, [])
        >>> feats, used = features_from_tensordict(td)
        >>> feats["observation.state"]
        {'dtype': 'float32', 'shape': (3,), 'names': None}
        >>> sorted(used)
        ['action', 'next.reward', 'observation.state']
    """
    if image_mode not in ("image", "video"):
        raise ValueError(f"image_mode must be 'image' or 'video', got {image_mode!r}.")
    key_map = normalize_key_map(DEFAULT_KEY_MAP if key_map is None else key_map)
    keys = set(example.keys(include_nested=True, leaves_only=True))
    features: dict[str, dict] = {}
    used: dict[str, NestedKey] = {}
    for feature, key in key_map.items():
        if key not in keys:
            continue
        value = example.get(key)
        shape = tuple(int(s) for s in value.shape[example.batch_dims :])
        if _is_image(value, example.batch_dims):
            if isinstance(key, tuple) and key[0] == "next" and not next_images:
                continue
            if image_mode == "video" and min(shape[:2]) < MIN_VIDEO_SIZE:
                raise ValueError(
                    f"{feature!r}: video frames of {shape[0]}x{shape[1]} are below the "
                    f"{MIN_VIDEO_SIZE}x{MIN_VIDEO_SIZE} that the AV1 encoder accepts; "
                    "use image_mode='image'."
                )
            features[feature] = {
                "dtype": image_mode,
                "shape": shape,
                "names": ["height", "width", "channels"],
            }
        else:
            if value.dtype not in _NUMPY_DTYPES:
                raise ValueError(f"{feature!r} ({key!r}): unsupported dtype {value.dtype}.")
            if len(shape) == 0:
                shape = (1,)
            features[feature] = {"dtype": _NUMPY_DTYPES[value.dtype], "shape": shape, "names": None}
        used[feature] = key
    return features, used


@contextlib.contextmanager
def _quiet_datasets_progress():
    """Hide the ``datasets`` library's per-episode "Map" progress bars (ours shows episodes)."""
    from datasets.utils import logging as ds_logging  # lazy: seconds of start-up time

    was_enabled = ds_logging.is_progress_bar_enabled()
    ds_logging.disable_progress_bar()
    try:
        yield
    finally:
        if was_enabled:
            ds_logging.enable_progress_bar()


def _is_lerobot_root(root: Path) -> bool:
    return (root / "meta" / "info.json").is_file()


def remove_dataset_root(root: str | Path) -> None:
    """Delete an existing LeRobot dataset folder (and nothing else).

    Args:
        root: the dataset root.

    Raises:
        LeRobotDatasetError: if ``root`` exists, is not empty and is not a LeRobot dataset (no
            ``meta/info.json``): such a folder is never deleted.
    """
    root = Path(root)
    if not root.exists():
        return
    if root.is_dir() and not any(root.iterdir()):
        root.rmdir()
        return
    if not root.is_dir() or not _is_lerobot_root(root):
        raise LeRobotDatasetError(
            f"Refusing to delete {root}: it is not a LeRobot dataset (no meta/info.json)."
        )
    shutil.rmtree(root)


class LeRobotWriter:
    """Write episodes (TensorDicts in TorchRL layout) to a new LeRobot v3.0 dataset.

    The features are fixed at construction from ``example`` (see
    :func:`features_from_tensordict`); each :meth:`add_episode` call writes one episode with
    ``add_frame`` per step and ``save_episode``. :meth:`finalize` (also run by the context
    manager, on errors too) closes LeRobot's parquet writers: without it the files lack their
    footers and the dataset cannot be read. Root-level keys are stored for step ``t`` and
    ``"next"`` keys as ``next.*`` features of the same frame, so no transition is lost.

    Args:
        root: the dataset folder; must not exist unless ``overwrite=True``.
        example: a transition TensorDict in TorchRL layout that fixes the features (e.g.
            ``env.fake_tensordict()``).

    Keyword Args:
        repo_id: LeRobot repo id stored in the metadata (nothing is uploaded).
        fps: frames per second of the env (LeRobot needs an int).
        task: task string stored with every frame (e.g. the env name).
        key_map: LeRobot feature -> TensorDict key. Defaults to :data:`DEFAULT_KEY_MAP`.
        image_mode: ``"image"`` (lossless PNG) or ``"video"`` (AV1 mp4, lossy).
        next_images: also store next-step images as ``next.observation.image``.
        metadata: JSON-serialisable dict written to ``meta/torchrl_goalplan.json`` (env name,
            policy, seed, ...).
        overwrite: delete an existing dataset at ``root`` first (only a LeRobot dataset or an
            empty folder is deleted).
        robot_type: optional LeRobot ``robot_type``.
        image_writer_threads: threads LeRobot uses to write PNG frames (0: synchronous).

    Raises:
        FileExistsError: if ``root`` exists and ``overwrite`` is False.
        LeRobotDatasetError: if ``overwrite`` would delete something that is not a dataset.
        ValueError: if no feature of the key map is in ``example``.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> ep = TensorDict({"observation": torch.randn(4, 3), "action": torch.rand(4, 2),
        ...                  ("next", "observation"): torch.randn(4, 3),
        ...                  ("next", "reward"): torch.zeros(4, 1),
        ...                  ("next", "done"): torch.tensor([[False]] * 3 + [[True]])}, [4])
        >>> root = tempfile.mkdtemp() + "/ds"
        >>> with LeRobotWriter(root, ep[0], fps=10, task="demo") as writer:
        ...     writer.add_episode(ep)
        >>> writer.num_episodes, writer.num_frames
        (1, 4)
    """

    def __init__(
        self,
        root: str | Path,
        example: TensorDictBase,
        *,
        repo_id: str = "local/torchrl_goalplan",
        fps: int = 10,
        task: str = "",
        key_map: Mapping[str, NestedKey] | None = None,
        image_mode: str = "image",
        next_images: bool = False,
        metadata: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        robot_type: str | None = None,
        image_writer_threads: int = 0,
    ) -> None:
        self.root = Path(root)
        if self.root.exists():
            if not overwrite:
                raise FileExistsError(
                    f"{self.root} already exists; pass overwrite=True (CLI: --overwrite) to "
                    "replace it."
                )
            remove_dataset_root(self.root)
        self.features, self.key_map = features_from_tensordict(
            example, key_map=key_map, image_mode=image_mode, next_images=next_images
        )
        if not self.features:
            raise ValueError(
                "None of the key map's TensorDict keys is in the example; keys present: "
                f"{sorted(map(str, example.keys(True, True)))}."
            )
        self.task = task
        self.fps = int(fps)
        self.image_mode = image_mode
        self._finalized = False
        self._num_episodes = 0
        self._num_frames = 0
        self._started = time.time()
        self._metadata = dict(metadata or {})
        self._dataset = compat.lerobot_create_dataset(
            repo_id,
            fps=self.fps,
            features=self.features,
            root=self.root,
            robot_type=robot_type,
            use_videos=image_mode == "video",
            image_writer_threads=image_writer_threads,
            video_backend="pyav",
        )
        self._write_sidecar(complete=False)

    @property
    def num_episodes(self) -> int:
        """Episodes saved so far."""
        return self._num_episodes

    @property
    def num_frames(self) -> int:
        """Frames (transitions) saved so far."""
        return self._num_frames

    def _write_sidecar(self, *, complete: bool) -> None:
        info = {
            "format": "torchrl_goalplan LeRobot schema v1",
            **self._metadata,
            "task": self.task,
            "fps": self.fps,
            "image_mode": self.image_mode,
            "key_map": {f: list(k) if isinstance(k, tuple) else k for f, k in self.key_map.items()},
            "num_episodes": self._num_episodes,
            "num_frames": self._num_frames,
            "complete": complete,
            "created_unix": self._started,
        }
        path = self.root / SIDECAR_PATH
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(info, indent=2, default=str))

    def add_episode(self, episode: TensorDictBase, task: str | None = None) -> None:
        """Write one episode.

        Args:
            episode: a TensorDict of batch size ``[T]`` in TorchRL layout (e.g. a
                single-env ``env.rollout`` result).
            task: task string for this episode (defaults to the writer's ``task``).

        Raises:
            RuntimeError: if the writer was finalized.
            ValueError: if ``episode`` is not 1-dimensional or misses a feature's key.
        """
        if self._finalized:
            raise RuntimeError("The writer is finalized; no more episodes can be added.")
        if episode.batch_dims != 1:
            raise ValueError(f"An episode has batch size [T], got {list(episode.batch_size)}.")
        steps = episode.batch_size[0]
        arrays: dict[str, np.ndarray] = {}
        for feature, key in self.key_map.items():
            value = episode.get(key, None)
            if value is None:
                raise ValueError(f"The episode has no {key!r} (feature {feature!r}).")
            arr = value.detach().cpu().numpy()
            spec = self.features[feature]
            if spec["dtype"] not in ("image", "video"):
                arr = arr.astype(spec["dtype"], copy=False).reshape(steps, *spec["shape"])
            arrays[feature] = arr
        task = self.task if task is None else task
        ds = self._dataset
        try:
            for t in range(steps):
                frame: dict[str, Any] = {feature: arr[t] for feature, arr in arrays.items()}
                frame["task"] = task
                ds.add_frame(frame)
            with (
                warnings.catch_warnings(),
                compat.lerobot_batched_embed_images(),
                _quiet_datasets_progress(),
            ):
                # lerobot's stats cast bool features to uint8 for histograms, and says so
                warnings.filterwarnings("ignore", message="Converting input from bool")
                ds.save_episode(parallel_encoding=False)
        except BaseException:
            # Drop the half-written episode (and its temporary PNGs) before re-raising.
            compat.lerobot_discard_pending_episode(ds)
            raise
        self._num_episodes += 1
        self._num_frames += steps

    def finalize(self, *, complete: bool = True) -> None:
        """Close the parquet writers and update the sidecar. Safe to call twice.

        Keyword Args:
            complete: recorded in the sidecar (``False`` for an interrupted collection).
        """
        if self._finalized:
            return
        self._finalized = True
        try:
            compat.lerobot_stop_image_writer(self._dataset)
        finally:
            self._dataset.finalize()
            self._write_sidecar(complete=complete)

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.finalize(complete=exc_type is None)
