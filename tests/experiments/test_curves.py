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
    argv += ["--actors", "1", "--tests", "1", "--episodes", "2", "--set", "env.timeout_tics=100"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "services.cli", *argv]
    first = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=360)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    run = out / "runs" / "ncp-s0"
    state = json.loads((run / "compare-run.json").read_text())
    assert "--set learn.snapshot_every=20" in state["command"]
    snapshots = sorted(p.name for p in (run / "snapshots").iterdir())
    assert snapshots == ["ckpt-20.pt", "ckpt-40.pt", "ckpt-60.pt"]
    assert load_checkpoint(run / "snapshots" / "ckpt-40.pt")["counters"]["updates"] == 40
    curve = json.loads((run / "curve.json").read_text())
    assert curve["protocol"] == {
        "tests": 1,
        "episodes": 2,
        "seed": 12345,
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
    assert "ncp-s0: skipped" in second.stdout and "curve of" not in second.stdout + second.stderr
    assert (run / "curve.json").stat().st_mtime_ns == mtime  # nothing evaluated, nothing rewritten
    assert time.monotonic() - started < 60
