"""The live dashboard the monitor serves (docs/dashboard.md): a page, Server-Sent Events and JSON.

A standard-library :class:`~http.server.ThreadingHTTPServer` runs in a daemon thread of the monitor,
one thread per browser. The monitor's main loop hands it every summary it publishes on Zenoh
(:meth:`Dashboard.publish_summary`) and every preview frame (:meth:`Dashboard.offer_preview`); those
calls only append to a small ring and notify under a lock, so a slow or stuck browser holds up its own
handler thread (which gives up after a socket timeout), never the monitor.

Endpoints:

* ``/``: the page (``static/index.html``, ``dashboard.js``, ``dashboard.css`` and the vendored uPlot),
  every asset served from memory, nothing fetched from the network.
* ``/events``: the SSE stream. On connect: ``hello`` (run, charted fields, stale threshold, server
  time), ``history`` (the charted figures so far), the latest ``summary`` and ``preview``; then every
  ``summary`` (the JSON published on ``visualization/summary``, byte for byte) and ``preview``.
* ``/summary.json``, ``/history.json``, ``/preview.json`` and ``/preview.png``: the same, for tools.
* ``/metrics``: the latest summary's figures for Prometheus (prometheus.py), OpenMetrics when the
  scraper asks for it.
* ``/healthz``: ``ok`` while the monitor's main loop publishes its summaries; ``503 unhealthy: ...`` once
  none came for ``monitor.stale_after_s`` (a hung main loop, whose HTTP thread would still answer).
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import struct
import threading
import time
import zlib
from collections import deque
from collections.abc import Mapping, Sequence
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np

from common import clock
from common.wire import codec, schema
from services.monitor import prometheus

log = logging.getLogger("ncpdoom.monitor.dashboard")

STATIC = Path(__file__).resolve().parent / "static"
ASSETS: dict[str, str] = {  # file in static/ -> content type; nothing else is ever served from disk
    "index.html": "text/html; charset=utf-8",
    "dashboard.js": "text/javascript; charset=utf-8",
    "dashboard.css": "text/css; charset=utf-8",
    "uPlot.iife.min.js": "text/javascript; charset=utf-8",
    "uPlot.min.css": "text/css; charset=utf-8",
    "uPlot.LICENSE": "text/plain; charset=utf-8",
}
# The charted figures: dotted paths into the summary (common/metrics/run_metrics.py build_summary). The page
# reads
# the same list from the hello event, so a figure is added here only.
HISTORY_FIELDS: tuple[str, ...] = (
    "time",
    "train.success_rate",
    "eval.success_rate",
    "train.mean_steps",
    "eval.mean_steps",
    "train.mean_score",
    "eval.mean_score",
    "env_steps_per_s",
    "learner.updates_per_s",
    "learner.loss",
    "learner.mean_q",
    "learner.policy_version",
    "policy_lag",
    "env_steps",
    "actors_alive",
)
# Each one a number of the summary's model (common/wire/schema.py), or no import.
for _path in HISTORY_FIELDS:
    if schema.path_type(schema.Summary, _path) not in (int, float, bool):
        raise TypeError(f"dashboard: chart field {_path!r} is not a number of the summary")
HISTORY_POINTS = 3600  # beyond, every other point is dropped and the stride doubles: bounded, whole run
ACTION_NAMES = ("left", "right", "attack")  # basic's buttons, in common/env/doom.py's order
STALE_AFTER_S = 3.0  # the page's banner: no summary (or nothing from the run) for this long
EVAL_PREVIEW_HOLD_S = 10.0  # an evaluation frame this recent is shown rather than a training one
MAX_CLIENTS = 32  # simultaneous event streams
KEEPALIVE_S = 10.0
SOCKET_TIMEOUT_S = 30.0


def pluck(summary: Mapping[str, Any], path: str) -> float | None:
    """The number at a dotted path of the summary, or None (missing, null, not a number)."""
    node: Any = summary
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    if isinstance(node, bool):
        return float(node)
    return node if isinstance(node, int | float) else None


class History:
    """The charted figures of every summary, at most ``max_points`` rows: when full, every other row
    is dropped and only every ``stride``-th summary is kept from then on, so it spans the whole run."""

    def __init__(self, max_points: int = HISTORY_POINTS) -> None:
        self.max_points = max(2, max_points)
        self.stride = 1
        self.points: list[list[float | None]] = []
        self._seen = 0

    def add(self, summary: Mapping[str, Any]) -> None:
        self._seen += 1
        if (self._seen - 1) % self.stride:
            return
        self.points.append([pluck(summary, f) for f in HISTORY_FIELDS])
        if len(self.points) >= self.max_points:
            self.points = self.points[::2]
            self.stride *= 2

    def to_json(self) -> bytes:
        return json.dumps({"fields": HISTORY_FIELDS, "points": self.points}, allow_nan=False).encode()


def png_gray(frame: np.ndarray) -> bytes:
    """An 8-bit greyscale PNG of a uint8 [H, W] array (standard library only)."""
    if frame.dtype != np.uint8 or frame.ndim != 2:
        raise ValueError(f"png_gray needs uint8 [H, W], got {frame.dtype}{list(frame.shape)}")
    h, w = frame.shape
    rows = np.zeros((h, w + 1), np.uint8)  # each row starts with filter type 0 (none)
    rows[:, 1:] = frame

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    body = chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)) + chunk(b"IEND", b"")
    return b"\x89PNG\r\n\x1a\n" + body


def preview_info(p: codec.Preview, action_names: Sequence[str] = ACTION_NAMES) -> dict[str, Any]:
    """What the page shows of a preview (the frame itself travels as a base64 PNG beside it);
    ``action_names``: the scenario's buttons, in its .cfg's order (basic's by default)."""
    names = [action_names[i] if i < len(action_names) else f"action {i}" for i in range(len(p.q))]
    return {
        "actor": p.actor,
        "env": p.env,
        "mode": p.mode,
        "action": p.action,
        "action_name": names[p.action],
        "actions": names,
        "q": list(p.q),
        "policy_version": p.policy_version,
        "time": p.time,
        "height": int(p.frame.shape[0]),
        "width": int(p.frame.shape[1]),
    }


def sse(event: str, data: bytes, id: int | None = None) -> bytes:
    """One Server-Sent Event (``data`` is single-line JSON)."""
    head = f"event: {event}\n" + (f"id: {id}\n" if id is not None else "")
    return head.encode() + b"data: " + data.replace(b"\n", b"\ndata: ") + b"\n\n"


class Hub:
    """What the handler threads serve: the latest summary and preview, the history, and a ring of
    recent events with sequence numbers that each stream follows. Thread-safe; nothing here blocks."""

    def __init__(
        self,
        run: str,
        period_s: float,
        history_points: int = HISTORY_POINTS,
        scenario: str = "basic",
        action_names: Sequence[str] = ACTION_NAMES,
        alive_after_s: float = 10.0,
    ) -> None:
        self.run = run
        self.alive_after_s = alive_after_s  # /healthz: the main loop hung after this long with no summary
        self._summary_at = time.monotonic()  # the last summary, or the start: the main loop's heartbeat
        self.scenario = scenario
        self.action_names = tuple(action_names)
        self.period_s = period_s
        self.stale_s = max(STALE_AFTER_S, 2.5 * period_s)
        self._cond = threading.Condition()
        self._seq = 0
        self._events: deque[tuple[int, bytes]] = deque(maxlen=64)
        self._history = History(history_points)
        self._summary: bytes | None = None
        self._summary_dict: Mapping[str, Any] | None = None
        self.metrics = prometheus.registry(run, scenario, self.latest_summary)  # /metrics
        self._preview_event: bytes | None = None
        self._preview_png: bytes | None = None
        self._preview_info: bytes | None = None
        self._last_eval_preview = -float("inf")
        self.closed = False
        self.clients = 0

    def _push(self, event: str, data: bytes) -> None:
        """Called with the lock held."""
        self._seq += 1
        self._events.append((self._seq, sse(event, data, self._seq)))
        self._cond.notify_all()

    def publish_summary(self, payload: bytes, summary: Mapping[str, Any]) -> None:
        with self._cond:
            self._summary, self._summary_dict = payload, summary
            self._summary_at = time.monotonic()
            self._history.add(summary)
            self._push("summary", payload)

    def latest_summary(self) -> Mapping[str, Any] | None:
        """The latest summary as published (None before the first): what ``/metrics`` shows."""
        with self._cond:
            return self._summary_dict

    def summary_age(self) -> float:
        """Seconds since the main loop last published a summary (since the start, before the first)."""
        with self._cond:
            return time.monotonic() - self._summary_at

    def offer_preview(self, p: codec.Preview, now: float | None = None) -> bool:
        """Show it, unless it is a training frame and an evaluation one came in the last
        EVAL_PREVIEW_HOLD_S (``now``: monotonic seconds); True if shown."""
        now = time.monotonic() if now is None else now
        if p.mode != "eval" and now - self._last_eval_preview < EVAL_PREVIEW_HOLD_S:
            return False
        if p.mode == "eval":
            self._last_eval_preview = now
        png = png_gray(p.frame)
        meta = preview_info(p, self.action_names)
        info = json.dumps(meta, allow_nan=False).encode()
        event = json.dumps({**meta, "png": base64.b64encode(png).decode()}, allow_nan=False).encode()
        with self._cond:
            self._preview_png, self._preview_info, self._preview_event = png, info, event
            self._push("preview", event)
        return True

    def hello(self) -> bytes:
        body = {
            "run": self.run,
            "scenario": self.scenario,
            "fields": HISTORY_FIELDS,
            "period_s": self.period_s,
            "stale_s": self.stale_s,
            "server_time": clock.wall(),  # the summaries' clock: the page ages them on it
        }
        return b"retry: 1000\n" + sse("hello", json.dumps(body).encode())

    def opening(self) -> tuple[int, bytes]:
        """(sequence number, bytes) a new stream starts with: hello, history, latest summary and preview."""
        with self._cond:
            out = [self.hello(), sse("history", self._history.to_json())]
            if self._summary is not None:
                out.append(sse("summary", self._summary))
            if self._preview_event is not None:
                out.append(sse("preview", self._preview_event))
            return self._seq, b"".join(out)

    def wait(self, after: int, timeout: float) -> tuple[int, bytes]:
        """Events newer than ``after`` (waiting up to ``timeout`` for one): (last sequence, bytes)."""
        with self._cond:
            self._cond.wait_for(lambda: self._seq > after or self.closed, timeout)
            new = [e for s, e in self._events if s > after]
            return self._seq, b"".join(new)

    def snapshot(self, what: str) -> bytes | None:
        with self._cond:
            if what == "summary":
                return self._summary
            if what == "history":
                return self._history.to_json()
            if what == "preview.png":
                return self._preview_png
            if what == "preview":
                return self._preview_info
        raise KeyError(what)

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def enter(self) -> bool:
        with self._cond:
            if self.clients >= MAX_CLIENTS or self.closed:
                return False
            self.clients += 1
            return True

    def leave(self) -> None:
        with self._cond:
            self.clients -= 1


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    hub: Hub
    assets: dict[str, tuple[bytes, str]]


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"
    timeout = SOCKET_TIMEOUT_S  # a client that stops reading is dropped, freeing its thread
    server_version = "ncpdoom-monitor"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    def _send(self, status: int, body: bytes, content_type: str, cache: str = "no-store") -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", cache)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _not_found(self, why: str = "not found") -> None:
        self._send(HTTPStatus.NOT_FOUND, f"{why}\n".encode(), "text/plain; charset=utf-8")

    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        path = self.path.split("?", 1)[0]
        hub = self.server.hub
        if path == "/events":
            self._events(hub)
            return
        if path in ("/", "/index.html"):
            path = "/static/index.html"
        if path.startswith("/static/"):
            asset = self.server.assets.get(path.removeprefix("/static/"))
            if asset is None:
                self._not_found()
            else:
                self._send(HTTPStatus.OK, asset[0], asset[1], "no-cache")
            return
        json_type = "application/json"
        routes = {
            "/summary.json": ("summary", json_type, "no summary yet"),
            "/history.json": ("history", json_type, ""),
            "/preview.json": ("preview", json_type, "no preview yet (actor.preview_hz is 0 by default)"),
            "/preview.png": ("preview.png", "image/png", "no preview yet (actor.preview_hz is 0 by default)"),
        }
        if path in routes:
            what, content_type, missing = routes[path]
            body = hub.snapshot(what)
            if body is None:
                self._not_found(missing)
            else:
                self._send(HTTPStatus.OK, body, content_type)
        elif path == "/metrics":
            try:
                body, content_type = prometheus.exposition(hub.metrics, self.headers.get("Accept"))
            except Exception:  # a bug in the collector fails this scrape, never the server
                log.exception("/metrics: the exposition failed")
                self._send(HTTPStatus.INTERNAL_SERVER_ERROR, b"exposition failed\n", "text/plain")
            else:
                self._send(HTTPStatus.OK, body, content_type)
        elif path == "/healthz":
            age = hub.summary_age()
            if age > hub.alive_after_s:
                why = f"unhealthy: the monitor's main loop published no summary for {age:.0f} s\n"
                self._send(HTTPStatus.SERVICE_UNAVAILABLE, why.encode(), "text/plain; charset=utf-8")
            else:
                self._send(HTTPStatus.OK, b"ok\n", "text/plain; charset=utf-8")
        else:
            self._not_found()

    def _events(self, hub: Hub) -> None:
        if not hub.enter():
            self._send(HTTPStatus.SERVICE_UNAVAILABLE, b"too many event streams\n", "text/plain")
            return
        try:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Accel-Buffering", "no")  # a proxy in front must not buffer the stream
            self.send_header("Connection", "close")
            self.end_headers()
            self.close_connection = True
            if self.command == "HEAD":
                return
            seq, data = hub.opening()
            self.wfile.write(data)
            self.wfile.flush()
            while not hub.closed:
                seq, data = hub.wait(seq, KEEPALIVE_S)
                self.wfile.write(data or b": keepalive\n\n")
                self.wfile.flush()
        except (ConnectionError, TimeoutError, OSError):
            pass  # the browser went away
        finally:
            hub.leave()


def _load_assets() -> dict[str, tuple[bytes, str]]:
    return {name: ((STATIC / name).read_bytes(), ctype) for name, ctype in ASSETS.items()}


class Dashboard:
    """The HTTP server in a daemon thread; :meth:`start` returns False (logged) if it cannot bind."""

    def __init__(
        self,
        host: str,
        port: int,
        run: str,
        period_s: float = 1.0,
        scenario: str = "basic",
        action_names: Sequence[str] = ACTION_NAMES,
        alive_after_s: float = 10.0,
    ) -> None:
        self.host, self.port = host, port
        self.hub = Hub(
            run, period_s, scenario=scenario, action_names=action_names, alive_after_s=alive_after_s
        )
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("0.0.0.0", "127.0.0.1", "::", "") else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> bool:
        try:
            server = _Server((self.host, self.port), _Handler)
        except OSError as exc:
            log.error(
                "dashboard: cannot listen on %s:%d (%s); the monitor goes on without it",
                self.host,
                self.port,
                exc,
            )
            return False
        server.hub = self.hub
        server.assets = _load_assets()
        self.port = server.server_address[1]  # the real one when asked for port 0
        self._server = server
        self._thread = threading.Thread(
            target=server.serve_forever, args=(0.2,), name="dashboard", daemon=True
        )
        self._thread.start()
        log.info("dashboard on %s", self.url)
        return True

    def publish_summary(self, payload: bytes, summary: Mapping[str, Any]) -> None:
        self.hub.publish_summary(payload, summary)

    def offer_preview(self, p: codec.Preview, now: float | None = None) -> bool:
        return self.hub.offer_preview(p, now)

    def close(self) -> None:
        self.hub.close()
        if self._server is not None:
            self._server.shutdown()
            with contextlib.suppress(OSError):
                self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
