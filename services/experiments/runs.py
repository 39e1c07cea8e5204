"""One run of ``ncpdoom compare``: its folder and state, its training through ``ncpdoom up``, the
paper's test of its checkpoint.

A run keeps ``compare-run.json`` (budget, minutes trained so far, done), so an interrupted run
continues for the rest of its budget (``up`` resumes from the checkpoint), and its evaluations are
cached by the checkpoint's digest. With ``--curve-every N`` the learner keeps a snapshot every N
updates (``learn.snapshot_every``) and :func:`evaluate_curve` tests each, and the final checkpoint, into
``curve.json``, cached by each file's digest too.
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

from tqdm import tqdm

from common.config import MODEL_NAMES
from common.learning.checkpoint import (
    CheckpointError,
    checkpoint_dir,
    list_snapshots,
    load_checkpoint,
    scenario_of_config,
    snapshot_updates,
)
from common.metrics.run_metrics import write_text_atomic
from services import procs
from services.bus import free_tcp_endpoint
from services.flags import scenario_overrides

log = logging.getLogger("ncpdoom.compare")
STATE = "compare-run.json"
CURVE = "curve.json"
CURVE_FIELDS = ("success_rate", "mean_score", "mean_steps", "episodes")  # kept per point and sigma
EVAL_SEED = 12345
MIN_PIECE_MINUTES = 0.2  # a remainder shorter than this counts as done (about what up takes to start)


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


def seed_list(args: argparse.Namespace) -> range:
    """The training seeds of a compare: ``--first-seed`` S, then ``--seeds`` K of them."""
    return range(args.first_seed, args.first_seed + args.seeds)


def parse_models(text: str) -> list[str]:
    models = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in models if m not in MODEL_NAMES]
    if bad or not models:
        raise ValueError(f"--models: unknown {bad or text!r}; choose from {', '.join(MODEL_NAMES)}")
    return list(dict.fromkeys(models))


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
    curve_every = getattr(args, "curve_every", 0)
    for override in [
        *args.overrides,
        *scenario_overrides(args),
        *([f"learn.snapshot_every={curve_every}"] if curve_every else []),
        f"learn.seed={spec.seed}",
        f"actor.seed={spec.seed}",
        f"net.run={spec.name}",
    ]:
        cmd += ["--set", override]
    return cmd


def train(spec: RunSpec, budget: float, args: argparse.Namespace) -> str:
    """Train ``spec`` up to ``budget`` minutes (inf: none) and ``--max-updates`` in total; returns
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
        same = same and cached["frame_source"] == source and cached.get("seed") == args.eval_seed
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
    seed = args.eval_seed
    report = evaluate_loaded(loaded, tests=args.tests, episodes=args.episodes, seed=seed, progress=False)
    report.extra.update(checkpoint_sha256=digest, run=spec.name, seed=seed, train_seed=spec.seed)
    return write_json(report, out)


def trained_scenarios(runs: list[RunSpec]) -> set[str]:
    """The scenarios the runs already in the folder were trained on (each run's config.json)."""
    found = set()
    for spec in runs:
        with contextlib.suppress(OSError, ValueError, CheckpointError):  # no or a bad config.json
            stored = json.loads((spec.dir / "config.json").read_text())
            found.add(scenario_of_config(stored))
    return found


def curve_protocol(args: argparse.Namespace) -> dict[str, Any]:
    """What a curve point's figures depend on besides its weights: a change re-evaluates every point."""
    return {
        "tests": args.curve_tests,
        "episodes": args.curve_episodes,
        "seed": args.eval_seed,
        "frame_source": args.eval_frame_source,
    }


def curve_files(spec: RunSpec) -> list[tuple[Path, bool]]:
    """(file, final) of each curve point: the snapshots, fewest updates first, then the final checkpoint
    (which stands in for a snapshot at its own update count)."""
    snapshots = list_snapshots(spec.dir)
    if not spec.checkpoint.is_file():
        return [(p, False) for p in snapshots]
    try:
        final = int(load_checkpoint(spec.checkpoint)["counters"]["updates"])
    except (CheckpointError, KeyError, TypeError, ValueError) as exc:
        log.error("%s", exc)
        return [(p, False) for p in snapshots]
    kept = [(p, False) for p in snapshots if (snapshot_updates(p) or 0) < final]
    return [*kept, (spec.checkpoint, True)]


def read_curve(spec: RunSpec) -> dict[str, Any] | None:
    try:
        curve = json.loads((spec.dir / CURVE).read_text())
    except (OSError, ValueError):
        return None
    return curve if isinstance(curve, dict) and isinstance(curve.get("points"), list) else None


def evaluate_curve(
    spec: RunSpec, sigmas: tuple[float, ...], args: argparse.Namespace, scenario: str
) -> dict[str, Any] | None:
    """The learning curve of a run: each snapshot and the final checkpoint tested greedily at each
    sigma, ``--curve-tests`` x ``--curve-episodes`` on the final protocol's evaluation seeds (test i
    plays EVAL_SEED + i), into ``RUN_DIR/curve.json``. A point whose file digest, protocol and sigma are
    in the file already is not evaluated again; the file is rewritten after each new evaluation (an
    interrupted one keeps what it did) and not at all when nothing changed. ``--only-report``: the
    file as it is."""
    from services.experiments import sources
    from services.experiments.eval import evaluate_loaded

    old = read_curve(spec)
    if args.only_report:
        return old
    files = curve_files(spec)
    if not files:
        return old
    protocol = {**curve_protocol(args), "sigmas": list(sigmas)}
    same = old is not None and {k: v for k, v in old["protocol"].items() if k != "sigmas"} == curve_protocol(
        args
    )
    cached = {p.get("sha256"): p for p in (old or {}).get("points", []) if same and isinstance(p, dict)}
    points: list[dict[str, Any]] = []
    for path, final in files:
        digest = file_digest(path)
        known = cached.get(digest, {})
        points.append(
            {
                "file": str(path.relative_to(spec.dir)),
                "sha256": digest,
                "final": final,
                "updates": known.get("updates", snapshot_updates(path)),
                "env_steps": known.get("env_steps"),
                "sigma": {k: v for k, v in known.get("sigma", {}).items() if float(k) in sigmas},
            }
        )
    curve = {
        "run": spec.name,
        "model": spec.model,
        "train_seed": spec.seed,
        "protocol": protocol,
        "points": points,
    }
    changed = old != curve

    def write() -> None:
        write_text_atomic(spec.dir / CURVE, json.dumps(curve, indent=2) + "\n")

    source = protocol["frame_source"]
    for (path, _), point in zip(files, points):
        for sigma in sigmas:
            if f"{sigma:g}" in point["sigma"]:
                continue
            noise = [f"env.noise_sigma={sigma}", "env.noise_sigma_max=0", f"env.frame_source={source}"]
            try:
                loaded = sources.from_checkpoint(path, [*noise, f"env.scenario={scenario}"])
            except CheckpointError as exc:
                log.error("%s", exc)
                break
            point["updates"] = loaded.meta.get("updates", point["updates"])
            point["env_steps"] = loaded.meta.get("env_steps")
            tqdm.write(f"compare: curve of {spec.name}: {point['updates']} updates, sigma {sigma:g}")
            report = evaluate_loaded(
                loaded,
                tests=protocol["tests"],
                episodes=protocol["episodes"],
                seed=protocol["seed"],
                progress=False,
            )
            overall = report.to_json()["overall"]
            point["sigma"][f"{sigma:g}"] = {k: overall[k] for k in CURVE_FIELDS}
            write()
            changed = False
    if changed:  # points dropped or renamed, nothing to evaluate
        write()
    return curve
