# SPDX-License-Identifier: MIT
"""Helpers under the training engine and the examples.

Seeding, resumable RNG state, atomic checkpoints, progress bars and confidence intervals for
reported numbers.

They are deliberately plain functions: :mod:`torchrl_goalplan.recipes.engine` and the scripts in
``examples/`` own their loops, these only make "stop and resume bit for bit" and "report a
number with its interval" one line each.

Example:
    >>> import tempfile, pathlib, torch
    >>> from torchrl_goalplan.training import save_checkpoint, latest_checkpoint
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = save_checkpoint(d, 10, {"w": torch.ones(2)}, keep=2)
    >>> _ = save_checkpoint(d, 20, {"w": torch.zeros(2)}, keep=2)
    >>> latest_checkpoint(d).name
    'step_000000020.pt'
    >>> lo, hi = wilson_interval(19, 20)
    >>> round(lo, 3), round(hi, 3)
    (0.764, 0.991)
"""

from __future__ import annotations

import math
import os
import random
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "CheckpointError",
    "atomic_save",
    "atomic_write_text",
    "checkpoints",
    "latest_checkpoint",
    "load_checkpoint",
    "mean_confidence_interval",
    "progress_bar",
    "rng_state",
    "save_checkpoint",
    "seed_everything",
    "set_rng_state",
    "wilson_interval",
]


#: Seconds between progress-bar updates when the output is not a terminal (a log file).
PROGRESS_INTERVAL_NOT_A_TTY = 30.0


def progress_bar(iterable: Iterable | None = None, **kwargs: Any) -> Any:
    """A tqdm bar that stays readable when its output goes to a file.

    On a terminal it is plain ``tqdm``. Otherwise (a log file, a pipe, CI) it redraws at most
    every :data:`PROGRESS_INTERVAL_NOT_A_TTY` seconds, in ASCII and at a fixed width, instead
    of writing hundreds of carriage-return updates into the log.

    Args:
        iterable: what to iterate over (``None``: update the bar by hand).
        **kwargs: passed to ``tqdm`` (``desc``, ``total``, ``initial``, ``disable``, ``file``,
            ...); an explicit ``mininterval`` wins.

    Returns:
        The ``tqdm`` bar.

    Example:
        >>> import io
        >>> out = io.StringIO()
        >>> for _ in progress_bar(range(1000), file=out, desc="demo"):
        ...     pass
        >>> out.getvalue().count(chr(13)) <= 3  # carriage returns: first and last draws
        True
    """
    from tqdm.auto import tqdm

    stream = kwargs.get("file") or sys.stderr
    is_tty = bool(getattr(stream, "isatty", lambda: False)())
    if not is_tty:
        kwargs.setdefault("mininterval", PROGRESS_INTERVAL_NOT_A_TTY)
        kwargs.setdefault("maxinterval", max(PROGRESS_INTERVAL_NOT_A_TTY, kwargs["mininterval"]))
        kwargs.setdefault("ascii", True)
        kwargs.setdefault("ncols", 100)
        from tqdm import tqdm  # the plain bar: tqdm.auto may pick a notebook widget
    return tqdm(iterable, **kwargs)


def seed_everything(seed: int) -> None:
    """Seeds Python's ``random``, NumPy's global RNG and torch.

    Args:
        seed: the seed.

    Example:
        >>> seed_everything(0); a = torch.rand(1); seed_everything(0)
        >>> bool(torch.equal(a, torch.rand(1)))
        True
    """
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """Every global RNG state a trainer draws from (torch CPU/CUDA, NumPy, Python).

    Returns:
        a dict to store in a checkpoint and give back to :func:`set_rng_state`.

    Example:
        >>> s = rng_state(); a = torch.rand(2); set_rng_state(s)
        >>> bool(torch.equal(a, torch.rand(2)))
        True
    """
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restores a state saved by :func:`rng_state`.

    Args:
        state: the dict :func:`rng_state` returned.
    """
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class CheckpointError(RuntimeError):
    """A checkpoint could not be written, or a file on disk is not a readable checkpoint."""


def _fsync_dir(folder: Path) -> None:
    """Make a rename inside ``folder`` durable (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _cause(err: BaseException) -> str:
    """``err`` in a few words: the OS's reason and errno name for an ``OSError``."""
    if isinstance(err, OSError) and err.errno is not None:
        import errno

        return f"{err.strerror or err} ({errno.errorcode.get(err.errno, err.errno)})"
    return f"{type(err).__name__}: {err}"


def atomic_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` through a temporary file in the same folder, an fsync and a rename.

    A crash or a failed write (disk full, no permission) never leaves a half-written file at
    ``path``, and the previous file at ``path`` survives until the new one is complete. The
    temporary file is removed when the write fails.

    Args:
        obj: anything ``torch.save`` accepts.
        path: destination.

    Returns:
        the destination path.

    Raises:
        CheckpointError: naming ``path`` and the cause, if the file could not be written.
    """
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except Exception as err:
        tmp.unlink(missing_ok=True)
        raise CheckpointError(f"could not write {path}: {_cause(err)}") from err
    _fsync_dir(path.parent)
    return path


def atomic_write_text(text: str, path: str | Path) -> Path:
    """Writes a text file through a temporary file and a rename.

    Args:
        text: the content.
        path: destination.

    Returns:
        the destination path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Any:
    """``torch.load`` of a checkpoint, with one error type for every way a file can be broken.

    Args:
        path: the file.
        map_location: where tensors are loaded.

    Returns:
        What was saved.

    Raises:
        CheckpointError: naming the file and the cause, if it is truncated, corrupt or unreadable.
    """
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # torch raises RuntimeError, EOFError, UnpicklingError, ...
        raise CheckpointError(f"{path} is not a readable checkpoint ({_cause(err)})") from err


def latest_checkpoint(ckpt_dir: str | Path) -> Path | None:
    """The ``step_*.pt`` file with the highest step in ``ckpt_dir``, or ``None``."""
    found = checkpoints(ckpt_dir)
    return found[-1] if found else None


def checkpoints(ckpt_dir: str | Path) -> list[Path]:
    """The ``step_*.pt`` files of ``ckpt_dir``, oldest first (names sort by step)."""
    return sorted(Path(ckpt_dir).glob("step_*.pt"))


def save_checkpoint(ckpt_dir: str | Path, step: int, payload: dict, keep: int = 2) -> Path:
    """Writes ``step_<step>.pt`` atomically, then prunes all but the newest ``keep``.

    Nothing is pruned when the write fails, so the previous checkpoints stay loadable.

    Args:
        ckpt_dir: checkpoint folder (created if missing).
        step: the step number, zero-padded in the file name so names sort by step.
        payload: what to save.
        keep: how many checkpoints to keep (>= 1).

    Returns:
        the path written.

    Raises:
        ValueError: if ``keep`` < 1.
        CheckpointError: naming the path and the cause, if the write failed.
    """
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    ckpt_dir = Path(ckpt_dir)
    path = atomic_save(payload, ckpt_dir / f"step_{step:09d}.pt")
    for old in checkpoints(ckpt_dir)[:-keep]:
        old.unlink()
    return path


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for ``z=1.96``).

    Args:
        successes: number of successes.
        n: number of trials (``0`` gives the uninformative ``(0, 1)``).
        z: normal quantile.

    Returns:
        ``(low, high)`` in [0, 1].
    """
    if n == 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mean_confidence_interval(
    values: Sequence[float], z: float = 1.96
) -> tuple[float, float, float]:
    """Mean and normal-approximation interval ``mean +- z * std / sqrt(n)``.

    Args:
        values: samples (for example per-episode returns or per-seed scores).
        z: normal quantile.

    Returns:
        ``(mean, low, high)``; with one value the interval collapses to the mean.

    Example:
        >>> mean_confidence_interval([1.0, 2.0, 3.0])[0]
        2.0
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("mean_confidence_interval needs at least one value")
    mean = float(x.mean())
    if x.size == 1:
        return mean, mean, mean
    half = z * float(x.std(ddof=1)) / math.sqrt(x.size)
    return mean, mean - half, mean + half
