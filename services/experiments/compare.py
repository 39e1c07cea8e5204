"""``ncpdoom compare``: train every head through the real distributed system, test each, report.

For each seed and model (seed-major, so a partial report already compares all models on seed 0):
``ncpdoom up`` in a subprocess (its own run dir ``OUT/runs/<model>-s<seed>``, its own router on a free
port, ``learn.seed`` and ``actor.seed`` set to the seed, the same ``--budget-minutes`` of wall time for
all), then the paper's protocol on the run's ``latest.pt``: 5 tests x 30 episodes clean and with
sigma 50 noise (the same evaluation seeds for every model). Finally ``OUT/report.md`` with the
parameter table, clean and noisy results side by side, training curves and bar/box plots.

Resumable: each run keeps ``compare-run.json`` (budget, minutes trained so far, done). Rerunning
skips finished runs, continues interrupted ones for the rest of their budget (``up`` resumes from the
checkpoint), reuses evaluations of unchanged checkpoints, and rebuilds the report from what exists,
so a long comparison can be built in pieces (``--only-report`` trains and evaluates nothing).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import math
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from common.agent.models import parameter_table
from common.config import MODEL_NAMES, Config
from common.learning.checkpoint import CheckpointError, checkpoint_dir, scenario_of_config
from common.metrics.run_metrics import read_episodes_csv, score_decimals, write_text_atomic
from services import procs
from services.bus import free_tcp_endpoint
from services.experiments.stats import fmt, format_p, mean_std, significant_gaps, welch
from services.flags import config_from_args, scenario_overrides

log = logging.getLogger("ncpdoom.compare")
STATE = "compare-run.json"
EVAL_SEED = 12345
MIN_PIECE_MINUTES = 0.2  # a remainder shorter than this counts as done (up needs ~10 s to start)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", default=",".join(MODEL_NAMES), help="comma-separated (default: all six)")
    parser.add_argument(
        "--budget-minutes",
        type=float,
        default=None,
        help="wall minutes of `up` per run (with --budget-updates: a cap on each run's minutes)",
    )
    parser.add_argument(
        "--budget-updates",
        type=int,
        default=None,
        help="learner updates per run, exact (`up --max-updates`): the same budget for every head",
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..K-1 per model (default 3)")
    parser.add_argument("--out", required=True, metavar="DIR", help="report folder (runs/ inside)")
    parser.add_argument("--actors", type=int, default=2, help="actor processes per run (default 2)")
    parser.add_argument("--tests", type=int, default=5, help="evaluation tests (default 5)")
    parser.add_argument("--episodes", type=int, default=30, help="episodes per test (default 30)")
    parser.add_argument("--noise-sigma", type=float, default=50.0, help="the noise test's sigma (default 50)")
    parser.add_argument(
        "--eval-frame-source",
        choices=("auto", "paper", "render"),
        default="auto",
        help="the evaluation frames (`eval --frame-source`): 'auto' (default) tests clean on the training "
        "render and noisy on the paper's 320x240 RGB24 state; 'paper' tests both on the paper's state",
    )
    parser.add_argument("--only-report", action="store_true", help="train and evaluate nothing")
    parser.add_argument("--no-train", action="store_true", help="evaluate and report what is trained")


@dataclass
class RunSpec:
    model: str
    seed: int
    root: Path

    @property
    def name(self) -> str:
        return f"{self.model}-s{self.seed}"

    @property
    def dir(self) -> Path:
        return self.root / "runs" / self.name

    @property
    def checkpoint(self) -> Path:
        return checkpoint_dir(self.dir) / "latest.pt"

    def state(self) -> dict[str, Any]:
        try:
            return json.loads((self.dir / STATE).read_text())
        except (OSError, ValueError):
            return {"model": self.model, "seed": self.seed, "trained_minutes": 0.0, "done": False}

    def save_state(self, state: dict[str, Any]) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.dir / STATE, json.dumps(state, indent=2) + "\n")


def parse_models(text: str) -> list[str]:
    models = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in models if m not in MODEL_NAMES]
    if bad or not models:
        raise ValueError(f"--models: unknown {bad or text!r}; choose from {', '.join(MODEL_NAMES)}")
    return list(dict.fromkeys(models))


# --------------------------------------------------------------------------------------------- training


def up_command(spec: RunSpec, minutes: float, args: argparse.Namespace) -> list[str]:
    cmd = [sys.executable, "-m", "services.cli", "up", "--model", spec.model, "--run-dir", str(spec.dir)]
    cmd += ["--router", free_tcp_endpoint(), "--actors", str(args.actors), "--print-every", "30"]
    cmd += ["--final-eval-tests", "0"]  # compare evaluates each run itself, clean and noisy
    if math.isfinite(minutes):
        cmd += ["--max-minutes", f"{minutes:.4f}"]
    if args.budget_updates is not None:
        cmd += ["--max-updates", str(args.budget_updates)]
    if args.config:
        cmd += ["--config", args.config]
    for override in [
        *args.overrides,
        *scenario_overrides(args),
        f"learn.seed={spec.seed}",
        f"actor.seed={spec.seed}",
        f"net.run={spec.name}",
    ]:
        cmd += ["--set", override]
    return cmd


def train(spec: RunSpec, budget: float, args: argparse.Namespace) -> str:
    """Train ``spec`` up to ``budget`` minutes (inf: none) and ``--budget-updates`` in total; returns
    "done", "skipped" or "failed ..."."""
    state = spec.state()
    trained = float(state.get("trained_minutes", 0.0))
    budget_updates = args.budget_updates
    if state.get("budget_minutes") not in (None, budget):
        log.warning("%s: budget was %s min, now %s min", spec.name, state["budget_minutes"], budget)
    remaining = budget - trained
    spent = remaining < MIN_PIECE_MINUTES
    if budget_updates is not None:  # an update budget: done once the learner stopped at it
        spent = spent or bool(state.get("done") and state.get("budget_updates") == budget_updates)
    if spent and spec.checkpoint.is_file():
        if not state.get("done"):
            spec.save_state({**state, "budget_minutes": budget, "done": True})
        return "skipped"
    cmd = up_command(spec, remaining, args)
    spec.dir.mkdir(parents=True, exist_ok=True)
    state.update(
        budget_minutes=budget, budget_updates=budget_updates, done=False, command=shlex.join(cmd[1:])
    )
    spec.save_state(state)
    what = f"{remaining:.2f} min ({trained:.2f} of {budget:g} done)" if math.isfinite(budget) else ""
    if budget_updates is not None:
        what = f"up to {budget_updates} learner updates" + (f", at most {what}" if what else "")
    tqdm.write(f"compare: training {spec.name} for {what}")
    started = time.monotonic()
    with open(spec.dir / "up.log", "ab") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            while proc.poll() is None:
                time.sleep(1.0)
                spec.save_state({**state, "trained_minutes": trained + (time.monotonic() - started) / 60})
        except BaseException:  # Ctrl-C or SIGTERM: let `up` stop its children in order (it checkpoints)
            procs.ignore_sigterm()  # a second one must not cut this short (the caller restores it)
            proc.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(60)
            if proc.poll() is None:
                proc.kill()
            spec.save_state({**state, "trained_minutes": trained + (time.monotonic() - started) / 60})
            raise
    trained += (time.monotonic() - started) / 60
    ok = proc.returncode == 0 and spec.checkpoint.is_file()
    spec.save_state({**state, "trained_minutes": trained, "done": ok, "returncode": proc.returncode})
    return "done" if ok else f"failed (exit {proc.returncode}; see {spec.dir / 'up.log'})"


# --------------------------------------------------------------------------------------------- evaluation


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def evaluate_run(
    spec: RunSpec, sigma: float, args: argparse.Namespace, scenario: str
) -> dict[str, Any] | None:
    """The paper's protocol on the run's latest checkpoint; cached per checkpoint digest."""
    from services.experiments import sources
    from services.experiments.eval import evaluate_loaded, write_json

    if not spec.checkpoint.is_file():
        return None
    out = spec.dir / f"eval-sigma{sigma:g}.json"
    digest = file_digest(spec.checkpoint)
    source = args.eval_frame_source
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        cached = json.loads(out.read_text())
        same = cached.get("checkpoint_sha256") == digest and len(cached["tests"]) == args.tests
        same = same and cached["frame_source"] == source
        if same and cached["tests"][0]["episodes"] == args.episodes:
            return cached
    if args.only_report:
        return None
    try:
        noise = [f"env.noise_sigma={sigma}", "env.noise_sigma_max=0", f"env.frame_source={source}"]
        # The report's scenario, so that a checkpoint of another one is refused, not evaluated as its own.
        loaded = sources.from_checkpoint(spec.checkpoint, [*noise, f"env.scenario={scenario}"])
    except CheckpointError as exc:
        log.error("%s", exc)
        return None
    tqdm.write(f"compare: evaluating {spec.name}, sigma {sigma:g}")
    report = evaluate_loaded(loaded, tests=args.tests, episodes=args.episodes, seed=EVAL_SEED, progress=False)
    report.extra.update(checkpoint_sha256=digest, run=spec.name, seed=EVAL_SEED, train_seed=spec.seed)
    return write_json(report, out)


# --------------------------------------------------------------------------------------------- curves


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


# --------------------------------------------------------------------------------------------- report


def seeds_text(n: int) -> str:
    return "1 seed" if n == 1 else f"{n} seeds"


def seed_range(n: int) -> str:
    return "seed 0" if n == 1 else f"seeds 0..{n - 1}"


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


def collect(models: list[str], seeds: int, root: Path, sigma: float) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for m in models:
        entry: dict[str, Any] = {"clean": [], "noisy": [], "runs": [], "missing": []}
        for s in range(seeds):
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
    """Where the evaluations put their noise, from their JSONs (those before issue 15 have no ``noise``)."""
    for entry in results.values():
        for e in entry["noisy"]:
            spec = e.get("noise")
            if spec is None:
                return "on the 160x120 GRAY8 render (the noise test before issue 15)"
            clean = (
                "clean tests on the same frame source"
                if e.get("frame_source") == "paper"
                else ("clean tests on the training render")
            )
            return f"on the {spec['width']}x{spec['height']} {spec['format']} frame; {clean}"
    return ""


def training_noise(env: dict[str, Any]) -> str:
    """How the training frames were noised, in words."""
    source = env.get("frame_source", "render")  # a config from before issue 15 trained on the render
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
    results = collect(models, args.seeds, root, sigma)
    made = figures(results, root, sigma)
    train_cfg = cfg.to_dict()
    lines = [
        f"# Model comparison on ViZDoom {cfg.env.scenario}",
        "",
        f"Made by `ncpdoom {made_by()}` (report rebuilt {time.strftime('%Y-%m-%d %H:%M')}).",
        "",
        f"Each model trained through `ncpdoom up` (actors: {args.actors}, its own router) for "
        f"{budget_text(args)} per seed, {seed_range(args.seeds)} "
        "(`learn.seed`, `actor.seed`), "
        f"frame_skip {train_cfg['env']['frame_skip']}, training reward `{train_cfg['env']['reward']}`, "
        + training_noise(train_cfg["env"])
        + f". Evaluation: the paper's protocol, {args.tests} tests x {args.episodes} greedy episodes on "
        f"seeds {EVAL_SEED}.. (the same for every model), clean and with Gaussian pixel noise "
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
    lines += ["", "## Figures", ""]
    captions = {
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
    write_text_atomic(root / "results.json", json.dumps(summary, indent=2) + "\n")
    return path


def trained_scenarios(runs: list[RunSpec]) -> set[str]:
    """The scenarios the runs already in the folder were trained on (each run's config.json)."""
    found = set()
    for spec in runs:
        with contextlib.suppress(OSError, ValueError, CheckpointError):  # no or a bad config.json
            stored = json.loads((spec.dir / "config.json").read_text())
            found.add(scenario_of_config(stored))
    return found


def run(args: argparse.Namespace, cfg: Config) -> int:
    try:
        models = parse_models(args.models)
    except ValueError as exc:
        print(f"compare: {exc}", file=sys.stderr)
        return 2
    runs = [RunSpec(m, seed, Path(args.out)) for seed in range(args.seeds) for m in models]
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
        print("compare: give --budget-minutes, --budget-updates or both", file=sys.stderr)
        return 2
    budget = math.inf if args.budget_minutes is None else args.budget_minutes
    if budget <= 0 or (args.budget_updates or 1) < 1 or min(args.seeds, args.tests, args.episodes) < 1:
        print(
            "compare: --budget-minutes, --budget-updates, --seeds, --tests and --episodes must be positive",
            file=sys.stderr,
        )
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
    path = report(args, cfg, models, root)
    print(path.read_text())
    print(f"compare: wrote {path} in {(time.monotonic() - started) / 60:.1f} min")
    if failures:
        print(f"compare: FAILED runs: {', '.join(failures)}", file=sys.stderr)
        return 1
    return 0
