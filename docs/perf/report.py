"""Render docs/performance.md and the performance figures of the README and docs/deployment.md from the
benchmark JSONs in docs/perf/.

    .venv/bin/python docs/perf/report.py           # write them (also part of `make results`)
    .venv/bin/python docs/perf/report.py --check   # exit 1 if any is not what the JSONs give

Every figure in those places comes from a JSON here through docs/perf/performance.md.j2 and the
templates of blocks in other documents (:data:`BLOCKS`; only the text between the two ``perf`` markers
is rendered there). Jinja2, undefined names are errors: a number
cannot drift from its file, and tests/test_docs.py runs the check.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

import jinja2

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
PERFORMANCE = ROOT / "docs" / "performance.md"
# Documents with one rendered block each, between the markers, and the template of the block.
BLOCKS = {ROOT / "README.md": "readme.md.j2", ROOT / "docs" / "deployment.md": "deployment.md.j2"}
BEGIN = "<!-- perf: begin (rendered by docs/perf/report.py from docs/perf/*.json: edit the template) -->"
END = "<!-- perf: end -->"


# JSONs from elsewhere that the rendered text quotes, under the names the templates use.
OTHER_SOURCES = {"random-policy": ROOT / "docs" / "results" / "scenarios" / "random-policy.json"}


def load() -> dict[str, Any]:
    """Every JSON under docs/perf/ by its path without the suffix (``learner``, ``tune/default``), and
    :data:`OTHER_SOURCES`."""
    data: dict[str, Any] = {}
    for path in sorted(HERE.rglob("*.json")):
        data[path.relative_to(HERE).with_suffix("").as_posix()] = json.loads(path.read_text())
    for name, path in OTHER_SOURCES.items():
        data[name] = json.loads(path.read_text())
    return data


def num(x: Any, digits: int = 1) -> str:
    """A figure as the docs print it: thousands separated, ``digits`` decimals, '-' for none."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, int) and not isinstance(x, bool):
        return f"{x:,}"
    return f"{x:,.{digits}f}"


def environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(HERE),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["num"] = num
    env.filters["pct"] = lambda x, digits=0: "-" if x is None else f"{100 * x:.{digits}f}%"
    env.globals.update(median=statistics.median, mean=statistics.fmean, min=min, max=max, len=len, zip=zip)
    return env


def rendered() -> dict[Path, str]:
    data = load()
    env = environment()
    out = {PERFORMANCE: env.get_template("performance.md.j2").render(perf=data)}
    for path, template in BLOCKS.items():
        block = env.get_template(template).render(perf=data).strip("\n")
        text = path.read_text()
        try:
            head, rest = text.split(BEGIN, 1)
            _, tail = rest.split(END, 1)
        except ValueError:
            raise SystemExit(f"{path}: the markers {BEGIN!r} and {END!r} are missing") from None
        out[path] = f"{head}{BEGIN}\n{block}\n{END}{tail}"
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only check that the files are up to date")
    args = parser.parse_args(argv)
    stale = []
    for path, text in rendered().items():
        if path.read_text() != text:
            stale.append(path)
            if not args.check:
                path.write_text(text)
    if args.check and stale:
        names = ", ".join(str(p.relative_to(ROOT)) for p in stale)
        print(f"not what docs/perf/*.json give: {names}; run .venv/bin/python docs/perf/report.py")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
