"""The command line as a newcomer reads it: every --help complete, with an example and no markup."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys

import pytest

from services.cli import SERVICES, build_parser

NAMES = ["models", "serial", "config", *SERVICES]


def help_of(name: str) -> str:
    parser, _ = build_parser(name)
    sub = next(
        a for a in parser._actions if isinstance(a, argparse._SubParsersAction) and a.dest == "command"
    )
    return sub.choices[name].format_help()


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
