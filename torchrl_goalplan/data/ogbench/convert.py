"""OGBench ``.npz`` <-> LeRobot conversion, and the ``"ogbench"`` entry of TorchRL's registry.

Example:
    >>> import tempfile, numpy as np
    >>> d = tempfile.mkdtemp()
    >>> np.savez(f"{d}/pointmaze-medium-navigate-v0.npz", observations=np.zeros((3, 2), np.float32),
    ...          actions=np.zeros((3, 2), np.float32), terminals=np.array([0, 0, 1], np.float32))
    >>> convert_dataset(f"{d}/pointmaze-medium-navigate-v0.npz", f"{d}/lerobot").name
    'lerobot'
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDictBase

from torchrl_goalplan.data.lerobot.metadata import read_info
from torchrl_goalplan.data.lerobot.reader import load_lerobot_dataset
from torchrl_goalplan.data.lerobot.replay import make_replay_buffer
from torchrl_goalplan.data.lerobot.schema import DEFAULT_KEY_MAP
from torchrl_goalplan.data.lerobot.writer import LeRobotWriter, remove_dataset_root
from torchrl_goalplan.data.ogbench.conventions import (
    DEFAULT_DATASET_DIR,
    OGBENCH_KEY_MAP,
    _dataset_name,
)
from torchrl_goalplan.data.ogbench.reader import load_ogbench_dataset
from torchrl_goalplan.data.ogbench.writer import _episode_ends, export_ogbench_dataset

__all__ = ["convert_dataset", "ogbench_experience_replay"]

# --------------------------------------------------------------------------- LeRobot <-> npz


def _write_lerobot(
    data: TensorDictBase, root: Path, *, task: str, fps: int, overwrite: bool, source: str
) -> None:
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
    folder = Path(root if root is not None else DEFAULT_DATASET_DIR).expanduser()
    path = folder / f"{dataset_id}.npz"
    if not path.is_file():
        raise FileNotFoundError(
            f"OGBench dataset {dataset_id!r}: {path} does not exist (nothing is downloaded; "
            "put the file there, e.g. with ogbench.download_datasets, or pass root=)."
        )
    data = load_ogbench_dataset(path, task=task or _dataset_name(path))
    return make_replay_buffer(data, batch_size=batch_size, **replay_buffer_kwargs)
