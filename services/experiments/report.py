"""The report of ``ncpdoom compare``: the runs' evaluations read back, the statistics said in words
(the verdict, Welch's t-tests), the figures, ``report.md`` and ``results.json``.

Built from what the folder holds, so it can be rebuilt at any time (``compare --only-report``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.agent.models import parameter_table
from common.config import MODEL_NAMES, Config
from common.metrics.run_metrics import read_episodes_csv, score_decimals, write_text_atomic
from services.experiments.runs import RunSpec, read_curve, seed_list
from services.experiments.stats import fmt, format_p, mean_std, plateau, significant_gaps, welch

log = logging.getLogger("ncpdoom.compare")


def curves(run_dir: Path, window: int = 50, gap_s: float = 30.0) -> dict[str, np.ndarray] | None:
    """Training curves from episodes.csv: rolling success and steps against env steps and wall minutes.

    Env steps: the cumulative steps of finished episodes (all actors). Wall time: time since the first
    episode, with pauses longer than ``gap_s`` (between resumed pieces) cut out."""
    records, _ = read_episodes_csv(run_dir / "episodes.csv")
    records = sorted((r for r in records if not r.aborted), key=lambda r: r.time)
    if len(records) < 2:
        return None
    t = np.array([r.time for r in records])
    dt = np.clip(np.diff(t, prepend=t[0]), 0, gap_s)
    success = np.array([r.success for r in records], dtype=float)
    steps = np.array([r.steps for r in records], dtype=float)
    w = max(1, min(window, len(records)))
    kernel = np.ones(w)
    norm = np.convolve(np.ones(len(records)), kernel)[: len(records)]
    return {
        "env_steps": np.cumsum(steps),
        "minutes": np.cumsum(dt) / 60,
        "success": np.convolve(success, kernel)[: len(records)] / norm,
        "steps": np.convolve(steps, kernel)[: len(records)] / norm,
    }


def seeds_text(n: int) -> str:
    return "1 seed" if n == 1 else f"{n} seeds"


def seed_range(seeds: range) -> str:
    return f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}..{seeds[-1]}"


def seed_scores(results: dict[str, dict[str, Any]], model: str, cond: str, field: str = "mean_score") -> list:
    return [e["overall"][field] for e in results[model][cond]]


def score_digits(results: dict[str, dict[str, Any]]) -> int:
    """Decimals for the report's game scores, by the largest seed mean (``score_decimals``)."""
    scores = [
        abs(e["overall"]["mean_score"]) for r in results.values() for c in ("clean", "noisy") for e in r[c]
    ]
    return score_decimals(max(scores, default=10.0))


def welch_rows(results: dict[str, dict[str, Any]], sigma: float, against: str = "ncp") -> list[str]:
    """A markdown table: ``against`` minus each other head, clean and noisy, with Welch's t-test."""
    if against not in results or not results[against]["clean"]:
        return []
    rows = [
        f"| {against} minus | score clean | score sigma {sigma:g} | success clean "
        f"| success sigma {sigma:g} |",
        "|---|---:|---:|---:|---:|",
    ]
    score_d = score_digits(results)
    for m in results:
        if m == against or not results[m]["clean"]:
            continue
        cells = []
        for field in ("mean_score", "success_rate"):
            for cond in ("clean", "noisy"):
                w = welch(seed_scores(results, against, cond, field), seed_scores(results, m, cond, field))
                digits = score_d if field == "mean_score" else 3
                cells.append(f"{w.diff:+.{digits}f} (p {format_p(w.p)})" if not math.isnan(w.diff) else "–")
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    return rows


def collect(models: list[str], seeds: range, root: Path, sigma: float) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for m in models:
        entry: dict[str, Any] = {"clean": [], "noisy": [], "runs": [], "missing": []}
        for s in seeds:
            spec = RunSpec(m, s, root)
            clean, noisy = (_read(spec.dir / f"eval-sigma{x:g}.json") for x in (0.0, sigma))
            state = spec.state()
            entry["runs"].append({"spec": spec, "state": state, "clean": clean, "noisy": noisy})
            if clean is None or noisy is None or not state.get("done"):
                entry["missing"].append(spec.name)
            if clean is not None:
                entry["clean"].append(clean)
            if noisy is not None:
                entry["noisy"].append(noisy)
        out[m] = entry
    return out


def _read(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def curve_series(
    curves: list[dict[str, Any]], sigma: float, field: str = "mean_score"
) -> tuple[list[int], list[list[float]], list[list[int]]]:
    """A head's learning curves at one sigma: the union of their update counts, and for each run its
    value at each of them (nan where it has none) and its env steps (-1 where unknown)."""
    key = f"{sigma:g}"
    updates = sorted({int(p["updates"]) for c in curves for p in c["points"] if p.get("updates") is not None})
    values, steps = [], []
    for c in curves:
        by = {int(p["updates"]): p for p in c["points"] if p.get("updates") is not None}
        cells = [by[u]["sigma"].get(key) if u in by else None for u in updates]
        values.append([float(cell[field]) if cell else math.nan for cell in cells])
        steps.append([int(by[u].get("env_steps") or -1) if u in by else -1 for u in updates])
    return updates, values, steps


def seed_mean(values: list[list[float]]) -> list[float]:
    """The mean over runs at each point, of the runs that have one (nan where none has)."""
    out = []
    for column in zip(*values):
        known = [v for v in column if not math.isnan(v)]
        out.append(float(np.mean(known)) if known else math.nan)
    return out


def collect_curves(results: dict[str, dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Each head's runs' curve.json (heads without any left out)."""
    out = {}
    for m, entry in results.items():
        found = [c for r in entry["runs"] if (c := read_curve(r["spec"])) is not None and c["points"]]
        if found:
            out[m] = found
    return out


def plateaus(
    curves: dict[str, list[dict[str, Any]]], share: float, points: int
) -> tuple[dict[str, int | None], float]:
    """Each head's plateau (:func:`~services.experiments.stats.plateau`) on the mean over its seeds of
    the clean mean score, with the tolerance ``share`` of the span of all heads' mean clean curves;
    and that tolerance."""
    means = {}
    for m, cs in curves.items():
        updates, values, _ = curve_series(cs, 0.0)
        means[m] = (updates, seed_mean(values))
    known = [v for _, ys in means.values() for v in ys if not math.isnan(v)]
    tolerance = share * (max(known) - min(known)) if known else 0.0
    return {m: plateau(u, ys, tolerance, points) for m, (u, ys) in means.items()}, tolerance


def curve_figure(
    curves: dict[str, list[dict[str, Any]]], root: Path, sigma: float, found: dict[str, int | None]
) -> str:
    """``curves-eval.png``: the mean clean and noisy score (top) and success rate (bottom) against
    learner updates, each seed faint, each head's plateau (``found``) a dotted line."""
    import matplotlib

    from services.experiments.plots import plt, save

    colors = dict(zip(MODEL_NAMES, matplotlib.color_sequences["tab10"]))
    fig, axes = plt.subplots(2, 2, figsize=(13, 8), sharex=True)
    rows = (("mean_score", "mean game score"), ("success_rate", "success rate"))
    for (field, ylabel), row in zip(rows, axes):
        for ax, cond, title in ((row[0], 0.0, "clean"), (row[1], sigma, f"noise sigma {sigma:g}")):
            for m, cs in curves.items():
                updates, values, _ = curve_series(cs, cond, field)
                for ys in values:
                    ax.plot(updates, ys, color=colors[m], lw=0.8, alpha=0.4)
                at = found.get(m)
                label = f"{m} ({seeds_text(len(cs))}; " + (
                    f"plateau {at:,})" if at is not None else "no plateau)"
                )
                ax.plot(updates, seed_mean(values), color=colors[m], lw=1.8, marker="o", ms=3, label=label)
                if at is not None:
                    ax.axvline(at, color=colors[m], ls=":", lw=1.2)
            ax.set(ylabel=ylabel, title=f"{ylabel}, {title}")
            ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set(xlabel="learner updates")
    axes[0][0].legend(fontsize=8)
    protocol = next(iter(curves.values()))[0]["protocol"]
    fig.suptitle(
        f"learning curves: greedy tests of the snapshots, {protocol['tests']} x {protocol['episodes']} "
        "episodes per point (bold: mean over seeds; faint: each seed; dotted: where the clean mean plateaus)",
        fontsize=10,
    )
    fig.tight_layout()
    return save(fig, root / "curves-eval.png").name


def curve_lines(curves: dict[str, list[dict[str, Any]]], args: argparse.Namespace, sigma: float) -> list[str]:
    """The report's learning-curve section: the protocol, each head's plateau, the table of means."""
    if not curves:
        return []
    found, tolerance = plateaus(curves, args.plateau_tolerance, args.plateau_points)
    protocol = next(iter(curves.values()))[0]["protocol"]
    d = score_digits_of(curves, sigma)
    lines = [
        "## Learning curves",
        "",
        f"Each run's learner kept a snapshot of its weights every {args.curve_every:,} updates "
        "(`learn.snapshot_every`); each snapshot and the final checkpoint (the last point) tested greedily, "
        f"{protocol['tests']} x {protocol['episodes']} episodes (test i on seed {protocol['seed']} + i: "
        f"the final protocol's first seeds), clean and at sigma {sigma:g}. The table: mean ± sample std "
        "over seeds (`runs/<run>/curve.json`).",
        "",
        "Plateau rule (`services.experiments.stats.plateau`), on the mean over seeds of the clean mean "
        f"score: the first update count at which the best score so far is within {tolerance:.{d}f} "
        f"({args.plateau_tolerance:g} of the span of all heads' mean clean curves) of the curve's best, "
        f"with at least {args.plateau_points} points after it.",
        "",
    ]
    for m in curves:
        u = found[m]
        lines.append(
            f"- {m}: " + (f"plateau at {u:,} updates" if u is not None else "no plateau within the budget")
        )
    lines += [
        "",
        f"| model | updates | seeds | env steps | score clean | score sigma {sigma:g} | success clean "
        f"| success sigma {sigma:g} | steps clean | steps sigma {sigma:g} |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m, cs in curves.items():
        table = {
            (cond, field): curve_series(cs, cond, field)
            for cond in (0.0, sigma)
            for field in ("mean_score", "success_rate", "mean_steps")
        }
        updates, clean, steps = table[(0.0, "mean_score")]
        for i, u in enumerate(updates):
            seeds = sum(not math.isnan(v[i]) for v in clean)
            env = [s[i] for s in steps if s[i] >= 0]
            cells = [f"{u:,}", str(seeds), f"{np.mean(env):,.0f}" if env else "–"]
            for field, digits in (("mean_score", d), ("success_rate", 3), ("mean_steps", 1)):
                for cond in (0.0, sigma):
                    column = [v[i] for v in table[(cond, field)][1] if not math.isnan(v[i])]
                    cells.append(fmt(column, digits))
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def score_digits_of(curves: dict[str, list[dict[str, Any]]], sigma: float) -> int:
    """Decimals for the curve scores, by the largest (``score_decimals``)."""
    scores = [
        abs(v)
        for cs in curves.values()
        for c in (0.0, sigma)
        for ys in curve_series(cs, c)[1]
        for v in ys
        if not math.isnan(v)
    ]
    return score_decimals(max(scores, default=10.0))


def figures(results: dict[str, dict[str, Any]], root: Path, sigma: float) -> list[str]:
    import matplotlib

    from services.experiments.plots import band, plt, save

    made = []
    colors = dict(zip(MODEL_NAMES, matplotlib.color_sequences["tab10"]))
    per_model = {
        m: [c for r in entry["runs"] if (c := curves(r["spec"].dir)) is not None]
        for m, entry in results.items()
    }
    if not any(per_model.values()):  # no episodes.csv(.gz) kept: leave an older curves.png as it is
        log.warning("no runs/*/episodes.csv(.gz) under %s: curves.png not redrawn", root)
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    for m, series in per_model.items():
        if not series:
            continue
        for row, key in enumerate(("success", "steps")):
            for col, xkey in enumerate(("env_steps", "minutes")):
                grid = np.linspace(0, min(c[xkey][-1] for c in series), 200)
                ys = [np.interp(grid, c[xkey], c[key]) for c in series]
                band(axes[row, col], grid, ys, f"{m} ({seeds_text(len(series))})", colors[m])
    xlabels = ("environment steps (finished episodes)", "wall minutes since the first episode (pauses cut)")
    for col, xlabel in enumerate(xlabels):
        axes[0, col].set(xlabel=xlabel, ylabel="success rate (rolling 50 episodes)", ylim=(0, 1.02))
        axes[1, col].set(xlabel=xlabel, ylabel="steps per episode (rolling 50)")
    if any(per_model.values()):  # a legend of no curves is a matplotlib warning
        axes[0, 0].legend(fontsize=8)
    fig.suptitle(
        "training curves (exploring actors and greedy evaluation episodes; mean of seeds, range shaded)"
    )
    fig.tight_layout()
    if any(per_model.values()):
        made.append(save(fig, root / "curves.png").name)
    else:
        plt.close(fig)
        if (root / "curves.png").is_file():
            made.append("curves.png")

    names = [m for m, e in results.items() if e["clean"] or e["noisy"]]
    if not names:
        return made
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, field, title in (
        (axes[0], "success_rate", "success rate"),
        (axes[1], "mean_steps", "mean steps to the end"),
        (axes[2], "mean_score", "mean game score"),
    ):
        for k, (cond, label) in enumerate((("clean", "clean"), ("noisy", f"noise sigma {sigma:g}"))):
            vals = [mean_std([e["overall"][field] for e in results[m][cond]]) for m in names]
            means, stds = [v[0] for v in vals], [v[1] for v in vals]
            color = ("tab:blue", "tab:orange")[k]
            ax.bar(x + (k - 0.5) * 0.38, means, 0.38, yerr=stds, capsize=3, label=label, color=color)
        ax.set_xticks(x, names)
        ax.set_title(f"{title} (5 x 30 episodes; error bar: std over seeds)", fontsize=9)
    axes[0].set_ylim(0, 1.05)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    made.append(save(fig, root / "bars.png").name)

    fig, axes = plt.subplots(1, 2, figsize=(14, 4.2))
    for ax, key in zip(axes, ("score", "steps")):
        data, labels, cols = [], [], []
        for m in names:
            for cond, box_color in (("clean", "tab:blue"), ("noisy", "tab:orange")):
                eps = [ep[key] for e in results[m][cond] for ep in e.get("episodes", [])]
                data.append(eps or [np.nan])
                labels.append(f"{m}\n{'clean' if cond == 'clean' else f's{sigma:g}'}")
                cols.append(box_color)
        box = ax.boxplot(data, tick_labels=labels, patch_artist=True)
        for patch, box_color in zip(box["boxes"], cols):
            patch.set_facecolor(box_color)
            patch.set_alpha(0.5)
        ax.set_title(f"{key} per evaluation episode (all seeds pooled)", fontsize=9)
        ax.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    made.append(save(fig, root / "box.png").name)
    return made


def verdict(results: dict[str, dict[str, Any]], sigma: float) -> list[str]:
    """Which model won, said plainly, with the spread that qualifies it."""
    lines = []
    d = score_digits(results)

    def ms(m: float, s: float) -> str:
        return f"{m:.{d}f}" if math.isnan(s) else f"{m:.{d}f} ± {s:.{d}f}"

    def over(model: str, cond: str) -> str:
        return " over seeds" if len(results[model][cond]) > 1 else ", one seed"

    def score(runs: list[dict[str, Any]]) -> tuple[float, float]:
        return mean_std([e["overall"]["mean_score"] for e in runs])

    scored = {
        m: (score(r["noisy"]), score(r["clean"])) for m, r in results.items() if r["noisy"] and r["clean"]
    }
    if not scored:
        return ["No model has been evaluated yet: no winner to name."]
    if len(scored) == 1:  # nothing to rank: say what was measured, and that it compares nothing
        (only,) = scored
        (nm, ns), (cm, cs) = scored[only]
        return [
            f"Only {only} was trained here, so this report names no winner and cannot test the paper's "
            f"claim. Mean game score{over(only, 'clean')}: clean {ms(cm, cs)}, with noise sigma {sigma:g} "
            f"{ms(nm, ns)} (a loss of {cm - nm:.{d}f} to noise)."
        ]
    for label, idx in ((f"with noise sigma {sigma:g}", 0), ("clean", 1)):
        ranked = sorted(scored, key=lambda m: -scored[m][idx][0])
        best = ranked[0]
        (bm, bs) = scored[best][idx]
        cond = ("noisy", "clean")[idx]
        text = f"**{label}**: {best} scored highest ({ms(bm, bs)}{over(best, cond)})"
        if len(ranked) > 1:
            second = ranked[1]
            sm, ss = scored[second][idx]
            test = welch(seed_scores(results, best, cond), seed_scores(results, second, cond))
            text += f", ahead of {second} ({ms(sm, ss)})"
            if math.isnan(test.p):
                text += "; too few seeds (or no spread) for a test of the gap."
            elif test.p < 0.05:
                text += f"; Welch's t-test: p {format_p(test.p)}, a significant gap at 0.05."
            else:
                text += f"; Welch's t-test: p {format_p(test.p)}, not significant at 0.05: not a clear win."
        lines.append(text)
        lines.append("Ranking: " + " > ".join(f"{m} {scored[m][idx][0]:.{d}f}" for m in ranked) + ".")
    drops = {m: scored[m][1][0] - scored[m][0][0] for m in scored}
    # Only a model that plays well on clean frames can show resilience: one that never learned the task
    # may even score higher under noise (noise changes what a broken policy does, not how badly).
    solved = [
        m for m in drops if mean_std([e["overall"]["success_rate"] for e in results[m]["clean"]])[0] >= 0.9
    ]
    text = "Loss of mean score from clean to noisy: " + ", ".join(
        f"{m} {drops[m]:+.{d}f}" for m in sorted(drops, key=lambda m: drops[m])
    )
    if solved:
        robust = min(solved, key=lambda m: drops[m])
        unsolved = sorted(set(drops) - set(solved))
        text += f" (least affected of the models with clean success >= 0.9: {robust}"
        text += f"; {', '.join(unsolved)} never learned the task clean)." if unsolved else ")."
    else:  # noise cannot show the resilience of a policy that fails clean
        text += " (no model reached clean success 0.9, so none shows resilience)."
    lines.append(text)
    if "ncp" in scored and len(scored) > 1:
        noisy_rank = sorted(scored, key=lambda m: -scored[m][0][0]).index("ncp") + 1
        tests = {
            m: welch(seed_scores(results, "ncp", "noisy"), seed_scores(results, m, "noisy"))
            for m in scored
            if m != "ncp"
        }
        better = sorted(m for m, w in tests.items() if w.p < 0.05 and w.diff > 0)
        worse = sorted(m for m, w in tests.items() if w.p < 0.05 and w.diff < 0)
        text = (
            f"The paper claims the NCP is the most noise-resilient. Here ncp ranked {noisy_rank} of "
            f"{len(scored)} by mean score under noise; by Welch's t-test at 0.05 it "
            + significant_gaps("scored", (("higher", better), ("lower", worse)))
        )
        if not worse and better == sorted(tests):
            text += ", which agrees with that claim."
        elif worse:
            text += ", which contradicts that claim for those heads."
        elif better:
            text += "; the other gaps are not significant with these seeds: the data neither supports nor "
            text += "refutes the claim against those heads."
        else:
            text += ": with these seeds the data neither supports nor refutes the claim."
        lines.append(text)
    return lines


def goal_check(results: dict[str, dict[str, Any]], sigma: float) -> list[str]:
    r = results.get("ncp")
    if not r or not r["clean"] or not r["noisy"]:
        return []
    out = []
    for cond, succ_goal, score_goal in (("clean", 0.99, 70.0), ("noisy", 0.95, 60.0)):
        for e in r[cond]:
            o = e["overall"]
            ok = o["success_rate"] >= succ_goal and o["mean_score"] >= score_goal
            out.append(
                f"- ncp seed {e.get('train_seed', '?')} {cond}: success {o['success_rate']:.3f} (goal >= "
                f"{succ_goal}), score {o['mean_score']:.1f} (goal >= {score_goal:g}): "
                + ("met" if ok else "NOT met")
            )
    return out


def made_by() -> str:
    """This command line without the flags that only rebuild the report (what trained the runs)."""
    return " ".join(shlex.quote(a) for a in sys.argv[1:] if a not in ("--only-report", "--no-train"))


def tested_frames(results: dict[str, dict[str, Any]]) -> str:
    """Where the evaluations put their noise, from their JSONs (one without ``noise`` put it on the
    160x120 GRAY8 render, the noise test of the first reports)."""
    for entry in results.values():
        for e in entry["noisy"]:
            spec = e.get("noise")
            if spec is None:
                return "on the 160x120 GRAY8 render (the noise test of the first reports)"
            clean = (
                "clean tests on the same frame source"
                if e.get("frame_source") == "paper"
                else ("clean tests on the training render")
            )
            return f"on the {spec['width']}x{spec['height']} {spec['format']} frame; {clean}"
    return ""


def training_noise(env: dict[str, Any]) -> str:
    """How the training frames were noised, in words."""
    source = env.get("frame_source", "render")  # a config without frame_source trained on the render
    if source == "auto":
        source = (
            "paper"
            if max(float(env["noise_sigma"]), float(env.get("noise_sigma_max") or 0)) > 0
            else "render"
        )
    where = {
        "paper": ", rendered as the paper's state (320x240 RGB24, then gray)",
        "render": f", rendered as {env.get('resolution', '160x120')} GRAY8",
    }.get(source, "")
    return _training_noise(env) + where


def _training_noise(env: dict[str, Any]) -> str:
    low, high = float(env["noise_sigma"]), float(env.get("noise_sigma_max") or 0.0)
    if high > low:
        return (
            f"training on noisy frames: each episode draws its pixel-noise sigma uniformly from "
            f"[{low:g}, {high:g}] (`env.noise_sigma_max={high:g}`)"
        )
    if low > 0:
        return f"training on noisy frames, sigma {low:g}"
    return "training on clean frames"


def budget_text(args: argparse.Namespace) -> str:
    parts = []
    if args.budget_updates is not None:
        parts.append(f"{args.budget_updates:,} learner updates")
    if args.budget_minutes is not None:
        parts.append(f"{args.budget_minutes:g} wall minutes" + (" at most" if parts else ""))
    return ", ".join(parts)


def report(args: argparse.Namespace, cfg: Config, models: list[str], root: Path) -> Path:
    sigma = args.noise_sigma
    results = collect(models, seed_list(args), root, sigma)
    made = figures(results, root, sigma)
    curves = collect_curves(results)
    if curves:
        found, _ = plateaus(curves, args.plateau_tolerance, args.plateau_points)
        made.append(curve_figure(curves, root, sigma, found))
    train_cfg = cfg.to_dict()
    lines = [
        f"# Model comparison on ViZDoom {cfg.env.scenario}",
        "",
        f"Made by `ncpdoom {made_by()}` (report rebuilt {time.strftime('%Y-%m-%d %H:%M')}).",
        "",
        f"Each model trained through `ncpdoom up` (actors: {args.actors}, its own router) for "
        f"{budget_text(args)} per seed, {seed_range(seed_list(args))} "
        "(`learn.seed`, `actor.seed`), "
        f"frame_skip {train_cfg['env']['frame_skip']}, training reward `{train_cfg['env']['reward']}`, "
        + training_noise(train_cfg["env"])
        + f". Evaluation: the paper's protocol, {args.tests} tests x {args.episodes} greedy episodes on "
        f"seeds {args.eval_seed}.. (the same for every model), clean and with Gaussian pixel noise "
        f"sigma {sigma:g} " + tested_frames(results) + ".",
        "",
        "## Verdict",
        "",
        *verdict(results, sigma),
        "",
    ]
    goals = goal_check(results, sigma) if cfg.env.scenario == "basic" else []  # basic's thresholds
    if goals:
        lines += [
            "Goal for ncp (clean success >= 0.99 and score >= 70; noisy success >= 0.95 and score >= 60):",
            "",
            *goals,
            "",
        ]
    pending = [n for e in results.values() for n in e["missing"]]
    if pending:
        lines += [f"**Incomplete**: not yet trained and evaluated: {', '.join(pending)}.", ""]
    lines += ["## Network sizes (trainable parameters; the paper's Table 3)", ""]
    lines += [
        "| model | head | state | CNN | head params | total | synapses |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for row in parameter_table(cfg.model, cfg.env.frame_size, cfg.env.num_actions):
        if row[0] in models:
            lines.append("| " + " | ".join(str(v) for v in row) + " |")
    lines += [
        "",
        f"## Results (mean ± sample std over seeds of each seed's {args.tests * args.episodes}-episode "
        "figure)",
        "",
        "| model | seeds | success clean | success noisy | steps clean | steps noisy "
        "| score clean | score noisy |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    d = score_digits(results)  # one scale for every score in the report
    for m, e in results.items():
        cells = [str(len(e["clean"]))]
        for field, digits in (("success_rate", 3), ("mean_steps", 1), ("mean_score", d)):
            for cond in ("clean", "noisy"):
                cells.append(fmt([x["overall"][field] for x in e[cond]], digits))
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    stats_rows = welch_rows(results, sigma)
    if stats_rows:
        lines += [
            "",
            "### ncp against each other head (difference of seed means; Welch's t-test, two-sided)",
            "",
            *stats_rows,
        ]
    lines += [
        "",
        "### Per run",
        "",
        "| run | minutes trained | env steps | updates | success clean/noisy | score clean/noisy |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for e in results.values():
        for r in e["runs"]:
            c, n, st = r["clean"], r["noisy"], r["state"]
            counters = (c or n or {}).get("checkpoint_counters", {})
            sc = (
                f"{c['overall']['success_rate']:.3f} / {n['overall']['success_rate']:.3f}" if c and n else "–"
            )
            ss = (
                f"{c['overall']['mean_score']:.{d}f} / {n['overall']['mean_score']:.{d}f}" if c and n else "–"
            )
            lines.append(
                f"| {r['spec'].name} | {st.get('trained_minutes', 0):.1f} | "
                f"{counters.get('env_steps', '–')} | {counters.get('updates', '–')} | {sc} | {ss} |"
            )
    lines += ["", *curve_lines(curves, args, sigma)]
    lines += ["## Figures", ""]
    captions = {
        "curves-eval.png": "Learning curves: mean game score and success rate of the snapshots against "
        f"learner updates, clean and at sigma {sigma:g}.",
        "curves.png": "Training curves: success rate and steps per episode against env steps and wall time.",
        "bars.png": "Clean vs noisy: success rate, mean steps and mean score per model.",
        "box.png": "Distribution of game score and steps per evaluation episode.",
    }
    for name in made:
        lines += [f"![{name}]({name})", "", captions.get(name, ""), ""]
    lines += ["Raw figures: `runs/<model>-s<seed>/eval-sigma*.json`, `episodes.csv`, `compare-run.json`.", ""]
    path = root / "report.md"
    write_text_atomic(path, "\n".join(lines))
    summary = {
        m: {
            "clean": [x["overall"] for x in e["clean"]],
            "noisy": [x["overall"] for x in e["noisy"]],
            "missing": e["missing"],
        }
        for m, e in results.items()
    }
    if curves:
        found, tolerance = plateaus(curves, args.plateau_tolerance, args.plateau_points)
        for m, cs in curves.items():
            series = {}
            for level in (0.0, sigma):
                updates, values, _ = curve_series(cs, level)
                series[f"{level:g}"] = seed_mean(values)
            summary[m]["curve"] = {
                "updates": updates,
                "mean_score": series,
                "plateau_updates": found[m],
                "plateau_tolerance": tolerance,
            }
    write_text_atomic(root / "results.json", json.dumps(summary, indent=2) + "\n")
    return path
