"""Render docs/performance.md and the performance figures of the README and docs/deployment.md from the
benchmark JSONs in docs/perf/, and the random policy's table in docs/results/scenarios/README.md from
docs/results/scenarios/random-policy.json (:data:`OTHER_SOURCES`).

    .venv/bin/python docs/perf/report.py           # write them (also part of `make results`)
    .venv/bin/python docs/perf/report.py --check   # exit 1 if any is not what the JSONs give

Every figure in those places comes from a JSON here through docs/perf/performance.md.j2 and the
templates of blocks in other documents (:data:`BLOCKS`; only the text between the two ``perf`` markers
is rendered there). Jinja2, undefined names are errors: a number
cannot drift from its file, and tests/test_docs.py runs the check.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path
from typing import Any

import jinja2

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT / "docs"))

import render  # noqa: E402  # docs/render.py

PERFORMANCE = ROOT / "docs" / "performance.md"
# Documents with one rendered block each, between the markers, and the template of the block.
BLOCKS = {
    ROOT / "README.md": "readme.md.j2",
    ROOT / "docs" / "deployment.md": "deployment.md.j2",
    ROOT / "docs" / "results" / "scenarios" / "README.md": "random-policy.md.j2",
}
BEGIN = "<!-- perf: begin (rendered by docs/perf/report.py from docs/perf/*.json: edit the template) -->"
END = "<!-- perf: end -->"


# JSONs from elsewhere that the rendered text quotes, under the names the templates use.
OTHER_SOURCES = {
    "random-policy": ROOT / "docs" / "results" / "scenarios" / "random-policy.json",
    "random-300": ROOT / "docs" / "results" / "scenarios" / "my_way_home" / "random-300.json",
}


def load() -> dict[str, Any]:
    """Every JSON under docs/perf/ by its path without the suffix (``learner``, ``tune/default``), and
    :data:`OTHER_SOURCES`."""
    data: dict[str, Any] = {}
    for path in sorted(HERE.rglob("*.json")):
        data[path.relative_to(HERE).with_suffix("").as_posix()] = json.loads(path.read_text())
    for name, path in OTHER_SOURCES.items():
        data[name] = json.loads(path.read_text())
    return data


def environment() -> jinja2.Environment:
    env = render.environment(HERE)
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
    return render.main(
        rendered,
        __doc__.split("\n\n")[0],
        lambda names: f"not what docs/perf/*.json give: {names}; run .venv/bin/python docs/perf/report.py",
        argv,
    )


if __name__ == "__main__":
    sys.exit(main())
