"""``ncpdoom health``: exit 0 when a process is alive, as the router sees it: its liveliness token is
there and its main loop beats; else 1.

Every service declares the liveliness token ``ncpdoom/<run>/alive/<role>/<id>`` once its session is
open (:class:`services.bus.Presence`), and Zenoh withdraws it the moment that session dies. A token alone
says only that the session is up: Zenoh's own threads keep it while the main loop hangs. So this command
opens a client session to the run's router (``net.connect``), listens to the run's heartbeats (each
process's main loop sends one every ``net.heartbeat_period_s``), asks the router for the matching tokens,
and exits 0 once a process holding its token has sent a heartbeat, which a healthy one does within a
heartbeat period. A token with no heartbeat for ``--max-age`` seconds (default ``monitor.stale_after_s``,
the age at which the monitor shows a process as hung) is a hung main loop: exit 1, as when no token is
there (or no router answers, or its login cannot be used: a password file that cannot be read or a
password the router refuses), each said in one ``unhealthy: ...`` line. A healthcheck therefore fails
when the process, its main loop, its session, its link to the router or the router itself is down; it
takes up to ``--timeout`` (the router and its answer together: ``net.connect_timeout_s`` is capped by
it, even a negative one) plus ``--max-age`` seconds to say so. SIGTERM or Ctrl-C ends any of its waits
within about a second: one ``health: stopped ...`` line, exit 143 or 130 (never 0).

``--id`` names the process, exactly or as a glob (``actor-*``); ``--this-host`` keeps only the ids that
:func:`services.bus.process_id` gives on this host (``[PREFIX-]HOST-PID``), which is how a container
checks its own actor or monitor without knowing its pid. Container healthchecks run it as
``python -m services.health`` (the same flags; it skips the ``ncpdoom`` command's imports of every
service, torch included).
"""

from __future__ import annotations

import argparse
import fnmatch
import logging
import re
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from common.config import Config
from common.wire import codec, keys
from services import bus, flags, procs

log = logging.getLogger("ncpdoom.health")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--role", required=True, help="the process's role: actor, learner, monitor, infer (the key chunk)"
    )
    parser.add_argument(
        "--id", default=None, metavar="ID", help="its id, or a glob such as 'actor-*' (unset: any)"
    )
    parser.add_argument(
        "--this-host",
        action="store_true",
        help="only ids made on this host by the default id scheme ([PREFIX-]HOST-PID)",
    )
    parser.add_argument(
        "--timeout", type=float, default=5.0, help="seconds to reach the router and to wait for its answer"
    )
    parser.add_argument(
        "--max-age",
        type=float,
        default=None,
        metavar="S",
        help="seconds without a heartbeat after which a process holding its token is hung "
        "(unset: monitor.stale_after_s)",
    )
    flags.add_json_flag(parser, "the verdict, what it found and the line it prints")
    # the shared -q (services/flags.py: verbosity) says more here: no verdict line either
    parser._option_string_actions["--quiet"].help = "print nothing; the exit status says it"


def this_host_pattern() -> re.Pattern[str]:
    """Ids that :func:`services.bus.process_id` makes on this host, whatever the prefix and pid."""
    host = bus.process_id().rsplit("-", 1)[0]
    return re.compile(rf"(?:.+-)?{re.escape(host)}-\d+")


def matches(id: str, pattern: str | None, this_host: re.Pattern[str] | None) -> bool:
    if pattern is not None and not fnmatch.fnmatchcase(id, pattern):
        return False
    return this_host is None or this_host.fullmatch(id) is not None


class Beats:
    """The ids of one role heard beating since this was made (a subscriber callback on a zenoh thread).
    A malformed heartbeat, or one published under another process's key, is ignored."""

    def __init__(self, role: str) -> None:
        self.role = role
        self._lock = threading.Lock()
        self.heard = threading.Event()  # set at each heartbeat of the role
        self._ids: set[str] = set()

    def __call__(self, sample: Any) -> None:
        try:
            beat = codec.decode_heartbeat(sample.payload.to_bytes())
            if (beat.role, beat.id) != keys.parse_heartbeat(str(sample.key_expr)) or beat.role != self.role:
                return
        except (codec.WireError, ValueError):
            return
        with self._lock:
            self._ids.add(beat.id)
        self.heard.set()

    def ids(self) -> set[str]:
        with self._lock:
            return set(self._ids)


def _tokens(
    session: Any,
    run: str,
    role: str,
    timeout_s: float,
    exact_id: str | None,
    stop: threading.Event | None = None,
) -> list[str]:
    """The ids of ``role`` whose liveliness token the router holds now."""
    selector = keys.alive(run, role, exact_id) if exact_id is not None else keys.alive_all(run)
    found = []
    for reply in bus.ask(session.liveliness().get, selector, timeout_s, stop):
        if reply.ok is None:
            continue
        try:
            got_role, got_id = keys.parse_alive(str(reply.ok.key_expr))
        except ValueError:
            continue
        if got_role == role:
            found.append(got_id)
    return sorted(set(found))


def check(
    cfg: Config,
    role: str,
    timeout_s: float,
    max_age_s: float,
    wanted: Callable[[str], bool],
    exact_id: str | None = None,
    stop: threading.Event | None = None,
) -> tuple[list[str], list[str]]:
    """``(beating, silent)``: the wanted ids of ``role`` holding their token that sent a heartbeat within
    ``max_age_s``, and those that sent none. Returns as soon as one beats (BusError if no router answers).
    ``timeout_s`` bounds the router's connection and its answer together; ``stop`` ends every wait
    (:class:`services.bus.Stopped` while connecting; afterwards the caller looks at ``stop``).
    """
    run = cfg.net.run
    beats = Beats(role)
    deadline = time.monotonic() + timeout_s
    # never waits longer than --timeout for the router, even where net.connect_timeout_s is negative
    with bus.open_session(
        cfg.net, stop=stop, timeout_s=timeout_s, timeout_name="health --timeout"
    ) as session:
        # Listening first: a beat sent while the tokens are asked for is not missed.
        heard_on = keys.heartbeat(run, role, exact_id) if exact_id is not None else keys.heartbeat_all(run)
        sub = session.declare_subscriber(heard_on, beats)
        since = time.monotonic()
        left_s = max(0.05, deadline - since)  # what is left of --timeout, a moment at least
        tokens = {i for i in _tokens(session, run, role, left_s, exact_id, stop) if wanted(i)}
        beating: set[str] = set()
        while tokens and not (stop is not None and stop.is_set()):
            beating = beats.ids() & tokens
            left = since + max_age_s - time.monotonic()
            if beating or left <= 0:
                break
            beats.heard.wait(min(left, 0.2))  # short: a stop is looked at between waits
            beats.heard.clear()  # after the wait: a beat that comes later is in beats.ids() when looked at
        sub.undeclare()
    return sorted(beating), sorted(tokens - beating)


def run(args: argparse.Namespace, cfg: Config) -> int:
    try:
        role = keys.check_name("role", args.role)
        exact = args.id if args.id is not None and not any(c in args.id for c in "*?[") else None
        if exact is not None:
            keys.check_name("id", exact)
    except ValueError as exc:
        print(f"health: {exc}", file=sys.stderr)
        return 2
    max_age = cfg.monitor.stale_after_s if args.max_age is None else args.max_age
    if not max_age > 0:
        print(f"health: --max-age must be > 0, got {max_age}", file=sys.stderr)
        return 2
    host = this_host_pattern() if args.this_host else None
    where = ", ".join(cfg.net.connect)
    beating: list[str] = []
    silent: list[str] = []
    stop = procs.stop_event()
    try:
        beating, silent = check(
            cfg, role, args.timeout, max_age, lambda i: matches(i, args.id, host), exact, stop
        )
    except bus.Stopped as exc:
        if not args.quiet:
            print(f"health: {exc}", file=sys.stderr)
        return procs.stopped_exit_code(stop)
    except bus.BusError as exc:
        line = f"unhealthy: {exc}"
    else:
        if stop.is_set():  # stopped after connecting: no verdict
            if not args.quiet:
                print(f"health: stopped by {bus.stop_name(stop)} before an answer", file=sys.stderr)
            return procs.stopped_exit_code(stop)
        wanted = f"{role}/{args.id or '*'}" + (f" on host {host.pattern}" if host else "")
        if beating:
            line = f"healthy: {', '.join(f'{role}/{i}' for i in beating)} alive and beating at router {where}"
        elif silent:
            held = ", ".join(f"{role}/{i}" for i in silent)
            line = (
                f"unhealthy: {held} holds its liveliness token at router {where} but sent no heartbeat "
                f"in {max_age:g} s (its main loop is hung)"
            )
        else:
            line = f"unhealthy: router {where} holds no liveliness token for {wanted} in run {cfg.net.run!r}"
    if args.json:
        flags.write_json(
            args.json,
            {
                "healthy": bool(beating),
                "role": role,
                "id": args.id,
                "run": cfg.net.run,
                "router": list(cfg.net.connect),
                "max_age_s": max_age,
                "beating": [f"{role}/{i}" for i in beating],
                "hung": [f"{role}/{i}" for i in silent],
                "message": line,
            },
        )
    if not args.quiet:
        print(line)
    return 0 if beating else 1


if __name__ == "__main__":
    from services.cli import service_main

    sys.exit(service_main("health", add_arguments, run))
