"""The paper-condition plan's pinned settings (docs/results/paper-condition/pin.py, settings.json,
paper-exact.json): every field that decides what is learnt is pinned, the files load, and the runs get
the pinned values whatever the defaults and basic's scenario settings say."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest
from helpers import load_script

from common.config import load_config

REPO = Path(__file__).resolve().parents[2]
PLAN = REPO / "docs" / "results" / "paper-condition"


def load_pin() -> ModuleType:
    return load_script(PLAN / "pin.py")


def test_the_committed_files_pin_every_field_and_load() -> None:
    done = subprocess.run(
        [sys.executable, str(PLAN / "pin.py"), "--check"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "does not pin" not in done.stdout


def test_a_field_the_files_do_not_pin_fails_the_check(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pin = load_pin()
    for name in pin.ARMS:
        shutil.copy(PLAN / name, tmp_path / name)
    tree = json.loads((tmp_path / "settings.json").read_text())
    del tree["actor"]["envs"]  # as if actor.envs were a field added after the files were written
    (tmp_path / "settings.json").write_text(json.dumps(tree))
    monkeypatch.setattr(pin, "HERE", tmp_path)
    missing, _ = pin.missing_and_changed("settings.json", pin.ARMS["settings.json"])
    assert missing == ["actor.envs"]
    assert pin.main(["--check"]) == 1


def test_a_changed_default_is_listed_but_the_pinned_value_holds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pin = load_pin()
    for name in pin.ARMS:
        shutil.copy(PLAN / name, tmp_path / name)
    tree = json.loads((tmp_path / "settings.json").read_text())
    tree["learn"]["lr"] = 1e-4  # as if the default had moved away from what the runs had
    (tmp_path / "settings.json").write_text(json.dumps(tree))
    monkeypatch.setattr(pin, "HERE", tmp_path)
    _, changed = pin.missing_and_changed("settings.json", pin.ARMS["settings.json"])
    assert [c.split(":")[0] for c in changed] == ["learn.lr"]
    assert pin.main(["--check"]) == 0
    assert load_config(tmp_path / "settings.json", environ={}).learn.lr == 1e-4


def test_the_runs_get_the_pinned_values_above_basics_scenario_settings() -> None:
    pin = load_pin()
    for name in pin.ARMS:
        committed = json.loads((PLAN / name).read_text())
        run = load_config(PLAN / name, ["model.name=gru", "learn.seed=2000", "actor.seed=2000"], environ={})
        got = pin.pinned(run)
        assert got == committed, name
        assert run.env.frame_source == "paper" and run.env.noise_sigma == 0 and run.env.noise_sigma_max == 0
        assert run.actor.envs == committed["actor"]["envs"]
    main = load_config(PLAN / "settings.json", environ={})
    exact = load_config(PLAN / "paper-exact.json", environ={})
    differ = {
        f"{s}.{k}"
        for s in pin.SECTIONS
        for k, v in pin.pinned(main)[s].items()
        if pin.pinned(exact)[s][k] != v
    }
    assert differ == {
        k for k, v in pin.PAPER_EXACT.items() if pin.pinned(main)[k.split(".")[0]][k.split(".")[1]] != v
    }
    assert exact.env.reward == "success" and exact.env.frame_skip == 1 and exact.learn.gamma == 0.95


def test_run_sh_runs_what_the_plan_fixes() -> None:
    plan = (PLAN / "PLAN.md").read_text()
    for needed in ("settings.json", "paper-exact.json", "Primary: success rate at sigma 50", "Holm"):
        assert needed in plan, needed
    for script in ("run.sh", "run_scenarios.sh", "run-first-pass.sh"):
        checked = subprocess.run(["bash", "-n", str(PLAN / script)], capture_output=True, text=True)
        assert checked.returncode == 0, checked.stderr
    run = (PLAN / "run.sh").read_text()
    # the stages' seeds, budgets and evaluation seeds, as the plan's table gives them
    for flag in (
        "--first-seed 1000 --seeds 2",
        "--curve-every 500",
        "--plateau-tolerance 0.03 --plateau-points 3",
        "--eval-seed 30000",
        "--config $OUT/settings.json",
        "--config $OUT/paper-exact.json",
    ):
        assert flag in run, flag
    assert "PILOT=6000" in run and "EVAL_SEED=31000" in run
    for fact in (
        "1000, 1001",
        "P = 6,000 updates",
        "a snapshot every 500",
        "30000",
        "2000-2009",
        "2000-2004",
    ):
        assert fact in plan, fact
    assert "3000-3004" in plan and "31000-31004" in plan and "32000-32004" in plan
    scenarios = (PLAN / "run_scenarios.sh").read_text()
    assert "--first-seed 7000 --seeds 3" in scenarios and "--eval-seed 32000" in scenarios


def dry_run(
    tmp_path: Path, budget: dict[str, int] | None, folders: tuple[str, ...], **env: str
) -> list[list[str]]:
    """run.sh in a copy of its folder with ``budget`` as pilot/budget.json and the given stage folders
    present, ``ncpdoom`` and the report recorded instead of run: the calls it made."""
    stage = tmp_path / "docs" / "results" / "paper-condition"
    stage.mkdir(parents=True)
    shutil.copy(PLAN / "run.sh", stage / "run.sh")
    for folder in folders:
        (stage / folder / "runs").mkdir(parents=True)
    if budget is not None:
        (stage / "pilot").mkdir(exist_ok=True)
        (stage / "pilot" / "budget.json").write_text(json.dumps(budget))
    log = tmp_path / "calls.txt"
    recorder = tmp_path / "record"
    # records each call; python's one-liners (reading budget.json) run for real
    recorder.write_text(f'#!/bin/bash\n[[ $1 == -c ]] && exec {sys.executable} "$@"\necho "$*" >> {log}\n')
    recorder.chmod(0o755)
    ran = subprocess.run(
        ["bash", str(stage / "run.sh")],
        env={"PATH": "/usr/bin:/bin", "NCPDOOM": str(recorder), "PY": str(recorder), **env},
        capture_output=True,
        text=True,
    )
    assert ran.returncode == 0, ran.stderr
    return [line.split() for line in log.read_text().splitlines()]


def flag(call: list[str], name: str) -> str:
    return call[call.index(name) + 1]


def test_run_sh_trains_the_grid_seed_by_seed(tmp_path: Path) -> None:
    """Stages 3 and 4 with the budget already set: each training call is one seed of the plan's table,
    at the budget, on the pinned file, and a last call per folder reports every seed without training."""
    calls = dry_run(tmp_path, {"updates": 3000}, (), STAGES="3 4")
    compares = [c for c in calls if c[0] == "compare"]
    trained = [c for c in compares if "--no-train" not in c]
    assert all(flag(c, "--seeds") == "1" and flag(c, "--max-updates") == "3000" for c in trained)
    assert all(flag(c, "--eval-seed") == "31000" for c in compares)

    def cell(c: list[str]) -> tuple[str, str, str, int]:
        folder, config = (flag(c, name).rsplit("/", 1)[1] for name in ("--out", "--config"))
        return folder, config, flag(c, "--models"), int(flag(c, "--first-seed"))

    grid = {cell(c) for c in trained}
    six, four = "ncp,cfc,lstm,gru,rnn,rowwise", "ncp,gru,lstm,rnn"
    assert grid == (
        {("main", "settings.json", six, s) for s in range(2000, 2005)}
        | {("main", "settings.json", four, s) for s in range(2005, 2010)}
        | {("paper-exact", "paper-exact.json", "ncp,gru", s) for s in range(3000, 3005)}
    )
    assert len(trained) == len(grid), "a seed trained twice"
    reports = [c for c in compares if "--no-train" in c]
    assert [
        (flag(c, "--out").rsplit("/", 1)[1], flag(c, "--first-seed"), flag(c, "--seeds")) for c in reports
    ] == [
        ("main", "2000", "10"),
        ("paper-exact", "3000", "5"),
    ]
    # seed-major: every seed's training call comes before the next seed's, and the folder's report last
    seeds = [int(flag(c, "--first-seed")) for c in trained]
    assert seeds == sorted(seeds)
    assert calls[-1][:2] == ["-m", "services.experiments.paper_report"]


def test_run_sh_only_report_redraws_the_stages_that_ran_and_trains_nothing(tmp_path: Path) -> None:
    calls = dry_run(tmp_path, {"updates": 3000, "pilot_updates": 12000}, ("pilot", "main"), ONLY_REPORT="1")
    compares = [c for c in calls if c[0] == "compare"]
    assert all("--only-report" in c for c in compares)
    assert [(flag(c, "--out").rsplit("/", 1)[1], flag(c, "--max-updates")) for c in compares] == [
        ("pilot", "12000"),  # the pilot's length as the budget rule last applied it
        ("main", "3000"),
    ]
    assert flag(compares[0], "--curve-every") == "500"
    assert calls[-1][:2] == ["-m", "services.experiments.paper_report"]
