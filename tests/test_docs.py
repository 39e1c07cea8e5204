"""The performance figures of the docs are the committed JSONs' (docs/perf/report.py renders them), and
docs/reliability.md is its template and the chaos soak's JSONs' (docs/reliability/report.py)."""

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


def test_the_reliability_doc_is_rendered_from_the_committed_soaks() -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "reliability_report", REPO / "docs" / "reliability" / "report.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    stale = [p.relative_to(REPO) for p, text in module.rendered().items() if p.read_text() != text]
    assert not stale, (
        f"{stale} differ from docs/reliability/: run .venv/bin/python docs/reliability/report.py"
    )
    assert module.load(), "no chaos soak recorded in docs/reliability/"
