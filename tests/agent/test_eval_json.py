"""The eval JSON's declaration (common/agent/eval_json.py) and its published JSON Schema
(docs/eval.schema.json): the file is the declaration's, it is a valid draft 2020-12 schema, the committed
evaluations of the current format pass it, and a broken document is refused by both. A real `ncpdoom eval`
output is validated against it in tests/experiments/test_experiments.py."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from common.agent import eval_json
from common.agent.eval_json import check_eval_json

REPO = Path(__file__).resolve().parents[2]
SCHEMA = REPO / "docs" / "eval.schema.json"
# a committed `ncpdoom eval --json` of the current format (its noise, scenario and kills included)
COMMITTED = REPO / "docs" / "results" / "scenarios" / "take_cover" / "ncp-12min" / "final-eval.json"


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft202012Validator:
    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    return jsonschema.Draft202012Validator(schema)


def test_the_published_schema_is_the_declarations() -> None:
    assert SCHEMA.read_text() == eval_json.schema_text(), (
        "docs/eval.schema.json drifted: run `python -m common.agent.eval_json --write`"
    )
    assert eval_json.main(["--check"]) == 0


def test_a_committed_eval_passes_and_broken_ones_are_refused(
    validator: jsonschema.Draft202012Validator,
) -> None:
    doc: dict[str, Any] = json.loads(COMMITTED.read_text())
    assert "scenario" in doc and "noise" in doc  # the current format
    validator.validate(doc)
    check_eval_json(doc)
    broken = [
        {**doc, "overall": {**doc["overall"], "mean_score": "64.8"}},  # a string is not a number
        {**doc, "overall": {**doc["overall"], "episodes": 0}},  # no episodes
        {**doc, "spread": {**doc["spread"], "mean_score": -1.0}},
        {**doc, "episodes": [{**doc["episodes"][0], "success": 1}]},  # an int is not a bool
        {k: v for k, v in doc.items() if k != "tests"},
    ]
    for bad in broken:
        assert not validator.is_valid(bad)
        with pytest.raises(ValueError, match=r"^eval\."):
            check_eval_json(bad)


def test_every_committed_eval_of_the_current_format_passes(
    validator: jsonschema.Draft202012Validator,
) -> None:
    listed = subprocess.run(
        ["git", "grep", "-l", '"episodes_per_test"', "--", "docs/results"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    current = [json.loads((REPO / p).read_text()) for p in listed]
    current = [d for d in current if "noise" in d]  # the older ones name no noise frame
    assert len(current) > 100
    for doc in current:
        validator.validate(doc)
        assert all(s is None or s >= 0 for s in doc["spread"].values())
