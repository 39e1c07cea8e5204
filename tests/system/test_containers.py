"""`docker compose up` for real: the images built, the stack run, scaled and broken, in real containers.

The engine is podman with runc and its Docker-compatible API socket, driven by Debian's docker-compose
(deploy/podman/engine.sh sets it up; deploy/podman/containers.conf is its configuration). The router is
the project's image running deploy/zenoh.json5 (deploy/compose.local.yml), since no registry answers
here. The tests run in file order against one stack:

1. ``make images``, ``make secrets``, ``up -d``: router, learner, 2 actors, monitor, each healthy by the
   compose healthcheck run inside its container (podman runs no healthchecks itself here).
2. It trains: the summary, read from the host through the published Zenoh port with the ``viewer``
   login, reaches an evaluation score of 70 within 1.5 times what ``ncpdoom up`` needs on this machine
   (measured first, in this run, with the same config file, 3 seeds: 1.5 times the slowest of them, since
   the stack's actors are seeded from their container ids, one uncontrolled draw from the same spread).
3. ``up -d --scale actor=4``: 4 actors alive, with distinct ids and seeds.
4. One actor's process killed inside its container: the restart policy brings it back, and nothing
   already counted goes missing from the learner's or the monitor's figures.
5. The learner container stopped and started: it resumes from the named volume, versions never go back.
6. The dashboard and ``ncpdoom watch`` from the host.
7. ``down -v`` leaves no container, network or volume behind.

``make compose-test`` installs the engine (deploy/podman/engine.sh install: Debian packages, as root) and
runs this file alone; .ci/run installs it before ``make test``. The test itself installs nothing: a
machine without the engine, or where it cannot run containers, skips with one line saying why.
"""

from __future__ import annotations

import ast
import json
import os
import re
import secrets
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml

from common.wire import codec
from services import bus, up
from services import procs as services_procs

REPO = Path(__file__).resolve().parents[2]
ENGINE = REPO / "deploy" / "podman" / "engine.sh"
BIN = Path(sys.executable).parent
TARGET_SCORE = 70.0
SLOWER_AT_MOST = 1.5  # containers against `ncpdoom up`, to the same evaluation score
REFERENCE_LIMIT_MIN = 10  # `ncpdoom up` gets this long to reach the score
REFERENCE_SEEDS = 3  # `ncpdoom up` runs; the slowest of them is the reference
FILES = ["-f", "docker-compose.yml", "-f", "deploy/compose.local.yml"]

pytestmark = pytest.mark.containers


def engine_problem() -> str | None:
    """Why this machine cannot run the stack (engine.sh check's one line), or None where it can. Only
    checked: installing the engine is `make compose-test`'s and .ci/run's job, not a test's."""
    check = subprocess.run(["bash", str(ENGINE), "check"], capture_output=True, text=True)
    if check.returncode == 0:
        return None
    return check.stdout.strip() or check.stderr.strip() or "engine: check failed"


# At collection, so that the whole file skips in one line (a fixture's skip is one line per test).
if (_problem := engine_problem()) is not None:
    pytest.skip(_problem, allow_module_level=True)


def reached(summary: dict, score: float) -> bool:
    """``up.reached`` on a summary dict (summary.json, or a line of ``watch --json -``), read by its model."""
    try:
        return up.reached(codec.summary_model(summary), score)
    except codec.WireError:
        return False


def free_port() -> int:
    return int(bus.free_tcp_endpoint().rsplit(":", 1)[1])


_CAPTURE: list[Any] = []  # pytest's capture manager, once the engine fixture has run


def log(message: str) -> None:
    """A progress line on the terminal, past pytest's capture (so CI's log shows the timings too)."""
    line = f"[containers {time.strftime('%H:%M:%S')}] {message}"
    if _CAPTURE:
        with _CAPTURE[0].global_and_fixture_disabled():
            print(line, flush=True)
    else:
        print(line, flush=True)


# ------------------------------------------------------------------------------------------ the engine


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory, pytestconfig: pytest.Config) -> Iterator[dict[str, str]]:
    """The podman API socket, started here and stopped by pid; the environment docker-compose needs."""
    capture = pytestconfig.pluginmanager.get_plugin("capturemanager")
    if capture is not None:
        _CAPTURE[:] = [capture]
    socket_path = tmp_path_factory.mktemp("podman") / "podman.sock"
    started = subprocess.run(
        ["bash", str(ENGINE), "start", str(socket_path)], capture_output=True, text=True, timeout=60
    )
    assert started.returncode == 0, started.stderr
    pid = started.stdout.strip()
    env = {
        **os.environ,
        "CONTAINERS_CONF": str(REPO / "deploy" / "podman" / "containers.conf"),
        "DOCKER_HOST": f"unix://{socket_path}",
    }
    try:
        yield env
    finally:
        subprocess.run(["bash", str(ENGINE), "stop", pid], timeout=30)


# ------------------------------------------------------------------------------------- the host's view


@dataclass
class Watch:
    """``ncpdoom watch --json -`` from the host, as the viewer: every summary, with its arrival time."""

    argv: list[str]
    env: dict[str, str]
    summaries: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(
            self.argv, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                self.summaries.append((time.monotonic(), json.loads(line)))
            except json.JSONDecodeError:
                continue

    def latest(self) -> dict[str, Any] | None:
        return self.summaries[-1][1] if self.summaries else None

    def stop(self) -> str:
        if self.proc is None:
            return ""
        self.proc.terminate()
        try:
            _, err = self.proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return err


@dataclass
class Stack:
    project: str
    env: dict[str, str]
    secrets: Path
    zenoh_port: int
    dashboard_port: int
    watch: Watch
    started: float = 0.0  # monotonic time of `up -d`
    facts: dict[str, Any] = field(default_factory=dict)  # what one test measures for the next

    def compose(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        done = subprocess.run(
            ["docker-compose", "-p", self.project, *FILES, *args],
            cwd=REPO,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        if check:
            assert done.returncode == 0, (args, done.stdout[-2000:], done.stderr[-2000:])
        return done

    def podman(self, *args: str, timeout: float = 60, check: bool = True) -> subprocess.CompletedProcess:
        done = subprocess.run(
            ["podman", *args], env=self.env, capture_output=True, text=True, timeout=timeout
        )
        if check:
            assert done.returncode == 0, (args, done.stdout[-2000:], done.stderr[-2000:])
        return done

    def containers(self, service: str) -> list[str]:
        return self.compose("ps", "-q", service).stdout.split()

    def in_container(self, container: str, code: str) -> str:
        return self.podman("exec", container, "python", "-c", code).stdout

    def wait(self, probe: Callable[[dict[str, Any]], Any], what: str, timeout: float) -> dict[str, Any]:
        """The first summary (from now on) for which ``probe`` is true; fails with the last one seen."""
        deadline = time.monotonic() + timeout
        seen = len(self.watch.summaries)
        while time.monotonic() < deadline:
            for _, summary in self.watch.summaries[seen:]:
                if probe(summary):
                    return summary
            seen = len(self.watch.summaries)
            assert self.watch.proc is not None and self.watch.proc.poll() is None, self.watch.stop()
            time.sleep(0.5)
        logs = self.compose("logs", "--tail=15", check=False).stdout
        raise AssertionError(f"no {what} within {timeout:.0f} s; last summary {self.watch.latest()}\n{logs}")


# The process of a service inside its container (PID 1 is the init compose asks for): pid and argv.
SERVICE_PROCESS = r"""
import os, sys
for pid in sorted((int(p) for p in os.listdir('/proc') if p.isdigit())):
    try:
        argv = open(f'/proc/{pid}/cmdline', 'rb').read().split(b'\0')
    except OSError:
        continue
    if b'ncpdoom' in b' '.join(argv[:2]) and sys.argv[1].encode() in argv and pid != os.getpid():
        print(pid, ' '.join(a.decode() for a in argv if a))
        break
"""


def service_process(stack: Stack, container: str, subcommand: str) -> tuple[int, str]:
    out = stack.podman("exec", container, "python", "-c", SERVICE_PROCESS, subcommand).stdout.strip()
    assert out, f"no `ncpdoom {subcommand}` process in {container}"
    pid, _, argv = out.partition(" ")
    return int(pid), argv


def seconds_to_score(run_dir: Path, seed: int) -> float:
    """One `ncpdoom up` (processes on this machine, the containers' config file) until it scores 70."""
    argv = [str(BIN / "ncpdoom"), "up", "--actors", "2", "--model", "ncp", "--config", "deploy/ncpdoom.toml"]
    argv += ["--until-score", str(TARGET_SCORE), "--max-minutes", str(REFERENCE_LIMIT_MIN)]
    # A router of its own on a free port: the default 7447 may be taken (another run, another stack).
    argv += ["--run-dir", str(run_dir), "--router", bus.free_tcp_endpoint(), "--set", "monitor.http_port=0"]
    argv += ["--set", f"learn.seed={seed}", "--set", f"actor.seed={seed}"]
    log("reference: " + " ".join(argv[1:]))
    start = time.monotonic()
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    summary_path = run_dir / "summary.json"
    summary: dict = {"eval": "no summary"}
    try:
        while proc.poll() is None:
            try:
                summary = json.loads(summary_path.read_text())
                if reached(summary, TARGET_SCORE):
                    break
            except (OSError, json.JSONDecodeError):
                pass
            time.sleep(0.5)
        seconds = time.monotonic() - start
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    # The summary that stopped the clock: episodes still in flight while `up` stops its children can
    # move the rolling window after it (seen: 70 reached, 66.9 in the last summary written).
    assert reached(summary, TARGET_SCORE), f"`ncpdoom up` did not reach {TARGET_SCORE}: {summary['eval']}"
    return seconds


@dataclass(frozen=True)
class Reference:
    """What `ncpdoom up` needed here, seed by seed."""

    times: tuple[float, ...]

    @property
    def median(self) -> float:
        return statistics.median(self.times)

    @property
    def slowest(self) -> float:
        return max(self.times)


@pytest.fixture(scope="module")
def reference_seconds(engine: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Reference:
    """What `ncpdoom up` needs here, over REFERENCE_SEEDS seeds. One run is not enough: with nothing
    else changed, the time to 70 varies from seed to seed by up to 1.6x (docs/performance.md), and the
    stack's actors draw their seeds from their container ids, so its one run is a draw from that spread:
    it is held to the slowest seed's time (against the median it failed now and then with nothing wrong).
    It asks for the engine first, so that a machine without one skips before these minutes are spent."""
    times = [seconds_to_score(tmp_path_factory.mktemp(f"up-seed-{s}"), s) for s in range(REFERENCE_SEEDS)]
    ref = Reference(tuple(times))
    log(f"reference: `ncpdoom up` reached {TARGET_SCORE} in {', '.join(f'{t:.0f}' for t in times)} s")
    log(f"reference: median {ref.median:.0f} s, slowest {ref.slowest:.0f} s")
    return ref


@pytest.fixture(scope="module")
def stack(engine: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Images built, secrets made, nothing started yet; everything of the project removed at the end."""
    start = time.monotonic()
    built = subprocess.run(["make", "images"], cwd=REPO, env=engine, capture_output=True, text=True)
    assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
    log(f"make images: {time.monotonic() - start:.0f} s ({built.stderr.strip().splitlines()[-1]})")
    secrets_dir = tmp_path_factory.mktemp("compose") / "secrets"
    zenoh_port, dashboard_port = free_port(), free_port()
    made = subprocess.run(  # viewer.json5 then dials the port compose publishes, as for a user
        ["make", "secrets", f"NCPDOOM_SECRETS={secrets_dir}"],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, "NCPDOOM_ZENOH_PUBLISH": f"127.0.0.1:{zenoh_port}"},
    )
    assert made.returncode == 0, made.stderr
    env = {
        **engine,
        "NCPDOOM_SECRETS": str(secrets_dir),
        "NCPDOOM_ZENOH_PUBLISH": f"127.0.0.1:{zenoh_port}",
        "NCPDOOM_DASHBOARD_PUBLISH": f"127.0.0.1:{dashboard_port}",
    }
    watch_argv = [str(BIN / "ncpdoom"), "watch", "--connect", f"tcp/127.0.0.1:{zenoh_port}", "--json", "-"]
    watch_argv += ["--user", "viewer", "--password-file", str(secrets_dir / "viewer.password")]
    watch = Watch(watch_argv, {**os.environ, "NCPDOOM__NET__CONNECT_TIMEOUT_S": "120"})
    project = f"ncpdoom-test-{secrets.token_hex(3)}"
    stack = Stack(project, env, secrets_dir, zenoh_port, dashboard_port, watch)
    try:
        yield stack
    finally:
        watch.stop()
        if not stack.facts.get("down"):
            stack.compose("down", "-v", "--timeout", "30", check=False, timeout=300)


# ----------------------------------------------------------------------------------------------- tests


def test_1_up_brings_up_every_service_healthy(reference_seconds: Reference, stack: Stack) -> None:
    stack.started = time.monotonic()
    stack.compose("up", "-d")
    stack.watch.start()
    for service, count in (("zenoh", 1), ("learner", 1), ("actor", 2), ("monitor", 1)):
        assert len(stack.containers(service)) == count, service
    spec = yaml.safe_load((REPO / "docker-compose.yml").read_text())["services"]
    override = yaml.safe_load((REPO / "deploy" / "compose.local.yml").read_text())["services"]
    checks = {name: spec[name]["healthcheck"]["test"] for name in ("learner", "actor", "monitor")}
    checks["zenoh"] = override["zenoh"]["healthcheck"]["test"]

    def healthy(service: str, container: str) -> bool:
        kind, *argv = checks[service]
        assert kind == "CMD", checks[service]
        return stack.podman("exec", container, *argv, check=False, timeout=60).returncode == 0

    deadline = time.monotonic() + 120
    pending = {(s, c) for s in checks for c in stack.containers(s)}
    while pending and time.monotonic() < deadline:
        pending = {(s, c) for s, c in pending if not healthy(s, c)}
        if pending:
            time.sleep(2)
    assert not pending, f"unhealthy after 120 s: {pending}\n{stack.compose('logs', '--tail=20').stdout}"
    log(f"up: every service healthy {time.monotonic() - stack.started:.0f} s after `up -d`")


def test_2_the_stack_trains_as_fast_as_ncpdoom_up(reference_seconds: Reference, stack: Stack) -> None:
    first = stack.wait(lambda s: (s["learner"].get("updates") or 0) > 0, "learner update", 180)
    log(f"first learner update {stack.watch.summaries[-1][0] - stack.started:.0f} s after `up -d`")
    ref = reference_seconds
    limit = SLOWER_AT_MOST * ref.slowest
    left = limit - (time.monotonic() - stack.started)
    summary = stack.wait(
        lambda s: reached(s, TARGET_SCORE), f"evaluation score of {TARGET_SCORE}", max(left, 1)
    )
    seconds = time.monotonic() - stack.started
    ln = summary["learner"]
    log(
        f"containers reached {TARGET_SCORE} in {seconds:.0f} s (`ncpdoom up`: median {ref.median:.0f} s, "
        f"slowest {ref.slowest:.0f} s; ratio to the median {seconds / ref.median:.2f}, limit {limit:.0f} s); "
        f"{ln['updates']} updates, replay ratio "
        f"{ln.get('replay_ratio')}/{ln.get('replay_ratio_target')}"
    )
    assert first["run"] == "default" and summary["eval"]["mean_score"] >= TARGET_SCORE
    assert seconds <= limit


def test_3_scale_to_four_actors(stack: Stack) -> None:
    stack.compose("up", "-d", "--scale", "actor=4", "--no-recreate")
    containers = stack.containers("actor")
    assert len(containers) == 4
    summary = stack.wait(lambda s: s["actors_alive"] == 4, "4 actors alive", 90)
    alive = [a for a, v in summary["actors"].items() if v["alive"]]
    assert len(set(alive)) == 4
    found = [re.search(r"--seed (\d+)", service_process(stack, c, "actor")[1]) for c in containers]
    assert all(found), found
    seeds = {m.group(1) for m in found if m}
    assert len(seeds) == 4, seeds
    stack.facts["actors"] = containers


def test_4_a_killed_actor_comes_back_and_nothing_is_lost(stack: Stack) -> None:
    victim = stack.facts["actors"][0]

    def restart_count() -> int:
        return int(stack.podman("inspect", "--format", "{{.RestartCount}}", victim).stdout)

    restarts = restart_count()
    before = stack.watch.latest()
    assert before is not None
    pid, _ = service_process(stack, victim, "actor")
    # The kill takes the container's main process down under `podman exec`, which may then fail to find
    # its own exec session ("unable to find event", status 255): the RestartCount says whether it happened.
    kill = f"import os, signal; os.kill({pid}, signal.SIGKILL)"
    stack.podman("exec", victim, "python", "-c", kill, check=False)
    services_procs.wait_until(
        lambda: restart_count() > restarts,
        "the actor's container to restart",
        60,
        poll_s=1.0,
        error=AssertionError,
    )
    back = stack.wait(
        lambda s: s["actors_alive"] == 4 and s["train"]["episodes"] > before["train"]["episodes"] + 20,
        "4 actors alive again, and more episodes",
        120,
    )
    for actor, figures in before["actors"].items():  # every actor's count goes on from where it was
        assert back["actors"][actor]["episodes"] >= figures["episodes"], actor
    assert back["learner"]["env_steps"] >= before["learner"]["env_steps"]
    assert back["learner"]["updates"] > before["learner"]["updates"]
    # Nothing that reached the learner was refused, and no message was dropped on the way.
    assert back["rejected_messages"] == 0 and back["dropped_messages"] == 0, back


def test_5_a_restarted_learner_resumes_and_versions_never_go_back(stack: Stack) -> None:
    before = stack.watch.latest()
    assert before is not None
    version = before["learner"]["policy_version"]
    stack.compose("stop", "learner", timeout=120)
    stack.compose("start", "learner")
    after = stack.wait(
        lambda s: s["learner"]["alive"] and (s["learner"]["policy_version"] or 0) > version + 1,
        f"the learner back, publishing versions above {version}",
        180,
    )
    logs = stack.compose("logs", "learner").stdout
    assert "resumed from /var/lib/ncpdoom/run/checkpoints/" in logs, logs[-3000:]
    versions = [s["learner"]["policy_version"] for _, s in stack.watch.summaries]
    seen = [v for v in versions if v is not None]
    assert seen == sorted(seen), "a policy version went back"
    assert after["learner"]["updates"] >= before["learner"]["updates"]


def test_6_the_dashboard_and_watch_work_from_the_host(stack: Stack) -> None:
    base = f"http://127.0.0.1:{stack.dashboard_port}"
    with urllib.request.urlopen(f"{base}/", timeout=10) as page:
        assert page.status == 200 and b"<html" in page.read().lower()
    with urllib.request.urlopen(f"{base}/summary.json", timeout=10) as answer:
        assert json.loads(answer.read())["run"] == "default"
    assert len(stack.watch.summaries) > 20  # the stream the tests above read
    once = subprocess.run(
        [*stack.watch.argv, "--once"], env=stack.watch.env, capture_output=True, text=True, timeout=90
    )
    assert once.returncode == 0, once.stderr
    assert json.loads(once.stdout.splitlines()[-1])["actors_alive"] == 4
    latest, live = readme_reader_lines(stack.secrets.parent, 2)
    assert "mean_score" in ast.literal_eval(latest)  # the summary's eval window
    steps, _, alive = live.split()
    assert int(steps) > 0 and alive == "4", live


def readme_reader_lines(cwd: Path, lines: int, timeout_s: float = 90.0) -> list[str]:
    """The README's Python reader, as it is, run in ``cwd`` (which holds ``secrets/viewer.json5``): its
    first ``lines`` lines, then it is stopped (it reads for ever)."""
    (code,) = re.findall(
        r"<!-- reader:python -->\n```python\n(.*?)```\n", (REPO / "README.md").read_text(), re.S
    )
    script = cwd / "readme_reader.py"
    script.write_text(code)
    reader = subprocess.Popen(
        [sys.executable, str(script)], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    got: list[str] = []
    timer = threading.Timer(timeout_s, reader.kill)
    timer.start()
    try:
        assert reader.stdout is not None
        while len(got) < lines and (line := reader.stdout.readline()):
            got.append(line.strip())
    finally:
        timer.cancel()
        reader.kill()
        _, err = reader.communicate(timeout=30)
    assert len(got) == lines, f"the README's reader printed {got}; stderr: {err[-2000:]}"
    return got


def test_7_down_leaves_nothing_behind(stack: Stack) -> None:
    stack.compose("down", "-v", "--timeout", "30")
    stack.facts["down"] = True
    label = f"label=com.docker.compose.project={stack.project}"
    assert stack.podman("ps", "-a", "-q", "--filter", label).stdout.split() == []
    assert stack.podman("volume", "ls", "-q", "--filter", label).stdout.split() == []
    names = stack.podman("network", "ls", "--format", "{{.Name}}").stdout.split()
    assert not [n for n in names if n.startswith(stack.project)], names
