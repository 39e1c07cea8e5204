"""The stored scenario settings on fresh seeds (docs/results/paper-condition/PLAN.md, stage 5).

Each setting below was chosen on the seed its headline figure comes from, and on evaluation seeds
12345-12349. ``run_scenarios.sh`` trains it again on training seeds 7000-7002 and evaluates each run on
seeds 32000-32004 (``<scenario>/fresh-seeds/``); this script renders the table that sets the fresh
seeds beside the selection run, between the markers in README.md, from the committed evaluations:

    python docs/results/scenarios/fresh_seeds.py           # rewrite the block
    python docs/results/scenarios/fresh_seeds.py --check   # exit 1 if the block is not what it renders
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from common import scenarios
from services.experiments.stats import bootstrap_ci

HERE = Path(__file__).resolve().parent
README = HERE / "README.md"
BEGIN = "<!-- fresh-seeds:begin (python docs/results/scenarios/fresh_seeds.py) -->"
END = "<!-- fresh-seeds:end -->"
FRESH = "fresh-seeds"
TRAIN_SEEDS = (7000, 7001, 7002)
EVAL_SEED = 32000

# scenario: (the setting, the run it was chosen on: its headline figure)
CHOSEN = {
    "defend_the_center": ("`env.ammo_reward` 0.3", "ncp-ammo-0.3"),
    "my_way_home": ("`env.frame_skip` 8", "ncp-30min-frame-skip-8"),
    "health_gathering": ("`env.health_reward` 0.01", "ncp-30min-envs8"),
}


def _read(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def fresh_runs(root: Path, scenario: str) -> list[tuple[int, dict[str, Any]]]:
    """(training seed, clean evaluation) of each finished fresh-seed run of ``scenario``, seeds in order."""
    out = []
    for seed in TRAIN_SEEDS:
        run = root / scenario / FRESH / "runs" / f"ncp-s{seed}"
        state, found = _read(run / "compare-run.json") or {}, _read(run / "eval-sigma0.json")
        if state.get("done") and found is not None:
            out.append((seed, found))
    return out


def row(root: Path, scenario: str) -> str:
    setting, chosen_run = CHOSEN[scenario]
    spec = scenarios.get(scenario)
    chosen = _read(root / scenario / chosen_run / "final-eval.json")
    if chosen is None:
        raise FileNotFoundError(f"{root / scenario / chosen_run / 'final-eval.json'}: the selection run")
    score = chosen["overall"]["mean_score"]
    first = f"{score:.2f} (`{chosen_run}`, seed 0, evaluation seeds {chosen['seed']}..)"
    runs = fresh_runs(root, scenario)
    cells = [scenario, setting, first, f"{spec.random_score:g}", f"{spec.target:g}"]
    if not runs:
        return "| " + " | ".join([*cells, "not run yet", "–", "–"]) + " |"
    scores = [float(e["overall"]["mean_score"]) for _, e in runs]
    each = ", ".join(f"{s:.2f}" for s in scores)
    if len(scores) > 1:
        low, high = bootstrap_ci(scores)
        summary = f"**{np.mean(scores):.2f} ± {np.std(scores, ddof=1):.2f}** [{low:.2f}, {high:.2f}]"
    else:
        summary = f"**{scores[0]:.2f}** (1 seed)"
    reached = sum(s >= spec.target for s in scores)
    return "| " + " | ".join([*cells, each, summary, f"{reached} of {len(scores)}"]) + " |"


def block(root: Path = HERE) -> str:
    lines = [
        BEGIN,
        "## The stored settings on fresh seeds",
        "",
        "Each setting here was chosen on the seed of its headline run and on evaluation seeds "
        "12345-12349, so that figure is the selection run. `docs/results/paper-condition/"
        "run_scenarios.sh` trains each again for 30 minutes (`ncpdoom compare --max-minutes 30`, 2 actors, "
        f"the stored settings) on training seeds {TRAIN_SEEDS[0]}-{TRAIN_SEEDS[-1]}, none of which chose "
        f"anything, and evaluates each run 5 x 30 greedy episodes on seeds {EVAL_SEED}-{EVAL_SEED + 4} "
        f"(`<scenario>/{FRESH}/`). Fresh mean: ± the sample std over seeds, then the 95 % bootstrap "
        "interval of the mean (10,000 resamples of the seeds; with 3 seeds it cannot reach beyond them). "
        "The random policy's mean score and the target, the scenario's goal, are `common/scenarios.py`'s; "
        "a run meets the target when its mean score reaches it.",
        "",
        "| scenario | setting | selection run: mean score | random policy (frame skip 4) | target "
        "| fresh seeds: each run's mean score | fresh mean | fresh runs at the target |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
        *(row(root, s) for s in CHOSEN),
        "",
        END,
    ]
    return "\n".join(lines)


def render(text: str, root: Path = HERE) -> str:
    """``text`` with the block between the markers replaced by :func:`block`."""
    begin, end = text.index(BEGIN), text.index(END) + len(END)
    return text[:begin] + block(root) + text[end:]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if README.md is not up to date")
    args = parser.parse_args(argv)
    text = README.read_text()
    new = render(text)
    if args.check:
        if new != text:
            print(f"fresh_seeds: {README} is not what the evaluations give; run it without --check")
            return 1
        return 0
    README.write_text(new)
    print(f"fresh_seeds: wrote {README}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
