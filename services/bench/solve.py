"""``ncpdoom bench solve``: time to the stop of ``ncpdoom up --until-score`` and the final evaluation of
the checkpoint it stopped with, per model and seed; with ``--baseline REV``, the same for the code at
``REV``, seed by seed in turn.

Each run is ``ncpdoom up --actors 2 --eval-actor --until-score SCORE --max-minutes M`` from a fresh
run directory, with a config that sets only the model and the seeds (every other setting is the tree's
own default). It records the seconds from the start of ``up`` to its stop line (the rolling window of
100 evaluation episodes reached ``SCORE``), the env steps and learner updates by then, and the final
evaluation ``up`` then runs (5 x 30 greedy episodes from seed 12345, clean: ``final-eval.json``). With a
baseline, the two trees alternate which goes first from seed to seed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
from pathlib import Path
from typing import Any

from common.config import MODEL_NAMES, Config
from services.bench.shared import Result, baseline_tree, format_table, progress, run_up

STOP_LINE = "evaluation mean score reached"  # what `up` prints when --until-score stops it


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """For each model and seed (and tree), one ``up`` run to ``--until-score`` within ``--max-minutes``."""
    models = [m for m in args.models.split(",") if m.strip()]
    for m in models:
        if m not in MODEL_NAMES:
            raise SystemExit(f"bench solve: unknown model {m!r}")
    if args.score is None:
        from common import scenarios

        args.score = scenarios.get(cfg.env.scenario).target  # basic: 70
    minutes = args.max_minutes or (0.3 if args.quick else 30.0)
    seeds = 1 if args.quick else args.seeds
    first = getattr(args, "first_seed", 0)
    rev = args.baseline or None
    runs: list[dict[str, Any]] = []
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ncpdoom-bench-")))
        trees: dict[str, Path | None] = {"this": None}
        if rev:
            trees["baseline"] = stack.enter_context(baseline_tree(rev))
        plan = []
        for model in models:
            for i, seed in enumerate(range(first, first + seeds)):
                order = list(trees) if i % 2 == 0 else list(reversed(trees))
                plan += [(model, seed, side) for side in order]
        for model, seed, side in progress(plan, "bench solve", "run"):
            run_dir = tmp / f"{side}-{model}-{seed}"
            config = run_config(user_settings(args), cfg.env.scenario, model, seed, run_dir)
            runs.append(
                solve_run(config, run_dir, trees[side], args.score, minutes)
                | {
                    "model": model,
                    "seed": seed,
                    "tree": side,
                }
            )
    summary = {
        f"{side}/{model}": side_summary([r for r in runs if r["tree"] == side and r["model"] == model])
        for side in ("this", "baseline")
        for model in models
        if any(r["tree"] == side and r["model"] == model for r in runs)
    }
    ratio = None
    if rev and len(models) == 1:
        this, base = summary[f"this/{models[0]}"], summary[f"baseline/{models[0]}"]
        if this["median_stop_s"] is not None and base["median_stop_s"]:
            ratio = this["median_stop_s"] / base["median_stop_s"]
    elif len(models) > 1:
        a, b = summary[f"this/{models[0]}"], summary[f"this/{models[1]}"]
        if a["median_stop_s"] is not None and b["median_stop_s"]:
            ratio = a["median_stop_s"] / b["median_stop_s"]
    result = {
        "name": "solve",
        "scenario": cfg.env.scenario,
        "score": args.score,
        "max_minutes": minutes,
        "baseline": rev,
        "runs": runs,
        "summary": summary,
        "ratio": ratio,
    }
    header = ("tree", "model", "seed", "stopped", "stop s", "env steps", "updates", "final eval")
    keys = ("tree", "model", "seed", "solved", "stop_s", "env_steps", "updates", "final_score")
    rows = [tuple(r[k] for k in keys) for r in runs]
    table = format_table(header, rows)
    for key, s in summary.items():
        stop = "-" if s["median_stop_s"] is None else f"{s['median_stop_s']:.1f} s"
        final = "-" if s["mean_final_score"] is None else f"{s['mean_final_score']:.1f}"
        table += (
            f"\n{key}: {s['solved']}/{s['runs']} stopped at the score; median time to the stop {stop}; "
            f"mean final evaluation {final}"
        )
    if ratio is not None:
        what = "this tree over the baseline" if rev and len(models) == 1 else f"{models[0]} over {models[1]}"
        table += f"\nratio: median seconds to the stop, {what}"
    return result, table


def user_settings(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The fields set by the user (config file, ``NCPDOOM__`` variables, ``--set``), by section: not the
    defaults, not the scenario's settings, which each tree has its own of."""
    from common.config import config_sources

    out: dict[str, dict[str, Any]] = {}
    for dotted, value, source in config_sources(
        getattr(args, "config", None), getattr(args, "overrides", [])
    ):
        if source == "default" or source.startswith("scenario ") or source.endswith(".cfg"):
            continue
        section, name = dotted.split(".", 1)
        if section != "net":
            out.setdefault(section, {})[name] = value
    return out


def run_config(
    settings: dict[str, dict[str, Any]], scenario: str, model: str, seed: int, run_dir: Path
) -> Path:
    """The run's config file: the user's settings, the scenario, the model and the seeds; every other
    field is the tree's own default or its scenario setting (a baseline tree has its own, and may not
    know fields added since)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "bench-config.json"
    data = json.loads(json.dumps(settings, default=str))
    for section, fields in {
        "env": {"scenario": scenario},
        "model": {"name": model},
        "learn": {"seed": seed},
        "actor": {"seed": seed},
        "monitor": {"http_port": 0},
    }.items():
        data.setdefault(section, {}).update(fields)
    path.write_text(json.dumps(data))
    return path


def solve_run(config: Path, run_dir: Path, tree: Path | None, score: float, minutes: float) -> dict[str, Any]:
    last: dict[str, Any] = {}
    extra = ["--eval-actor", "--until-score", str(score)]
    up = run_up(config, run_dir, 2, minutes, extra, last.update, final=True, tree=tree, marker=STOP_LINE)
    final: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError, KeyError):
        final = json.loads((run_dir / "final-eval.json").read_text())["overall"]
    learner = last.get("learner") or {}
    return {
        "solved": up.marked_s is not None,
        "stop_s": up.marked_s,
        "wall_s": up.wall_s,
        "exit_code": up.code,
        "env_steps": last.get("env_steps"),
        "updates": learner.get("updates"),
        "eval_window_score": (last.get("eval") or {}).get("mean_score"),
        "final_score": final.get("mean_score"),
        "final_success": final.get("success_rate"),
        "final_steps": final.get("mean_steps"),
    }


def side_summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    stops = [r["stop_s"] for r in runs if r["solved"]]
    finals = [r["final_score"] for r in runs if r["final_score"] is not None]
    return {
        "runs": len(runs),
        "solved": len(stops),
        "median_stop_s": statistics.median(stops) if stops else None,
        "mean_stop_s": statistics.fmean(stops) if stops else None,
        "mean_final_score": statistics.fmean(finals) if finals else None,
        "min_final_score": min(finals) if finals else None,
    }
