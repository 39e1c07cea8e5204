"""Freeze one thread of a running process, and only that one: the main loop of a service hangs while its
other threads (Zenoh's, which keep its session and liveliness token) run on.

The kernel does it: the test process attaches to the thread with ``PTRACE_SEIZE`` and stops it with
``PTRACE_INTERRUPT``, as a debugger pauses a thread; ``PTRACE_DETACH`` lets it go on. Nothing in the
service knows. A SIGSTOP would stop every thread of the process, Zenoh's too, which is another fault.
Linux only, and the tracer must be allowed to trace the process (root, or a child of this process
where Yama's ptrace_scope is 1): :func:`unavailable` says why not here, for a skip.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import subprocess
import sys
import time
from collections.abc import Iterator

PTRACE_DETACH = 17
PTRACE_SEIZE = 0x4206
PTRACE_INTERRUPT = 0x4207
WALL = 0x40000000  # __WALL: wait for any child or tracee, thread or not


def _libc() -> ctypes.CDLL:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.ptrace.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p]
    libc.ptrace.restype = ctypes.c_long
    return libc


def _ptrace(request: int, tid: int) -> None:
    if _libc().ptrace(request, tid, None, None) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"ptrace({request:#x}, {tid}): {os.strerror(err)}")


def thread_state(pid: int, tid: int) -> str:
    """The kernel's one-letter state of thread ``tid`` of ``pid`` (R, S, D, t for traced-stopped...)."""
    with open(f"/proc/{pid}/task/{tid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0]


@contextlib.contextmanager
def frozen(pid: int, tid: int | None = None) -> Iterator[None]:
    """Thread ``tid`` of ``pid`` (default: its main thread) stopped for the block; it runs again after.
    Enter and leave on the same thread of this process (ptrace binds a tracee to one tracer thread)."""
    tid = pid if tid is None else tid
    _ptrace(PTRACE_SEIZE, tid)
    try:
        _ptrace(PTRACE_INTERRUPT, tid)
        _, status = os.waitpid(tid, WALL)
        if not os.WIFSTOPPED(status):
            raise OSError(f"thread {tid} did not stop (wait status {status:#x})")
        yield
    finally:
        with contextlib.suppress(OSError):
            _ptrace(PTRACE_DETACH, tid)


def unavailable() -> str | None:
    """None if :func:`frozen` works here (tried on a child), else why not, in one line."""
    if not sys.platform.startswith("linux"):
        return "freezing one thread needs Linux's ptrace"
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        time.sleep(0.2)
        with frozen(child.pid):
            if thread_state(child.pid, child.pid) != "t":
                return "a thread attached with PTRACE_SEIZE did not stop on PTRACE_INTERRUPT"
    except OSError as exc:
        return f"cannot stop one thread with ptrace here: {exc}"
    finally:
        child.kill()
        child.wait()
    return None
