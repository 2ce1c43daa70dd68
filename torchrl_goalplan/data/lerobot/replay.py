"""A loaded dataset as a TorchRL replay buffer (its storage, uniform, slice or prioritized).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> data = TensorDict({"observation": torch.zeros(4, 1), "episode": torch.zeros(4)}, [4])
    >>> len(make_replay_buffer(data, batch_size=2))
    4
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import (
    PrioritizedSampler,
    PrioritizedSliceSampler,
    RandomSampler,
    SliceSampler,
    TensorDictReplayBuffer,
    TensorStorage,
)

from torchrl_goalplan import compat

__all__ = ["make_replay_buffer"]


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
