"""The flags every command shares, the grammar they follow, and how they become configuration.

* :func:`add_config_flags`: ``--config FILE``, ``--set SECTION.FIELD=VALUE`` (repeatable) and
  ``--scenario NAME`` (only where the scenario acts).
* :func:`add_net_flags`: ``--connect``, ``--listen``, ``--run``, ``--user``, ``--password-file``, the
  Zenoh settings of ``net`` (services/bus.py opens the session from them).
* :func:`add_json_flag` and :func:`write_json`: the one report flag, ``--json FILE`` (``-``: stdout,
  with the command's text moved to stderr by :func:`json_on_stdout`).
* :func:`add_alias`: an old spelling of a flag, hidden from ``--help``, still parsed, with a
  deprecation line.
* :func:`verbosity`: ``-v/--verbose`` and ``-q/--quiet``, accepted before and after the subcommand.
* :class:`HelpFormatter`: every option's default printed from the parser itself.
* :func:`config_from_args`: the parsed flags as the run's :class:`~common.config.Config`, through the
  same ``--set``-style overrides as the command line, so ``ncpdoom config show`` names their source.

The grammar, checked by tests/services/test_grammar.py: a report is ``--json FILE``; a budget is
``--max-minutes``, ``--max-updates`` or ``--max-env-steps``; a target is ``--until-score``.

Argument parsing only: services/cli.py runs the commands, and a service whose own code reads a flag
(the router's ``--listen``, the monitor's ``--run``) adds these to its parser itself.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TextIO

from common.atomic import write_text_atomic
from common.config import Config, load_config
from services.bus import DEFAULT_ROUTER_ENDPOINT

STDOUT = "-"  # ``--json -``: the JSON on standard output
# The budgets and the target, each with one metavar wherever it is taken.
BUDGETS = {"--max-minutes": "MINUTES", "--max-updates": "N", "--max-env-steps": "N", "--until-score": "SCORE"}


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions and epilogs as written; after each option's help, its default from the parser
    (none shown for an unset one, a switch, or a help that places ``%(default)s`` itself)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help
        default = action.default
        if (
            text is None
            or text == argparse.SUPPRESS
            or "%(default)" in text
            or not action.option_strings
            or default is None
            or default is False
            or default is argparse.SUPPRESS
            or (isinstance(default, list) and not default)
        ):
            return text
        return f"{text} (default: %(default)s)"


def verbosity(top: bool) -> argparse.ArgumentParser:
    """A parent parser with ``-v/--verbose`` and ``-q/--quiet``. Under a subcommand (``top`` False)
    their defaults are SUPPRESS, so ``ncpdoom -v COMMAND`` is not undone by the subcommand's unset ``-v``."""
    parent = argparse.ArgumentParser(add_help=False)
    default = False if top else argparse.SUPPRESS
    parent.add_argument("-v", "--verbose", action="store_true", default=default, help="debug logging")
    parent.add_argument(
        "-q", "--quiet", action="store_true", default=default, help="log warnings and errors only"
    )
    return parent


class _Deprecated(argparse.Action):
    """An old spelling of an option: stores as the new one does, and says once that it is old."""

    def __init__(self, option_strings: Sequence[str], dest: str, new: str, **kwargs: Any) -> None:
        self.new = new
        super().__init__(option_strings, dest, **kwargs)

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        deprecated(option_string or self.option_strings[0], self.new)
        setattr(namespace, self.dest, values)


def deprecated(old: str, new: str) -> None:
    """One line on stderr and a DeprecationWarning: ``old`` still works, ``new`` is its name now."""
    text = f"{old} is deprecated and will go in a later release; use {new}"
    print(f"ncpdoom: warning: {text}", file=sys.stderr)
    warnings.warn(text, DeprecationWarning, stacklevel=3)


def name_budgets(parser: argparse.ArgumentParser) -> None:
    """Give the budgets and the target a parser takes their one metavar (:data:`BUDGETS`)."""
    for flag, metavar in BUDGETS.items():
        if flag in parser._option_string_actions:
            parser._option_string_actions[flag].metavar = metavar


def add_alias(parser: argparse.ArgumentParser, old: str, new: str) -> None:
    """``old`` as a hidden spelling of the option ``new``: the same destination, type and choices."""
    target = parser._option_string_actions[new]
    same: dict[str, Any] = {"type": target.type, "choices": target.choices, "metavar": target.metavar}
    parser.add_argument(
        old,
        action=_Deprecated,
        new=new,
        dest=target.dest,
        default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
        **{k: v for k, v in same.items() if v is not None},
    )


_SWITCH = object()  # the const of ``--json`` given with no FILE (watch's old switch)


class _JsonFile(argparse.Action):
    """``--json FILE``; with ``switch``, ``--json`` alone is the old switch: stdout, said to be old."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        if values is _SWITCH:
            deprecated("--json without a FILE", "--json -")
            values = STDOUT
        setattr(namespace, self.dest, values)


def add_json_flag(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    what: str,
    *,
    old: Sequence[str] = (),
    switch: bool = False,
) -> None:
    """``--json FILE``: write ``what`` as JSON to FILE, ``-`` for stdout. ``old``: former spellings
    (hidden aliases); ``switch``: ``--json`` with no FILE still means stdout (deprecated)."""
    extra: dict[str, Any] = {"nargs": "?", "const": _SWITCH} if switch else {}
    parser.add_argument(
        "--json",
        metavar="FILE",
        default=None,
        action=_JsonFile,
        help=f"write {what} to FILE as JSON ('-': stdout, the text then on stderr)",
        **extra,
    )
    for spelling in old:
        parser.add_argument(
            spelling,
            action=_Deprecated,
            new="--json",
            dest="json",
            metavar="FILE",
            default=argparse.SUPPRESS,
            help=argparse.SUPPRESS,
        )


_stdout: list[TextIO] = []  # the real stdout while json_on_stdout() has moved the text to stderr


@contextlib.contextmanager
def json_on_stdout(path: str | None) -> Iterator[None]:
    """With ``--json -``, stdout holds the JSON alone: what the command prints goes to stderr, and
    :func:`write_json` writes to the stdout there was."""
    if path != STDOUT:
        yield
        return
    _stdout.append(sys.stdout)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        _stdout.pop()


def json_text(obj: Any, indent: int | None = 2) -> str:
    separators = (",", ":") if indent is None else None
    return json.dumps(obj, indent=indent, separators=separators, default=float) + "\n"


def write_json(path: str | Path, obj: Any, *, indent: int | None = 2, append: bool = False) -> None:
    """``obj`` as JSON to ``path`` (written whole, atomically; ``append``: one more line), or to
    stdout for ``-``."""
    text = json_text(obj, indent)
    if str(path) == STDOUT:
        out = _stdout[-1] if _stdout else sys.stdout
        out.write(text)
        out.flush()
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if append:
        with open(path, "a", encoding="utf-8") as f:
            f.write(text)
    else:
        write_text_atomic(path, text)


def add_config_flags(parser: argparse.ArgumentParser, scenario: bool = True) -> None:
    """Flags every subcommand shares: a config file and dotted overrides; ``--scenario`` where the
    scenario acts."""
    parser.add_argument("--config", metavar="FILE", help="TOML or JSON config file")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override one config field (repeatable), e.g. --set learn.lr=3e-4",
    )
    if not scenario:
        return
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


def add_net_flags(parser: argparse.ArgumentParser, endpoints: bool = True) -> None:
    """``--connect`` (repeatable), ``--listen`` (repeatable), ``--run``, the login; adding them twice is
    a no-op. ``endpoints`` False: no ``--connect``/``--listen`` (a command that sets them itself)."""
    if "--run" in parser._option_string_actions:
        return
    g = parser.add_argument_group("zenoh")
    if endpoints:
        g.add_argument(
            "--connect",
            action="append",
            default=None,
            metavar="ENDPOINT",
            help=f"router endpoint to connect to (repeatable; unset: net.connect, {DEFAULT_ROUTER_ENDPOINT})",
        )
        g.add_argument(
            "--listen", action="append", default=None, metavar="ENDPOINT", help="endpoint to listen on"
        )
    g.add_argument("--run", default=None, metavar="NAME", help="run name, the key prefix (unset: net.run)")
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
