"""One writer per run directory: an advisory lock on ``RUN_DIR/learner.lock``.

The writer (a learner, ``ncpdoom serial``) holds ``fcntl.flock(LOCK_EX)`` on the lock file for as long
as it runs, and writes its pid, host and start time into it. The kernel drops a flock when the last
descriptor of it closes, so a writer that dies, even by SIGKILL, never leaves a stale lock: the file
stays, its lock does not. The descriptor is not inherited by child processes (Python opens files
non-inheritable), so nothing the writer starts can keep the lock alive after it. Two containers that
mount the same volume on one host share the kernel's locks too.

A second writer gets :class:`RunDirLocked` at once (no waiting), naming the holder from the file.

Exit statuses of a learner that must not start (with those of ``services/bus.py``): a checkpoint that
cannot be resumed (4), a run directory that another writer holds (7), a checkpoint that does not fit
the configured model (8). ``ncpdoom up`` does not restart a learner that exited with 7 or 8: another
try would meet the same.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
from pathlib import Path
from types import TracebackType
from typing import Any

LOCK_FILE = "learner.lock"  # the writer of checkpoints: a learner, or `ncpdoom serial`
EXIT_CANNOT_RESUME = 4
EXIT_LOCKED = 7
EXIT_MISFIT = 8
FINAL_EXITS = (EXIT_LOCKED, EXIT_MISFIT)  # retrying cannot help


class RunDirLocked(RuntimeError):
    """Another live process holds the run directory."""

    def __init__(self, run_dir: Path, holder: dict[str, Any]) -> None:
        self.run_dir = run_dir
        self.holder = holder
        super().__init__(f"{run_dir} is in use by {describe_holder(holder)}")


def describe_holder(holder: dict[str, Any]) -> str:
    """``"ncpdoom learner pid 4242 on host box, since 2026-12-24 12:00:03 UTC"`` (what is known of it)."""
    if not holder:
        return "another process (its details are not written yet)"
    what = str(holder.get("role") or "a process")
    text = f"{what} pid {holder.get('pid', '?')} on host {holder.get('host', '?')}"
    started = holder.get("started")
    if isinstance(started, int | float):
        text += ", since " + time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(started))
    return text


def read_holder(run_dir: str | Path) -> dict[str, Any]:
    """What the lock file says of its last holder ({} if nothing readable): it may no longer hold it."""
    try:
        data = json.loads((Path(run_dir) / LOCK_FILE).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


class RunDirLock:
    """``with RunDirLock(run_dir, "ncpdoom learner"):`` the run directory is this process's alone.

    :meth:`acquire` raises :class:`RunDirLocked` at once when another process holds it.
    """

    def __init__(self, run_dir: str | Path, role: str) -> None:
        self.run_dir = Path(run_dir)
        self.role = role
        self.path = self.run_dir / LOCK_FILE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> RunDirLock:
        if self._fd is not None:
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)  # never truncate: it names the holder
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunDirLocked(self.run_dir, self._holder_of_locked()) from None
        except BaseException:
            os.close(fd)
            raise
        me = {"role": self.role, "pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
        data = (json.dumps(me) + "\n").encode()
        with contextlib.suppress(OSError):  # a full disk: locked all the same, the holder unnamed
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
        self._fd = fd
        return self

    def _holder_of_locked(self) -> dict[str, Any]:
        """The holder's record; it writes it just after it locks, so wait a moment for it if empty."""
        for _ in range(20):
            holder = read_holder(self.run_dir)
            if holder:
                return holder
            time.sleep(0.05)
        return {}

    def release(self) -> None:
        """Unlock (the file stays: removing it would race a writer that just opened it)."""
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunDirLock:
        return self.acquire()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()
