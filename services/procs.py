"""Child processes, signals and waits, shared by every command, ``up``, the benchmarks and the tests.

:func:`start` execs a fresh interpreter (never a forked one holding a Zenoh session), by default as the
leader of its own process group, so that :func:`stop` can reap whatever it spawned with it (a ViZDoom
engine is a child of its actor and outlives an actor that crashed or was killed, holding memory and
/dev/shm). :func:`wait_until` polls a condition instead of sleeping a fixed time; :func:`listening`
is the condition "a TCP endpoint accepts connections". A process's own signals:
:func:`sigterm_as_interrupt` while it starts (services/cli.py), then :func:`stop_event`, which its main
loop polls to stop in order.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import IO, TypeVar

log = logging.getLogger("ncpdoom.procs")
T = TypeVar("T")


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM if the parent dies, so no process is left behind."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def start(
    argv: Sequence[str],
    output: Path | int | None = subprocess.DEVNULL,
    *,
    stderr: int | None = subprocess.STDOUT,
    cwd: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    group: bool = True,
    die_with_parent: bool = False,
) -> subprocess.Popen:
    """Exec ``argv`` with stdin from /dev/null.

    ``output``: a log file its stdout is appended to, ``subprocess.DEVNULL`` or None (inherited);
    ``stderr`` goes with stdout by default. ``group``: the child leads its own process group (Ctrl-C
    in the terminal then reaches only this process, which stops the child itself; :func:`stop` kills
    the group). ``die_with_parent``: the child gets SIGTERM when this process dies.
    """
    log_file: IO[bytes] | None = None
    stdout: IO[bytes] | int | None
    if isinstance(output, Path):
        stdout = log_file = open(output, "ab")  # noqa: SIM115 (closed below)
    else:
        stdout = output
    try:
        return subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=stderr,
            cwd=cwd,
            env=None if env is None else dict(env),
            process_group=0 if group else None,
            preexec_fn=_die_with_parent if die_with_parent else None,
        )
    finally:
        if log_file is not None:
            log_file.close()  # the child has its own copy of the descriptor


def stop(
    proc: subprocess.Popen | BaseProcess,
    timeout_s: float = 20.0,
    sig: int = signal.SIGTERM,
    *,
    group: bool = True,
    name: str | None = None,
) -> int:
    """Stop a child: ``sig``, wait up to ``timeout_s`` (0: SIGKILL at once, for a hung child), then
    SIGKILL; returns its exit status. With ``group`` (a child from :func:`start` with ``group=True``),
    whatever is left in its process group is SIGKILLed too, even if the wait is interrupted.

    A ``multiprocessing`` child gets ``terminate()`` (SIGTERM) and ``kill()``; it has no group of its own.
    """
    who = name or f"pid {proc.pid}"
    if isinstance(proc, BaseProcess):
        if proc.is_alive() and timeout_s > 0:
            proc.terminate()
            proc.join(timeout_s)
        if proc.is_alive():
            log.warning("%s did not stop in %.0f s: killing it", who, timeout_s)
            proc.kill()
        proc.join()
        assert proc.exitcode is not None  # joined
        return proc.exitcode
    try:
        if proc.poll() is None and timeout_s <= 0:
            proc.kill()
        elif proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s: killing it", who, timeout_s)
                proc.kill()
        return proc.wait()
    finally:
        if group:
            # while any member is left the group's id is not reused, so this reaches only that group
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)


class WaitTimeout(TimeoutError):
    """:func:`wait_until` ran out of time."""


def wait_until(
    probe: Callable[[], T],
    what: str,
    timeout_s: float = 30.0,
    *,
    poll_s: float = 0.05,
    detail: Callable[[], str] | None = None,
    error: type[Exception] = WaitTimeout,
) -> T:
    """Call ``probe`` every ``poll_s`` until it returns something truthy, and return that.

    After ``timeout_s``: ``error`` ("timed out after N s waiting for WHAT", then ``detail()``, e.g. the
    children's logs). The probe runs at least once.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = probe()
        if value:
            return value
        if time.monotonic() >= deadline:
            extra = f"\n{detail()}" if detail is not None else ""
            raise error(f"timed out after {timeout_s:g} s waiting for {what}{extra}")
        time.sleep(poll_s)


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a Zenoh endpoint over TCP (``tcp/`` or ``tls/HOST:PORT``, IPv6 in brackets),
    else None."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if proto not in ("tcp", "tls") or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def listening(endpoint: str, connect_timeout_s: float = 0.2) -> bool:
    """True if a TCP endpoint (``tcp/HOST:PORT``) accepts a connection now; False for any other."""
    address = tcp_address(endpoint)
    if address is None:
        return False
    try:
        socket.create_connection(address, connect_timeout_s).close()
    except OSError:
        return False
    return True


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread while :func:`sigterm_as_interrupt` is in force."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated(signal.Signals(signum).name)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM stops the code inside the way Ctrl-C does (:class:`Terminated`, a KeyboardInterrupt), so
    its ``finally`` blocks run: ViZDoom engines are closed instead of left running until they notice
    their parent is gone. A service replaces it with its own stop handler once it is up
    (:func:`stop_event`). The previous handler comes back afterwards (tests call the entry points)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


class StopEvent(threading.Event):
    """Set by SIGTERM or SIGINT; :attr:`signum` says which (None while unset, or set by the code)."""

    signum: int | None = None

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else "a stop"


def stop_event() -> StopEvent:
    """An event set by SIGTERM or SIGINT (handlers installed only when called from the main thread).

    Every wait of a process that has one polls it (a wait for a router, for weights, for a child), so a
    stop ends any wait within about a second (services/bus.py: :func:`~services.bus.open_session`)."""
    event = StopEvent()

    def handler(signum: int, frame: object) -> None:
        log.info("%s received: stopping", signal.Signals(signum).name)
        event.signum = signum
        event.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
    return event


def ignore_sigterm() -> None:
    """From now on SIGTERM does nothing (while an ordered stop must not be cut short); main thread only."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def interrupted_exit_code(exc: KeyboardInterrupt) -> int:
    """The shell's status for a process stopped by the signal: 143 for SIGTERM, 130 for Ctrl-C."""
    return 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)


def stopped_exit_code(stop: threading.Event) -> int:
    """A one-shot command's status when ``stop`` ended it: the shell's for its signal, as
    :func:`interrupted_exit_code` (143 for SIGTERM, 130 for Ctrl-C, and 130 for a stop without one)."""
    signum = getattr(stop, "signum", None)
    return 128 + (signum if signum is not None else signal.SIGINT)


def lower_priority(nice: int, idle: bool) -> None:
    """Lower this process's CPU priority before it starts its threads and children, which inherit it:
    ``nice`` more niceness, and with ``idle`` Linux's SCHED_IDLE policy (a core only when no other
    process wants it; nothing where the OS has no such policy)."""
    if nice:
        os.nice(nice)
    if idle and hasattr(os, "SCHED_IDLE"):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def can_run(*argv: str, timeout_s: float = 20.0) -> str | None:
    """None if the command runs here (exit 0), else why not: its error output or exit status."""
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    return None if done.returncode == 0 else (done.stderr.strip() or f"exit {done.returncode}")
