"""The monitor's live dashboard: its pieces without a network, then the page in a real headless Chromium.

The browser test starts a real router and a real monitor (separate processes, free ports); this test
process publishes liveliness tokens, heartbeats, episodes, learner stats and previews (through the
actor's own PreviewPublisher) over Zenoh; Debian's ``/usr/bin/chromium``, driven by Playwright, opens
the page twice and checks that the charts receive new points, the actor table lists the actors, the
frame shows, and the stale banner appears when publishing stops and again when the monitor dies.
"""

from __future__ import annotations

import http.client
import json
import socket
import struct
import threading
import time
import zlib
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from processes import Procs, wait_for, wait_port

from common.config import NetConfig, load_config
from common.wire import codec, keys, schema
from services import bus
from services.actor.preview import PreviewPublisher
from services.monitor.dashboard import HISTORY_FIELDS, Dashboard, History, pluck, png_gray
from services.monitor.service import Inbound, MonitorCore

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
RUN = "dashtest"


def summary(t: float, n: int = 0) -> dict[str, Any]:
    """A summary as metrics.build_summary makes it (the fields the page and the history read)."""
    figures = {"episodes": n, "success_rate": 0.5, "mean_steps": 20.0 + n, "mean_score": 10.0}
    return {
        "run": RUN,
        "time": t,
        "uptime_s": 1.0,
        "window": 100,
        "train": figures,
        "eval": {**figures, "success_rate": None},
        "env_steps": 100 * n,
        "env_steps_per_s": 50.0,
        "learner": {"updates": n, "loss": 0.1, "policy_version": n, "last_seen": t},
        "actors": {},
        "actors_alive": 0,
        "policy_lag": 1.0,
        "rejected_messages": 0,
        "dropped_messages": 0,
    }


def frame(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (85, 85), dtype=np.uint8)


# ------------------------------------------------------------------------------------------ pieces


def test_history_is_bounded_and_spans_the_run() -> None:
    h = History(max_points=8)
    for i in range(100):
        h.add(summary(1000.0 + i, i))
    assert 4 <= len(h.points) < 8 and h.stride == 16
    times = [t for p in h.points if (t := p[0]) is not None]
    assert len(times) == len(h.points)  # every point has its time
    assert times[0] == 1000.0 and times == sorted(times) and times[-1] >= 1080.0
    row = dict(zip(HISTORY_FIELDS, h.points[1]))
    assert row["eval.success_rate"] is None and row["train.success_rate"] == 0.5
    steps = row["env_steps"]
    assert steps is not None and row["learner.policy_version"] == steps / 100
    body = json.loads(h.to_json())
    assert body["fields"] == list(HISTORY_FIELDS) and len(body["points"]) == len(h.points)
    assert pluck({"a": {"b": True}}, "a.b") == 1.0 and pluck({"a": "x"}, "a") is None
    assert pluck({}, "a.b") is None


def test_png_gray_round_trips() -> None:
    img = frame(3)
    png = png_gray(img)
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    width, height, depth, color = struct.unpack(">IIBB", png[16:26])
    assert (width, height, depth, color) == (85, 85, 8, 0)
    start = png.index(b"IDAT") + 4
    (length,) = struct.unpack(">I", png[start - 8 : start - 4])
    rows = np.frombuffer(zlib.decompress(png[start : start + length]), np.uint8).reshape(85, 86)
    assert (rows[:, 0] == 0).all() and np.array_equal(rows[:, 1:], img)
    with pytest.raises(ValueError):
        png_gray(img.astype(np.float32))


def test_core_hands_valid_previews_to_the_dashboard() -> None:
    cfg = load_config(overrides=[f"net.run={RUN}"], environ={})
    core = MonitorCore(cfg)
    shown: list[codec.Preview] = []
    core.on_preview = shown.append
    good = codec.encode_preview(codec.Preview("a0", frame(), 1, (0.0, 1.0, 0.5), "eval"))
    core.handle(Inbound("preview", keys.preview(RUN, "a0"), good))
    core.handle(Inbound("preview", keys.preview(RUN, "a1"), good))  # a0's preview on a1's key
    core.handle(Inbound("preview", keys.preview(RUN, "a0"), b"\x93\x01"))
    small = codec.Preview("a0", np.zeros((10, 10), np.uint8), 0, (0.0,), "eval")
    core.handle(Inbound("preview", keys.preview(RUN, "a0"), codec.encode_preview(small)))  # not 85x85
    assert [p.actor for p in shown] == ["a0"] and shown[0].action == 1
    assert core.rejects.counts() == {"preview": 3}


class FakePublisher:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)

    def undeclare(self) -> None:
        pass


class FakeSession:
    def __init__(self) -> None:
        self.publishers: dict[str, FakePublisher] = {}

    def declare_publisher(self, key: str, **kwargs: Any) -> FakePublisher:
        self.publishers[key] = FakePublisher()
        return self.publishers[key]


def test_preview_publisher_is_free_when_off_and_pairs_frame_with_action() -> None:
    off = PreviewPublisher(None, RUN, "a0", 0.0)  # type: ignore[arg-type]  # declares nothing at 0 Hz
    off.offer(None)  # type: ignore[arg-type]  # returns before touching the actor
    assert off.sent == 0

    clock = [0.0]
    session = FakeSession()
    pub = PreviewPublisher(session, RUN, "a0", 2.0, clock=lambda: clock[0])  # type: ignore[arg-type]
    actor = SimpleNamespace(
        actor_id="a0", obs=np.stack([frame(0), frame(1)]), modes=["train", "eval"], policy_version=4,
        last_q=None, last_actions=None,
    )  # fmt: skip
    captured = actor.obs[1].copy()
    pub.offer(actor)  # captures env 1 (the evaluation one), sends nothing yet
    actor.obs[1] = frame(9)  # step(): the next frame replaces it, and the action chosen on it is known
    actor.last_q, actor.last_actions = np.array([[0, 0, 0], [0.2, 0.1, 0.7]], np.float32), np.array([0, 2])
    for t in (0.1, 0.2, 0.3, 0.6, 0.7):  # 2 Hz: one capture per 0.5 s, sent on the next call
        clock[0] = t
        pub.offer(actor)
    sent = session.publishers[keys.preview(RUN, "a0")].sent
    assert pub.sent == len(sent) == 2
    first = codec.decode_preview(sent[0], frame_size=85)
    assert np.array_equal(first.frame, captured) and first.action == 2 and first.mode == "eval"
    assert first.env == 1 and first.policy_version == 4 and first.q == pytest.approx((0.2, 0.1, 0.7))
    pub.close()


def _get(port: int, path: str) -> tuple[int, str, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request("GET", path)
        r = conn.getresponse()
        return r.status, r.getheader("Content-Type", ""), r.read()
    finally:
        conn.close()


class Stream:
    """A raw SSE client: collects (event, data) pairs in a thread."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.sock.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\nAccept: text/event-stream\r\n\r\n")
        self.events: list[tuple[str, str]] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        buf = b""
        try:
            while chunk := self.sock.recv(65536):
                buf += chunk
                while b"\n\n" in buf:
                    block, buf = buf.split(b"\n\n", 1)
                    lines = block.decode().splitlines()
                    event = next((x[7:] for x in lines if x.startswith("event: ")), "")
                    data = "\n".join(x[6:] for x in lines if x.startswith("data: "))
                    if event:
                        self.events.append((event, data))
        except OSError:
            pass

    def kinds(self) -> list[str]:
        return [e for e, _ in self.events]

    def close(self) -> None:
        self.sock.close()


def test_the_page_names_the_scenario_and_its_actions() -> None:
    from services.monitor.dashboard import Hub
    from services.monitor.service import action_names

    cfg = load_config(overrides=["env.scenario=take_cover"], environ={})
    hub = Hub(RUN, 1.0, scenario=cfg.env.scenario, action_names=action_names(cfg))
    body = hub.hello().decode()
    assert json.loads(body.split("data: ", 1)[1])["scenario"] == "take_cover"
    assert hub.offer_preview(codec.Preview("a0", frame(1), 1, (0.1, 0.2), "eval"), now=1.0)
    info = json.loads(hub.snapshot("preview") or b"{}")
    assert info["actions"] == ["move_left", "move_right"] and info["action_name"] == "move_right"
    assert action_names(load_config(environ={})) == ("left", "right", "attack")  # basic's, as before
    js = (Path(__file__).resolve().parents[2] / "services/monitor/static/dashboard.js").read_text()
    assert "scenario ${scenario}" in js


def test_http_endpoints_and_event_streams() -> None:
    dash = Dashboard("127.0.0.1", 0, RUN, period_s=1.0)
    assert dash.start()
    port = dash.port
    try:
        assert _get(port, "/summary.json")[0] == 404 and _get(port, "/preview.png")[0] == 404
        status, ctype, body = _get(port, "/")
        assert status == 200 and ctype.startswith("text/html") and b"/static/uPlot.iife.min.js" in body
        for asset in ("uPlot.iife.min.js", "uPlot.min.css", "dashboard.js", "uPlot.LICENSE"):
            assert _get(port, f"/static/{asset}")[0] == 200
        for bad in ("/static/../service.py", "/static/%2e%2e/service.py", "/static/", "/nope"):
            assert _get(port, bad)[0] == 404

        first = Stream(port)
        wait_for(lambda: first.kinds()[:2] == ["hello", "history"], "hello and history", 5.0)
        hello = json.loads(first.events[0][1])
        assert hello["run"] == RUN and hello["fields"] == list(HISTORY_FIELDS) and hello["stale_s"] == 3.0
        assert hello["scenario"] == "basic"
        now = time.time()
        payload = codec.encode_summary(summary(now, 1))
        dash.publish_summary(payload, summary(now, 1))
        second = Stream(port)  # joins later: gets the history and the latest summary at once
        wait_for(lambda: "summary" in second.kinds(), "the latest summary on a new stream", 5.0)
        assert json.loads(second.events[1][1])["points"][0][0] == now
        dash.publish_summary(codec.encode_summary(summary(now + 1, 2)), summary(now + 1, 2))
        # first saw both summaries live; second got the first one when it joined, then the new one
        wait_for(
            lambda: first.kinds().count("summary") == 2 and second.kinds().count("summary") == 2,
            "both summaries on both streams",
            5.0,
            lambda: f"first {first.kinds()}, second {second.kinds()}",
        )
        got = [e for e in second.events if e[0] == "summary"][-1][1]
        assert codec.decode_summary(got.encode())["env_steps"] == 200  # the published JSON, as is
        status, ctype, body = _get(port, "/summary.json")
        assert (
            status == 200 and ctype == "application/json" and codec.decode_summary(body)["env_steps"] == 200
        )
        assert len(json.loads(_get(port, "/history.json")[2])["points"]) == 2

        ev = codec.Preview("a0", frame(1), 2, (0.1, 0.2, 0.3), "eval", policy_version=3)
        tr = codec.Preview("a1", frame(2), 0, (0.1, 0.2, 0.3), "train")
        assert dash.offer_preview(ev, now=100.0)
        assert not dash.offer_preview(tr, now=105.0)  # an evaluation frame is recent: it stays
        assert dash.offer_preview(tr, now=111.0)
        status, ctype, png = _get(port, "/preview.png")
        assert status == 200 and ctype == "image/png" and png == png_gray(tr.frame)
        info = json.loads(_get(port, "/preview.json")[2])
        assert info["actor"] == "a1" and info["action_name"] == "left" and info["mode"] == "train"
        wait_for(lambda: second.kinds().count("preview") == 2, "previews on the stream", 5.0)
        pv = json.loads(next(d for e, d in second.events if e == "preview"))
        assert pv["action_name"] == "attack" and pv["png"] and pv["policy_version"] == 3
        first.close()
        second.close()
    finally:
        dash.close()
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        assert not Dashboard("127.0.0.1", busy.getsockname()[1], RUN).start()  # logged, not raised
    finally:
        busy.close()


def test_healthz_is_ok_only_while_summaries_come() -> None:
    """/healthz is answered by an HTTP thread: it must say unhealthy once the main loop (which publishes
    the summaries) stops, not just while the thread runs."""
    dash = Dashboard("127.0.0.1", 0, RUN, period_s=0.1, alive_after_s=1.0)
    assert dash.start()
    try:
        assert _get(dash.port, "/healthz")[:2] == (200, "text/plain; charset=utf-8")
        t0 = time.monotonic()
        for i in range(15):  # 1.5 s of summaries, every 0.1 s: healthy throughout
            dash.publish_summary(codec.encode_summary(summary(time.time(), i)), summary(time.time(), i))
            stopped = time.monotonic()
            assert _get(dash.port, "/healthz")[0] == 200
            time.sleep(0.1)
        assert time.monotonic() - t0 > 1.0
        _, _, body = wait_for(
            lambda: r if (r := _get(dash.port, "/healthz"))[0] == 503 else None, "/healthz to say 503", 5.0
        )
        assert 1.0 <= time.monotonic() - stopped < 4.0
        assert body.startswith(b"unhealthy: the monitor's main loop published no summary for ")
        dash.publish_summary(codec.encode_summary(summary(time.time(), 99)), summary(time.time(), 99))
        assert _get(dash.port, "/healthz")[0] == 200  # beating again
    finally:
        dash.close()


# ------------------------------------------------------------------------------------------ browser


def free_port() -> int:
    return int(bus.free_tcp_endpoint().rsplit(":", 1)[1])


class Feeder:
    """Publishes what two actors and a learner would, from this process, until stopped."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self.tokens = [session.liveliness().declare_token(keys.alive(RUN, "actor", a)) for a in ("a0", "a1")]
        self.beats = {a: bus.json_publisher(session, keys.heartbeat(RUN, "actor", a)) for a in ("a0", "a1")}
        self.episodes = bus.json_publisher(session, keys.episode(RUN, "a0"), block=True)
        self.stats = bus.json_publisher(session, keys.stats(RUN))
        self.preview = PreviewPublisher(session, RUN, "a1", 4.0)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        rng = np.random.default_rng(0)
        actor = SimpleNamespace(
            actor_id="a1", obs=np.stack([frame(0), frame(1)]), modes=["train", "eval"], policy_version=0,
            last_q=None, last_actions=None,
        )  # fmt: skip
        n = 0
        while not self.stop.is_set():
            n += 1
            for i, (a, pub) in enumerate(self.beats.items()):
                beat = schema.Heartbeat("actor", a, env_steps=40 * n + i, steps_per_s=160.0, episodes=n)
                pub.put(codec.encode_heartbeat(beat))
            success = bool(rng.random() < 0.6)
            steps = int(rng.integers(8, 40)) if success else 75
            record = schema.EpisodeRecord(
                "a0", n, success, steps, 4 * steps, 101.0 - 4 * steps if success else -300.0, n // 4,
                "eval" if n % 3 == 0 else "train",
            )  # fmt: skip
            self.episodes.put(codec.encode_episode(record))
            stats = schema.LearnerStats(
                updates=10 * n, updates_per_s=40.0, loss=1 / n, mean_q=0.1 * n, policy_version=n // 4,
                policy_lag=1.5, replay_size=8 * n,
            )  # fmt: skip
            self.stats.put(codec.encode_stats(stats))
            actor.obs = np.stack([frame(n), frame(n + 1)])
            actor.policy_version = n // 4
            self.preview.offer(actor)
            actor.last_q = rng.normal(size=(2, 3)).astype(np.float32)
            actor.last_actions = actor.last_q.argmax(axis=1)
            self.stop.wait(0.25)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.preview.close()
        for token in self.tokens:
            token.undeclare()


@pytest.mark.timeout(180)
def test_dashboard_in_headless_chromium(procs: Procs, tmp_path: Path) -> None:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is missing: apt-get install chromium (.ci/run installs it)")
    from playwright.sync_api import sync_playwright  # a test dependency (pyproject [test])

    endpoint = bus.free_tcp_endpoint()
    http_port = free_port()
    procs.start("router", "-m", "services.router", "--listen", endpoint)
    monitor_args = [
        "-m", "services.monitor", "--connect", endpoint, "--run", RUN, "--http-port", str(http_port),
        "--set", "monitor.period_s=0.5", "--set", "monitor.print_period_s=0",
    ]  # fmt: skip
    monitor = procs.start("monitor", *monitor_args)
    wait_port(f"tcp/127.0.0.1:{http_port}")
    url = f"http://127.0.0.1:{http_port}/"
    errors: list[str] = []

    with (
        bus.open_session(NetConfig(run=RUN, connect=[endpoint], connect_timeout_s=10)) as session,
        sync_playwright() as pw,
    ):
        feeder = Feeder(session)
        feeder.thread.start()
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            pages = [browser.new_page(viewport={"width": 1400, "height": 1000}) for _ in range(2)]
            for page in pages:
                page.on("pageerror", lambda exc: errors.append(str(exc)))
                page.goto(url)

            def js(page: Any, expr: str, what: str, timeout_s: float = 15.0) -> Any:
                try:
                    page.wait_for_function(expr, timeout=timeout_s * 1000)
                except Exception as exc:
                    state = page.evaluate("() => [ncpdoom.summaries, ncpdoom.stale]")
                    raise AssertionError(f"{what}: {exc}\nstate {state}\n{procs.logs()}") from None
                return page.evaluate(f"() => {expr}")

            page = pages[0]
            js(page, "ncpdoom.summaries >= 2 && ncpdoom.stale === ''", "live summaries")
            n0 = page.evaluate("() => ncpdoom.charts.success.data[0].length")
            js(page, f"ncpdoom.charts.success.data[0].length >= {n0 + 3}", "new points on the charts")
            for chart in ("success", "steps", "score"):  # train and eval, both drawn
                for series in (1, 2):
                    expr = f"ncpdoom.charts.{chart}.data[{series}].some(v => v !== null)"
                    js(page, expr, f"{chart} series {series} has values")
            for chart in ("throughput", "loss", "policy"):
                js(page, f"ncpdoom.charts.{chart}.data[1].some(v => v !== null)", f"{chart} has values")
            rows = page.locator("#actors tbody tr")
            js(page, "document.querySelectorAll('#actors tbody tr').length === 2", "two actor rows")
            assert [rows.nth(i).get_attribute("data-actor") for i in range(2)] == ["a0", "a1"]
            assert rows.nth(0).locator("td").nth(1).inner_text() == "alive"
            js(page, "ncpdoom.previews >= 1", "a preview frame")
            js(page, "document.getElementById('preview-img').naturalWidth === 85", "the frame decoded")
            assert page.locator("#pv-action").inner_text().upper() in ("LEFT", "RIGHT", "ATTACK")
            assert page.locator("#pv-mode").inner_text().startswith("evaluation")
            assert page.locator("#t-version").inner_text().startswith("v")
            js(pages[1], "ncpdoom.summaries >= 2 && ncpdoom.stale === ''", "the second page live too")
            assert not page.locator("#stale-banner").is_visible()

            feeder.close()  # publishing stops (the tokens go too, as when the actors exit)
            js(page, "document.body.dataset.stale === 'run'", "the run-silent banner", timeout_s=10)
            banner = page.locator("#stale-banner")
            assert banner.is_visible() and "nothing has come from the run" in banner.inner_text()

            points = page.evaluate("() => ncpdoom.charts.success.data[0].length")
            monitor.kill()  # SIGKILL: the stream goes silent at once
            monitor.wait()
            js(page, "document.body.dataset.stale === 'monitor'", "the monitor-silent banner", timeout_s=10)
            assert "No new data" in banner.inner_text()
            assert page.locator("#status").inner_text() == "stale"

            procs.start("monitor", *monitor_args)  # on the same port: the page reconnects by itself
            js(page, "ncpdoom.histories >= 2 && ncpdoom.stale !== 'monitor'", "reconnected", timeout_s=20)
            assert page.evaluate("() => ncpdoom.charts.success.data[0].length") >= points  # old points kept
            page.screenshot(path=str(tmp_path / "dashboard.png"))
        finally:
            browser.close()
            if not feeder.stop.is_set():
                feeder.close()
    assert not errors, f"JavaScript errors on the page: {errors}"
    assert (tmp_path / "dashboard.png").stat().st_size > 10_000  # kept in tmp_path, for a person debugging
