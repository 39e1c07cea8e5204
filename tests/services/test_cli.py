"""The command line as a newcomer reads it: every --help complete, with an example and no markup; every
service the same command under ``ncpdoom NAME`` and ``python -m services.NAME``."""

from __future__ import annotations

import argparse
import importlib
import re
import subprocess
import sys

import pytest

from services.cli import SERVICES, build_parser, service_parser

NAMES = ["models", "serial", "config", *SERVICES]


def subcommand(name: str) -> argparse.ArgumentParser:
    parser, _ = build_parser(name)
    sub = next(
        a for a in parser._actions if isinstance(a, argparse._SubParsersAction) and a.dest == "command"
    )
    return sub.choices[name]


def help_of(name: str) -> str:
    return subcommand(name).format_help()


def options(parser: argparse.ArgumentParser) -> dict[str, tuple[object, ...]]:
    """Each option string with what parsing it does (destination, default, choices, repeatable)."""
    return {
        flag: (a.dest, a.default, tuple(a.choices or ()), type(a).__name__)
        for a in parser._actions
        for flag in a.option_strings
    }


@pytest.mark.parametrize("name", list(SERVICES))
def test_a_service_on_its_own_takes_the_flags_of_its_ncpdoom_command(name: str) -> None:
    module = importlib.import_module(SERVICES[name].module)
    alone = service_parser(name, module.add_arguments)
    under = subcommand(name)
    top = {flag: options(alone)[flag] for flag in ("-v", "--verbose", "-q", "--quiet")}
    assert options(alone) == {**options(under), **top}
    assert alone.description == under.description and alone.epilog == under.epilog
    assert alone.prog == f"python -m services.{name}"
    assert {"--config", "--set"} <= set(options(alone))


@pytest.mark.parametrize("name", NAMES)
def test_every_subcommand_help_has_a_whole_description_and_an_example(name: str) -> None:
    text = help_of(name)
    description = text.split("\n\n")[1]
    assert description.rstrip().endswith(".") and len(description) > 40, description
    assert not re.search(r"``|:class:|:func:|:mod:", text), "reST markup in --help"
    example = text.rstrip().splitlines()[-1].strip()
    assert text.rstrip().splitlines()[-2] == "example:" and example.startswith(f"ncpdoom {name}")


def test_the_top_level_help_names_every_benchmark_and_the_version_prints() -> None:
    from services.bench import NAMES as BENCHES

    parser, _ = build_parser(None)
    top = parser.format_help()
    line = " ".join(top[top.index("bench ") :].split())
    assert all(b in line for b in BENCHES), line
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "--version"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and re.fullmatch(r"ncpdoom \d+\.\d+\.\d+\S*\n", out.stdout), out
