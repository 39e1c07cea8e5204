"""The flags every command shares, and how they become configuration.

* :func:`add_config_flags`: ``--config FILE``, ``--set SECTION.FIELD=VALUE`` (repeatable) and
  ``--scenario NAME``.
* :func:`add_net_flags`: ``--connect``, ``--listen``, ``--run``, ``--user``, ``--password-file``, the
  Zenoh settings of ``net`` (services/bus.py opens the session from them).
* :func:`config_from_args`: the parsed flags as the run's :class:`~common.config.Config`, through the
  same ``--set``-style overrides as the command line, so ``ncpdoom config show`` names their source.

Argument parsing only: services/cli.py runs the commands, and a service whose own code reads a flag
(the router's ``--listen``, the monitor's ``--run``) adds these to its parser itself.
"""

from __future__ import annotations

import argparse
import json

from common.config import Config, load_config
from services.bus import DEFAULT_ROUTER_ENDPOINT


def add_config_flags(parser: argparse.ArgumentParser) -> None:
    """Flags every subcommand shares: a config file and dotted overrides."""
    parser.add_argument("--config", metavar="FILE", help="TOML or JSON config file")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override one config field (repeatable), e.g. --set learn.lr=3e-4",
    )
    parser.add_argument(
        "--scenario",
        metavar="NAME",
        default=None,
        help="ViZDoom scenario (`ncpdoom scenarios`), the same as --set env.scenario=NAME",
    )


def scenario_overrides(args: argparse.Namespace) -> list[str]:
    """``--scenario NAME`` as the override it stands for (after the --set ones: it wins over them)."""
    name = getattr(args, "scenario", None)
    return [] if name is None else [f"env.scenario={name}"]


def add_net_flags(parser: argparse.ArgumentParser) -> None:
    """``--connect`` (repeatable), ``--listen`` (repeatable), ``--run``; adding them twice is a no-op."""
    if "--connect" in parser._option_string_actions:
        return
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"router endpoint to connect to (repeatable; default {DEFAULT_ROUTER_ENDPOINT})",
    )
    g.add_argument(
        "--listen", action="append", default=None, metavar="ENDPOINT", help="endpoint to listen on"
    )
    g.add_argument("--run", default=None, metavar="NAME", help="run name, the key prefix (default 'default')")
    g.add_argument("--user", default=None, help="log in to a secured router as this user (net.user)")
    g.add_argument(
        "--password-file", default=None, metavar="FILE", help="the user's password (net.password_file)"
    )


def net_overrides(args: argparse.Namespace) -> list[str]:
    """The net flags as ``net.field=JSON`` overrides for :func:`common.config.load_config`."""
    out = []
    if getattr(args, "connect", None):
        out.append(f"net.connect={json.dumps(list(args.connect))}")
    if getattr(args, "listen", None):
        out.append(f"net.listen={json.dumps(list(args.listen))}")
    if getattr(args, "run", None):
        out.append(f"net.run={json.dumps(args.run)}")
    if getattr(args, "user", None):
        out.append(f"net.user={json.dumps(args.user)}")
    if getattr(args, "password_file", None):
        out.append(f"net.password_file={json.dumps(args.password_file)}")
    return out


def config_from_args(args: argparse.Namespace) -> Config:
    """The configuration a command runs with: ``--config``, then ``--set``, ``--scenario``, the net
    flags and ``--model`` (where the command has one), later ones winning."""
    overrides = [*getattr(args, "overrides", []), *scenario_overrides(args), *net_overrides(args)]
    if getattr(args, "model", None):
        overrides.append(f"model.name={args.model}")
    return load_config(getattr(args, "config", None), overrides)
