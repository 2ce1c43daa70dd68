"""The differences between the dependency sets we support, in one place.

``torchrl_goalplan`` runs unchanged on two families of releases (the locks in
``requirements/``):

=========  ==================================  ==========================================
Python     lerobot / torch / torchrl           what differs for us
=========  ==================================  ==========================================
3.11       lerobot 0.4.4, torch 2.10,          ``LeRobotDataset`` writes by itself; its
           torchrl 0.13.3, tensordict 0.13     ``embed_images`` lives in
                                               ``lerobot.datasets.lerobot_dataset``
3.12/3.13  lerobot 0.7 (0.6 too), torch 2.15,  writing goes through ``dataset.writer``
           torchrl 0.15, tensordict 0.15,      (a ``DatasetWriter``); ``create`` has no
           numpy 2.5                           ``vcodec``; ``embed_images`` lives in
                                               ``lerobot.datasets.dataset_writer``
=========  ==================================  ==========================================

Everything else in the package calls the helpers below instead of testing versions itself.
They detect features (an attribute, a module), not version numbers, so a release between the
tested ones takes the right branch too.

TorchRL's prioritized samplers need its C++ extension, which only loads with the torch build
it was compiled against; a mismatched pair installs without complaint and fails at the first
prioritized sample. :func:`check_prioritized_sampling` turns that into an error that names the
installed versions and the fix; the package's replay-buffer factories call it whenever a
prioritized sampler is passed.

Examples:
    >>> from torchrl_goalplan import compat
    >>> sorted(compat.versions())
    ['lerobot', 'numpy', 'tensordict', 'torch', 'torchrl']
    >>> compat.prioritized_sampling_error() is None  # the locks ship matching builds
    True
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "PrioritizedSamplingUnavailableError",
    "TESTED_TORCH_TORCHRL",
    "check_prioritized_sampling",
    "is_prioritized_sampler",
    "lerobot_batched_embed_images",
    "lerobot_create_dataset",
    "lerobot_discard_pending_episode",
    "lerobot_stop_image_writer",
    "load_dataset",
    "ogbench_error",
    "prioritized_sampling_error",
    "register_dataset",
    "torchrl_dataset_registry",
    "versions",
]

#: (torch, torchrl) release pairs whose prioritized samplers were run here (see the locks).
TESTED_TORCH_TORCHRL: tuple[tuple[str, str], ...] = (("2.10", "0.13.3"), ("2.15", "0.15.0"))


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def versions() -> dict[str, str]:
    """Installed versions of the packages whose APIs this module bridges.

    Returns:
        ``{"torch": ..., "torchrl": ..., "tensordict": ..., "lerobot": ..., "numpy": ...}``.
    """
    return {d: _version(d) for d in ("torch", "torchrl", "tensordict", "lerobot", "numpy")}


# --------------------------------------------------------------------------- ogbench


def ogbench_error() -> str | None:
    """Why OGBench's envs cannot be used here, or ``None`` when they can.

    The Python 3.11 and 3.12 sets pin ``ogbench`` 1.2.2 with ``dm_control`` 1.0.28 (newer
    dm_control releases need mujoco >= 3.4, which breaks metaworld's ``mujoco==3.3.0`` pin).
    ``import ogbench`` imports its manipulation envs, which need dm_control, and dm_control
    needs ``labmaze``, which has no Python 3.13 wheel: the 3.13 set leaves OGBench out.

    Returns:
        The reason, naming the failing import, or ``None``.

    Examples:
        >>> reason = ogbench_error()
        >>> reason is None or "ogbench" in reason
        True
    """
    try:
        import ogbench.locomaze  # noqa: F401
    except ImportError as err:
        return (
            f"the OGBench tasks need the `ogbench` package, which does not import here ({err}). "
            "It is part of the Python 3.11 and 3.12 dependency sets (ogbench 1.2.2 with "
            "dm_control 1.0.28, the newest dm_control that keeps metaworld's mujoco 3.3.0); "
            "the Python 3.13 set leaves it out, because dm_control needs labmaze, which has no "
            "Python 3.13 wheel (docs/ogbench.md)"
        )
    return None


# --------------------------------------------------------------------------- torchrl


class PrioritizedSamplingUnavailableError(RuntimeError):
    """TorchRL's prioritized samplers cannot run with the installed torch / torchrl pair."""


def prioritized_sampling_error() -> str | None:
    """Why TorchRL's prioritized samplers cannot run here, or ``None`` if they can.

    Imports the segment trees from ``torchrl._torchrl`` (what ``PrioritizedSampler`` needs); a
    torchrl wheel built against another torch fails that import with an undefined symbol.

    Returns:
        ``None``, or a message naming the installed versions, the import error and the fix.
    """
    try:
        ext = importlib.import_module("torchrl._torchrl")
        missing = [
            name for name in ("SumSegmentTreeFp32", "MinSegmentTreeFp32") if not hasattr(ext, name)
        ]
        if not missing:
            return None
        reason = f"torchrl._torchrl has no {missing}"
    except ImportError as err:
        reason = f"importing torchrl._torchrl failed: {err}"
    v = versions()
    pairs = ", ".join(f"torch {t} with torchrl {r}" for t, r in TESTED_TORCH_TORCHRL)
    return (
        f"TorchRL's prioritized samplers are not available with torch {v['torch']} and torchrl "
        f"{v['torchrl']} ({reason}). Their C++ extension only loads with the torch release the "
        f"torchrl wheel was built against. Install a matching pair, e.g. {pairs} "
        "(`pip install -c requirements/lock-py312.txt -e .` installs one), or build torchrl from "
        "source against your torch; uniform samplers work either way."
    )


def check_prioritized_sampling() -> None:
    """Raise a clear error if TorchRL's prioritized samplers cannot run here.

    Raises:
        PrioritizedSamplingUnavailableError: with the message of
            :func:`prioritized_sampling_error`.
    """
    message = prioritized_sampling_error()
    if message is not None:
        raise PrioritizedSamplingUnavailableError(message)


def is_prioritized_sampler(sampler: Any) -> bool:
    """Whether ``sampler`` is one of TorchRL's prioritized samplers (slice variants too).

    Args:
        sampler: any object (``None`` included).

    Returns:
        ``True`` for :class:`~torchrl.data.PrioritizedSampler` and its subclasses.
    """
    from torchrl.data.replay_buffers.samplers import PrioritizedSampler

    return isinstance(sampler, PrioritizedSampler)


# --------------------------------------------------------------------------- dataset registry

#: The registry used where torchrl has none (torchrl 0.13): prefix -> "module:attribute".
_DATASET_REGISTRY: dict[str, str] = {}


def torchrl_dataset_registry() -> tuple[Any, Any] | None:
    """TorchRL's ``(register_dataset, load_dataset)``, or ``None`` where it has no registry.

    torchrl 0.15 has ``torchrl.data.datasets.register_dataset`` / ``load_dataset``
    (``"prefix:name"`` ids); torchrl 0.13 (the Python 3.11 set) has neither.

    Returns:
        The two functions, or ``None``.
    """
    try:
        module = importlib.import_module("torchrl.data.datasets")
    except ImportError:  # pragma: no cover - torchrl is a dependency
        return None
    register = getattr(module, "register_dataset", None)
    load = getattr(module, "load_dataset", None)
    return None if register is None or load is None else (register, load)


def register_dataset(prefix: str, factory: str) -> None:
    """Register a dataset factory under ``prefix``, in TorchRL's registry where there is one.

    The factory is always recorded here too, for :func:`load_dataset`'s fallback. A prefix that
    TorchRL already knows (its own, or registered by another package) is left as it is.

    Args:
        prefix: the part before ``":"`` of the dataset ids (e.g. ``"ogbench"``).
        factory: ``"module:attribute"`` of a callable ``factory(name, **kwargs)``, imported on
            first use.
    """
    prefix = prefix.lower().strip()
    _DATASET_REGISTRY.setdefault(prefix, factory)
    registry = torchrl_dataset_registry()
    if registry is not None:
        with contextlib.suppress(KeyError):  # already registered: keep the existing entry
            registry[0](prefix, factory)


def load_dataset(dataset_id: str, **kwargs: Any) -> Any:
    """``torchrl.data.datasets.load_dataset`` where it exists, else the same from our registry.

    Args:
        dataset_id: ``"prefix:name"``, e.g. ``"ogbench:pointmaze-medium-navigate-v0"``.
        **kwargs: passed to the dataset's factory (``root=...``).

    Returns:
        What the factory returns (for ``"ogbench"``: a TorchRL replay buffer over the file).

    Raises:
        ValueError: an id without a prefix, or an unknown prefix.

    Examples:
        >>> import torchrl_goalplan.data  # registers "ogbench"
        >>> from torchrl_goalplan import compat
        >>> try:
        ...     compat.load_dataset("ogbench:no-such-dataset-v0", root="/nonexistent")
        ... except FileNotFoundError as err:
        ...     print(str(err)[:60])
        OGBench dataset 'no-such-dataset-v0': /nonexistent/no-such-d
    """
    registry = torchrl_dataset_registry()
    if registry is not None:
        return registry[1](dataset_id, **kwargs)
    prefix, sep, name = dataset_id.partition(":")
    factory = _DATASET_REGISTRY.get(prefix.lower().strip())
    if not sep or factory is None:
        raise ValueError(
            f"dataset_id must be 'prefix:name' with a registered prefix, got {dataset_id!r}; "
            f"registered prefixes: {sorted(_DATASET_REGISTRY)}."
        )
    module_name, attribute = factory.split(":", 1)
    return getattr(importlib.import_module(module_name), attribute)(name, **kwargs)


# --------------------------------------------------------------------------- lerobot


def lerobot_create_dataset(
    repo_id: str,
    *,
    fps: int,
    features: dict[str, dict],
    root: str | Path,
    robot_type: str | None = None,
    use_videos: bool = False,
    image_writer_threads: int = 0,
    video_backend: str = "pyav",
    data_files_size_in_mb: float | None = None,
) -> Any:
    """``LeRobotDataset.create`` with the arguments every supported lerobot accepts.

    The video codec is left to lerobot's default (AV1 through SVT-AV1 in 0.4 to 0.7): 0.4 takes
    it as ``vcodec``, 0.6+ as an ``rgb_encoder`` config.

    Args:
        repo_id: stored in the metadata (nothing is uploaded).
        fps: frames per second.
        features: lerobot feature dict.
        root: the new dataset's folder.
        robot_type: optional ``robot_type``.
        use_videos: store image features as mp4 videos.
        image_writer_threads: PNG writer threads (0: synchronous).
        video_backend: decoder used when the dataset is read back through this object.
        data_files_size_in_mb: start a new parquet file once one reaches this size (lerobot's
            default when ``None``).

    Returns:
        A write-mode ``LeRobotDataset``.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset.create(
        repo_id,
        fps=fps,
        features=features,
        root=root,
        robot_type=robot_type,
        use_videos=use_videos,
        image_writer_threads=image_writer_threads,
        video_backend=video_backend,
    )
    if data_files_size_in_mb is not None:
        dataset.meta.update_chunk_settings(data_files_size_in_mb=data_files_size_in_mb)
    return dataset


def _writer(dataset: Any) -> Any:
    """The object that holds the episode buffer and image writer (0.6+: ``dataset.writer``)."""
    writer = getattr(dataset, "writer", None)
    return dataset if writer is None else writer


def lerobot_stop_image_writer(dataset: Any) -> None:
    """Stop a write-mode dataset's asynchronous PNG writer, if it has one.

    Args:
        dataset: a ``LeRobotDataset`` from :func:`lerobot_create_dataset`.
    """
    stop = getattr(_writer(dataset), "stop_image_writer", None)
    if stop is not None:
        stop()


def lerobot_discard_pending_episode(dataset: Any) -> None:
    """Drop a half-written episode (and its temporary PNGs), if there is one.

    Args:
        dataset: a ``LeRobotDataset`` from :func:`lerobot_create_dataset`.
    """
    buffer = getattr(_writer(dataset), "episode_buffer", None)
    if buffer is not None and buffer.get("size", 0):
        dataset.clear_episode_buffer(delete_images=True)


def _embed_images_batched(dataset: Any) -> Any:
    """The ``embed_images`` of lerobot with a batched map (same table, one Arrow call per batch).

    lerobot (0.4.4 to 0.7.1) embeds image bytes with ``dataset.map(embed_table_storage,
    batched=False)``, one Arrow call per frame, even for datasets without images: most of the
    cost of writing state data (``docs/datasets.md``). Tables without image features are returned
    as they are.
    """
    import datasets
    from datasets.table import embed_table_storage

    if not any(isinstance(f, datasets.Image) for f in dataset.features.values()):
        return dataset
    fmt = dataset.format
    dataset = dataset.with_format("arrow").map(embed_table_storage, batched=True)
    return dataset.with_format(**fmt)


# lerobot 0.6+ writes through dataset_writer; 0.4 through lerobot_dataset.
_EMBED_IMAGES_MODULES = ("lerobot.datasets.dataset_writer", "lerobot.datasets.lerobot_dataset")


@contextlib.contextmanager
def lerobot_batched_embed_images() -> Iterator[None]:
    """Swap lerobot's per-frame ``embed_images`` for a batched one while saving episodes.

    Only the module-level name that lerobot's episode writer looks up is patched, and it is
    restored on exit; a lerobot without that name is left alone.
    """
    patched: list[tuple[Any, Any]] = []
    for name in _EMBED_IMAGES_MODULES:
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        original = getattr(module, "embed_images", None)
        if original is not None:
            patched.append((module, original))
            module.embed_images = _embed_images_batched
    try:
        yield
    finally:
        for module, original in patched:
            module.embed_images = original
