"""``ncpdoom router``: a Zenoh router for local runs, as a Python session in router mode.

There is no zenohd on PyPI; a Python session opened in mode "router" routes pub/sub, queries and
liveliness between client sessions. It listens on ``tcp/127.0.0.1:7447`` unless ``--listen`` says
otherwise, connects to other routers only when ``--connect`` is given explicitly (``net.connect``'s
default points at this very router), logs sessions and processes as they come and go, and runs until
SIGTERM or SIGINT. For deployments across machines the ``eclipse/zenoh`` docker image is the real router.

``--secure --credentials DIR`` turns on user/password login (the ``DIR/users`` dictionary) and the access
rules of services/security.py, the same rules deploy/zenoh.json5 gives zenohd.

A ``--listen`` other machines can reach (0.0.0.0, ::, a LAN address, a host name other than localhost)
is refused without ``--secure`` (one line, exit status 2) unless ``--insecure`` accepts an open router;
``tls/HOST:PORT`` endpoints encrypt the traffic with the certificate of ``net.tls`` (docs/deployment.md).

``--zenoh-config FILE`` runs the router from a zenohd config file instead, e.g. deploy/zenoh.json5 with its
listen endpoints, login dictionary and access rules as they are (deploy/compose.local.yml does that where
the ``eclipse/zenoh`` image cannot be had). Plugins are turned off: the REST plugin and the storages exist
only in zenohd, so HTTP on 8000 and the stored metrics are absent; the monitor still answers the summary
as a query.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import zenoh

from common.config import Config, ConfigError
from common.wire import keys, limits
from services import bus, flags, procs, security

log = logging.getLogger("ncpdoom.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--secure",
        action="store_true",
        help="require a user/password login and apply the access rules of services/security.py",
    )
    parser.add_argument(
        "--credentials",
        metavar="DIR",
        default=None,
        help="with --secure: the directory holding the `users` dictionary (name:password lines), as "
        "written by `python -m services.security DIR` or `ncpdoom up --secure` (RUN_DIR/secrets)",
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="listen on an address other machines reach (0.0.0.0, a LAN address, a host name) with no "
        "login and no access rules: anyone who reaches it may publish weights and read everything",
    )
    parser.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="run from this zenohd config file (json5: listen endpoints, login, access rules), plugins off; "
        "replaces --listen, --secure and --credentials",
    )
    flags.add_net_flags(parser)


def config_from_file(path: str) -> zenoh.Config:
    """A router config from a zenohd config file, plugins off; ValueError naming the file if unusable."""
    try:
        conf = zenoh.Config.from_file(path)
    except (zenoh.ZError, OSError) as exc:
        raise ValueError(f"--zenoh-config {path}: {exc}") from None
    mode = json.loads(conf.get_json("mode"))
    if mode != "router":
        raise ValueError(f"--zenoh-config {path}: mode is {mode!r}, not 'router'")
    conf.insert_json5("plugins_loading/enabled", "false")  # the REST plugin and storages: zenohd only
    return conf


def secure_settings(args: argparse.Namespace) -> dict[str, Any]:
    """zenoh_config's keyword arguments for ``--secure`` (none without it); ValueError if unusable."""
    if not getattr(args, "secure", False):
        if getattr(args, "credentials", None):
            raise ValueError("--credentials needs --secure")
        return {}
    if not getattr(args, "credentials", None):
        raise ValueError("--secure needs --credentials DIR (the directory with the `users` dictionary)")
    users = security.users_path(args.credentials)
    if not users.is_file():
        raise ValueError(f"--secure: no user dictionary at {users}")
    return {"users_file": str(users), "access_control": security.access_control()}


def check_exposure(listen: list[str], *, secured: bool, insecure: bool) -> None:
    """ValueError when the router would listen where other machines reach it with no login and no
    access rules, unless ``--insecure`` says so; a warning when it does so anyway, or in clear text."""
    open_to = bus.exposed(listen)
    if not open_to:
        return
    where = ", ".join(open_to)
    if not secured and not insecure:
        raise ValueError(
            f"refusing to listen on {where} without --secure: other machines could publish weights and "
            "read everything; add --secure --credentials DIR, listen on 127.0.0.1, or pass --insecure"
        )
    if not secured:
        log.warning("--insecure: listening on %s with no login and no access rules", where)
    plain = [ep for ep in open_to if not ep.startswith("tls/")]
    if plain:
        log.warning(
            "%s carries its traffic unencrypted: use tls/ endpoints across networks", ", ".join(plain)
        )


def run(args: argparse.Namespace, cfg: Config) -> int:
    listen = list(cfg.net.listen) or [bus.DEFAULT_ROUTER_ENDPOINT]
    connect = list(getattr(args, "connect", None) or [])
    from_file = getattr(args, "zenoh_config", None)
    insecure = bool(getattr(args, "insecure", False))
    try:
        if from_file:
            if getattr(args, "secure", False) or getattr(args, "credentials", None):
                raise ValueError("--zenoh-config takes the login and access rules from its file: no --secure")
            conf = config_from_file(from_file)
            listen = json.loads(conf.get_json("listen/endpoints"))
            users = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
            if users and not Path(users).is_file():
                raise ValueError(f"--zenoh-config {from_file}: no user dictionary at {users}")
            rules = json.loads(conf.get_json("access_control/enabled"))
            check_exposure(listen, secured=bool(users and rules), insecure=insecure)
            detail = f", from {from_file} (plugins off: no REST, no storages)"
            detail += f", login on (users from {users})" if users else ", no login"
            detail += ", access rules on" if rules else ", no access rules"
        else:
            secure = secure_settings(args)
            if secure and insecure:
                raise ValueError("--secure and --insecure contradict each other: give one")
            check_exposure(listen, secured=bool(secure), insecure=insecure)
            login = cfg.net.credentials() if connect else None  # to log in to the routers it connects to
            conf = bus.zenoh_config(
                "router",
                connect,
                listen,
                connect_timeout_s=None,
                credentials=login,
                max_message_bytes=limits.session_max_message_bytes(cfg),
                **secure,
            )
            bus.apply_tls(conf, cfg.net.tls, listen)
            detail = f", login and access rules on (users from {secure['users_file']})" if secure else ""
            if any(ep.startswith("tls/") for ep in listen):
                detail += f", TLS certificate {cfg.net.tls.certificate}"
                detail += ", client certificates required (mtls)" if cfg.net.tls.mtls else ""
    except (ValueError, ConfigError) as exc:
        print(f"router: {exc}", file=sys.stderr)
        return 2
    stop = procs.stop_event()
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        log.error("cannot start the router on %s: %s", listen, exc)
        return 3
    with session:
        transports = session.info.declare_transport_events_listener(zenoh.handlers.FifoChannel(256))
        tokens = session.liveliness().declare_subscriber(
            keys.alive_every_run(), zenoh.handlers.FifoChannel(256), history=True
        )
        log.info(
            "router %s listening on %s%s%s",
            session.zid(),
            ", ".join(listen),
            f", connected to {', '.join(connect)}" if connect else "",
            detail,
        )
        print(f"router listening on {', '.join(listen)}", flush=True)  # a line `up` and people can wait for
        sessions = 0
        while not stop.wait(0.2):
            while (ev := transports.try_recv()) is not None:
                opened = ev.kind == zenoh.SampleKind.PUT
                sessions += 1 if opened else -1
                log.info(
                    "%s %s %s (%d open)",
                    str(ev.transport.whatami).lower(),
                    ev.transport.zid,
                    "connected" if opened else "left",
                    sessions,
                )
            while (sample := tokens.try_recv()) is not None:
                up = sample.kind == zenoh.SampleKind.PUT
                log.info("%s %s", sample.key_expr, "alive" if up else "gone")
        log.info("router stopping")
    return 0


if __name__ == "__main__":
    from services.cli import service_main

    sys.exit(service_main("router", add_arguments, run))
