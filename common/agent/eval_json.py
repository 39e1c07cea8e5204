"""The JSON that ``ncpdoom eval --json`` writes, declared once: :class:`EvalJson` validates a document
(:func:`check_eval_json`) and its ``model_json_schema()`` is the published JSON Schema (draft 2020-12),
docs/eval.schema.json.

    python -m common.agent.eval_json            # print the schema
    python -m common.agent.eval_json --write    # rewrite docs/eval.schema.json
    python -m common.agent.eval_json --check    # exit 1 if docs/eval.schema.json is not the declaration's

Every ``std`` and every ``spread`` figure is the sample standard deviation (ddof 1); null where it is
undefined (fewer than two values). Keys beyond the declared ones are allowed (``compare`` adds the run's
name, its training seed and the checkpoint's digest).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

SCHEMA_PATH = Path(__file__).resolve().parents[2] / "docs" / "eval.schema.json"

# Finite numbers only (JSON has no NaN; Python's json module would write one); ints are numbers too.
Num = Annotated[float, Field(allow_inf_nan=False)]
Std = Annotated[
    float | None, Field(ge=0.0, allow_inf_nan=False, description="sample std (ddof 1); null below 2 values")
]
Rate = Annotated[float, Field(ge=0.0, le=1.0)]
Count = Annotated[int, Field(ge=1)]


class _Strict(BaseModel):
    # strict: a string or a bool is not a number; extra keys stay (other tools add their own)
    model_config = ConfigDict(strict=True, extra="allow")


class Summary(_Strict):
    """Means over a set of episodes: one test, or all of them."""

    episodes: Count
    success_rate: Rate
    mean_steps: Num
    mean_tics: Num
    mean_score: Num
    mean_kills: Num | None = None
    mean_health: Annotated[Num | None, Field(description="the player's health at the episode's end")] = None


class TestSummary(Summary):
    """One test: its episodes' means, the seed its environment was given and the spread of its episodes."""

    seed: int | None = None
    std_steps: Std = None
    std_score: Std = None


class Spread(_Strict):
    """The sample std (ddof 1) of each figure over the test means (the paper's error bars)."""

    success_rate: Std = None
    mean_steps: Std = None
    mean_tics: Std = None
    mean_score: Std = None
    mean_kills: Std = None
    mean_health: Std = None


class Noise(_Strict):
    """Where the evaluation's pixel noise went: the frame it was added to."""

    sigma: Num
    width: int
    height: int
    format: str


class Episode(_Strict):
    """One greedy episode; ``test`` is the index of its test."""

    test: int
    success: bool
    steps: int
    tics: int
    score: Num
    kills: int | None = None
    health: Num | None = None


class EvalJson(_Strict):
    """What ``ncpdoom eval --json FILE`` writes: ``tests`` tests of ``episodes_per_test`` greedy episodes."""

    model_config = ConfigDict(
        title="ncpdoom eval",
        json_schema_extra={"$schema": "https://json-schema.org/draft/2020-12/schema"},
    )

    checkpoint: str
    model: str
    noise_sigma: Num
    noise: Noise
    tests: Annotated[list[TestSummary], Field(min_length=1)]
    overall: Summary
    spread: Spread | None = None
    seed: int | None = None
    episodes: list[Episode] | None = None
    scenario: str | None = None
    episodes_per_test: Count | None = None
    frame_skip: Count | None = None
    resolution: str | None = None
    frame_source: str | None = None
    wall_s: Num | None = None
    checkpoint_counters: dict[str, Any] | None = None


def check_eval_json(obj: Any) -> None:
    """Raise ValueError naming the first field of ``obj`` that :class:`EvalJson` refuses."""
    try:
        EvalJson.model_validate(obj)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in ("eval", *err["loc"]))
        raise ValueError(f"{where}: {err['msg']}") from None


def schema_text() -> str:
    """docs/eval.schema.json as the declaration gives it."""
    return json.dumps(EvalJson.model_json_schema(), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m common.agent.eval_json", description=__doc__.split("\n")[0]
    )
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--write", action="store_true", help=f"rewrite {SCHEMA_PATH.name} in docs/")
    group.add_argument("--check", action="store_true", help=f"exit 1 if docs/{SCHEMA_PATH.name} has drifted")
    args = parser.parse_args(argv)
    text = schema_text()
    if args.write:
        SCHEMA_PATH.write_text(text)
    elif args.check:
        if not SCHEMA_PATH.is_file() or SCHEMA_PATH.read_text() != text:
            print(f"docs/{SCHEMA_PATH.name} drifted: run `python -m common.agent.eval_json --write`")
            return 1
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
