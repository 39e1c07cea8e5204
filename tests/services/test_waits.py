"""Waits that end, with a router that never comes (a free port nobody listens on), for real processes.

A client's ``--timeout`` bounds its whole wait, the router's connection included, even where the config
says to wait for a router as long as it takes (``deploy/ncpdoom.toml``: ``connect_timeout_s = -1``);
SIGTERM and SIGINT (Ctrl-C) end any wait for a router within about a second: one line, the status a stop
has (0 for a service, 143 or 130 for a one-shot client), no traceback, no engine left behind.
docs/reliability.md, "Waits, timeouts and stops".
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from helpers import UpProcess, cheap, set_args
from processes import REPO, Procs, child_env, wait_for

from common.wire import keys
from services import bus

DEPLOY_CONFIG = REPO / "deploy" / "ncpdoom.toml"  # connect_timeout_s = -1: wait for ever
MARGIN_S = 10.0  # what "at once" must stay under here (measured: under 1 s; the machine is shared)
CHEAP = {  # a small actor and a quiet monitor: the waits, not the services, are under test
    "NCPDOOM__ACTOR__ENVS": "1",
    "NCPDOOM__MONITOR__HTTP_PORT": "0",
    "NCPDOOM__MONITOR__TENSORBOARD": "false",
}


def lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def clean_env(tag: str, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in child_env(tag).items() if not k.startswith("NCPDOOM__")}
    return {**env, **CHEAP, **extra}


def no_router_line(who: str, endpoint: str, seconds: str, bound: str) -> str:
    return (
        f"{who}no zenoh router answered at {endpoint} in {seconds} s ({bound}): "
        f"Unable to connect to any of [Single({endpoint})]. Timeout!"
    )


@pytest.mark.parametrize("once", [True, False], ids=["once", "follow"])
def test_watch_timeout_bounds_the_wait_for_a_router_that_never_comes(once: bool) -> None:
    """``watch --timeout 2`` under a config that waits for ever: exit 3 after about 2 s, one line."""
    endpoint = bus.free_tcp_endpoint()
    argv = [sys.executable, "-m", "services.cli", "watch", "--config", str(DEPLOY_CONFIG)]
    argv += ["--connect", endpoint, "--timeout", "2", *(["--once"] if once else [])]
    t0 = time.monotonic()
    done = subprocess.run(argv, cwd=REPO, env=clean_env("waits"), capture_output=True, text=True, timeout=60)
    elapsed = time.monotonic() - t0
    assert done.returncode == bus.EXIT_NO_ROUTER, done.stderr
    assert 2.0 <= elapsed < MARGIN_S, (elapsed, done.stderr)
    assert lines(done.stderr) == [no_router_line("watch: ", endpoint, "2", "watch --timeout")]
    assert done.stdout == ""


def test_health_timeout_bounds_the_wait_for_a_router_that_never_comes() -> None:
    """``health --timeout 2`` under a config that waits for ever: unhealthy (1) after about 2 s."""
    endpoint = bus.free_tcp_endpoint()
    argv = [sys.executable, "-m", "services.health", "--role", "learner", "--config", str(DEPLOY_CONFIG)]
    argv += ["--connect", endpoint, "--timeout", "2"]
    t0 = time.monotonic()
    done = subprocess.run(argv, cwd=REPO, env=clean_env("waits"), capture_output=True, text=True, timeout=60)
    elapsed = time.monotonic() - t0
    assert done.returncode == 1, done.stdout + done.stderr
    assert 2.0 <= elapsed < MARGIN_S, (elapsed, done.stdout + done.stderr)
    assert lines(done.stdout) == [no_router_line("unhealthy: ", endpoint, "2", "health --timeout")]
    assert "Traceback" not in done.stderr


def test_the_shorter_of_timeout_and_connect_timeout_holds() -> None:
    """A finite ``net.connect_timeout_s`` below ``--timeout`` still holds, and says it is the one."""
    endpoint = bus.free_tcp_endpoint()
    argv = [sys.executable, "-m", "services.cli", "watch", "--once", "--connect", endpoint]
    argv += ["--timeout", "30", "--set", "net.connect_timeout_s=1"]
    t0 = time.monotonic()
    done = subprocess.run(argv, cwd=REPO, env=clean_env("waits"), capture_output=True, text=True, timeout=60)
    assert done.returncode == bus.EXIT_NO_ROUTER and time.monotonic() - t0 < MARGIN_S, done.stderr
    bound = "net.connect_timeout_s; negative waits as long as it takes"
    assert lines(done.stderr) == [no_router_line("watch: ", endpoint, "1", bound)]


# who: (its command line after `python -m services.cli`, the prefix of its last line, its status on a stop)
WAITERS: dict[str, tuple[list[str], str, int | None]] = {
    "watch": (["watch", "--once", "--timeout", "600"], "watch: ", None),  # None: the signal's (143, 130)
    "health": (["health", "--role", "learner", "--timeout", "600"], "health: ", None),
    "monitor": (["monitor", "--run-dir", "{tmp}/run"], "ncpdoom monitor: ", 0),
    "actor": (["actor", "--id", "actor-0", "--inference", "local"], "ncpdoom actor: ", 0),
    "learner": (["learner", "--run-dir", "{tmp}/run"], "ncpdoom learner: ", 0),
}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["sigterm", "ctrl-c"])
@pytest.mark.parametrize("who", list(WAITERS))
def test_a_stop_ends_the_wait_for_a_router_at_once(
    who: str, sig: signal.Signals, tmp_path: Path, procs: Procs
) -> None:
    """Told to wait for a router for ever (or 600 s), each process is stopped mid-wait: it exits within
    the margin with one ``stopped by SIG... while waiting`` line and the status of a stop, no traceback,
    no waiting line after the signal, and its ViZDoom engine gone with it (the ``procs`` fixture)."""
    endpoint = bus.free_tcp_endpoint()
    args, prefix, status = WAITERS[who]
    env = clean_env(
        procs.tag,
        NCPDOOM__NET__CONNECT=json.dumps([endpoint]),
        NCPDOOM__NET__CONNECT_TIMEOUT_S="-1",
        NCPDOOM__NET__CONNECT_LOG_EVERY_S="0.5",
    )
    proc = procs.start(who, "-m", "services.cli", *[a.format(tmp=tmp_path) for a in args], env=env)
    waiting = f"waiting for a zenoh router at {endpoint}: nothing accepts connections there yet"
    procs.wait_alive(lambda: waiting in procs.log(who), f"{who} waiting", 180)
    procs.remember_tree()  # the actor's engine, checked gone after the test
    t0 = time.monotonic()
    proc.send_signal(sig)
    code = proc.wait(MARGIN_S + 20)
    elapsed = time.monotonic() - t0
    log = procs.log(who)
    assert elapsed < MARGIN_S, (elapsed, log)
    assert code == (128 + sig if status is None else status), log
    assert "Traceback" not in log, log
    after = log[log.index(f"{sig.name} received: stopping") :]
    assert waiting not in after, log  # nothing more is waited for once the signal is in
    last = lines(log)[-1]
    assert re.fullmatch(
        re.escape(f"{prefix}stopped by {sig.name} while waiting for a zenoh router at {endpoint} (")
        + r"\d+ s\)",
        last,
    ), log
    assert sum("stopped by" in ln for ln in lines(log)) == 1, log
    print(f"waits-figure: {who} {sig.name}: exit {code} {elapsed:.2f} s after the signal")


def test_watch_stopped_while_it_waits_for_a_summary_ends_at_once(tmp_path: Path, procs: Procs) -> None:
    """Past the router, in the wait for a first summary (a router, no monitor): SIGTERM ends it at
    once with the signal's status and one line, not after ``--timeout``."""
    endpoint = bus.free_tcp_endpoint()
    procs.start("router", "-m", "services.router", "--listen", endpoint)
    wait_for(lambda: "router listening on" in procs.log("router"), "the router", 60, procs.logs)
    env = clean_env(procs.tag, NCPDOOM__NET__CONNECT=json.dumps([endpoint]))
    proc = procs.start("watch", "-m", "services.cli", "watch", "--once", "--timeout", "600", env=env)
    time.sleep(4.0)  # long enough to connect and ask (a stop before that is the test above)
    assert proc.poll() is None, procs.log("watch")
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(MARGIN_S + 20)
    elapsed = time.monotonic() - t0
    log = procs.log("watch")
    assert elapsed < MARGIN_S and code == 128 + signal.SIGTERM, (elapsed, log)
    assert "Traceback" not in log and "waiting for a zenoh router" not in log, log
    assert lines(log)[-1] == f"watch: stopped by SIGTERM before a summary came on {keys.summary('default')}"


@pytest.mark.timeout(400)
def test_a_stop_ends_ups_final_evaluation_at_once(tmp_path: Path) -> None:
    """`up` past its budget, in its final evaluation (a child `ncpdoom eval` of 5 x 30 episodes): SIGTERM
    to `up` alone stops that child at once, no figure is written, `up` exits 0 and leaves nothing."""
    up = UpProcess(tmp_path)
    try:
        up.launch(
            *["--actors", "1", "--print-every", "1", "--max-updates", "6", "--final-eval-tests", "5"],
            *set_args(cheap("waits-up")),
        )
        up.wait(lambda: "final evaluation of" in up.output(), "the final evaluation to start", 300)

        def evaluating() -> bool:
            for p in up.snapshot():
                with contextlib.suppress(psutil.Error):
                    if "eval" in p.cmdline():
                        return True
            return False

        up.wait(evaluating, "the evaluation's process", 60)
        assert up.proc is not None
        t0 = time.monotonic()
        up.proc.send_signal(signal.SIGTERM)
        code = up.proc.wait(MARGIN_S + 30)
        elapsed = time.monotonic() - t0
        out = up.output()
        assert code == 0 and elapsed < MARGIN_S, (code, elapsed, out)
        assert "ncpdoom up: stopped by SIGTERM: no final evaluation" in out and "Traceback" not in out, out
        assert not (up.run_dir / "final-eval.json").exists()
        up.assert_clean()
        print(f"waits-figure: up's final evaluation stopped, up exit {code} {elapsed:.2f} s after SIGTERM")
    finally:
        up.close()
