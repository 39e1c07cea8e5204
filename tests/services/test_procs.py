"""services/procs.py with real child processes: stop escalates to SIGKILL and reaps the process group,
waits poll a condition and say what they waited for, ``listening`` sees a real socket."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

from services import procs

# prints its grandchild's pid, then ignores SIGTERM (or not) and waits
PARENT = textwrap.dedent(
    """
    import signal, subprocess, sys, time
    if sys.argv[1] == "stubborn":
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    grandchild = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    print(grandchild.pid, flush=True)
    time.sleep(60)
    """
)


def started(tmp_path: Path, how: str, group: bool = True) -> tuple[subprocess.Popen, psutil.Process]:
    """A child from :func:`procs.start` and its grandchild (both in the child's process group)."""
    log = tmp_path / f"{how}.log"
    proc = procs.start([sys.executable, "-c", PARENT, how], log, group=group)
    pid = procs.wait_until(lambda: log.read_text().strip(), "the grandchild's pid", 30)
    return proc, psutil.Process(int(pid))


def gone(p: psutil.Process) -> bool:
    try:
        return not p.is_running() or p.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def test_stop_sends_sigterm_and_reaps_the_group(tmp_path: Path) -> None:
    proc, grandchild = started(tmp_path, "polite")
    assert proc.pid == os.getpgid(proc.pid)  # a group leader
    t0 = time.monotonic()
    assert procs.stop(proc, timeout_s=20) == -signal.SIGTERM
    assert time.monotonic() - t0 < 10  # no wait for the timeout
    procs.wait_until(lambda: gone(grandchild), "the grandchild killed with the group", 10)


def test_stop_kills_a_child_that_ignores_sigterm(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    proc, grandchild = started(tmp_path, "stubborn")
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, "ncpdoom.procs"):
        assert procs.stop(proc, timeout_s=1.0, name="stubborn") == -signal.SIGKILL
    assert 0.9 < time.monotonic() - t0 < 10
    assert "stubborn did not stop in 1 s: killing it" in caplog.text
    procs.wait_until(lambda: gone(grandchild), "the grandchild killed with the group", 10)


def test_stop_with_no_timeout_kills_at_once_and_sigint_is_a_choice(tmp_path: Path) -> None:
    proc, _ = started(tmp_path, "stubborn")
    assert procs.stop(proc, timeout_s=0) == -signal.SIGKILL
    assert procs.stop(proc) == -signal.SIGKILL  # stopping a stopped child: its status again
    # Python's own Ctrl-C handler, set explicitly: a test run started in the background by a shell
    # without job control inherits SIGINT ignored, and Python then installs none.
    ready = tmp_path / "sleeper.log"
    code = (
        "import signal, time; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "print('ready', flush=True); time.sleep(60)"
    )
    sleeper = procs.start([sys.executable, "-c", code], ready)
    procs.wait_until(lambda: "ready" in ready.read_text(), "the sleeper's SIGINT handler", 30)
    assert procs.stop(sleeper, sig=signal.SIGINT) == -signal.SIGINT  # how Python ends on Ctrl-C


def test_without_a_group_only_the_child_is_stopped(tmp_path: Path) -> None:
    proc, grandchild = started(tmp_path, "polite", group=False)
    try:
        assert os.getpgid(proc.pid) != proc.pid
        assert procs.stop(proc, group=False) == -signal.SIGTERM
        assert not gone(grandchild)  # an orphan, as expected without a group: stopped here by hand
    finally:
        grandchild.kill()


def test_start_appends_stdout_and_stderr_to_the_log(tmp_path: Path) -> None:
    log = tmp_path / "child.log"
    log.write_text("earlier\n")
    code = "import sys; print('out'); print('err', file=sys.stderr)"
    assert procs.start([sys.executable, "-c", code], log).wait(30) == 0
    assert log.read_text().splitlines() == ["earlier", "out", "err"]


def test_die_with_parent(tmp_path: Path) -> None:
    script = textwrap.dedent(
        """
        import sys, time
        from services import procs
        child = procs.start([sys.executable, "-c", "import time; time.sleep(60)"], die_with_parent=True)
        print(child.pid, flush=True)
        time.sleep(60)
        """
    )
    log = tmp_path / "parent.log"
    parent = procs.start([sys.executable, "-c", script], log, cwd=Path(__file__).resolve().parents[2])
    pid = procs.wait_until(lambda: log.read_text().strip(), "the child's pid", 30)
    child = psutil.Process(int(pid))
    assert procs.stop(parent, timeout_s=0) == -signal.SIGKILL
    procs.wait_until(lambda: gone(child), "the child to get SIGTERM with its parent gone", 10)


def _sleep() -> None:
    time.sleep(60)


def test_stop_a_multiprocessing_child() -> None:
    child = mp.get_context("spawn").Process(target=_sleep)
    child.start()
    assert procs.stop(child, timeout_s=10) == -signal.SIGTERM and not child.is_alive()


def test_wait_until_returns_the_value_or_says_what_it_waited_for() -> None:
    calls = []

    def third_time() -> str | None:
        calls.append(1)
        return "ready" if len(calls) >= 3 else None

    assert procs.wait_until(third_time, "three calls", 10, poll_s=0.01) == "ready" and len(calls) == 3
    t0 = time.monotonic()
    with pytest.raises(procs.WaitTimeout, match=r"timed out after 0.2 s waiting for never\nthe logs"):
        procs.wait_until(lambda: None, "never", 0.2, detail=lambda: "the logs")
    assert 0.2 <= time.monotonic() - t0 < 5
    with pytest.raises(AssertionError, match="waiting for never"):
        procs.wait_until(lambda: 0, "never", 0, error=AssertionError)


def test_listening_sees_a_real_socket() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{server.getsockname()[1]}"
        assert not procs.listening(endpoint)  # bound, not yet listening
        server.listen()
        assert procs.listening(endpoint)
    assert not procs.listening(endpoint)
    assert not procs.listening("udp/127.0.0.1:7447") and not procs.listening("tcp/nowhere")
    assert procs.tcp_address("tcp/[::1]:7447") == ("::1", 7447) and procs.tcp_address("tcp/:1") is None
