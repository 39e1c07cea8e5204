"""Helpers for tests that run real service processes over real Zenoh on loopback.

Every child is a fresh interpreter (``subprocess``: fork + exec, never a forked interpreter holding a
Zenoh session), started in its own process group so that whatever it spawned (a ViZDoom engine is a
child process of its actor) can be reaped with it: :func:`stop_tree` sends SIGTERM, waits, SIGKILLs,
and then SIGKILLs the group. :func:`leftovers` scans the process table for anything a test left behind.
:func:`routed` starts a router on a free port beside which a test starts its services (and
:func:`routed_client` adds the test's own session to it); both stop and check everything on leaving.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, Generic, TypeVar

import psutil
import zenoh

from common.config import NetConfig
from services import bus
from services import procs as services_procs

REPO = Path(__file__).resolve().parents[1]
TAG_VAR = "NCPDOOM_TEST_TAG"  # set in every child's environment: its descendants inherit it
T = TypeVar("T")


def new_tag() -> str:
    return uuid.uuid4().hex


def child_env(tag: str) -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1", TAG_VAR: tag}


def stop_tree(proc: subprocess.Popen, timeout: float = 20.0, sig: int = signal.SIGTERM) -> int:
    """Stop a child started with ``process_group=0``: ``sig``, wait, SIGKILL; then kill its group."""
    return services_procs.stop(proc, timeout, sig)


class Procs:
    """Subprocesses started by a test, each logging to its own file; :meth:`stop_all` stops them all."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        log_dir.mkdir(parents=True, exist_ok=True)
        self.tag = new_tag()
        self.procs: dict[str, subprocess.Popen] = {}
        self.seen: list[psutil.Process] = []  # every process observed in a child's tree

    def start(self, name: str, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        if name in self.procs and self.procs[name].poll() is None:
            raise AssertionError(f"{name} is already running")
        proc = services_procs.start(
            [sys.executable, *args], self.log_path(name), cwd=REPO, env={**child_env(self.tag), **(env or {})}
        )
        self.procs[name] = proc
        return proc

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    def log(self, name: str) -> str:
        p = self.log_path(name)
        return p.read_text(errors="replace") if p.is_file() else ""

    def logs(self, tail: int = 3000) -> str:
        files = sorted(self.log_dir.glob("*.log"))
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-tail:]}" for p in files)

    def remember_tree(self) -> None:
        """Note every descendant of every child now (e.g. the engines) so that it can be checked later."""
        for proc in self.procs.values():
            self.seen += [p for p in tree(proc.pid) if p not in self.seen]

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        self.remember_tree()
        return stop_tree(self.procs[name], timeout, sig)

    def stop_all(self) -> None:
        self.remember_tree()
        for name in reversed(list(self.procs)):
            stop_tree(self.procs[name])

    def assert_alive(self, names: Iterable[str] | None = None) -> None:
        """AssertionError (with the logs) if a child of ``names`` (every one started, by default) exited."""
        dead = {n: self.procs[n].poll() for n in (self.procs if names is None else names)}
        dead = {n: code for n, code in dead.items() if code is not None}
        assert not dead, f"died: {dead}\n{self.logs()}"

    def wait_alive(
        self, probe: Callable[[], T | None], what: str, timeout: float, names: Iterable[str] | None = None
    ) -> T:
        """:func:`wait_for` ``probe``, failing at once if a child of ``names`` (default: all) exited."""
        names = None if names is None else list(names)

        def checked() -> T | None:
            self.assert_alive(names)
            return probe()

        return wait_for(checked, what, timeout, self.logs)


@contextlib.contextmanager
def routed(base: Path, *router_args: str) -> Iterator[tuple[Procs, str]]:
    """A router on a free loopback port (started with ``router_args`` too) and the :class:`Procs`
    (logging under ``base/logs``) to start services beside it. On leaving, every child is stopped; on a
    clean exit nothing that names ``base`` or the endpoint, or carries the tag, may be left running (else
    it is killed and this fails)."""
    endpoint = bus.free_tcp_endpoint()
    procs = Procs(base / "logs")
    try:
        procs.start("router", "-m", "services.router", "--listen", endpoint, *router_args)
        wait_port(endpoint)
        yield procs, endpoint
    finally:
        procs.stop_all()
    assert_all_gone(procs.seen, str(base), endpoint, tag=procs.tag)


def client(endpoint: str, run: str, **options: Any) -> zenoh.Session:
    """A test's own session to the router at ``endpoint`` (30 s to connect), for the run ``run``."""
    return bus.open_session(NetConfig(run=run, connect=[endpoint], connect_timeout_s=30), **options)


@contextlib.contextmanager
def routed_client(base: Path, run: str, **options: Any) -> Iterator[tuple[Procs, str, zenoh.Session]]:
    """:func:`routed` with the test's own session to it (``options`` go to ``bus.open_session``), closed
    after the children are stopped."""
    with routed(base) as (procs, endpoint):
        session = None
        try:
            session = client(endpoint, run, **options)
            yield procs, endpoint, session
        finally:
            procs.stop_all()
            if session is not None:
                session.close()


def tree(pid: int) -> list[psutil.Process]:
    """The process and all its descendants (empty if it is gone)."""
    try:
        p = psutil.Process(pid)
        return [p, *p.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def still_running(procs: Iterable[psutil.Process]) -> list[psutil.Process]:
    """Those of ``procs`` that still run (psutil compares the creation time too: no pid-reuse mix-up)."""
    alive = []
    for p in procs:
        with contextlib.suppress(psutil.NoSuchProcess):
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                alive.append(p)
    return alive


def command_lines(procs: Iterable[psutil.Process]) -> str:
    """The command lines of those of ``procs`` still running, one a line."""
    lines = []
    for p in still_running(procs):
        with contextlib.suppress(psutil.Error):
            lines.append(" ".join(p.cmdline()))
    return "\n".join(lines)


def _names(arg: str, needle: str) -> bool:
    return arg == needle or arg.startswith(needle + "/")  # the endpoint itself, or a path under a dir


def leftovers(*needles: str, tag: str | None = None) -> list[psutil.Process]:
    """Processes (other than this one) with an argument that is one of ``needles`` (or a path under
    one), or whose environment carries ``tag`` (every descendant of a child started with it)."""
    found = []
    me = os.getpid()
    for p in psutil.process_iter(["pid", "cmdline", "status"]):
        if p.info["pid"] == me or p.info["status"] == psutil.STATUS_ZOMBIE:
            continue
        hit = any(_names(a, n) for a in p.info["cmdline"] or [] for n in needles)
        if not hit and tag is not None:
            with contextlib.suppress(psutil.Error):
                hit = p.environ().get(TAG_VAR) == tag
        if hit:
            found.append(p)
    return found


def assert_all_gone(
    procs: Iterable[psutil.Process], *needles: str, tag: str | None = None, grace_s: float = 5.0
) -> None:
    """Every process in ``procs``, naming one of ``needles`` or tagged ``tag`` is gone within
    ``grace_s``; else they are SIGKILLed (a failed test leaves nothing behind either) and it fails."""
    procs = list(procs)
    deadline = time.monotonic() + grace_s
    while True:
        left = still_running(procs) + [p for p in leftovers(*needles, tag=tag) if p not in procs]
        if not left:
            return
        if time.monotonic() > deadline:
            lines = command_lines(left).splitlines()
            for p in left:
                with contextlib.suppress(psutil.Error):
                    p.kill()
            raise AssertionError("processes left behind:\n  " + "\n  ".join(x[:300] for x in lines))
        time.sleep(0.1)


def wait_port(endpoint: str, timeout: float = 20.0) -> None:
    services_procs.wait_until(
        lambda: services_procs.listening(endpoint), f"{endpoint} to listen", timeout, error=AssertionError
    )


def wait_for(
    probe: Callable[[], T | None], what: str, timeout: float = 30.0, logs: Callable[[], str] | None = None
) -> T:
    """Poll ``probe`` until it returns something truthy; AssertionError (with the logs) on timeout."""
    value = services_procs.wait_until(probe, what, timeout, detail=logs, error=AssertionError)
    assert value is not None
    return value


class Collector(Generic[T]):
    """A subscriber callback decoding each payload and keeping every message (a bad one raises here:
    the test wants to see it). Runs on a zenoh thread: it only decodes and appends under a lock."""

    def __init__(self, decode: Callable[[bytes], T]) -> None:
        self._decode = decode
        self._lock = threading.Lock()
        self._items: list[tuple[str, T]] = []
        self.errors: list[str] = []

    def __call__(self, sample: Any) -> None:
        try:
            item = self._decode(sample.payload.to_bytes())
        except Exception as exc:  # never raise into zenoh's thread
            self.errors.append(f"{sample.key_expr}: {exc!r}")
            return
        with self._lock:
            self._items.append((str(sample.key_expr), item))

    def items(self) -> list[tuple[str, T]]:
        with self._lock:
            return list(self._items)

    def values(self) -> list[T]:
        return [v for _, v in self.items()]

    def latest(self) -> T | None:
        with self._lock:
            return self._items[-1][1] if self._items else None

    def require_latest(self, what: str = "a message") -> T:
        """The latest message, for a test that knows one came: AssertionError if none did."""
        value = self.latest()
        if value is None:
            raise AssertionError(f"no {what} received yet")
        return value
