"""The paper-condition report: every head trained clean (and, apart, on noise), tested at sigma 0 and
sigma 50 on the paper's state, with Welch's t-test for the NCP against each other head.

``python -m services.experiments.paper_report [ROOT]`` (default ``docs/results/paper-condition``) reads
what ``ncpdoom compare`` left in ``ROOT/<condition>/runs/*`` (the eval JSONs, ``compare-run.json``) and
writes ``ROOT/report.md``, ``ROOT/results.json`` and ``ROOT/scores.png``. It trains and evaluates
nothing, so it redraws the report from what is committed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.config import MODEL_NAMES
from common.metrics.run_metrics import write_text_atomic
from services.experiments import verdict as plan
from services.experiments.report import curve_series, seed_mean
from services.experiments.stats import Welch, fmt, format_p, holm, significant_gaps, welch

DEFAULT_ROOT = Path("docs/results/paper-condition")
SIGMA = 50
# The heads the paper compares (SimpleRNN, LSTM, GRU, NCP): its claim is about these.
PAPER_HEADS = ("rnn", "lstm", "gru")


@dataclass(frozen=True)
class Condition:
    folder: str
    title: str
    training: str


CONDITIONS = (
    Condition("clean-train", "A. The paper's condition: trained clean", "clean frames"),
    Condition(
        "noisy-train",
        "B. Trained on noise",
        "noisy frames: each episode draws its sigma uniformly from [0, 60], on the same paper state",
    ),
)
CLIP = {"clean-train": "clip-clean-train", "noisy-train": "clip-noisy-train"}


@dataclass
class Run:
    name: str
    clean: dict[str, Any]
    noisy: dict[str, Any]
    state: dict[str, Any]

    def figure(self, cond: str, field: str = "mean_score") -> float:
        return float((self.clean if cond == "clean" else self.noisy)["overall"][field])

    @property
    def drop(self) -> float:
        return self.figure("clean") - self.figure("noisy")

    @property
    def counters(self) -> dict[str, Any]:
        return self.noisy.get("checkpoint_counters", {})


def _read(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_runs(folder: Path) -> dict[str, list[Run]]:
    """model -> its finished runs (both evaluations present), seeds in order."""
    out: dict[str, list[Run]] = {}
    for model in MODEL_NAMES:
        runs = []
        for run_dir in sorted(
            (folder / "runs").glob(f"{model}-s*"), key=lambda p: int(p.name.rsplit("s", 1)[1])
        ):
            clean, noisy = _read(run_dir / "eval-sigma0.json"), _read(run_dir / f"eval-sigma{SIGMA}.json")
            state = _read(run_dir / "compare-run.json") or {}
            if clean is not None and noisy is not None and state.get("done"):
                runs.append(Run(run_dir.name, clean, noisy, state))
        if runs:
            out[model] = runs
    return out


def per_seed(runs: dict[str, list[Run]]) -> dict[str, plan.Seeds]:
    """Each run's figures as the plan's analysis reads them (services/experiments/verdict.py)."""
    out = {}
    for model, rs in runs.items():
        out[model] = [
            {
                "success σ0": r.figure("clean", "success_rate"),
                "success σ50": r.figure("noisy", "success_rate"),
                "steps σ0": r.figure("clean", "mean_steps"),
                "steps σ50": r.figure("noisy", "mean_steps"),
                "tics σ50": r.figure("noisy", "mean_tics"),
                "score σ0": r.figure("clean"),
                "score σ50": r.figure("noisy"),
            }
            for r in rs
        ]
    return out


PAPER_STEPS = 1_500_000  # "1.5 million steps" (§4), one tic each


def load_curves(pilot: Path) -> dict[str, list[dict[str, Any]]]:
    """model -> the curve.json of each of its pilot runs, seeds in order."""
    out: dict[str, list[dict[str, Any]]] = {}
    for model in MODEL_NAMES:
        found = []
        for run_dir in sorted(
            (pilot / "runs").glob(f"{model}-s*"), key=lambda p: int(p.name.rsplit("s", 1)[1])
        ):
            curve = _read(run_dir / "curve.json")
            if curve is not None and curve.get("points"):
                found.append(curve)
        if found:
            out[model] = found
    return out


def pilot_lines(pilot: Path, budget: dict[str, Any]) -> tuple[list[str], dict[str, Any]]:
    """What the budget is in agent steps and tics, and how each head's curves stand at it: the clean
    plateau, the figures at the budget, and how far its sigma-50 success moves between the snapshots
    from the budget to the pilot's end (each point one run's 30 episodes)."""
    curves = load_curves(pilot)
    b = int(budget["updates"])
    skips = {
        int(cfg["env"]["frame_skip"])
        for d in (pilot / "runs").iterdir()
        if (cfg := _read(d / "config.json")) is not None and "env" in cfg
    }
    steps = [
        int(p["env_steps"])
        for cs in curves.values()
        for c in cs
        for p in c["points"]
        if p.get("updates") == b and p.get("env_steps")
    ]
    lines: list[str] = []
    out: dict[str, Any] = {"budget_updates": b, "heads": {}}
    if steps and len(skips) == 1:
        skip = skips.pop()
        mean = float(np.mean(steps))
        out |= {"budget_env_steps": mean, "frame_skip": skip}
        lines += [
            f"At {b:,} updates the pilot's {len(steps)} runs had taken {mean:,.0f} agent steps on average "
            f"({min(steps):,}-{max(steps):,}), {mean * skip:,.0f} tics at {skip} tics per step: "
            f"1/{PAPER_STEPS / mean:.0f} of the paper's 1.5 million steps, "
            f"1/{PAPER_STEPS / (mean * skip):.0f} of its game time (it acts on every tic).",
            "",
        ]
    last = max(int(p["updates"]) for cs in curves.values() for c in cs for p in c["points"])
    lines += [
        f"Each head at the budget and after it, from the pilot's curves (mean over its seeds; the last "
        f"column: every snapshot of every run from {b:,} to {last:,} updates, its 30 episodes' sigma-50 "
        "success rate, mean and range). The sigma-50 columns are descriptive: the budget rule reads the "
        "clean curve only.",
        "",
        f"| head | seeds | clean plateau | score σ0 at {b:,} | success σ50 at {b:,} | steps σ50 at {b:,} "
        f"| success σ50 at {last:,} | success σ50, {b:,}-{last:,}: mean [min, max] |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m, cs in curves.items():
        updates, clean, _ = curve_series(cs, 0.0)
        _, success, _ = curve_series(cs, float(SIGMA), "success_rate")
        _, noisy_steps, _ = curve_series(cs, float(SIGMA), "mean_steps")

        def at(values: list[list[float]], u: int, updates: list[int] = updates) -> float:
            return seed_mean(values)[updates.index(u)] if u in updates else math.nan

        late = [v[i] for v in success for i, u in enumerate(updates) if u >= b and not math.isnan(v[i])]
        plateau = budget.get("plateaus", {}).get(m)
        row = {
            "seeds": len(cs),
            "plateau_updates": plateau,
            "score_sigma0_at_budget": at(clean, b),
            "success_sigma50_at_budget": at(success, b),
            "steps_sigma50_at_budget": at(noisy_steps, b),
            "success_sigma50_at_end": at(success, last),
            "success_sigma50_after_budget": [min(late), float(np.mean(late)), max(late)] if late else None,
        }
        out["heads"][m] = row
        spread = row["success_sigma50_after_budget"]
        lines.append(
            f"| {m} | {len(cs)} | " + (f"{plateau:,}" if plateau is not None else "none") + " | "
            f"{row['score_sigma0_at_budget']:.1f} | {row['success_sigma50_at_budget']:.3f} | "
            f"{row['steps_sigma50_at_budget']:.1f} | {row['success_sigma50_at_end']:.3f} | "
            + (f"{spread[1]:.3f} [{spread[0]:.3f}, {spread[2]:.3f}]" if spread else "–")
            + " |"
        )
    lines.append("")
    return lines, out


STAGES = (  # PLAN.md's stages after the first pass: folder, title, what the section shows
    ("main", "The verdict: the main grid (stage 3)", "verdict"),
    ("paper-exact", "The paper-exact arm (stage 4)", "verdict"),
)


# PLAN.md's table: the seeds each head gets in each stage
PLANNED_SEEDS = {
    "main": {"ncp": 10, "cfc": 5, "lstm": 10, "gru": 10, "rnn": 10, "rowwise": 5},
    "paper-exact": {"ncp": 5, "gru": 5},
}


def stage_sections(root: Path) -> tuple[list[str], dict[str, Any]]:
    """The plan's stages, each analysed by its rules where its runs exist, else said to be not run."""
    lines: list[str] = []
    summary: dict[str, Any] = {}
    pilot = root / "pilot"
    lines += ["## Learning curves: the pilot (stage 1) and the budget (stage 2)", ""]
    if (pilot / "curves-eval.png").is_file():
        lines += [
            "![pilot learning curves](pilot/curves-eval.png)",
            "",
            "Details: [pilot/report.md](pilot/report.md).",
            "",
        ]
    else:
        lines += ["Not run yet ([PLAN.md](PLAN.md), stage 1).", ""]
    budget = _read(pilot / "budget.json")
    if budget is not None:
        lines += [
            f"Budget by the plan's rule: **{budget['updates']:,} learner updates** ({budget['why']}).",
            "",
        ]
        summary["budget"] = budget
        if isinstance(budget.get("updates"), int):
            pilot_text, summary["pilot"] = pilot_lines(pilot, budget)
            lines += pilot_text
    for folder, title, _ in STAGES:
        lines += [f"## {title}", ""]
        runs = load_runs(root / folder)
        if not runs:
            lines += ["Not run yet ([PLAN.md](PLAN.md)).", ""]
            continue
        short = {
            m: len(runs.get(m, [])) for m, n in PLANNED_SEEDS[folder].items() if len(runs.get(m, [])) < n
        }
        if short:
            have = ", ".join(f"{m} {k} of {PLANNED_SEEDS[folder][m]}" for m, k in short.items())
            lines += [
                f"**Interim: the stage is not complete** (seeds so far: {have}). What follows is the "
                "plan's analysis of the seeds so far; the plan's verdict is the one on the full grid.",
                "",
            ]
        analysed, summary[folder] = plan.analyse(per_seed(runs))
        summary[folder]["complete"] = not short
        lines += analysed
    first = load_runs(root / "clean-train")
    if first:
        lines += [
            "## The first pass by the plan's rules (stage 0: 3 seeds, 800 updates, evaluation seeds "
            "12345-12349)",
            "",
            "Before the plan, at 1/44 of the paper's steps; shown for its steps and intervals, not as the "
            "verdict. With 3 seeds a percentile bootstrap interval is narrower than the truth (it cannot "
            "reach beyond the 3 values), and Holm's step at 0.05 / 3 needs large gaps.",
            "",
        ]
        analysed, summary["first-pass"] = plan.analyse(per_seed(first))
        lines += analysed
    return lines, summary


def head_table(runs: dict[str, list[Run]]) -> list[str]:
    lines = [
        "| head | seeds | updates | minutes | success σ0 | success σ50 | score σ0 | score σ50 "
        "| loss σ0→σ50 |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for model, rs in runs.items():
        updates = sorted({r.counters["updates"] for r in rs})
        minutes = [float(r.state.get("trained_minutes", math.nan)) for r in rs]
        lines.append(
            f"| {model} | {len(rs)} | {'/'.join(str(u) for u in updates)} | {fmt(minutes)} | "
            f"{fmt([r.figure('clean', 'success_rate') for r in rs], 3)} | "
            f"{fmt([r.figure('noisy', 'success_rate') for r in rs], 3)} | "
            f"{fmt([r.figure('clean') for r in rs])} | {fmt([r.figure('noisy') for r in rs])} | "
            f"{fmt([r.drop for r in rs])} |"
        )
    return lines


def tests_against(runs: dict[str, list[Run]], ref: list[Run]) -> dict[str, dict[str, Welch]]:
    """For each head: Welch's test of ``ref`` minus it on score σ50, score σ0, the loss and success σ50."""
    out = {}
    for model, rs in runs.items():
        out[model] = {
            "score σ50": welch([r.figure("noisy") for r in ref], [r.figure("noisy") for r in rs]),
            "score σ0": welch([r.figure("clean") for r in ref], [r.figure("clean") for r in rs]),
            "loss σ0→σ50": welch([r.drop for r in ref], [r.drop for r in rs]),
            "success σ50": welch(
                [r.figure("noisy", "success_rate") for r in ref],
                [r.figure("noisy", "success_rate") for r in rs],
            ),
        }
    return out


def welch_table(tests: dict[str, dict[str, Welch]], ref_name: str) -> list[str]:
    keys = ("score σ50", "score σ0", "loss σ0→σ50", "success σ50")
    lines = [f"| {ref_name} minus | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for model, by in tests.items():
        cells = []
        for k in keys:
            w = by[k]
            digits = 3 if k.startswith("success") else 1
            cells.append("–" if math.isnan(w.diff) else f"{w.diff:+.{digits}f} (p {format_p(w.p)})")
        lines.append(f"| {model} | " + " | ".join(cells) + " |")
    return lines


def verdict(runs: dict[str, list[Run]], cond: Condition) -> str:
    """One paragraph: where the NCP stands under noise, by test, and what that says about the claim."""
    if "ncp" not in runs or len(runs) < 2:
        return "Not enough heads finished to compare."
    ncp = runs["ncp"]
    tests = tests_against({m: r for m, r in runs.items() if m != "ncp"}, ncp)
    ranked = sorted(runs, key=lambda m: -float(np.mean([r.figure("noisy") for r in runs[m]])))
    ncp_noisy = [r.figure("noisy") for r in ncp]
    text = (
        f"**{cond.title}.** At sigma 50 the NCP scored {fmt(ncp_noisy)} (success "
        f"{fmt([r.figure('noisy', 'success_rate') for r in ncp], 3)}, {len(ncp)} seeds), "
        f"rank {ranked.index('ncp') + 1} of {len(ranked)} by mean score ("
        + ", ".join(f"{m} {np.mean([r.figure('noisy') for r in runs[m]]):.1f}" for m in ranked)
        + "). "
    )
    ncp_clean = float(np.mean([r.figure("clean", "success_rate") for r in ncp]))
    if ncp_clean < 0.9:
        text += (
            f"The NCP itself did not learn the task clean at this budget (success σ0 {ncp_clean:.3f}, "
            f"score σ0 {fmt([r.figure('clean') for r in ncp])}), so its noise figure says as much about "
            "its learning speed as about resilience. "
        )
    higher = [m for m, t in tests.items() if t["score σ50"].p < 0.05 and t["score σ50"].diff > 0]
    lower = [m for m, t in tests.items() if t["score σ50"].p < 0.05 and t["score σ50"].diff < 0]
    same = [m for m in tests if m not in higher and m not in lower]

    def named(ms: list[str]) -> str:
        return ", ".join(f"{m} (p {format_p(tests[m]['score σ50'].p)})" for m in ms) or "none"

    text += (
        f"Welch's t-test on the seeds' sigma-50 scores, two-sided, 0.05, uncorrected: the NCP scored "
        f"significantly higher than {named(higher)}; significantly lower than {named(lower)}; no "
        f"significant difference from {named(same)}. "
    )
    learned = [m for m in tests if np.mean([r.figure("clean", "success_rate") for r in runs[m]]) >= 0.9]
    unlearned = [m for m in tests if m not in learned]
    smaller = [m for m in learned if tests[m]["loss σ0→σ50"].p < 0.05 and tests[m]["loss σ0→σ50"].diff < 0]
    larger = [m for m in learned if tests[m]["loss σ0→σ50"].p < 0.05 and tests[m]["loss σ0→σ50"].diff > 0]
    loss = f"By the loss of score from σ0 to σ50 ({fmt([r.drop for r in ncp])} for the NCP), "
    if learned:
        text += (
            loss
            + "it "
            + significant_gaps("lost", (("less", smaller), ("more", larger)))
            + (f" ({', '.join(unlearned)}: not compared, clean success below 0.9). " if unlearned else ". ")
        )
    else:
        text += loss + f"no head is compared: {', '.join(unlearned)} had clean success below 0.9. "
    paper = [m for m in PAPER_HEADS if m in tests]
    beaten_by = [m for m in paper if m in lower]
    beats = [m for m in paper if m in higher]
    adjusted = dict(zip(paper, holm([tests[m]["score σ50"].p for m in paper])))
    corrected = [m for m in paper if adjusted[m] < 0.05]
    holm_text = (
        "With Holm's correction for the comparisons with the paper's three heads (adjusted p: "
        + ", ".join(f"{m} {format_p(adjusted[m])}" for m in paper)
        + "), "
        + (
            f"{', '.join(corrected)} still differ{'s' if len(corrected) == 1 else ''} significantly. "
            if corrected
            else "no difference is significant. "
        )
    )
    if beaten_by:
        claim = (
            "So the uncorrected tests contradict the paper's claim for this condition: "
            f"{', '.join(beaten_by)} "
            f"{'was' if len(beaten_by) == 1 else 'were'} more noise-resilient than the NCP"
            + (
                "; after the correction the evidence against it is suggestive, not conclusive."
                if not corrected
                else "."
            )
        )
    elif paper and len(beats) == len(paper):
        claim = "So the data support the paper's claim for this condition against SimpleRNN, LSTM and GRU."
    else:
        claim = (
            "So, with these seeds, the data neither support nor contradict the paper's claim against "
            + ", ".join(m for m in paper if m not in beats)
            + " (no significant difference)."
        )
    return text + holm_text + claim


def clip_section(root: Path, cond: Condition, soft: dict[str, list[Run]]) -> list[str]:
    clip = load_runs(root / CLIP[cond.folder]).get("ncp")
    if not clip or "ncp" not in soft:
        return [f"No clip-constraint runs under `{CLIP[cond.folder]}/` yet.", ""]
    lines = head_table({"ncp softplus": soft["ncp"], "ncp clip": clip})
    tests = tests_against({"ncp softplus": soft["ncp"]}, clip)["ncp softplus"]
    lines += [
        "",
        "clip minus softplus (Welch): "
        + "; ".join(
            f"{k} {w.diff:+.{3 if k.startswith('success') else 1}f} (p {format_p(w.p)})"
            for k, w in tests.items()
        )
        + ".",
        "",
    ]
    return lines


def scores_figure(root: Path, data: dict[str, dict[str, list[Run]]]) -> Path | None:
    from services.experiments.plots import plt, save

    conds = [c for c in CONDITIONS if data.get(c.folder)]
    if not conds:
        return None
    fig, axes = plt.subplots(1, len(conds), figsize=(7 * len(conds), 4.2), squeeze=False)
    for ax, cond in zip(axes[0], conds):
        runs = data[cond.folder]
        names = list(runs)
        x = np.arange(len(names))
        for k, (which, color, label) in enumerate(
            (("clean", "tab:blue", "σ 0"), ("noisy", "tab:orange", f"σ {SIGMA}"))
        ):
            for i, m in enumerate(names):
                ys = [r.figure(which) for r in runs[m]]
                xs = np.full(len(ys), x[i] + (k - 0.5) * 0.3)
                ax.scatter(xs, ys, color=color, s=18, zorder=3, label=label if i == 0 else None)
                ax.hlines(np.mean(ys), xs[0] - 0.12, xs[0] + 0.12, color=color, lw=2.5)
        ax.set_xticks(x, names)
        ax.set(ylabel="mean game score of a seed (5 x 30 episodes)", title=cond.title)
        ax.axhline(0, color="0.7", lw=0.8)
        ax.legend(fontsize=8, loc="best")
    fig.suptitle(
        "each dot one training seed, the bar the mean; the paper's state for both tests", fontsize=10
    )
    fig.tight_layout()
    return save(fig, root / "scores.png")


def noise_lines() -> list[str]:
    perf = _read(Path("docs/perf/noise.json"))
    if perf is None:
        return []
    std = perf["noise_std"]
    return [
        f"Noise that reaches the network's 85x85 input at sigma 50 (`ncpdoom bench noise`, "
        f"docs/perf/noise.json): {std['paper sigma 50']['std_at_input']:.2f} gray levels on the paper's "
        f"state, {std['render sigma 50']['std_at_input']:.1f} on the 160x120 gray render of the old test.",
        "",
    ]


def build(root: Path) -> Path:
    data = {c.folder: load_runs(root / c.folder) for c in CONDITIONS}
    updates = sorted({r.counters["updates"] for runs in data.values() for rs in runs.values() for r in rs})
    budget = str(updates[0]) if len(updates) == 1 else "/".join(str(u) for u in updates)
    lines = [
        "# The paper's condition: train clean, test clean and at sigma 50 on the paper's state",
        "",
        "Made by `bash docs/results/paper-condition/run.sh` (the plan's stages; the first pass: "
        "`run-first-pass.sh`) and redrawn by `python -m services.experiments.paper_report` (this page, "
        "`results.json`, `scores.png`).",
        "",
        "The stages, seeds, metrics, tests and verdict rules were fixed before their runs in "
        "[PLAN.md](PLAN.md); every setting the runs read is pinned in `settings.json` (and "
        "`paper-exact.json` for stage 4). Spread: the sample standard deviation (ddof 1) over seeds.",
        "",
        "@@STAGES@@",
        "# The first pass (stage 0), condition by condition",
        "",
        f"Every run: `ncpdoom up` with 2 actors for exactly {budget} learner updates (`--max-updates`; "
        "the minutes each took are in the tables), seeds 0, 1, 2 (`learn.seed`, `actor.seed`), frames "
        "rendered as the paper's State node renders them (`env.frame_source=paper`: 320x240 RGB24, "
        "converted to gray with BT.601, area-resized to 85x85) in training and in both tests. Tests: "
        "the paper's protocol, 5 tests x 30 greedy episodes on seeds 12345-12349, the same for every "
        f"run; clean (σ 0) and with Gaussian noise σ {SIGMA} added to each RGB channel of the 320x240 "
        "frame before the gray conversion.",
        "",
        *noise_lines(),
        "Figures: mean ± sample standard deviation (ddof 1) over the seeds of each seed's 150-episode "
        "mean. Tests: Welch's unequal-variance t-test on the seeds' figures (n = 3 a side), two-sided; "
        "the tables give uncorrected p, the verdicts also Holm's correction over the three heads the "
        "paper compares. With 3 seeds only large gaps can reach p < 0.05. "
        "The loss σ0→σ50 is each seed's clean score minus its noisy score.",
        "",
    ]
    staged, staged_summary = stage_sections(root)
    at = lines.index("@@STAGES@@")
    lines[at : at + 1] = staged
    summary: dict[str, Any] = {"budget_updates": updates, "stages": staged_summary, "conditions": {}}
    for cond in CONDITIONS:
        runs = data[cond.folder]
        lines += [f"## {cond.title}", "", f"Training on {cond.training}.", ""]
        if not runs:
            lines += ["No finished runs yet.", ""]
            continue
        lines += [*head_table(runs), ""]
        if "ncp" in runs:
            tests = tests_against({m: r for m, r in runs.items() if m != "ncp"}, runs["ncp"])
            lines += ["NCP minus each other head (Welch's t-test):", "", *welch_table(tests, "ncp"), ""]
        lines += [verdict(runs, cond), ""]
        lines += [
            "### The paper's parameter constraint for the NCP: softplus (ncps's torch) against clip (Keras "
            "NonNeg)",
            "",
            *clip_section(root, cond, runs),
        ]
        lines += [
            "Training curves (success rate and steps per episode against env steps and wall minutes; "
            "mean of the seeds, range shaded); more in "
            f"[`{cond.folder}/report.md`]({cond.folder}/report.md):",
            "",
            f"![{cond.folder} curves]({cond.folder}/curves.png)",
            "",
        ]
        summary["conditions"][cond.folder] = {
            m: [
                {
                    "run": r.name,
                    "score_sigma0": r.figure("clean"),
                    "score_sigma50": r.figure("noisy"),
                    "success_sigma0": r.figure("clean", "success_rate"),
                    "success_sigma50": r.figure("noisy", "success_rate"),
                    "updates": r.counters.get("updates"),
                    "minutes": r.state.get("trained_minutes"),
                }
                for r in rs
            ]
            for m, rs in runs.items()
        }
    figure = scores_figure(root, data)
    if figure is not None:
        lines += ["## Scores per seed", "", f"![{figure.name}]({figure.name})", ""]
    path = root / "report.md"
    write_text_atomic(path, "\n".join(lines))
    write_text_atomic(root / "results.json", json.dumps(summary, indent=2) + "\n")
    return path


PILOT_HEADS = ("ncp", "cfc", "lstm", "gru", "rnn", "rowwise")


def budget_rule(plateaus: Mapping[str, int | None], pilot_updates: int, last: bool) -> dict[str, Any]:
    """PLAN.md's stage 2: the largest plateau over the six heads, rounded up to the next 1,000 updates
    and at least 2,000; a head without one asks for the pilot to go on (``extend``), unless this is
    its ``last`` length, where the budget is the pilot's length and the head is named."""
    missing = [h for h in PILOT_HEADS if h not in plateaus]
    if missing:
        raise ValueError(f"the pilot has no curve for {', '.join(missing)}")
    none = [h for h in PILOT_HEADS if plateaus[h] is None]
    found = {h: u for h, u in plateaus.items() if u is not None}
    if none and not last:
        return {
            "updates": None,
            "extend": True,
            "plateaus": dict(plateaus),
            "why": f"no plateau yet: {', '.join(none)}",
        }
    if none:
        why = f"{', '.join(none)} had not plateaued within {pilot_updates:,} updates: the pilot's length"
        return {"updates": pilot_updates, "extend": False, "plateaus": dict(plateaus), "why": why}
    top = max(found.values())
    updates = max(2000, math.ceil(top / 1000) * 1000)
    head = max(found, key=lambda h: found[h])
    why = f"the largest plateau, {head}'s at {top:,} updates, rounded up to the next 1,000, at least 2,000"
    return {"updates": updates, "extend": False, "plateaus": dict(plateaus), "why": why}


def write_budget(pilot: Path, pilot_updates: int, last: bool) -> dict[str, Any]:
    """Apply :func:`budget_rule` to the pilot's results.json (compare's curve plateaus) into budget.json."""
    results = json.loads((pilot / "results.json").read_text())
    plateaus = {h: e["curve"]["plateau_updates"] for h, e in results.items() if "curve" in e}
    budget = budget_rule(plateaus, pilot_updates, last) | {"pilot_updates": pilot_updates}
    write_text_atomic(pilot / "budget.json", json.dumps(budget, indent=2) + "\n")
    return budget


README_BEGIN = "<!-- paper-condition:begin (python -m services.experiments.paper_report --readme) -->"
README_END = "<!-- paper-condition:end -->"


def claims_line(stage: dict[str, Any]) -> str:
    """Each claim's verdict and the heads' means on its metric, from a stage's analysis."""
    heads: dict[str, list[dict[str, float]]] = stage["heads"]
    parts = []
    for family in plan.FAMILIES:
        means = {
            h: float(np.mean([seed[family.metric] for seed in heads[h]]))
            for h in ("ncp", *PAPER_HEADS[::-1])
            if h in heads
        }
        figures = ", ".join(f"{h} {v:.{family.digits}f}" for h, v in means.items())
        verdict = stage["claims"][family.claim]["verdict"]
        parts.append(f"{family.claim} ({family.metric}): **{verdict}** ({figures})")
    return "; ".join(parts) + "."


def readme_block(root: Path, readme_dir: Path) -> str:
    """The README's summary of the paper-condition verdict, from ROOT/results.json (written by
    :func:`build`), its links relative to ``readme_dir``."""
    summary = json.loads((root / "results.json").read_text())
    stages = summary.get("stages", {})
    where = Path(os.path.relpath(root, readme_dir)).as_posix()
    link = f"[report.md]({where}/report.md)"
    lines = [
        README_BEGIN,
        f"**The paper's condition** ({link}): every head trained on clean frames of the paper's state "
        "(320x240 RGB24, gray, 85x85) and tested clean and with noise of sigma 50, by a plan fixed "
        f"before its runs ([PLAN.md]({where}/PLAN.md); `bash {where}/run.sh`, "
        "resumable). Heads' figures: means over seeds; verdicts by the plan's rules (Welch, Holm per "
        "claim).",
        "",
    ]
    pilot = stages.get("pilot")
    if pilot is None:
        lines.append("- The pilot (learning curves that set the budget): not run yet.")
    else:
        b = pilot["budget_updates"]
        steps = pilot.get("budget_env_steps")
        at = (
            f", {steps:,.0f} agent steps, 1/{PAPER_STEPS / steps:.0f} of the paper's 1.5 million"
            if steps
            else ""
        )
        lines.append(
            f"- The pilot's learning curves (six heads, two seeds) set the budget: **{b:,} learner "
            f"updates**{at}, where every head's clean curve had plateaued."
        )
    for folder, title in (("main", "The main grid"), ("paper-exact", "The paper-exact arm")):
        stage = stages.get(folder)
        if stage is None:
            lines.append(f"- {title}: not run yet.")
            continue
        seeds = ", ".join(f"{h} {len(v)}" for h, v in stage["heads"].items())
        state = "complete" if stage.get("complete") else "**interim**, not the verdict"
        lines.append(f"- {title} ({state}; seeds: {seeds}): {claims_line(stage)}")
    first = stages.get("first-pass")
    if first is not None:
        lines.append(
            "- The first pass, before the plan (3 seeds, 800 updates, evaluation seeds 12345-12349): "
            + claims_line(first)
        )
    lines += ["", README_END]
    return "\n".join(lines)


def write_readme(readme: Path, root: Path) -> bool:
    """Replace the block between the markers in ``readme``; whether it changed."""
    text = readme.read_text()
    begin, end = text.index(README_BEGIN), text.index(README_END) + len(README_END)
    new = text[:begin] + readme_block(root, readme.parent) + text[end:]
    if new != text:
        write_text_atomic(readme, new)
    return new != text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", nargs="?", default=str(DEFAULT_ROOT), help=f"default {DEFAULT_ROOT}")
    parser.add_argument(
        "--budget",
        type=int,
        metavar="PILOT_UPDATES",
        help="apply the plan's budget rule to ROOT/pilot, trained for PILOT_UPDATES: write "
        "ROOT/pilot/budget.json and print the budget (or 'extend')",
    )
    parser.add_argument("--last", action="store_true", help="with --budget: the pilot's last length")
    parser.add_argument(
        "--readme",
        nargs="?",
        const="README.md",
        metavar="FILE",
        help="also rewrite the verdict's summary between the markers in FILE (default README.md)",
    )
    args = parser.parse_args(argv)
    if args.budget is not None:
        budget = write_budget(Path(args.root) / "pilot", args.budget, args.last)
        print("extend" if budget["extend"] else budget["updates"])
        return 0
    path = build(Path(args.root))
    print(f"paper_report: wrote {path}")
    if args.readme is not None and write_readme(Path(args.readme), Path(args.root)):
        print(f"paper_report: wrote {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
