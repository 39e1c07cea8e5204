"""Render docs/reliability.md from docs/reliability/reliability.md.j2 and the chaos soak's JSONs here.

    .venv/bin/python docs/reliability/report.py           # write it
    .venv/bin/python docs/reliability/report.py --check   # exit 1 if it is not what the JSONs give

Every figure of the soak's section comes from a ``chaos-*.json`` here (``ncpdoom bench chaos --json``),
in the order of their minutes; the stop latencies from ``waits.json`` (docs/reliability/waits.py).
Jinja2 through docs/render.py, undefined names are errors; tests/test_docs.py runs the check.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
RELIABILITY = ROOT / "docs" / "reliability.md"
sys.path.insert(0, str(ROOT / "docs"))

import render  # noqa: E402  # docs/render.py


def load() -> dict[str, Any]:
    """Every ``chaos-*.json`` here by its name without the suffix, shortest soak first."""
    runs = {p.stem: json.loads(p.read_text()) for p in HERE.glob("chaos-*.json")}
    return dict(sorted(runs.items(), key=lambda kv: (kv[1]["minutes"], kv[0])))


def rendered() -> dict[Path, str]:
    waits = json.loads((HERE / "waits.json").read_text())  # docs/reliability/waits.py
    template = render.environment(HERE).get_template("reliability.md.j2")
    return {RELIABILITY: template.render(runs=load(), waits=waits)}


def main(argv: list[str] | None = None) -> int:
    return render.main(
        rendered,
        __doc__.split("\n\n")[0],
        lambda names: (
            f"{names} is not what docs/reliability/ gives: run .venv/bin/python docs/reliability/report.py"
        ),
        argv,
    )


if __name__ == "__main__":
    sys.exit(main())
