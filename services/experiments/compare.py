"""``ncpdoom compare``: train every head through the real distributed system, test each, report.

For each seed and model (seed-major, so a partial report already compares all models on seed 0):
``ncpdoom up`` in a subprocess (its own run dir ``OUT/runs/<model>-s<seed>``, its own router on a free
port, ``learn.seed`` and ``actor.seed`` set to the seed, the same ``--max-minutes`` of wall time for
all), then the paper's protocol on the run's ``latest.pt``: 5 tests x 30 episodes clean and with
sigma 50 noise (the same evaluation seeds for every model). Finally ``OUT/report.md`` with the
parameter table, clean and noisy results side by side, training curves and bar/box plots.

Resumable: each run keeps ``compare-run.json`` (budget, minutes trained so far, done). Rerunning
skips finished runs, continues interrupted ones for the rest of their budget (``up`` resumes from the
checkpoint), reuses evaluations of unchanged checkpoints, and rebuilds the report from what exists,
so a long comparison can be built in pieces (``--only-report`` trains and evaluates nothing).

Learning curves (``--curve-every N``): each run's learner keeps a snapshot every N updates; each
snapshot and the final checkpoint is tested clean and at ``--noise-sigma`` (``--curve-tests`` x
``--curve-episodes``, cheaper than the final protocol) into ``runs/<run>/curve.json``, and the report
draws ``curves-eval.png`` and says where each head's clean curve plateaus
(:func:`services.experiments.stats.plateau`).

This module is the command: its options and the order of the work. :mod:`.runs` trains and tests
one run; :mod:`.report` reads the runs back and writes the report.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from tqdm import tqdm

from common.config import MODEL_NAMES, Config
from services import flags
from services.experiments.report import report
from services.experiments.runs import (
    EVAL_SEED,
    RunSpec,
    evaluate_curve,
    evaluate_run,
    parse_models,
    seed_list,
    train,
    trained_scenarios,
)
from services.flags import config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", default=",".join(MODEL_NAMES), help="comma-separated")
    parser.add_argument(
        "--max-minutes",
        dest="budget_minutes",
        type=float,
        default=None,
        help="wall minutes of `up` per run (with --max-updates: a cap on each run's minutes)",
    )
    parser.add_argument(
        "--max-updates",
        dest="budget_updates",
        type=int,
        default=None,
        help="learner updates per run, exact (`up --max-updates`): the same budget for every head",
    )
    flags.add_alias(parser, "--budget-minutes", "--max-minutes")
    flags.add_alias(parser, "--budget-updates", "--max-updates")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds per model: S..S+K-1")
    parser.add_argument(
        "--first-seed",
        type=int,
        default=0,
        metavar="S",
        help="the first training seed (`learn.seed`, `actor.seed`)",
    )
    parser.add_argument(
        "--eval-seed",
        type=int,
        default=EVAL_SEED,
        metavar="SEED",
        help="the evaluation's first seed: test i plays seed SEED + i (the paper-protocol default is this "
        "project's historical one)",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="report folder (runs/ inside)")
    parser.add_argument("--actors", type=int, default=2, help="actor processes per run")
    parser.add_argument("--tests", type=int, default=5, help="evaluation tests")
    parser.add_argument("--episodes", type=int, default=30, help="episodes per test")
    parser.add_argument("--noise-sigma", type=float, default=50.0, help="the noise test's sigma")
    parser.add_argument(
        "--eval-frame-source",
        choices=("auto", "paper", "render"),
        default="auto",
        help="the evaluation frames (`eval --frame-source`): 'auto' tests clean on the training "
        "render and noisy on the paper's 320x240 RGB24 state; 'paper' tests both on the paper's state",
    )
    parser.add_argument(
        "--curve-every",
        type=int,
        default=0,
        metavar="N",
        help="learning curves: a snapshot every N learner updates (`learn.snapshot_every`), each tested "
        "clean and at --noise-sigma into runs/<run>/curve.json; 0: none",
    )
    parser.add_argument("--curve-tests", type=int, default=1, help="tests per learning-curve point")
    parser.add_argument("--curve-episodes", type=int, default=30, help="episodes per learning-curve test")
    parser.add_argument(
        "--plateau-tolerance",
        type=float,
        default=0.03,
        help="the plateau rule: a rise of the mean clean score smaller than this share of the span of "
        "all heads' mean clean curves is no rise",
    )
    parser.add_argument(
        "--plateau-points",
        type=int,
        default=3,
        help="the plateau rule: curve points that must follow a plateau to confirm it",
    )
    parser.add_argument("--only-report", action="store_true", help="train and evaluate nothing")
    flags.add_json_flag(parser, "each model's clean and noisy results (OUT/results.json)")
    parser.add_argument("--no-train", action="store_true", help="evaluate and report what is trained")


def run(args: argparse.Namespace, cfg: Config) -> int:
    try:
        models = parse_models(args.models)
    except ValueError as exc:
        print(f"compare: {exc}", file=sys.stderr)
        return 2
    runs = [RunSpec(m, seed, Path(args.out)) for seed in seed_list(args) for m in models]
    trained = trained_scenarios(runs)
    if len(trained) > 1:
        several = ", ".join(sorted(trained))
        print(f"compare: {args.out} holds runs of several scenarios ({several})", file=sys.stderr)
        return 2
    chosen = getattr(args, "scenario", None) is not None or "scenario" in cfg.env.model_fields_set
    if trained and not chosen and cfg.env.scenario != next(iter(trained)):
        # A scenario nobody named: a folder's runs keep the one they were trained on (resumed, reported).
        args.scenario = next(iter(trained))
        cfg = config_from_args(args)
    elif trained and cfg.env.scenario not in trained:
        print(
            f"compare: the runs in {args.out} were trained on {next(iter(trained))}, not {cfg.env.scenario}",
            file=sys.stderr,
        )
        return 2
    if args.budget_minutes is None and args.budget_updates is None:
        print("compare: give --max-minutes, --max-updates or both", file=sys.stderr)
        return 2
    budget = math.inf if args.budget_minutes is None else args.budget_minutes
    if budget <= 0 or (args.budget_updates or 1) < 1 or min(args.seeds, args.tests, args.episodes) < 1:
        print(
            "compare: --max-minutes, --max-updates, --seeds, --tests and --episodes must be positive",
            file=sys.stderr,
        )
        return 2
    if args.curve_every < 0 or min(args.curve_tests, args.curve_episodes, args.plateau_points) < 1:
        print(
            "compare: --curve-every must be >= 0; --curve-tests, --curve-episodes and --plateau-points >= 1",
            file=sys.stderr,
        )
        return 2
    if args.plateau_tolerance < 0:
        print("compare: --plateau-tolerance must be >= 0", file=sys.stderr)
        return 2
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    failures = []
    started = time.monotonic()
    if not (args.only_report or args.no_train):
        with tqdm(runs, desc="compare: training", unit="run", disable=None) as bar:  # None: a tty only
            for spec in bar:
                bar.set_postfix_str(spec.name)
                outcome = train(spec, budget, args)
                bar.write(f"compare: {spec.name}: {outcome}")
                if outcome.startswith("failed"):
                    failures.append(spec.name)
    with tqdm(runs, desc="compare: evaluating", unit="run", disable=None) as bar:
        for spec in bar:
            bar.set_postfix_str(spec.name)
            for sigma in (0.0, args.noise_sigma):
                evaluate_run(spec, sigma, args, cfg.env.scenario)
            if args.curve_every:
                evaluate_curve(spec, (0.0, args.noise_sigma), args, cfg.env.scenario)
    path = report(args, cfg, models, root)
    print(path.read_text())
    if args.json:
        flags.write_json(args.json, json.loads((root / "results.json").read_text()))
    print(f"compare: wrote {path} in {(time.monotonic() - started) / 60:.1f} min")
    if failures:
        print(f"compare: FAILED runs: {', '.join(failures)}", file=sys.stderr)
        return 1
    return 0
