"""Training curves of the scenario runs committed here: the game score of every episode against wall
minutes since the run's first episode, as a rolling mean of the last 100 training and the last 100
evaluation (greedy) episodes, with the scenario's random-policy score and target beside them.

    .venv/bin/python docs/results/scenarios/curves.py docs/results/scenarios/defend_the_center/goal-run

reads RUN/episodes.csv (or .csv.gz), RUN/final-eval.json (for the final figure) and RUN/config.json (the
model's name) and writes RUN/curves.png.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import json
from pathlib import Path

import numpy as np

from common import scenarios
from common.metrics.run_metrics import score_decimals
from services.experiments import plots


def rolling(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` values at each point (fewer at the start)."""
    sums = np.cumsum(np.concatenate([[0.0], values]))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (sums[idx] - sums[lo]) / (idx - lo)


HERE = Path(__file__).resolve().parent


def random_policy(name: str, frame_skip: int) -> tuple[float, str]:
    """The random policy's mean score at the run's frame skip: ``random-policy.json`` holds frame skip 4
    for every scenario, ``NAME/random-300.json`` (where measured) other frame skips."""
    measured = json.loads((HERE / "random-policy.json").read_text())
    if measured["frame_skip"] == frame_skip:
        return measured["scenarios"][name]["mean_score"], ""
    extra = HERE / name / "random-300.json"
    for run in json.loads(extra.read_text())["runs"] if extra.is_file() else []:
        if run["frame_skip"] == frame_skip:
            return run["scenarios"][name]["mean_score"], f" (frame skip {frame_skip})"
    return scenarios.get(name).random_score, f" (frame skip {measured['frame_skip']}, not this run's)"


def score_text(score: float) -> str:
    return f"{score:.{score_decimals(score)}f}"


def draw(run: Path, window: int = 100) -> Path:
    path = run / "episodes.csv"
    text = (
        path.read_text()
        if path.is_file()
        else gzip.decompress((run / "episodes.csv.gz").read_bytes()).decode()
    )
    rows = [r for r in csv.DictReader(io.StringIO(text)) if r["aborted"] != "True"]
    rows.sort(key=lambda r: float(r["time"]))
    start = float(rows[0]["time"])
    name = rows[0]["scenario"]
    scenario = scenarios.get(name)
    fig, ax = plots.plt.subplots(figsize=(8, 4.2))
    for mode, color in (("train", "tab:blue"), ("eval", "tab:orange")):
        picked = [r for r in rows if r["mode"] == mode]
        minutes = np.array([(float(r["time"]) - start) / 60 for r in picked])
        score = np.array([float(r["score"]) for r in picked])
        ax.plot(
            minutes, rolling(score, window), color=color, lw=1.5, label=f"{mode} (last {window} episodes)"
        )
    config = run / "config.json"
    trained = json.loads(config.read_text()) if config.is_file() else {}
    random_score, note = random_policy(name, trained.get("env", {}).get("frame_skip", 4))
    ax.axhline(random_score, color="gray", ls=":", label=f"random policy {score_text(random_score)}{note}")
    ax.axhline(scenario.target, color="k", ls="--", lw=1, label=f"target {scenario.target:g}")
    final = run / "final-eval.json"
    if final.is_file():
        report = json.loads(final.read_text())
        o, n = report["overall"], len(report["tests"])
        end = (float(rows[-1]["time"]) - start) / 60
        ax.plot(
            [end],
            [o["mean_score"]],
            "o",
            color="tab:red",
            label=f"final eval {score_text(o['mean_score'])} ({n}x30)",
        )
    ax.set(xlabel="minutes since the first episode", ylabel="game score")
    model = trained.get("model", {}).get("name", "ncp")
    ax.set_title(f"{name}: {model.upper()} through `ncpdoom up --actors 2`")
    ax.legend(loc="best", fontsize=8)
    return plots.save(fig, run / "curves.png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (episodes.csv or .csv.gz inside)")
    for run in parser.parse_args().runs:
        print(draw(run))


if __name__ == "__main__":
    main()
