# SPDX-License-Identifier: MIT
"""What keeps a run folder whole when clusters and people interrupt it.

Three pieces, used by the training engine (:func:`torchrl_goalplan.recipes.train`) and the
``torchrl-goalplan`` command, and usable in a script of one's own:

* :class:`RunLock`: one writer per run folder. ``train`` and ``eval`` hold ``run.lock``, a
  file created atomically that names the host, the pid and the start time of its holder; a
  second command on the same folder stops at once with :class:`RunInUseError`. A lock left by
  a dead process of the same host is taken over with a warning, and so is one of another host
  whose holder stopped refreshing it (the holder touches the file every ``heartbeat`` seconds).
  Readers (``aggregate``, :func:`~torchrl_goalplan.recipes.load_run`) take no lock.
* :class:`StopRequest`: SIGTERM and SIGINT (what Slurm, Kubernetes and Ctrl-C send) become a
  request to stop after the current update; the engine then writes a checkpoint and raises
  :class:`Preempted`. A second Ctrl-C interrupts at once.
* :func:`watch_parent`: under ``torchrun``, a rank whose agent dies (``kill -9`` of the agent
  does not reach the ranks, which are not in its process group) requests a stop, and exits
  hard ``grace`` seconds later if it is stuck, instead of training on as an orphan.

Example:
    >>> import tempfile
    >>> run = tempfile.mkdtemp()
    >>> with RunLock(run) as lock:
    ...     holder = RunLock.holder(run)
    ...     holder.pid == os.getpid()
    True
    >>> RunLock.holder(run) is None   # released on leaving the block
    True
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from types import FrameType
from typing import Any

__all__ = [
    "LockHolder",
    "Preempted",
    "RunInUseError",
    "RunLock",
    "StopRequest",
    "watch_parent",
]

#: The lock's file name inside a run folder.
LOCK_NAME = "run.lock"


class RunInUseError(RuntimeError):
    """Another live process holds the run folder's lock."""


class Preempted(RuntimeError):
    """Training stopped on a signal after writing a checkpoint; the same command resumes it.

    Attributes:
        signum: the signal that asked for the stop (SIGTERM for a dead torchrun agent).
        step: the step of the checkpoint written.
        checkpoint: its path (``None`` on ranks other than 0).
    """

    def __init__(self, signum: int, step: int, checkpoint: Path | None, why: str) -> None:
        self.signum, self.step, self.checkpoint = signum, step, checkpoint
        where = f"; checkpoint {checkpoint}" if checkpoint is not None else ""
        super().__init__(
            f"stopped by {why} at step {step}{where}; run the same command again to resume"
        )

    @property
    def exit_code(self) -> int:
        """``128 + signum``, the status a shell reports for a process ended by the signal."""
        return 128 + self.signum


def _process_start(pid: int) -> str | None:
    """The kernel's start time of ``pid`` (clock ticks since boot), to tell a reused pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # the command name (field 2) may hold spaces and parentheses: split after its last ')'
    return stat.rsplit(")", 1)[1].split()[19]


def _alive(pid: int, start: str | None) -> bool:
    """Whether ``pid`` runs and is still the process that started at ``start``."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    now = _process_start(pid)
    return start is None or now is None or now == start


@dataclass(frozen=True)
class LockHolder:
    """Who holds a run folder's lock, as written in ``run.lock``.

    Attributes:
        host: the holder's host name.
        pid: its process id.
        started: when it took the lock (seconds since the epoch).
        command: its command line.
        proc_start: the kernel's start time of the pid (tells a reused pid apart).
    """

    host: str
    pid: int
    started: float
    command: str = ""
    proc_start: str | None = None

    def describe(self) -> str:
        """``pid 123 on host h (since 2026-12-22 10:00:00, `torchrl-goalplan train ...`)``."""
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.started))
        cmd = f", `{self.command}`" if self.command else ""
        return f"pid {self.pid} on host {self.host} (since {since}{cmd})"


#: Locks this process holds: path -> [lock, depth]. Taking a held lock again nests.
_HELD: dict[Path, list[Any]] = {}
_HELD_GUARD = threading.Lock()


class RunLock:
    """One writer per run folder: an exclusive, re-entrant lock file ``run.lock``.

    The file is created with ``os.link`` from a complete temporary file, so that it exists
    whole or not at all, and two processes that race for it cannot both win. While held, a
    daemon thread refreshes its modification time every ``heartbeat`` seconds.

    A lock found in place is taken over, with a warning naming the former holder, when its
    holder is known to be gone: a pid of this host that no longer runs (or now belongs to
    another process), or a lock of another host not refreshed for ``stale_after`` seconds.
    Otherwise :meth:`acquire` raises :class:`RunInUseError` naming the folder, the pid and
    the host. Taking a lock this process already holds nests (released by the last release).

    Args:
        run_dir: the run folder (created if missing).
        heartbeat: seconds between refreshes of the lock file while held.
        stale_after: seconds without a refresh after which another host's lock is stale; it
            must be well above ``heartbeat``.
        command: the holder's command line to record (default: this process's ``sys.argv``).

    Raises:
        ValueError: if ``stale_after`` is not above twice ``heartbeat``.

    Example:
        >>> import tempfile
        >>> run = tempfile.mkdtemp()
        >>> first = RunLock(run).acquire()
        >>> with RunLock(run):          # the same process: nests
        ...     pass
        >>> first.release()
    """

    def __init__(
        self,
        run_dir: str | Path,
        *,
        heartbeat: float = 30.0,
        stale_after: float = 600.0,
        command: str | None = None,
    ) -> None:
        if stale_after <= 2 * heartbeat:
            raise ValueError(
                f"stale_after ({stale_after} s) must be above twice heartbeat ({heartbeat} s)"
            )
        self.path = (Path(run_dir) / LOCK_NAME).absolute()
        self.heartbeat, self.stale_after = heartbeat, stale_after
        if command is None:
            import sys

            command = " ".join(sys.argv)
        self.command = command
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def holder(run_dir: str | Path) -> LockHolder | None:
        """The holder recorded in ``run_dir/run.lock`` (``None`` without a lock).

        Raises:
            RunInUseError: if the file exists but cannot be read as a lock (it is never
                removed: a person must look at it).
        """
        path = Path(run_dir) / LOCK_NAME
        try:
            fields = json.loads(path.read_text())
            return LockHolder(**fields)
        except FileNotFoundError:
            return None
        except (OSError, ValueError, TypeError) as err:
            raise RunInUseError(
                f"{path} exists but is not a lock of torchrl_goalplan ({err}); if no command "
                "uses the run folder, remove that file"
            ) from err

    def _mine(self) -> LockHolder:
        pid = os.getpid()
        return LockHolder(
            host=socket.gethostname(),
            pid=pid,
            started=time.time(),
            command=self.command,
            proc_start=_process_start(pid),
        )

    def _stale_reason(self, holder: LockHolder) -> str | None:
        """Why ``holder``'s lock can be taken over, or ``None`` if it may be live."""
        if holder.host == socket.gethostname():
            if not _alive(holder.pid, holder.proc_start):
                return "its process no longer runs"
            return None
        try:
            age = time.time() - self.path.stat().st_mtime
        except FileNotFoundError:
            return "it was just released"
        if age > self.stale_after:
            return f"it was last refreshed {age:.0f} s ago (stale after {self.stale_after:.0f} s)"
        return None

    def acquire(self) -> RunLock:
        """Take the lock (or nest in this process's own).

        Returns:
            ``self``.

        Raises:
            RunInUseError: if a live process holds it.
        """
        with _HELD_GUARD:
            held = _HELD.get(self.path)
            if held is not None:
                held[1] += 1
                return self
            self.path.parent.mkdir(parents=True, exist_ok=True)
            mine = self._mine()
            for _ in range(10):  # a few rounds: another process may race for a stale lock
                if self._create(mine):
                    break
                holder = self.holder(self.path.parent)
                if holder is None:
                    continue
                reason = self._stale_reason(holder)
                if reason is None:
                    raise RunInUseError(
                        f"{self.path.parent} is in use by {holder.describe()}; wait for it to "
                        f"finish, stop it, or choose another run folder (lock: {self.path})"
                    )
                warnings.warn(
                    f"{self.path.parent}: taking over the lock of {holder.describe()}: {reason}",
                    stacklevel=2,
                )
                self._discard_stale()
            else:
                raise RunInUseError(f"could not take {self.path}: other processes keep racing")
            _HELD[self.path] = [self, 1]
        self._stop.clear()
        self._thread = threading.Thread(target=self._refresh, name="run-lock", daemon=True)
        self._thread.start()
        return self

    def _create(self, holder: LockHolder) -> bool:
        """Create the lock file whole (link from a written temporary), or ``False``."""
        tmp = self.path.with_name(f"{LOCK_NAME}.{holder.pid}.{threading.get_ident()}.tmp")
        tmp.write_text(json.dumps(asdict(holder)) + "\n")
        try:
            os.link(tmp, self.path)
            return True
        except FileExistsError:
            return False
        finally:
            tmp.unlink(missing_ok=True)

    def _discard_stale(self) -> None:
        """Move a stale lock aside atomically (one of several racing processes wins)."""
        aside = self.path.with_name(f"{LOCK_NAME}.stale.{os.getpid()}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return
        aside.unlink(missing_ok=True)

    def _refresh(self) -> None:
        while not self._stop.wait(self.heartbeat):
            try:
                os.utime(self.path)
            except OSError:  # the folder went away: nothing left to refresh
                return

    def release(self) -> None:
        """Release one level of the lock; the last removes ``run.lock`` if it is still ours."""
        with _HELD_GUARD:
            held = _HELD.get(self.path)
            if held is None:
                return
            held[1] -= 1
            if held[1] > 0:
                return
            del _HELD[self.path]
            owner = held[0]
        owner._stop.set()
        try:
            holder = self.holder(self.path.parent)
        except RunInUseError:
            return
        if holder is not None and holder.pid == os.getpid():
            if holder.host == socket.gethostname():
                self.path.unlink(missing_ok=True)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


_SIGNAL_NAMES = {signal.SIGTERM: "SIGTERM", signal.SIGINT: "SIGINT"}


class StopRequest:
    """SIGTERM / SIGINT as a request to stop at the next step boundary.

    Inside the ``with`` block the signals set :attr:`signum` instead of ending the process;
    the loop that owns the block checks :attr:`requested` after each update, checkpoints, and
    stops. A second SIGINT raises :class:`KeyboardInterrupt` at once (an impatient Ctrl-C).
    The former handlers come back when the block ends. Outside the main thread, where Python
    cannot set signal handlers, only :meth:`request` (e.g. from :func:`watch_parent`) works.

    Args:
        signals: the signals to catch.

    Example:
        >>> with StopRequest() as stop:
        ...     os.kill(os.getpid(), signal.SIGTERM)
        ...     stop.requested, stop.reason
        (True, 'SIGTERM')
    """

    def __init__(self, signals: Iterable[int] = (signal.SIGTERM, signal.SIGINT)) -> None:
        self.signals = tuple(signals)
        self.signum: int | None = None
        self.reason = ""
        self._former: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        """Whether a stop was asked for."""
        return self.signum is not None

    def request(self, signum: int = signal.SIGTERM, reason: str | None = None) -> None:
        """Ask for a stop (what the signal handler does).

        Args:
            signum: the signal it stands for (sets the exit status, ``128 + signum``).
            reason: what asked, for the message (default: the signal's name).
        """
        if signum == signal.SIGINT and self.signum == signal.SIGINT:
            raise KeyboardInterrupt
        if self.signum is None:
            self.signum = signum
            self.reason = reason or _SIGNAL_NAMES.get(signum, f"signal {signum}")

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.request(signum)

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                self._former[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._former.items():
            signal.signal(sig, handler)
        self._former.clear()


def watch_parent(
    on_death: Callable[[], None], *, interval: float = 0.5, grace: float = 20.0
) -> threading.Thread:
    """Call ``on_death`` when this process's parent dies; exit hard ``grace`` seconds later.

    The death shows as a change of ``os.getppid()`` (the orphan is re-parented), polled every
    ``interval`` seconds by a daemon thread. (The kernel's parent-death signal is not used:
    it fires when the parent's *thread* ends, which a launcher's worker thread may do while
    the launcher lives on.) After ``on_death`` the process has ``grace`` seconds to checkpoint
    and stop by itself, then :func:`os._exit` ends it with status 143.

    Args:
        on_death: called once, from the watching thread.
        interval: seconds between polls of the parent's pid.
        grace: seconds between ``on_death`` and the hard exit.

    Returns:
        The daemon thread that watches.

    Example:
        >>> t = watch_parent(lambda: None)   # the parent (this test runner) lives on
        >>> t.daemon
        True
    """
    parent = os.getppid()

    def run() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        on_death()
        time.sleep(grace)
        os._exit(128 + signal.SIGTERM)

    thread = threading.Thread(target=run, name="parent-watch", daemon=True)
    thread.start()
    return thread
