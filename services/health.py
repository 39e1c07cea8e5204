"""``ncpdoom health``: exit 0 when a process's Zenoh session is up, as the router sees it; else 1.

Every service declares the liveliness token ``ncpdoom/<run>/alive/<role>/<id>`` once its session is
open (:class:`services.bus.Presence`), and Zenoh withdraws it the moment that session dies. This
command opens a client session to the run's router (``net.connect``), asks it for the matching tokens
and exits 0 if one is there, 1 if none is (or no router answers, or its login cannot be used: a password
file that cannot be read or a password the router refuses, said in the one ``unhealthy: ...`` line), so a
healthcheck fails when the process, its session, its link to the router or the router itself is down.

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

from common import keys
from common.config import Config
from services import bus

log = logging.getLogger("ncpdoom.health")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--role", required=True, help="the process's role: actor, learner, monitor, infer (the key chunk)"
    )
    parser.add_argument(
        "--id", default=None, metavar="ID", help="its id, or a glob such as 'actor-*' (default: any)"
    )
    parser.add_argument(
        "--this-host",
        action="store_true",
        help="only ids made on this host by the default id scheme ([PREFIX-]HOST-PID)",
    )
    parser.add_argument(
        "--timeout", type=float, default=5.0, help="seconds to reach the router and to wait for its answer"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="print nothing; the exit status says it")


def this_host_pattern() -> re.Pattern[str]:
    """Ids that :func:`services.bus.process_id` makes on this host, whatever the prefix and pid."""
    host = bus.process_id().rsplit("-", 1)[0]
    return re.compile(rf"(?:.+-)?{re.escape(host)}-\d+")


def matches(id: str, pattern: str | None, this_host: re.Pattern[str] | None) -> bool:
    if pattern is not None and not fnmatch.fnmatchcase(id, pattern):
        return False
    return this_host is None or this_host.fullmatch(id) is not None


def alive_ids(cfg: Config, role: str, timeout_s: float, exact_id: str | None = None) -> list[str]:
    """The ids of ``role`` whose liveliness token the router holds now (BusError if none answers)."""
    net = cfg.net.model_copy(update={"connect_timeout_s": timeout_s})
    run = cfg.net.run
    selector = keys.alive(run, role, exact_id) if exact_id is not None else keys.alive_all(run)
    found = []
    with bus.open_session(net) as session:
        for reply in session.liveliness().get(selector, timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                got_role, got_id = keys.parse_alive(str(reply.ok.key_expr))
            except ValueError:
                continue
            if got_role == role:
                found.append(got_id)
    return sorted(set(found))


def run(args: argparse.Namespace, cfg: Config) -> int:
    try:
        role = keys.check_name("role", args.role)
        exact = args.id if args.id is not None and not any(c in args.id for c in "*?[") else None
        if exact is not None:
            keys.check_name("id", exact)
    except ValueError as exc:
        print(f"health: {exc}", file=sys.stderr)
        return 2
    host = this_host_pattern() if args.this_host else None
    where = ", ".join(cfg.net.connect)
    try:
        ids = [i for i in alive_ids(cfg, role, args.timeout, exact) if matches(i, args.id, host)]
    except bus.BusError as exc:
        if not args.quiet:
            print(f"unhealthy: {exc}")
        return 1
    wanted = f"{role}/{args.id or '*'}" + (f" on host {host.pattern}" if host else "")
    if not ids:
        if not args.quiet:
            print(f"unhealthy: router {where} holds no liveliness token for {wanted} in run {cfg.net.run!r}")
        return 1
    if not args.quiet:
        print(f"healthy: {', '.join(f'{role}/{i}' for i in ids)} alive at router {where}")
    return 0


if __name__ == "__main__":
    sys.exit(bus.service_main("health", add_arguments, run))
