"""What docs/perf/report.py and docs/reliability/report.py share: the number format, the Jinja2
environment (undefined names are errors, so a figure cannot go missing) and the write-or-check command.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jinja2

ROOT = Path(__file__).resolve().parents[1]


def num(x: Any, digits: int = 1) -> str:
    """A figure as the docs print it: thousands separated, ``digits`` decimals, '-' for none."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, int) and not isinstance(x, bool):
        return f"{x:,}"
    return f"{x:,.{digits}f}"


def environment(templates: Path) -> jinja2.Environment:
    """Templates from ``templates``; strict about undefined names, with the ``num`` filter."""
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(templates),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["num"] = num
    return env


def main(
    rendered: Callable[[], dict[Path, str]],
    description: str,
    stale_line: Callable[[str], str],
    argv: list[str] | None,
) -> int:
    """Write every file of ``rendered()`` that differs; with ``--check`` write nothing, print
    ``stale_line(names)`` and return 1 if any differs."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--check", action="store_true", help="only check that the files are up to date")
    args = parser.parse_args(argv)
    stale = []
    for path, text in rendered().items():
        if path.read_text() != text:
            stale.append(path)
            if not args.check:
                path.write_text(text)
    if args.check and stale:
        print(stale_line(", ".join(str(p.relative_to(ROOT)) for p in stale)))
        return 1
    return 0
