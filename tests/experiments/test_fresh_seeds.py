"""The scenario README's fresh-seed table (docs/results/scenarios/fresh_seeds.py): up to date with the
committed evaluations, and its figures recomputed from the runs it finds."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import ModuleType

import numpy as np
from helpers import load_script

REPO = Path(__file__).resolve().parents[2]
SCENARIOS = REPO / "docs" / "results" / "scenarios"


def load() -> ModuleType:
    return load_script(SCENARIOS / "fresh_seeds.py")


def test_the_readme_block_is_what_the_committed_evaluations_give() -> None:
    fresh = load()
    text = (SCENARIOS / "README.md").read_text()
    assert fresh.render(text) == text, "run python docs/results/scenarios/fresh_seeds.py"


def test_the_row_gives_each_finished_run_its_mean_spread_and_the_target_count(tmp_path: Path) -> None:
    fresh = load()
    for scenario, (_, chosen) in fresh.CHOSEN.items():
        (tmp_path / scenario / chosen).mkdir(parents=True)
        shutil.copy(SCENARIOS / scenario / chosen / "final-eval.json", tmp_path / scenario / chosen)
    scores = {7000: 12.5, 7001: 8.0, 7002: 11.0}
    for seed, score in scores.items():
        run = tmp_path / "defend_the_center" / fresh.FRESH / "runs" / f"ncp-s{seed}"
        run.mkdir(parents=True)
        (run / "eval-sigma0.json").write_text(json.dumps({"overall": {"mean_score": score}}))
        (run / "compare-run.json").write_text(json.dumps({"done": seed != 7002}))  # 7002 still training
    row = fresh.row(tmp_path, "defend_the_center")
    kept = [12.5, 8.0]
    assert f"**{np.mean(kept):.2f} ± {np.std(kept, ddof=1):.2f}**" in row
    assert "12.50, 8.00 |" in row and row.endswith("| 1 of 2 |")
    assert "10.55 (`ncp-ammo-0.3`" in row  # the selection run, from its committed final-eval.json
    assert "not run yet" in fresh.row(tmp_path, "my_way_home")
