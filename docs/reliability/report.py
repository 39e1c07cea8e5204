"""Render docs/reliability.md from docs/reliability/reliability.md.j2 and the chaos soak's JSONs here.

    .venv/bin/python docs/reliability/report.py           # write it
    .venv/bin/python docs/reliability/report.py --check   # exit 1 if it is not what the JSONs give

Every figure of the soak's section comes from a ``chaos-*.json`` here (``ncpdoom bench chaos --json``),
in the order of their minutes. Jinja2, undefined names are errors, as docs/perf/report.py;
tests/test_docs.py runs the check.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import jinja2

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
RELIABILITY = ROOT / "docs" / "reliability.md"
sys.path.insert(0, str(ROOT / "docs" / "perf"))

from report import num  # type: ignore[import-not-found]  # noqa: E402  # docs/perf/report.py's


def load() -> dict[str, Any]:
    """Every ``chaos-*.json`` here by its name without the suffix, shortest soak first."""
    runs = {p.stem: json.loads(p.read_text()) for p in HERE.glob("chaos-*.json")}
    return dict(sorted(runs.items(), key=lambda kv: (kv[1]["minutes"], kv[0])))


def environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(HERE),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["num"] = num
    return env


def rendered() -> dict[Path, str]:
    return {RELIABILITY: environment().get_template("reliability.md.j2").render(runs=load())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only check that the file is up to date")
    args = parser.parse_args(argv)
    stale = []
    for path, text in rendered().items():
        if path.read_text() != text:
            stale.append(path)
            if not args.check:
                path.write_text(text)
    if args.check and stale:
        print(
            f"{', '.join(str(p.relative_to(ROOT)) for p in stale)} is not what docs/reliability/ gives: "
            "run .venv/bin/python docs/reliability/report.py"
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
