"""The monitor process: subscribes to episodes, learner stats, heartbeats and liveliness; keeps the
rolling figures (common/metrics/run_metrics.py); publishes the summary at least once a second, answers
queries for it, prints a live line, and writes ``RUN_DIR/summary.json``, ``RUN_DIR/episodes.csv`` and
TensorBoard scalars (``RUN_DIR/tb/monitor``, board.py). It also serves the live dashboard (dashboard.py,
``monitor.http_port``), fed with the same summaries and with the actors' preview frames.

Zenoh callbacks only copy the payload into one queue bounded in messages and bytes (never blocking;
a payload over its kind's size limit is dropped unread; every drop counted by reason); the main loop
decodes through common/wire, so a malformed message is counted and logged and never reaches the
figures, and nothing a peer sends can stop the process. :class:`MonitorCore` holds
everything but the transport, so it can be tested without Zenoh.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from common.config import Config
from common.metrics import run_metrics
from common.wire import admission, codec, keys, limits
from common.wire.admission import OutOfBounds, ValueBounds
from common.wire.inbox import OVERSIZE, ByteQueue
from services import bus, flags
from services.monitor.board import MonitorBoard
from services.monitor.dashboard import ACTION_NAMES, Dashboard
from services.runtime import ITEM_OVERHEAD, Runtime, queue_samples

log = logging.getLogger("ncpdoom.monitor")

INBOX_SIZE = 10_000  # monitor.inbox's default
INBOX_BYTES = 16 * 2**20  # monitor.inbox_bytes's default
PREVIEWS = 8  # the newest previews kept for the dashboard
# No kind (episodes, stats, heartbeats, tokens) may fill more than half the inbox's bytes: a flood of
# junk episodes leaves room for the learner's stats and the heartbeats that say who is alive.
KIND_SHARE = 0.5


@dataclass(frozen=True, slots=True)
class Inbound:
    """One raw message as a callback saw it."""

    kind: str  # "episode", "stats", "heartbeat", "alive" or "preview"
    key: str
    payload: bytes
    put: bool = True  # False: a liveliness token went away


def action_names(cfg: Config) -> tuple[str, ...]:
    """The dashboard's names of the scenario's actions: basic's short ones, else its .cfg's buttons."""
    if cfg.env.scenario == "basic":
        return ACTION_NAMES
    from common import scenarios

    return scenarios.action_names(cfg.env.scenario)


class MonitorCore:
    """The monitor without the transport: feed :class:`Inbound` items, read summaries."""

    def __init__(self, cfg: Config, run_dir: str | Path | None = None, now: float | None = None) -> None:
        self.cfg = cfg
        self.run = cfg.net.run
        self.metrics = run_metrics.RunMetrics(
            self.run,
            cfg.monitor.window,
            stale_after_s=cfg.monitor.stale_after_s,
            start_time=now,
            scenario=cfg.env.scenario,
        )
        self.rejects = admission.RejectCounter(log)
        self.bounds = ValueBounds.from_config(cfg)  # the steps, tics and score an episode can have
        # An exact repeat of a recent valid message (a replay) is refused: it would count an episode
        # twice, or keep a hung process looking alive. One window per kind, so one cannot flush another.
        self._replays = {kind: admission.ReplayFilter() for kind in ("episode", "stats", "heartbeat")}
        self.io_errors = admission.RejectCounter(
            log, 30.0, what="{} failed"
        )  # disk trouble: logged, not a bad message
        self.dropped = 0  # set by the shell: messages dropped unread (over their limit, or no room)
        self.drop_reasons: dict[str, int] = {}  # the same by reason, set by the shell
        self.on_preview: Callable[[codec.Preview], object] | None = None  # the dashboard, when it runs
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self._csv: run_metrics.EpisodeCsv | None = None
        if self.run_dir is not None:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            records, bad = run_metrics.read_episodes_csv(self.run_dir / "episodes.csv")
            kept = [r for r in records if self.bounds.episode_problem(r.steps, r.tics, r.score) is None]
            records, bad = kept, bad + len(records) - len(kept)  # rows no game of this run can give
            if records or bad:
                self.metrics.restore(records)
                log.info(
                    "resumed %d episodes from %s (%d malformed or out-of-bounds rows skipped)",
                    len(records),
                    self.run_dir / "episodes.csv",
                    bad,
                )
            self._csv = run_metrics.EpisodeCsv(self.run_dir / "episodes.csv")

    def handle(self, item: Inbound, now: float | None = None) -> None:
        """Decode and apply one message; a bad one is counted in rejects, never raised."""
        try:
            self._apply(item, now)
        except OutOfBounds as exc:  # well formed, but no game of this run ends so: by field
            self.rejects.reject(f"{item.kind} {exc.reason}", exc)
        except (codec.WireError, ValueError) as exc:
            self.rejects.reject(item.kind, exc)
        except Exception as exc:  # a bug here must not take the monitor down with it
            log.exception("unexpected error on %s", item.key)
            self.rejects.reject(item.kind, exc)

    def _apply(self, item: Inbound, now: float | None) -> None:
        if item.kind == "episode":
            rec = codec.decode_episode(item.payload)
            if rec.actor != keys.actor_of(item.key):
                raise codec.WireError(f"episode from actor {rec.actor!r} published on {item.key}")
            if rec.scenario != self.cfg.env.scenario:  # an actor started with another --scenario
                playing = self.cfg.env.scenario
                raise codec.WireError(f"episode of scenario {rec.scenario}; this run plays {playing}")
            problem = self.bounds.episode_problem(rec.steps, rec.tics, rec.score)
            if problem is not None:
                raise OutOfBounds(problem[0], f"episode {rec.episode} from {rec.actor}: {problem[1]}")
            self._refuse_replay(item)
            self.metrics.add_episode(rec, now)
            if self._csv is not None:
                try:
                    self._csv.append(rec)
                except OSError as exc:
                    self.io_errors.reject("episodes.csv write", exc)
        elif item.kind == "stats":
            stats = codec.decode_stats(item.payload)
            self._refuse_replay(item)
            self.metrics.add_stats(stats, now)
        elif item.kind == "heartbeat":
            beat = codec.decode_heartbeat(item.payload)
            if (beat.role, beat.id) != keys.parse_heartbeat(item.key):
                raise codec.WireError(f"heartbeat of {beat.role}/{beat.id} published on {item.key}")
            self._refuse_replay(item)
            self.metrics.add_heartbeat(beat, now)
        elif item.kind == "alive":
            role, id = keys.parse_alive(item.key)
            self.metrics.set_alive(role, id, item.put, now)
        elif item.kind == "preview":
            preview = codec.decode_preview(item.payload, frame_size=self.cfg.env.frame_size)
            if preview.actor != keys.actor_of(item.key):
                raise codec.WireError(f"preview from actor {preview.actor!r} published on {item.key}")
            if self.on_preview is not None:
                self.on_preview(preview)
        else:
            raise ValueError(f"unknown inbound kind {item.kind!r}")

    def _refuse_replay(self, item: Inbound) -> None:
        if self._replays[item.kind].seen(item.payload):
            raise codec.WireError(f"{item.kind} on {item.key}: a repeat of a recent message (replayed)")

    def summary(self, now: float | None = None) -> dict[str, Any]:
        return self.metrics.build_summary(
            now,
            rejected_messages=self.rejects.total,
            dropped_messages=self.dropped,
            reject_reasons=self.rejects.counts(),
            drop_reasons=self.drop_reasons,
        )

    def write(self, summary: dict[str, Any]) -> None:
        """summary.json; a failed write (disk full) is logged and retried with the next summary."""
        if self.run_dir is None:
            return
        try:
            run_metrics.write_summary(self.run_dir / "summary.json", summary)
        except OSError as exc:
            self.io_errors.reject("summary.json write", exc)

    def close(self) -> None:
        if self._csv is not None:
            self._csv.close()
            self._csv = None


class Inbox:
    """A queue bounded in messages and bytes, fed from zenoh threads (common/wire/inbox.py): a payload over
    its kind's limit is dropped unread, a message that does not fit (in the inbox, or in its kind's
    share of it) is dropped (the newest: what is queued keeps its order), both counted by reason;
    callbacks never block and never raise."""

    def __init__(
        self, maxsize: int = INBOX_SIZE, max_bytes: int = INBOX_BYTES, limits: dict[str, int] | None = None
    ) -> None:
        self.queue: ByteQueue[Inbound] = ByteQueue(
            maxsize,
            max_bytes,
            limits=limits,
            default_limit=codec.MAX_JSON_BYTES,
            drop="newest",
            kind_share=KIND_SHARE,
        )

    @property
    def dropped(self) -> int:
        return self.queue.dropped

    def callback(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                put = sample.kind == zenoh.SampleKind.PUT
                size = len(sample.payload) if put else 0
                if self.queue.oversize(kind, size):
                    return
                payload = sample.payload.to_bytes() if put else b""
                key = str(sample.key_expr)
                self.queue.offer(
                    Inbound(kind, key, payload, put), size + len(key) + ITEM_OVERHEAD, kind, check=False
                )
            except Exception:  # never raise into zenoh's thread
                self.queue.drop_count("unreadable")

        return on_sample


def query_callback(queries: ByteQueue[zenoh.Query]) -> Callable[[zenoh.Query], None]:
    """A queryable callback into ``queries``: a query whose payload is over the ``query`` limit, or that
    does not fit, is finished at once with no reply (and counted)."""

    def on_query(query: zenoh.Query) -> None:
        try:
            size = len(query.payload) if query.payload is not None else 0
            if queries.oversize("query", size) or not queries.offer(query, size + ITEM_OVERHEAD, check=False):
                query.drop()
        except Exception:
            queries.drop_count("unreadable")

    return on_query


def preview_item(sample: zenoh.Sample, payload: bytes) -> Inbound:
    return Inbound("preview", str(sample.key_expr), payload)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--run-dir",
        default=None,
        metavar="DIR",
        help="write summary.json and episodes.csv here (and resume from them)",
    )
    parser.add_argument("--id", default=None, help="this monitor's id in the key space (unset: host-pid)")
    parser.add_argument(
        "--http-port",
        type=int,
        default=None,
        metavar="PORT",
        help="serve the live dashboard on this port (unset: monitor.http_port, 8080; 0: off)",
    )
    flags.add_net_flags(parser)


def run(args: argparse.Namespace, cfg: Config) -> int:
    run_name = cfg.net.run
    my_id = getattr(args, "id", None) or bus.process_id()
    runtime = Runtime(cfg, keys.ROLE_MONITOR, my_id)
    stop = runtime.stop
    run_dir = getattr(args, "run_dir", None)
    core = MonitorCore(cfg, run_dir)
    bounds = limits.kind_limits(cfg)
    inbox = Inbox(cfg.monitor.inbox, cfg.monitor.inbox_bytes, bounds)
    period, print_period = cfg.monitor.period_s, cfg.monitor.print_period_s
    http_port = cfg.monitor.http_port if getattr(args, "http_port", None) is None else args.http_port
    dashboard: Dashboard | None = None
    board: MonitorBoard | None = None
    try:
        if run_dir is not None and cfg.monitor.tensorboard:
            board = MonitorBoard(run_dir, min_period_s=max(1.0, period))
        if http_port:
            dashboard = Dashboard(
                cfg.monitor.http_host,
                http_port,
                run_name,
                period,
                cfg.env.scenario,
                action_names(cfg),
                alive_after_s=max(cfg.monitor.stale_after_s, 2 * period),
            )
            if not dashboard.start():
                dashboard = None  # the port is taken: logged; the figures matter more than the page
            else:
                core.on_preview = dashboard.offer_preview
        with runtime:
            session = runtime.session
            # Keep references: zenoh undeclares an entity when its Python object goes away.
            subscribers: list[Any] = [
                session.declare_subscriber(keys.episode_all(run_name), inbox.callback("episode")),
                session.declare_subscriber(keys.stats(run_name), inbox.callback("stats")),
                session.declare_subscriber(keys.heartbeat_all(run_name), inbox.callback("heartbeat")),
                session.liveliness().declare_subscriber(
                    keys.alive_all(run_name), inbox.callback("alive"), history=True
                ),
            ]
            # The summary queryable takes no payload: a query with a large one is finished unanswered.
            queries: ByteQueue[zenoh.Query] = ByteQueue(
                64, 64 * (bounds["query"] + ITEM_OVERHEAD), limits=bounds, drop="newest"
            )
            queryable = session.declare_queryable(keys.summary(run_name), query_callback(queries))
            # Previews (off unless actor.preview_hz > 0) only matter to the dashboard: the newest few are
            # kept, so they never compete with episodes for the inbox.
            previews: ByteQueue[Inbound] = ByteQueue(
                PREVIEWS, PREVIEWS * (codec.MAX_PREVIEW_BYTES + ITEM_OVERHEAD), limits=bounds, drop="oldest"
            )
            preview_sub = (
                session.declare_subscriber(
                    keys.preview_all(run_name),
                    queue_samples(previews, "preview", preview_item),
                )
                if dashboard is not None
                else None
            )
            publisher = bus.json_publisher(session, keys.summary(run_name))
            presence = runtime.announce()
            log.info(
                "monitor %s on run %r, connected to %s, summary on %s every %.2g s",
                my_id,
                run_name,
                ", ".join(cfg.net.connect),
                keys.summary(run_name),
                period,
            )
            payload = b""
            episodes = 0
            next_pub = next_print = time.monotonic()
            while True:
                stopping = stop.is_set()
                timeout = min(0.1, max(0.0, next_pub - time.monotonic()))
                item: Inbound | None = inbox.queue.get(timeout=timeout)
                for got in [item, *inbox.queue.drain(999)] if item is not None else []:
                    core.handle(got)
                mono = time.monotonic()
                if mono >= next_pub or stopping:
                    # Previews and queries beyond their few places are dropped by design; their
                    # oversized payloads count with the inbox's.
                    reasons = inbox.queue.drops()
                    reasons[OVERSIZE] += previews.drops()[OVERSIZE] + queries.drops()[OVERSIZE]
                    core.dropped, core.drop_reasons = sum(reasons.values()), reasons
                    summary = core.summary()
                    payload = codec.encode_summary(summary)
                    publisher.put(payload)
                    core.write(summary)
                    if dashboard is not None:
                        dashboard.publish_summary(payload, summary)
                    if board is not None:
                        board.log(summary)
                    episodes = summary["train"]["episodes"] + summary["eval"]["episodes"]
                    next_pub = max(next_pub + period, mono)
                    if print_period > 0 and (mono >= next_print or stopping):
                        print(run_metrics.format_line(summary), flush=True)
                        next_print = max(next_print + print_period, mono)
                presence.beat(episodes=episodes)  # every net.heartbeat_period_s, whatever monitor.period_s is
                for query in queries.drain() if payload else []:
                    with query:
                        query.reply(keys.summary(run_name), payload, encoding=bus.JSON)
                for preview in previews.drain():
                    core.handle(preview)
                if stopping:
                    break
            for entity in [*subscribers, queryable, *([preview_sub] if preview_sub is not None else [])]:
                entity.undeclare()
            presence.close()
    finally:
        if dashboard is not None:
            dashboard.close()
        if board is not None:
            board.close()
        core.close()
    log.info("monitor stopped")
    return 0
