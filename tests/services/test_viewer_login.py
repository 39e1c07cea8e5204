"""The read-only viewer's login as a zenoh client config, and the documented readers of the summary.

* ``make secrets`` (its command, as the Makefile spells it, with the standard library only) writes
  ``secrets/viewer.json5`` beside the passwords: zenoh loads it, it dials the port compose publishes
  (``NCPDOOM_ZENOH_PUBLISH``) as the ``viewer``, and a second run keeps every secret;
* the Python reader of docs/keys.md (the same block in docs/deployment.md and the README), run as it is
  in its own process with that file, gets the live summary from a secured router and a real monitor,
  and with a wrong password ends in one line, exit status 1, no traceback;
* the ``curl`` readers of docs/keys.md get the same summary from the monitor's dashboard.
"""

from __future__ import annotations

import ast
import json
import os
import re
import shlex
import shutil
import stat
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from processes import REPO, Procs, child_env, stop_tree, wait_for, wait_port

from common.config import NetConfig
from common.wire import codec, keys, schema
from services import bus, security
from services import procs as services_procs

RUN = "default"  # the run the documented readers name; every router here is the test's own
DOCS = {name: REPO / name for name in ("docs/keys.md", "docs/deployment.md", "README.md")}
SCORES = (21.0, 41.0, 61.0)  # the eval episodes fed: basic's +101 for the kill, -4 per step of 4 tics


def documented(marker: str, doc: str = "docs/keys.md") -> str:
    """The code block right after ``<!-- reader:MARKER -->`` in ``doc``."""
    found = re.search(rf"<!-- reader:{marker} -->\n```\w+\n(.*?)```\n", DOCS[doc].read_text(), re.S)
    assert found, f"{doc}: no code block after <!-- reader:{marker} -->"
    return found.group(1)


def make_secrets(cwd: Path, publish: str | None, *extra: str) -> subprocess.CompletedProcess[str]:
    """`make secrets`' command (the Makefile's line) in ``cwd``, with the standard library only (-S: no
    site-packages), compose's ``NCPDOOM_ZENOH_PUBLISH`` set to ``publish``."""
    (line,) = [ln for ln in (REPO / "Makefile").read_text().splitlines() if "services.security" in ln]
    argv = line.strip().replace("$(NCPDOOM_SECRETS)", "secrets").split()
    assert argv[0] == "$(PYTHON)", line
    env = {k: v for k, v in os.environ.items() if k != security.PUBLISH_VAR}
    env["PYTHONPATH"] = str(REPO)
    if publish is not None:
        env[security.PUBLISH_VAR] = publish
    return subprocess.run(
        [sys.executable, "-S", *argv[1:], *extra],
        cwd=cwd,
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


# ------------------------------------------------------------------------------------- the file


def test_make_secrets_writes_a_viewer_config_zenoh_loads(tmp_path: Path) -> None:
    done = make_secrets(tmp_path, "127.0.0.1:17447")
    assert done.returncode == 0, done.stderr
    secrets_dir = tmp_path / "secrets"
    path = security.viewer_config_path(secrets_dir)
    assert path.name in done.stdout and "tcp/127.0.0.1:17447" in done.stdout
    assert stat.S_IMODE(path.stat().st_mode) == 0o600  # it holds a password; no container mounts it
    conf = zenoh.Config.from_file(str(path))
    got = {k: json.loads(conf.get_json(k)) for k in ("mode", "connect/endpoints", "transport/auth/usrpwd")}
    password = security.password_path(secrets_dir, "viewer").read_text().strip()
    assert got["mode"] == "client" and got["connect/endpoints"] == ["tcp/127.0.0.1:17447"]
    assert got["transport/auth/usrpwd"]["user"] == "viewer"
    assert got["transport/auth/usrpwd"]["password"] == password
    users = dict(ln.split(":", 1) for ln in security.users_path(secrets_dir).read_text().splitlines())
    assert users["viewer"] == password  # the router's dictionary knows that login

    # Run again: every secret kept, byte for byte; the viewer's file too.
    before = snapshot(secrets_dir)
    again = make_secrets(tmp_path, "9999")
    assert again.returncode == 0 and "kept" in again.stderr and snapshot(secrets_dir) == before
    # A folder made before the viewer's file existed: the passwords stay, the file is made from them.
    path.unlink()
    old = make_secrets(tmp_path, None)  # compose's default: 7447 on every interface
    assert old.returncode == 0, old.stderr
    now = snapshot(secrets_dir)
    assert {k: v for k, v in now.items() if k != path.name} == {
        k: v for k, v in before.items() if k != path.name
    }
    remade = zenoh.Config.from_file(str(path))
    assert json.loads(remade.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(remade.get_json("transport/auth/usrpwd/password")) == password
    # --force: a new set, the viewer's file with the new password.
    forced = make_secrets(tmp_path, None, "--force")
    assert forced.returncode == 0, forced.stderr
    new = security.password_path(secrets_dir, "viewer").read_text().strip()
    assert new != password
    assert json.loads(zenoh.Config.from_file(str(path)).get_json("transport/auth/usrpwd/password")) == new
    # A port spec compose would not take either: one line, nothing written.
    shutil.rmtree(secrets_dir)
    bad = make_secrets(tmp_path, "localhost")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert security.PUBLISH_VAR in bad.stderr and not secrets_dir.exists()


def test_the_endpoint_is_what_compose_publishes() -> None:
    assert security.published_endpoint(None) == "tcp/127.0.0.1:7447"
    assert security.published_endpoint("17447") == "tcp/127.0.0.1:17447"
    assert security.published_endpoint("127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    assert security.published_endpoint("0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert security.published_endpoint("192.168.1.5:7447") == "tcp/192.168.1.5:7447"
    assert security.dialable("tcp/[::]:7447") == "tcp/[::1]:7447"
    assert security.dialable("tls/router.example:7447") == "tls/router.example:7447"
    for spec in ("", "x", "7447-7448", "127.0.0.1:0", "127.0.0.1:70000"):
        with pytest.raises(ValueError, match=security.PUBLISH_VAR):
            security.published_endpoint(spec)


def test_up_secure_writes_one_for_its_own_router(tmp_path: Path) -> None:
    """What ``ncpdoom up --secure`` does with its router's endpoint: a router on every interface is
    dialed on the loopback."""
    made = security.generate_secrets(tmp_path / "secrets", viewer_endpoint="tcp/0.0.0.0:17447")
    conf = zenoh.Config.from_file(str(security.viewer_config_path(tmp_path / "secrets")))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17447"]
    password = made["viewer"].read_text().strip()
    login = json.loads(conf.get_json("transport/auth/usrpwd"))
    assert (login["user"], login["password"]) == ("viewer", password)


def test_the_readers_are_one_text_in_every_doc() -> None:
    python = documented("python")
    for doc in ("docs/deployment.md", "README.md"):
        assert documented("python", doc) == python, f"{doc}'s Python reader differs from docs/keys.md's"
    assert documented("curl", "docs/deployment.md") == documented("curl")
    assert "zenoh.Config.from_file(CONFIG)" in python and 'CONFIG = "secrets/viewer.json5"' in python


# ------------------------------------------------------------------------------------- live


class Actor:
    """What an actor logged in as `actor` would send the monitor: its token, a heartbeat every 0.5 s,
    and the eval episodes of :data:`SCORES`."""

    def __init__(self, endpoint: str, secrets_dir: Path) -> None:
        net = NetConfig(
            run=RUN,
            connect=[endpoint],
            user="actor",
            password_file=str(security.password_path(secrets_dir, "actor")),
            connect_timeout_s=30,
        )
        self.session = bus.open_session(net)
        self.token = self.session.liveliness().declare_token(keys.alive(RUN, "actor", "a0"))
        self.beats = bus.json_publisher(self.session, keys.heartbeat(RUN, "actor", "a0"))
        self.episodes = bus.json_publisher(self.session, keys.episode(RUN, "a0"), block=True)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._beat, daemon=True)
        self.thread.start()

    def _beat(self) -> None:
        n = 0
        while not self.stop.is_set():
            n += 1
            beat = schema.Heartbeat("actor", "a0", env_steps=40 * n, steps_per_s=80.0, episodes=len(SCORES))
            self.beats.put(codec.encode_heartbeat(beat))
            self.stop.wait(0.5)

    def play(self) -> None:
        for i, score in enumerate(SCORES, 1):
            steps = int((101 - score) // 4)
            record = schema.EpisodeRecord("a0", i, True, steps, 4 * steps, score, 0, "eval")
            self.episodes.put(codec.encode_episode(record))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.token.undeclare()
        self.session.close()


def compose_router_config(folder: Path, endpoint: str, users: Path) -> Path:
    """deploy/zenoh.json5 as compose mounts it, with what compose maps put back here: the router listens
    on ``endpoint`` (compose publishes 7447), and its dictionary is ``users`` (/run/secrets/zenoh-users)."""
    text = (REPO / "deploy" / "zenoh.json5").read_text()
    for old, new in (("tcp/0.0.0.0:7447", endpoint), ("/run/secrets/zenoh-users", str(users))):
        assert text.count(f'"{old}"') == 1, old
        text = text.replace(f'"{old}"', json.dumps(new))
    path = folder / "zenoh.json5"
    path.write_text(text)
    return path


@pytest.fixture(params=["router --secure", "deploy/zenoh.json5"])
def stack(request: pytest.FixtureRequest, tmp_path: Path, procs: Procs) -> Iterator[tuple[Path, int, Procs]]:
    """`make secrets` for a router on a free port; that router, secured with them (``ncpdoom router
    --secure``, or, as deploy/compose.local.yml runs it, the compose router's own deploy/zenoh.json5), a
    real monitor logged in as `monitor` with its dashboard on a free port, and an actor's episodes.
    Yields (the folder holding ``secrets/``, the dashboard's port, the processes)."""
    endpoint = bus.free_tcp_endpoint()
    http_port = int(bus.free_tcp_endpoint().rsplit(":", 1)[1])
    done = make_secrets(tmp_path, endpoint.removeprefix("tcp/"))
    assert done.returncode == 0, done.stderr
    secrets_dir = tmp_path / "secrets"
    if request.param == "router --secure":
        secure = ["--listen", endpoint, "--secure", "--credentials", str(secrets_dir)]
    else:
        conf = compose_router_config(tmp_path, endpoint, security.users_path(secrets_dir))
        secure = ["--zenoh-config", str(conf)]
    procs.start("router", "-m", "services.router", *secure)
    wait_port(endpoint)
    monitor_args = [
        "-m", "services.monitor", "--connect", endpoint, "--run", RUN, "--http-port", str(http_port),
        "--user", "monitor", "--password-file", str(security.password_path(secrets_dir, "monitor")),
        "--set", "monitor.period_s=0.5", "--set", "monitor.print_period_s=0",
        "--set", "monitor.tensorboard=false",
    ]  # fmt: skip
    procs.start("monitor", *monitor_args)
    wait_port(f"tcp/127.0.0.1:{http_port}")
    actor = Actor(endpoint, secrets_dir)
    try:

        def summary(episodes: int) -> dict | None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/summary.json", timeout=5) as r:
                    s = json.loads(r.read())
            except OSError:
                return None
            return s if s["eval"]["episodes"] == episodes and s["actors_alive"] == 1 else None

        # Its beats reach the monitor first: its subscribers are known at the router, so no episode is
        # put before anyone listens (a put nobody subscribes to yet is gone).
        procs.wait_alive(lambda: summary(0), "the monitor counting the actor alive", 60)
        actor.play()
        procs.wait_alive(lambda: summary(len(SCORES)), "the monitor's summary of the fed episodes", 60)
        yield tmp_path, http_port, procs
    finally:
        actor.close()


def run_reader(cwd: Path, procs: Procs, name: str, lines: int, timeout: float = 60.0) -> list[str]:
    """docs/keys.md's Python reader, as it is, in its own interpreter in ``cwd`` (where its relative
    ``secrets/viewer.json5`` is): its first ``lines`` lines of output, then it is stopped."""
    script = cwd / f"{name}.py"
    script.write_text(documented("python"))
    out = cwd / f"{name}.out"
    proc = services_procs.start(
        [sys.executable, str(script)], out, stderr=None, cwd=cwd, env=child_env(procs.tag)
    )

    def printed() -> list[str] | None:
        text = out.read_text().splitlines()
        if len(text) >= lines:
            return text[:lines]
        if proc.poll() is not None:  # the reader reads for ever: an end is a failure
            raise AssertionError(f"the reader ended ({proc.returncode}): {text}\n{procs.logs()}")
        return None

    try:
        return wait_for(printed, f"{lines} lines from the reader", timeout, procs.logs)
    finally:
        stop_tree(proc)


@pytest.mark.timeout(240)
def test_the_documented_python_reader_gets_the_live_summary(stack: tuple[Path, int, Procs]) -> None:
    cwd, _, procs = stack
    first, *live = run_reader(cwd, procs, "reader", 3)
    latest = ast.literal_eval(first)  # print() of the summary's eval window, at once
    assert latest["episodes"] == len(SCORES) and latest["window_episodes"] == len(SCORES)
    assert latest["mean_score"] == pytest.approx(sum(SCORES) / len(SCORES))
    for line in live:  # then the live ones: env_steps, eval mean score, actors alive
        steps, score, alive = line.split()
        assert int(steps) > 0 and float(score) == pytest.approx(41.0) and alive == "1", live
    procs.assert_alive()


@pytest.mark.timeout(240)
def test_a_wrong_password_is_refused_in_one_line(stack: tuple[Path, int, Procs]) -> None:
    cwd, _, procs = stack
    wrong = cwd / "wrong"
    (wrong / "secrets").mkdir(parents=True)
    good = security.viewer_config_path(cwd / "secrets").read_text()
    password = security.password_path(cwd / "secrets", "viewer").read_text().strip()
    (wrong / "secrets" / security.VIEWER_CONFIG).write_text(good.replace(password, "not-the-password"))
    (wrong / "reader.py").write_text(documented("python"))
    done = subprocess.run(
        [sys.executable, "reader.py"], cwd=wrong, capture_output=True, text=True, timeout=60,
        env=child_env(procs.tag),
    )  # fmt: skip
    assert done.returncode == 1 and done.stdout == "", (done.returncode, done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    endpoints = zenoh.Config.from_file(str(wrong / "secrets" / "viewer.json5")).get_json("connect/endpoints")
    assert lines == [f"secrets/viewer.json5: no router at {endpoints}, or it refused the login"], lines
    # The right one still reads: the refusal was the password's, not the router's state.
    (first,) = run_reader(cwd, procs, "reader", 1)
    assert ast.literal_eval(first)["episodes"] == len(SCORES)


@pytest.mark.timeout(240)
def test_the_documented_curl_readers_get_the_summary(stack: tuple[Path, int, Procs]) -> None:
    if shutil.which("curl") is None:
        pytest.skip("curl is not installed: apt-get install curl")
    _, http_port, procs = stack
    latest, live = [
        shlex.split(ln.replace("127.0.0.1:8080", f"127.0.0.1:{http_port}"), comments=True)
        for ln in documented("curl").splitlines()
    ]
    assert latest[0] == live[0] == "curl"
    done = subprocess.run(latest, capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["run"] == RUN and summary["eval"]["episodes"] == len(SCORES)
    assert summary["eval"]["mean_score"] == pytest.approx(41.0) and summary["actors_alive"] == 1
    # Live: the stream runs until stopped; 4 s of it hold summaries published every 0.5 s.
    t0 = time.monotonic()
    streamed = subprocess.run([*live, "--max-time", "4"], capture_output=True, text=True, timeout=30)
    assert streamed.returncode == 28 and time.monotonic() - t0 >= 3.5, streamed.stderr  # curl: timed out
    events = [e for e in streamed.stdout.split("\n\n") if e.startswith("event: summary\n")]
    data = [json.loads(e.split("\ndata: ", 1)[1]) for e in events]
    assert all(d["run"] == RUN for d in data), streamed.stdout[:2000]
    assert len({d["time"] for d in data}) >= 3, streamed.stdout[:2000]  # new summaries, live
    procs.assert_alive()
