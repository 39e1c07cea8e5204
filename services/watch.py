"""``ncpdoom watch``: follow a run's summary from any host, one line per summary, until Ctrl-C.

Connects to the router as a client (``--connect tcp/ROUTER_HOST:7447``, or ``net.connect``),
subscribes to ``ncpdoom/<run>/visualization/summary``, then asks for the latest one (the monitor's
queryable and, behind the compose router, its storage answer) so the first line comes at once, and
prints each newer summary with :func:`common.metrics.run_metrics.format_line` (``--json FILE``: the
summary itself too, one JSON object per line, in FILE; ``--json -``: on stdout instead of the lines).
A summary that its model (:class:`common.wire.schema.Summary`) refuses is counted and skipped.
It needs neither torch nor ViZDoom.

``--timeout`` bounds the whole wait at start: the router (``net.connect_timeout_s`` is capped by it,
even a negative one), the latest summary and, with ``--once``, a first publication. Exit statuses: 0
once a summary was printed, 1 when none came, 3 when no router answered in time (5, 6: the login),
143 or 130 when SIGTERM or Ctrl-C stopped it before any summary (a stop is seen within about a second,
whatever it waits for; after a summary, Ctrl-C is the normal end: 0).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from common.config import Config
from common.metrics import run_metrics
from common.wire import admission, codec, keys, limits
from common.wire.inbox import ByteQueue
from common.wire.schema import Summary
from services import bus, flags, procs
from services.runtime import queue_samples, raw_payload

log = logging.getLogger("ncpdoom.watch")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    flags.add_json_flag(parser, "each summary (one JSON object a line)", switch=True)
    parser.add_argument("--once", action="store_true", help="print the latest summary and exit (1 if none)")
    parser.add_argument("--count", type=int, default=None, metavar="N", help="exit after N summaries")
    parser.add_argument(
        "--timeout",
        type=float,
        default=3.0,
        help="seconds to wait at start in all: the router, then the latest summary "
        "(with --once, a first one too); no router in time: exit 3. SIGTERM or Ctrl-C ends any wait at "
        "once (exit 143 or 130 before a summary)",
    )


@dataclass(frozen=True)
class Received:
    """A well-formed summary: the checked model, and the JSON as it came (``--json`` writes that, fields
    of a newer monitor included)."""

    summary: Summary
    raw: dict[str, Any]


class Printer:
    """Prints summaries newer than the last one printed (a query and the subscription may overlap)."""

    def __init__(self, json_out: str | None) -> None:
        self.json_out = json_out  # --json FILE, "-" for stdout; None: the text lines only
        self.last_time = -float("inf")
        self.printed = 0
        self.rejects = admission.RejectCounter(log)

    def decode(self, payload: bytes) -> Received | None:
        """The summary checked by its model (:class:`common.wire.schema.Summary`); None (counted) if not."""
        try:
            return Received(codec.decode_summary_model(payload), codec.decode_summary(payload))
        except codec.WireError as exc:
            self.rejects.reject("summary", exc)
            return None

    def show(self, got: Received) -> bool:
        if got.summary.time <= self.last_time:
            return False
        self.last_time = got.summary.time
        if self.json_out is not None:  # FILE starts afresh with this watch's first summary
            flags.write_json(self.json_out, got.raw, indent=None, append=self.printed > 0)
        if self.json_out != flags.STDOUT:
            print(run_metrics.format_line(got.summary), flush=True)
        self.printed += 1
        return True


def next_summary(
    inbox: ByteQueue[bytes], printer: Printer, stop: threading.Event, deadline: float
) -> Received | None:
    """The next well-formed summary received before ``deadline`` (None: none came, or stopping)."""
    while not stop.is_set() and time.monotonic() < deadline:
        payload = inbox.get(0.05)
        if payload is not None and (got := printer.decode(payload)) is not None:
            return got
    return None


def run(args: argparse.Namespace, cfg: Config) -> int:
    stop = procs.stop_event()
    key = keys.summary(cfg.net.run)
    printer = Printer(args.json)
    if not args.timeout > 0:
        print(f"watch: --timeout must be > 0, got {args.timeout:g}", file=sys.stderr)
        return 2
    deadline = time.monotonic() + args.timeout  # the whole wait at start, the router's included
    try:
        session = bus.open_session(
            cfg.net,
            max_message_bytes=limits.session_max_message_bytes(cfg),
            stop=stop,
            timeout_s=args.timeout,
            timeout_name="watch --timeout",
        )
    except bus.Stopped as exc:
        print(f"watch: {exc}", file=sys.stderr)
        return procs.stopped_exit_code(stop)
    except bus.BusError as exc:
        print(f"watch: {exc}", file=sys.stderr)
        return exc.exit_code
    with session:
        # Subscribe first: nothing published between the query and the subscription is missed.
        # Summaries wait in a queue bounded in messages and bytes; one over the JSON limit is dropped.
        inbox: ByteQueue[bytes] = ByteQueue(
            256, 16 * codec.MAX_JSON_BYTES, default_limit=codec.MAX_JSON_BYTES
        )
        sub = session.declare_subscriber(key, queue_samples(inbox, "summary", raw_payload))
        latest = None
        # what is left of --timeout (a moment at least: the router answers for its storage at once)
        for reply in bus.ask(session.get, key, max(0.05, deadline - time.monotonic()), stop):
            got = printer.decode(reply.ok.payload.to_bytes()) if reply.ok is not None else None
            if got is not None and (latest is None or got.summary.time > latest.summary.time):
                latest = got  # the monitor and the router's storage may both answer
        if latest is not None:
            printer.show(latest)
        if args.once:
            if latest is None:  # nobody answered the query: take the first publication, if one comes
                got = next_summary(inbox, printer, stop, deadline)
                if got is not None:
                    printer.show(got)
        else:
            if latest is None and not stop.is_set():
                print(f"waiting for {key} (router {', '.join(cfg.net.connect)})", file=sys.stderr)
            while not stop.is_set() and (args.count is None or printer.printed < args.count):
                if (got := next_summary(inbox, printer, stop, time.monotonic() + 1.0)) is not None:
                    printer.show(got)
        sub.undeclare()
    if printer.printed == 0 and stop.is_set():
        print(f"watch: stopped by {bus.stop_name(stop)} before a summary came on {key}", file=sys.stderr)
        return procs.stopped_exit_code(stop)
    if printer.printed == 0:
        print(f"watch: no summary on {key}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from services.cli import service_main

    sys.exit(service_main("watch", add_arguments, run))
