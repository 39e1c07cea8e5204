"""``ncpdoom router``: a Zenoh router for local runs, as a Python session in router mode.

There is no zenohd on PyPI; a Python session opened in mode "router" routes pub/sub, queries and
liveliness between client sessions. It listens on ``tcp/127.0.0.1:7447`` unless ``--listen`` says
otherwise, connects to other routers only when ``--connect`` is given explicitly (``net.connect``'s
default points at this very router), logs sessions and processes as they come and go, and runs until
SIGTERM or SIGINT. For deployments across machines the ``eclipse/zenoh`` docker image is the real router.
"""

from __future__ import annotations

import argparse
import logging
import sys

import zenoh

from common import keys
from common.config import Config
from services import bus

log = logging.getLogger("ncpdoom.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    bus.add_net_flags(parser)


def run(args: argparse.Namespace, cfg: Config) -> int:
    listen = list(cfg.net.listen) or [bus.DEFAULT_ROUTER_ENDPOINT]
    connect = list(getattr(args, "connect", None) or [])
    conf = bus.zenoh_config("router", connect, listen, connect_timeout_s=None)
    stop = bus.stop_event()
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
            "router %s listening on %s%s",
            session.zid(),
            ", ".join(listen),
            f", connected to {', '.join(connect)}" if connect else "",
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
    sys.exit(bus.service_main("router", add_arguments, run))
