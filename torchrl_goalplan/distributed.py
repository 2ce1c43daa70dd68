"""Data-parallel training over processes with :mod:`torch.distributed`, launched by ``torchrun``.

The engine (:func:`torchrl_goalplan.recipes.train`) uses these pieces when ``torchrun`` starts
it with more than one process; a single process never touches them and stays bit for bit what
it was. Launch::

    torchrun --nproc_per_node 2 -m torchrl_goalplan.cli train gcbc --preset quick

* **Process group.** :func:`init_process_group` reads torchrun's environment (``RANK``,
  ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT``) and joins the default group:
  gloo on CPU, nccl on CUDA (each process then uses ``cuda:<LOCAL_RANK>``).
* **One global batch.** A recipe's ``batch_size`` stays the *global* batch: every rank draws
  the same global batch from a sampling stream that all ranks share (:class:`BatchSharder`)
  and keeps its ``1 / world_size`` slice. The drawing is repeated on every rank, which costs
  little next to an update, and in exchange a run on ``W`` processes sees exactly the batches
  of the one-process run at the same ``batch_size``. Everything else a loss draws at random
  (CQL's random actions, a GAN's noise, target smoothing) comes from each rank's own stream,
  so the ranks' noise is independent.
* **Gradients.** :class:`GradientAverager` hooks every optimiser of the recipe: before
  ``step()`` the gradients of its parameters are averaged over the ranks with one coalesced
  ``all_reduce`` per optimiser and dtype. This is the all-reduce that
  :class:`torch.nn.parallel.DistributedDataParallel` does, applied to the optimisers rather
  than to a module's ``forward``: TorchRL's loss modules call their networks through functional
  parameter copies (``LossModule.convert_to_functional``), which a DDP wrapper around the
  network would never see. It does not overlap communication with the backward pass as DDP's
  buckets do; for the package's small networks the one all-reduce per optimiser is cheap.
  Gradient clipping must see averaged gradients: use :func:`clip_grad_norm_`.
* **Buffers** (batch-norm statistics) stay per rank between checkpoints and are averaged over
  the ranks before each checkpoint (:func:`average_buffers`).

With a loss that draws nothing at random (GCBC's regression), a ``W``-process run therefore
equals the one-process run up to float summation order; with a stochastic loss it is the same
algorithm with independent noise per rank.

Reference: Li et al. (2020), "PyTorch Distributed: Experiences on Accelerating Data Parallel
Training", https://arxiv.org/abs/2006.15704 (the all-reduce of averaged gradients).

Examples:
    >>> info = current()
    >>> info.world_size, info.is_main       # a plain (not torchrun) process
    (1, True)
    >>> sharder = BatchSharder(info)
    >>> sharder.draw(lambda: torch.arange(8)).tolist()   # one process keeps the whole batch
    [0, 1, 2, 3, 4, 5, 6, 7]
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
import torch.distributed as dist

from torchrl_goalplan.training import rng_state, seed_everything, set_rng_state

__all__ = [
    "BatchSharder",
    "GradientAverager",
    "ProcessInfo",
    "average_buffers",
    "all_reduce_sum_",
    "average_gradients",
    "broadcast_",
    "broadcast_modules",
    "clip_grad_norm_",
    "current",
    "init_process_group",
    "launched_by_torchrun",
]

T = TypeVar("T")


@dataclass(frozen=True)
class ProcessInfo:
    """Where this process stands in the process group.

    Attributes:
        rank: global rank (0 for a single process).
        world_size: number of processes.
        local_rank: rank on this machine (the CUDA device index under torchrun).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Whether this is rank 0, the one that writes files and logs."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """Whether more than one process trains together."""
        return self.world_size > 1


def launched_by_torchrun() -> bool:
    """Whether ``torchrun`` (or a launcher like it) started this process with world size > 1."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def current() -> ProcessInfo:
    """This process's :class:`ProcessInfo` (a single process when no group is initialised)."""
    if not (dist.is_available() and dist.is_initialized()):
        return ProcessInfo()
    return ProcessInfo(
        dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0"))
    )


def init_process_group(device: str | torch.device = "cpu") -> ProcessInfo:
    """Join torchrun's process group, if torchrun started this process with world size > 1.

    gloo for CPU training, nccl for CUDA; on CUDA the process's current device becomes
    ``cuda:<LOCAL_RANK>``, so that ``"cuda"`` in a config means each rank's own GPU. Calling it
    again, or without torchrun, does nothing.

    Args:
        device: the device the recipe trains on.

    Returns:
        This process's place in the group.

    Raises:
        RuntimeError: if CUDA is asked for with more processes on a machine than GPUs.
    """
    if not launched_by_torchrun() or dist.is_initialized():
        return current()
    device = torch.device(device)
    backend = "gloo"
    if device.type == "cuda":
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if local_rank >= torch.cuda.device_count():
            raise RuntimeError(
                f"LOCAL_RANK {local_rank} needs a GPU, but this machine has "
                f"{torch.cuda.device_count()}: start at most that many processes per node"
            )
        torch.cuda.set_device(local_rank)
        backend = "nccl"
    dist.init_process_group(backend=backend)
    return current()


def all_reduce_sum_(tensor: torch.Tensor) -> torch.Tensor:
    """Sum ``tensor`` over the ranks in place (nothing in a single process); returns it.

    For statistics that must cover the global batch, such as a VQ-VAE's EMA codebook counts.
    """
    if current().distributed:
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


def broadcast_(tensor: torch.Tensor, src: int = 0) -> torch.Tensor:
    """Overwrite ``tensor`` with rank ``src``'s value in place (nothing in one process)."""
    if current().distributed:
        dist.broadcast(tensor, src=src)
    return tensor


def _coalesced_all_reduce_mean(tensors: list[torch.Tensor], world_size: int) -> None:
    """Average ``tensors`` over the ranks in place, one all_reduce per (device, dtype)."""
    groups: dict[tuple[torch.device, torch.dtype], list[torch.Tensor]] = {}
    for t in tensors:
        groups.setdefault((t.device, t.dtype), []).append(t)
    for group in groups.values():
        flat = torch.cat([t.reshape(-1) for t in group])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat.div_(world_size)
        offset = 0
        for t in group:
            n = t.numel()
            t.copy_(flat[offset : offset + n].view_as(t))
            offset += n


def average_gradients(params: Iterable[torch.Tensor]) -> None:
    """Average the gradients of ``params`` over the ranks (nothing in a single process).

    Every rank must call it with the same parameters having gradients, in the same order.

    Args:
        params: parameters; those whose ``grad`` is ``None`` are skipped.
    """
    info = current()
    if not info.distributed:
        return
    params = list(params)
    grads = [p.grad for p in params if p.grad is not None]
    if grads:
        _coalesced_all_reduce_mean(grads, info.world_size)
    _AVERAGED.update(id(p) for p in params)


#: Parameters whose gradients were averaged since the last optimiser step (by id).
_AVERAGED: set[int] = set()


def clip_grad_norm_(params: Iterable[torch.Tensor], max_norm: float) -> torch.Tensor:
    """:func:`torch.nn.utils.clip_grad_norm_` of the gradients averaged over the ranks.

    Clipping each rank's own gradient and then averaging would not be the clipping of the
    one-process run; this averages first (the optimiser's hook then skips these parameters).

    Args:
        params: the parameters.
        max_norm: the norm to clip to.

    Returns:
        The total norm before clipping.

    Examples:
        >>> w = torch.nn.Parameter(torch.ones(4)); w.grad = torch.full((4,), 2.0)
        >>> float(clip_grad_norm_([w], 1.0))
        4.0
    """
    params = list(params)
    average_gradients(params)
    return torch.nn.utils.clip_grad_norm_(params, max_norm)


class GradientAverager:
    """Averages each optimiser's gradients over the ranks right before its ``step()``.

    Args:
        optimizers: the recipe's optimisers.

    Examples:
        >>> w = torch.nn.Parameter(torch.ones(2))
        >>> opt = torch.optim.SGD([w], lr=1.0)
        >>> averager = GradientAverager({"w": opt})   # a no-op in one process
        >>> w.grad = torch.ones(2); opt.step(); w.tolist()
        [0.0, 0.0]
        >>> averager.remove()
    """

    def __init__(self, optimizers: Mapping[str, torch.optim.Optimizer]) -> None:
        self._handles = [opt.register_step_pre_hook(self._hook) for opt in optimizers.values()]

    @staticmethod
    def _hook(optimizer: torch.optim.Optimizer, args: Any, kwargs: Any) -> None:
        params = [p for group in optimizer.param_groups for p in group["params"]]
        pending = [p for p in params if id(p) not in _AVERAGED]
        average_gradients(pending)
        _AVERAGED.difference_update(id(p) for p in params)

    def remove(self) -> None:
        """Remove the hooks."""
        for handle in self._handles:
            handle.remove()
        self._handles.clear()


def broadcast_modules(modules: Mapping[str, torch.nn.Module], src: int = 0) -> None:
    """Copy rank ``src``'s parameters and buffers to every rank (as DDP does when it starts).

    Args:
        modules: the recipe's modules.
        src: the rank whose values win.
    """
    if not current().distributed:
        return
    for module in modules.values():
        for t in [*module.parameters(), *module.buffers()]:
            dist.broadcast(t.data, src=src)


def average_buffers(modules: Mapping[str, torch.nn.Module]) -> None:
    """Average the floating-point buffers (e.g. batch-norm statistics) over the ranks.

    Integer buffers (``num_batches_tracked``) are equal on every rank and left alone.

    Args:
        modules: the recipe's modules.
    """
    info = current()
    if not info.distributed:
        return
    floats = [b.data for m in modules.values() for b in m.buffers() if b.is_floating_point()]
    if floats:
        _coalesced_all_reduce_mean(floats, info.world_size)


class BatchSharder:
    """Draws training batches: the same global batch on every rank, this rank's slice of it.

    The batches come from a sampling RNG stream that every rank shares (all RNGs: torch, NumPy,
    Python); the rest of the update runs on the rank's own stream. In a single process
    :meth:`draw` just calls the sampler, on the one stream.

    Args:
        info: this process's place in the group.
    """

    def __init__(self, info: ProcessInfo) -> None:
        self.info = info
        self.shared_state: dict[str, Any] | None = None

    def split_streams(self, seed: int, step: int, rank_states: list | None = None) -> None:
        """Make the current RNG state the shared sampling stream; give this rank its own.

        Args:
            seed: the run's seed.
            step: the step the run is at (a resumed run derives fresh per-rank streams from
                it when the checkpoint's world size differs).
            rank_states: the ranks' own streams saved by a checkpoint of the same world size,
                or ``None`` to derive them from ``(seed, rank, step)``.
        """
        if not self.info.distributed:
            return
        self.shared_state = rng_state()
        if rank_states is not None and len(rank_states) == self.info.world_size:
            set_rng_state(rank_states[self.info.rank])
        else:
            seed_everything((seed * 1_000_003 + 7919 * (self.info.rank + 1) + step) % 2**31)

    def draw(self, sample: Callable[[], T]) -> T:
        """``sample()``'s global batch, cut to this rank's share along the first dimension.

        Args:
            sample: draws one global batch (a tensor or a TensorDict with the batch first).

        Returns:
            The batch (one process), or rows ``[r * n / W, (r + 1) * n / W)`` of it on rank
            ``r`` of ``W``.

        Raises:
            ValueError: if the global batch does not split evenly over the ranks.
        """
        if not self.info.distributed:
            return sample()
        own = rng_state()
        set_rng_state(self.shared_state)
        try:
            batch = sample()
        finally:
            self.shared_state = rng_state()
            set_rng_state(own)
        n, world = batch.shape[0], self.info.world_size
        if n % world:
            raise ValueError(
                f"the global batch of {n} does not split over {world} processes: choose a "
                f"batch size that is a multiple of the world size"
            )
        k = n // world
        return batch[self.info.rank * k : (self.info.rank + 1) * k]

    def state(self) -> dict[str, Any]:
        """The stream a one-process run would continue from (the shared one under torchrun)."""
        return self.shared_state if self.info.distributed else rng_state()
