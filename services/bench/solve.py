"""``ncpdoom bench solve``: wall time and env steps until the evaluation score reaches ``--score``,
per model and seed, each a run of ``ncpdoom up --until-score``."""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path
from typing import Any

from common import benchmarks
from common.config import MODEL_NAMES, Config
from services.bench.shared import Result, progress, run_up, with_fields


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """For each model and seed, ``ncpdoom up --until-score SCORE`` (with a greedy evaluation actor):
    the wall time and env steps until the evaluation window's mean score reaches it, or the
    ``--max-minutes`` budget runs out."""
    models = [m for m in args.models.split(",") if m.strip()]
    for m in models:
        if m not in MODEL_NAMES:
            raise SystemExit(f"bench solve: unknown model {m!r}")
    if args.score is None:
        from common import scenarios

        args.score = scenarios.get(cfg.env.scenario).target  # basic: 70
    minutes = args.max_minutes or (0.3 if args.quick else 30.0)
    seeds = 1 if args.quick else args.seeds
    runs, rows = [], []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        first = getattr(args, "first_seed", 0)
        plan = [(model, seed) for model in models for seed in range(first, first + seeds)]
        for model, seed in progress(plan, "bench solve", "run"):
            mcfg = with_fields(
                cfg,
                model={"name": model},
                learn={"seed": seed},
                actor={"seed": seed},
            )
            last: dict[str, Any] = {}
            extra = ["--eval-actor", "--until-score", str(args.score)]
            run_dir = Path(tmp) / f"{model}-{seed}"
            code, wall = run_up(mcfg, run_dir, 2, minutes, extra, last.update, final=True)
            ev = last.get("eval", {})
            log_text = (run_dir / "bench-up.log").read_text(errors="replace")
            solved = "evaluation mean score reached" in log_text or (
                bool(ev.get("window_full"))
                and ev.get("mean_score") is not None
                and ev["mean_score"] >= args.score
            )
            runs.append(
                {
                    "model": model,
                    "seed": seed,
                    "solved": solved,
                    "wall_s": wall,
                    "env_steps": last.get("env_steps"),
                    "eval_mean_score": ev.get("mean_score"),
                    "exit_code": code,
                }
            )
            rows.append((model, seed, solved, wall, last.get("env_steps"), ev.get("mean_score")))
    medians = {}
    for model in models:
        solved = [r["wall_s"] for r in runs if r["model"] == model and r["solved"]]
        medians[model] = statistics.median(solved) if solved else float("nan")
    ratio = medians[models[0]] / medians[models[1]] if len(models) > 1 and medians[models[1]] else None
    result = {
        "name": "solve",
        "scenario": cfg.env.scenario,
        "score": args.score,
        "max_minutes": minutes,
        "runs": runs,
        "median_wall_s_solved": medians,
        "ratio": ratio if ratio == ratio else None,  # NaN (nothing solved) -> None
    }
    table = benchmarks.format_table(("model", "seed", "solved", "wall s", "env steps", "eval score"), rows)
    if len(models) > 1:
        table += f"\nratio: median wall time to solve, {models[0]} over {models[1]}"
    return result, table
