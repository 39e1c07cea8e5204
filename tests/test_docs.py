"""The performance figures of the docs are the committed JSONs' (docs/perf/report.py renders them)."""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "docs" / "perf"))

import report  # type: ignore[import-not-found]  # noqa: E402


def test_performance_docs_are_rendered_from_the_committed_json() -> None:
    stale = [p.relative_to(REPO) for p, text in report.rendered().items() if p.read_text() != text]
    assert not stale, (
        f"{stale} differ from what docs/perf/*.json give: run .venv/bin/python docs/perf/report.py"
    )


def test_a_figure_cannot_be_missing() -> None:
    """A template naming a field no JSON has fails, instead of printing nothing."""
    import jinja2
    import pytest

    env = report.environment()
    with pytest.raises(jinja2.UndefinedError):
        env.from_string("{{ perf.learner.no_such_field }}").render(perf=report.load())
