"""Learning curves in ``ncpdoom compare`` (``--curve-every``): a real short run through ``ncpdoom up``
keeps a snapshot every N updates, each is tested clean and at sigma 50 into curve.json, the report draws
curves-eval.png and tabulates the means; a rerun evaluates nothing again."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.learning.checkpoint import load_checkpoint

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(420)
def test_compare_draws_learning_curves_from_snapshots_and_caches_them(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    argv = ["compare", "--models", "ncp", "--seeds", "1", "--max-updates", "60", "--max-minutes", "2"]
    argv += ["--curve-every", "20", "--curve-episodes", "2", "--out", str(out)]
    argv += ["--first-seed", "7", "--eval-seed", "500"]  # a stage's own training and evaluation seeds
    argv += ["--actors", "1", "--tests", "1", "--episodes", "2", "--set", "env.timeout_tics=100"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "services.cli", *argv]
    first = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=360)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    run = out / "runs" / "ncp-s7"
    state = json.loads((run / "compare-run.json").read_text())
    assert "--set learn.snapshot_every=20" in state["command"]
    assert "--set learn.seed=7" in state["command"] and "--set actor.seed=7" in state["command"]
    snapshots = sorted(p.name for p in (run / "snapshots").iterdir())
    assert snapshots == ["ckpt-20.pt", "ckpt-40.pt", "ckpt-60.pt"]
    assert load_checkpoint(run / "snapshots" / "ckpt-40.pt")["counters"]["updates"] == 40
    curve = json.loads((run / "curve.json").read_text())
    assert curve["protocol"] == {
        "tests": 1,
        "episodes": 2,
        "seed": 500,
        "frame_source": "auto",
        "sigmas": [0.0, 50.0],
    }
    points = curve["points"]
    # the snapshots below the final count, then the final checkpoint standing in for ckpt-60
    assert [p["updates"] for p in points] == [20, 40, 60]
    assert [p["file"] for p in points] == [
        "snapshots/ckpt-20.pt",
        "snapshots/ckpt-40.pt",
        "checkpoints/latest.pt",
    ]
    assert [p["final"] for p in points] == [False, False, True]
    for p in points:
        assert set(p["sigma"]) == {"0", "50"} and p["env_steps"] > 0
        for cell in p["sigma"].values():
            assert cell["episodes"] == 2 and 0 <= cell["success_rate"] <= 1 and cell["mean_steps"] > 0
    assert points[0]["env_steps"] <= points[1]["env_steps"] <= points[2]["env_steps"]
    # the final point is the final evaluation's checkpoint, tested on its first seed
    final = json.loads((run / "eval-sigma0.json").read_text())
    assert final["checkpoint_sha256"] == points[2]["sha256"]
    assert final["seed"] == 500 and final["tests"][0]["seed"] == 500 and final["train_seed"] == 7
    assert (out / "curves-eval.png").stat().st_size > 10_000
    report = (out / "report.md").read_text()
    assert "## Learning curves" in report and "![curves-eval.png](curves-eval.png)" in report
    assert "- ncp: plateau at" in report or "- ncp: no plateau within the budget" in report
    rows = [line for line in report.splitlines() if line.startswith("| ncp | ") and line.count("|") == 11]
    assert [row.split(" | ")[1] for row in rows] == ["20", "40", "60"]
    results = json.loads((out / "results.json").read_text())
    assert results["ncp"]["curve"]["updates"] == [20, 40, 60]

    mtime = (run / "curve.json").stat().st_mtime_ns
    started = time.monotonic()
    second = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "ncp-s7: skipped" in second.stdout and "curve of" not in second.stdout + second.stderr
    assert (run / "curve.json").stat().st_mtime_ns == mtime  # nothing evaluated, nothing rewritten
    assert time.monotonic() - started < 60


def write_curve(root: Path, name: str, scores: list[tuple[int, float, float]]) -> None:
    """A run's curve.json as evaluate_curve leaves it: (updates, clean score, noisy score) per point."""
    run = root / "runs" / name
    run.mkdir(parents=True)

    def cell(score: float) -> dict:
        return {"success_rate": 0.5, "mean_score": score, "mean_steps": 10.0, "episodes": 30}

    points = [
        {
            "file": f"snapshots/ckpt-{u}.pt",
            "sha256": str(u),
            "final": False,
            "updates": u,
            "env_steps": 40 * u,
        }
        | {"sigma": {"0": cell(clean), "50": cell(noisy)}}
        for u, clean, noisy in scores
    ]
    protocol = {"tests": 1, "episodes": 30, "seed": 12345, "frame_source": "auto", "sigmas": [0.0, 50.0]}
    curve = {"run": name, "model": name.split("-")[0], "protocol": protocol, "points": points}
    (run / "curve.json").write_text(json.dumps(curve))


def test_the_report_averages_the_seeds_curves_and_finds_each_heads_plateau(tmp_path: Path) -> None:
    """From curve.json files alone (--only-report): the mean over seeds per point, the plateau of the
    mean clean curve, a head still rising said to have none, the figure drawn."""
    from services import cli

    out = tmp_path / "cmp"
    u = [100, 200, 300, 400, 500, 600]
    write_curve(out, "ncp-s0", list(zip(u, [-200, 0, 60, 62, 61, 63], [-250, -50, 0, 5, 2, 4])))
    write_curve(out, "ncp-s1", list(zip(u, [-100, 20, 64, 62, 63, 61], [-150, -30, 10, 5, 6, 4])))
    write_curve(out, "gru-s0", list(zip(u, [-300, -200, -100, 0, 30, 60], [-300, -250, -200, -100, -50, 0])))
    argv = ["compare", "--models", "ncp,gru", "--seeds", "2", "--max-updates", "600", "--out", str(out)]
    assert cli.main([*argv, "--only-report", "--curve-every", "100"]) == 0
    report = (out / "report.md").read_text()
    # span of the mean clean curves: 63 - (-300) = 363, so the tolerance is 0.03 x 363 = 10.9
    assert "within 10.9 (0.03 of the span" in report
    assert "- ncp: plateau at 300 updates" in report and "- gru: no plateau within the budget" in report
    assert "| ncp | 300 | 2 | 12,000 | 62.0 ± 2.8 | 5.0 ± 7.1 |" in report
    assert "| gru | 300 | 1 | 12,000 | -100.0 | -200.0 |" in report  # one seed of two: no spread
    assert (out / "curves-eval.png").stat().st_size > 10_000
    curve = json.loads((out / "results.json").read_text())["ncp"]["curve"]
    assert curve["plateau_updates"] == 300 and curve["mean_score"]["0"][0] == -150.0
