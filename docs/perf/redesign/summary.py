"""The redesign's speed check from the JSONs beside this file: the learner update and the actor process
of the redesigned tree against the tree it started from (ac2c139), on one machine, one after another.

- ``learner-vs-start-N.json``: ``ncpdoom bench learner --baseline ac2c139 --models ncp,gru`` (this
  tree's update in process, the start's in a child process, alternating); ``learner-vs-itself-N.json``:
  the same with ``--baseline HEAD``, which shows the bench's own spread between two identical trees.
- ``actor-start-N.json`` / ``actor-redesigned-N.json``: ``ncpdoom bench actor`` run from a worktree of
  ac2c139 and from this tree, alternately; the figure compared is the actor process's env steps/s over
  bare ViZDoom's measured in the same run (``ratio``), which cancels the machine's speed of the moment.

Run: python docs/perf/redesign/summary.py
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

HERE = Path(__file__).resolve().parent


def load(pattern: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(HERE.glob(pattern))]


def main() -> None:
    for name, runs in (
        ("start (ac2c139)", load("learner-vs-start-*.json")),
        ("itself", load("learner-vs-itself-*.json")),
    ):
        for model in ("ncp", "gru"):
            speedups = [r["models"][model]["speedup"] for r in runs]
            print(
                f"bench learner, {model}, against {name}: speed-ups "
                + ", ".join(f"{s:.3f}" for s in speedups)
                + f"; median {statistics.median(speedups):.3f}"
            )
    start, new = load("actor-start-*.json"), load("actor-redesigned-*.json")
    for label, runs in (("start (ac2c139)", start), ("redesigned", new)):
        ratios = [r["ratio"] for r in runs]
        print(
            f"bench actor, {label}: actor/raw "
            + ", ".join(f"{x:.3f}" for x in ratios)
            + f"; median {statistics.median(ratios):.3f}"
        )
    paired = [n["ratio"] / s["ratio"] for s, n in zip(start, new, strict=True)]
    print("bench actor, redesigned / start, run by run: " + ", ".join(f"{x:.3f}" for x in paired))


if __name__ == "__main__":
    main()
