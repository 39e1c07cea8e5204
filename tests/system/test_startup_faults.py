"""Faults at start, for real: a wrong or missing secret, and a router that is down when services start.

Every service runs as its own process with the environment docker-compose.yml gives it (a role's user
and ``/run/secrets/ROLE-password``-style file, ``deploy/ncpdoom.toml``'s ``connect_timeout_s = -1``),
against a real router started with ``--secure`` on a free port, through ``ncpdoom SERVICE`` (the
containers' entry point) and ``python -m services.SERVICE``. docs/reliability.md, "Faults at start".
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from processes import REPO, Collector, Procs, child_env, leftovers, wait_for

from common.config import NetConfig
from common.wire import codec, keys
from services import bus, security

RUN = "startfaults"
SERVICES: dict[str, tuple[str, list[str]]] = {  # service -> (its login, its command's own arguments)
    "learner": ("learner", ["--run-dir", "{tmp}/run"]),
    "actor": ("actor", ["--inference", "local"]),
    "monitor": ("monitor", ["--run-dir", "{tmp}/run"]),
    "infer": ("infer", []),
    "watch": ("viewer", ["--once"]),
}
CHEAP = {  # small and quick (the faults, not the training, are under test)
    "NCPDOOM__ENV__TIMEOUT_TICS": "120",
    "NCPDOOM__REPLAY__SEQ_LEN": "6",
    "NCPDOOM__REPLAY__MIN_SIZE": "8",
    "NCPDOOM__REPLAY__CAPACITY": "400",
    "NCPDOOM__LEARN__BATCH_SIZE": "4",
    "NCPDOOM__LEARN__REPLAY_RATIO": "2.0",
    "NCPDOOM__LEARN__PUBLISH_EVERY": "2",
    "NCPDOOM__ACTOR__ENVS": "1",
    "NCPDOOM__ACTOR__SEND_SEQUENCES": "2",
    "NCPDOOM__MONITOR__PERIOD_S": "0.5",
    "NCPDOOM__MONITOR__PRINT_PERIOD_S": "0",
    "NCPDOOM__MONITOR__HTTP_PORT": "0",
    "NCPDOOM__MONITOR__TENSORBOARD": "false",
}


def service_env(tag: str, endpoint: str, user: str, password_file: Path, **extra: str) -> dict[str, str]:
    """What docker-compose.yml gives a service (with deploy/ncpdoom.toml's wait-as-long-as-it-takes)."""
    env = {k: v for k, v in child_env(tag).items() if not k.startswith("NCPDOOM__")}
    return {
        **env,
        **CHEAP,
        "NCPDOOM__NET__RUN": RUN,
        "NCPDOOM__NET__CONNECT": json.dumps([endpoint]),
        "NCPDOOM__NET__CONNECT_TIMEOUT_S": "-1",
        "NCPDOOM__NET__USER": user,
        "NCPDOOM__NET__PASSWORD_FILE": str(password_file),
        **extra,
    }


def command(service: str, tmp: Path, module: bool = False) -> list[str]:
    args = [a.format(tmp=tmp) for a in SERVICES[service][1]]
    entry = ["-m", f"services.{service}"] if module else ["-m", "services.cli", service]
    return [sys.executable, *entry, *args]


def start_router(procs: Procs, endpoint: str, secrets_dir: Path) -> None:
    procs.start(
        "router", "-m", "services.router", "--listen", endpoint, "--secure", "--credentials", str(secrets_dir)
    )
    wait_for(lambda: "router listening on" in procs.log("router"), "the router", 30, procs.logs)


@pytest.fixture
def secrets_dir(tmp_path: Path) -> Path:
    d = tmp_path / "secrets"
    security.generate_secrets(d)
    return d


def run_once(argv: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """One start of a service, to its exit (a hang fails the test: nothing is left running)."""
    return subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)


def lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def test_a_bad_secret_ends_a_service_with_one_line_and_its_own_status(
    tmp_path: Path, procs: Procs, secrets_dir: Path
) -> None:
    """Missing, a directory, empty, or a password the router refuses: exit 5 (the secret cannot be read)
    or 6 (the router refused the login), one line naming the file and the user, never a traceback, the
    same again at every restart; even while told to wait for a router forever. Health says unhealthy."""
    endpoint = bus.free_tcp_endpoint()
    start_router(procs, endpoint, secrets_dir)
    bad = {
        "missing": tmp_path / "no-such.password",
        "directory": tmp_path,
        "empty": tmp_path / "empty.password",
    }
    bad["empty"].write_text("\n")
    wrong = tmp_path / "wrong.password"
    wrong.write_text("not-the-password\n")
    cases: list[tuple[str, str, Path, bool]] = []  # (service, case, password file, python -m form)
    for service in SERVICES:
        cases += [(service, "missing", bad["missing"], False), (service, "wrong", wrong, False)]
    cases += [("learner", case, bad[case], False) for case in ("directory", "empty")]
    cases += [
        ("learner", "wrong", wrong, False),
        ("learner", "wrong", wrong, True),
        ("actor", "missing", bad["missing"], True),
    ]

    def one(numbered: tuple[int, tuple[str, str, Path, bool]]) -> subprocess.CompletedProcess[str]:
        i, (service, _, password_file, module) = numbered
        env = service_env(procs.tag, endpoint, SERVICES[service][0], password_file)
        # A run directory each: two learners at once on one would meet its one-writer lock first.
        return run_once(command(service, tmp_path / f"start-{i}", module), env)

    t0 = time.monotonic()
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(one, enumerate(cases)))
    elapsed = time.monotonic() - t0
    restarts: dict[str, list[str]] = {}
    for (service, case, password_file, module), done in zip(cases, results, strict=True):
        user = SERVICES[service][0]
        prefix = f"{service}: " if module else f"ncpdoom {service}: "
        if service == "watch":  # watch reports a refused session itself, as "watch: ..."
            prefix = "watch: " if case == "wrong" else prefix
        out = done.stdout + done.stderr
        where = f"{service} {case} {'-m' if module else 'ncpdoom'}:\n{out}"
        assert "Traceback" not in out, where
        last = lines(done.stderr)[-1]
        assert last.startswith(prefix) and str(password_file) in last and repr(user) in last, where
        if case == "wrong":
            assert done.returncode == bus.EXIT_LOGIN_REFUSED, where
            assert f"the zenoh router at {endpoint} refused the login of user {user!r}" in last, where
            assert sum("refused the login" in ln for ln in lines(out)) == 1, where
            restarts.setdefault(f"{service} {module}", []).append(last)
        else:  # the password is read before anything else: that line is all there is
            assert done.returncode == bus.EXIT_SECRET, where
            assert lines(out) == [last], where
            why = {"missing": "No such file or directory", "directory": "Is a directory", "empty": "is empty"}
            assert why[case] in last, where
    assert (
        len(set(restarts["learner False"])) == 1 and len(restarts["learner False"]) == 2
    )  # a restart: the same line

    # The healthcheck says so in one line, with the healthcheck's status for "unhealthy" (1).
    for password_file, expect in (
        (wrong, "refused the login of user 'learner'"),
        (bad["missing"], "cannot log in"),
    ):
        env = service_env(procs.tag, endpoint, "learner", password_file)
        done = run_once(
            [sys.executable, "-m", "services.health", "--role", "learner", "--id", "learner"], env
        )
        assert done.returncode == 1 and "Traceback" not in done.stderr, done.stdout + done.stderr
        assert lines(done.stdout) == [lines(done.stdout)[0]] and lines(done.stdout)[0].startswith(
            "unhealthy: "
        )
        assert expect in done.stdout and str(password_file) in done.stdout, done.stdout
    assert procs.procs["router"].poll() is None
    assert not leftovers(tag=procs.tag) or all(
        p.pid == procs.procs["router"].pid for p in leftovers(tag=procs.tag)
    )
    print(f"startup-figure: {len(cases)} bad-secret starts in {elapsed:.1f} s (4 at a time)")


def test_no_router_within_the_timeout_is_one_line_and_status_3(tmp_path: Path) -> None:
    """Outside containers a timeout holds: waiting, logged every net.connect_log_every_s, then one line."""
    endpoint = bus.free_tcp_endpoint()
    env = {**child_env("none"), "NCPDOOM__NET__CONNECT": json.dumps([endpoint])}
    argv = [sys.executable, "-m", "services.cli", "watch", "--once", "--set", "net.connect_timeout_s=3"]
    t0 = time.monotonic()
    done = run_once([*argv, "--set", "net.connect_log_every_s=1"], env)
    assert done.returncode == bus.EXIT_NO_ROUTER and "Traceback" not in done.stderr, done.stderr
    assert 3 <= time.monotonic() - t0 < 60
    waiting = [ln for ln in lines(done.stderr) if "waiting for a zenoh router at" in ln]
    assert waiting and all("nothing accepts connections there yet" in ln for ln in waiting), done.stderr
    assert lines(done.stderr)[-1] == (
        f"watch: no zenoh router answered at {endpoint} in 3 s (net.connect_timeout_s; negative "
        f"waits as long as it takes): Unable to connect to any of [Single({endpoint})]. Timeout!"
    ), done.stderr


def test_services_started_before_their_router_wait_then_work_and_survive_its_restart(
    tmp_path: Path, procs: Procs, secrets_dir: Path
) -> None:
    """Learner, actor and monitor start first, logged in as in compose, waiting forever with a line a
    second; the router comes up later: they connect, train and report. Then the router is killed and
    started again: every session logs in again by itself, no service restarts, the summary goes on."""
    endpoint = bus.free_tcp_endpoint()
    names = {"learner": "learner", "actor": "actor-0", "monitor": "monitor"}
    for service in names:
        login = SERVICES[service][0]
        env = service_env(
            procs.tag,
            endpoint,
            login,
            security.password_path(secrets_dir, login),
            NCPDOOM__NET__CONNECT_LOG_EVERY_S="1",
        )
        extra = ["--id", "actor-0"] if service == "actor" else []
        procs.start(service, *command(service, tmp_path)[1:], *extra, env=env)
    waiting = f"waiting for a zenoh router at {endpoint}: nothing accepts connections there yet"
    for service in names:  # each says, again and again, what it waits for

        def waits(s: str = service) -> bool:
            return procs.log(s).count(waiting) >= 2

        wait_for(waits, f"{service} waiting", 90, procs.logs)
    t_router = time.monotonic()
    start_router(procs, endpoint, secrets_dir)
    for service in names:

        def connected(s: str = service) -> bool:
            return f"connected to the zenoh router at {endpoint} after" in procs.log(s)

        wait_for(connected, f"{service} connected", 30, procs.logs)

    viewer = NetConfig(
        run=RUN,
        connect=[endpoint],
        user="viewer",
        password_file=str(security.password_path(secrets_dir, "viewer")),
    )
    summaries = Collector(codec.decode_summary)
    with bus.open_session(viewer) as session:
        sub = session.declare_subscriber(keys.summary(RUN), summaries)

        def working(since: float, updates: int = 0) -> dict[str, Any] | None:
            assert all(p.poll() is None for p in procs.procs.values()), procs.logs()
            s = summaries.latest()
            ok = (
                s is not None
                and s["time"] > since
                and (s["learner"].get("updates") or 0) > updates
                and s["actors"].get("actor-0", {}).get("state") == "alive"
                and s["train"]["episodes"] >= 1
            )
            return s if ok else None

        first = wait_for(lambda: working(0), "a summary with updates and an alive actor", 180, procs.logs)
        t_working = time.monotonic() - t_router
        pids = {n: p.pid for n, p in procs.procs.items() if n != "router"}

        # The router goes away (kill -9) and comes back on the same port.
        procs.stop("router", sig=signal.SIGKILL)
        t_kill, killed_at = time.monotonic(), time.time()
        wait_port_closed(endpoint)
        start_router(procs, endpoint, secrets_dir)
        updates = first["learner"]["updates"]
        wait_for(
            lambda: working(killed_at + 0.5, updates),
            "training reported after the router restart",
            90,
            procs.logs,
        )
        t_back = time.monotonic() - t_kill
        assert {n: p.pid for n, p in procs.procs.items() if n != "router"} == pids
        assert all(p.poll() is None for p in procs.procs.values())
        sub.undeclare()
    for service in names:  # a clean stop after all that
        assert procs.stop(service) == 0, procs.log(service)
    print(
        f"startup-figure: late router: summary with updates {t_working:.1f} s after the router started; "
        f"router killed and restarted: a new summary {t_back:.1f} s after the kill"
    )


def wait_port_closed(endpoint: str, timeout: float = 10.0) -> None:
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)

    def closed() -> bool:
        try:
            socket.create_connection((host, int(port)), timeout=0.2).close()
            return False
        except OSError:
            return True

    wait_for(closed, f"{endpoint} closed", timeout)
