"""``ncpdoom up``: the whole service on one machine, each part its own OS process.

Starts a router, the learner, N actors and the monitor as ``python -m services.<role>`` (exec'd
children, never forked interpreters with a live Zenoh session; ``up`` itself opens no session),
supervises them (a child that dies is restarted up to ``--restarts`` times), prints the monitor's
summary line, and stops everything in order (actors, learner — which checkpoints —, monitor, router)
on Ctrl-C, SIGTERM, ``--until-score`` or ``--max-minutes``. Run it again with the same ``--run-dir``
to resume.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from common.config import MODEL_NAMES, Config
from common.metrics import format_line
from services.bus import DEFAULT_ROUTER_ENDPOINT, stop_event

log = logging.getLogger("ncpdoom.up")
STOP_ORDER = ("actor", "infer", "learner", "monitor", "router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--actors", type=int, default=2, help="actor processes (default 2)")
    parser.add_argument("--eval-actor", action="store_true", help="add a dedicated greedy evaluation actor")
    parser.add_argument(
        "--inference",
        choices=("local", "remote"),
        default="local",
        help="remote: thin actors + one batched `ncpdoom infer` process (the paper's State/AI split)",
    )
    parser.add_argument("--model", choices=MODEL_NAMES, help="recurrent head (default: the config's, ncp)")
    parser.add_argument("--run-dir", default="runs/default", help="checkpoints, logs, summary.json")
    parser.add_argument(
        "--router", default=DEFAULT_ROUTER_ENDPOINT, metavar="ENDPOINT", help="where the router listens"
    )
    parser.add_argument(
        "--until-score",
        type=float,
        default=None,
        help="stop once the full evaluation window's mean score reaches this",
    )
    parser.add_argument("--max-minutes", type=float, default=None, help="stop after this wall time")
    parser.add_argument("--restarts", type=int, default=3, help="restarts allowed per service")
    parser.add_argument("--print-every", type=float, default=5.0, help="seconds between progress lines")


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM if ``up`` dies, so no process is left behind."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class Child:
    name: str
    role: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    log_file: IO[bytes] | None = field(default=None, repr=False)

    def start(self) -> None:
        self.log_file = open(self.log_path, "ab")  # noqa: SIM115 (kept open for the child's life)
        self.proc = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=self.log_file,
            stderr=subprocess.STDOUT,
            process_group=0,  # Ctrl-C reaches only `up`, which stops the children in order; same
            # session, so the scheduler weighs the actors' niceness against the learner (autogroups)
            preexec_fn=_die_with_parent,
        )
        log.info("started %-10s pid %d  (%s)", self.name, self.proc.pid, " ".join(self.argv[1:]))

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 20.0) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s: killing it", self.name, timeout_s)
                self.proc.kill()
                self.proc.wait()
        # What it left in its process group (its own, from process_group=0): a ViZDoom engine outlives
        # an actor that crashed or was killed, idle but holding memory and /dev/shm, until killed.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        if self.log_file is not None:
            self.log_file.close()
            self.log_file = None


def plan(args: argparse.Namespace, cfg: Config, config_path: Path, run_dir: Path) -> list[Child]:
    py = sys.executable
    common = ["--config", str(config_path), "--connect", args.router]
    logs = run_dir / "logs"
    children = [
        Child(
            "router", "router", [py, "-m", "services.router", "--listen", args.router], logs / "router.log"
        ),
        Child(
            "learner",
            "learner",
            [py, "-m", "services.learner", *common, "--run-dir", str(run_dir)],
            logs / "learner.log",
        ),
    ]
    n = args.actors
    remote = getattr(args, "inference", "local") == "remote"
    if remote:
        children.append(Child("infer", "infer", [py, "-m", "services.infer", *common], logs / "infer.log"))
    for i in range(n):
        argv = [py, "-m", "services.actor", *common, "--id", f"actor-{i}", "--index", str(i)]
        argv += ["--num-actors", str(n), "--inference", "remote" if remote else "local"]
        children.append(Child(f"actor-{i}", "actor", argv, logs / f"actor-{i}.log"))
    if args.eval_actor:
        argv = [py, "-m", "services.actor", *common, "--id", "eval-0", "--eval", "--seed", "999"]
        children.append(Child("eval-0", "actor", argv, logs / "eval-0.log"))
    children.append(
        Child(
            "monitor",
            "monitor",
            [py, "-m", "services.monitor", *common, "--run-dir", str(run_dir)],
            logs / "monitor.log",
        )
    )
    return children


def read_summary(path: Path, since: float = 0.0) -> dict[str, Any] | None:
    """summary.json, or None if it is missing, unreadable or older than ``since`` (unix s)."""
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    stamp = summary.get("time") if isinstance(summary, dict) else None
    return summary if isinstance(stamp, int | float) and stamp >= since else None


def reached(summary: dict[str, Any] | None, until_score: float | None) -> bool:
    if summary is None or until_score is None:
        return False
    ev = summary.get("eval", {})
    score = ev.get("mean_score")
    return bool(ev.get("window_full")) and score is not None and score >= until_score


def run(args: argparse.Namespace, cfg: Config) -> int:
    if args.actors < 1:
        print("up: --actors must be at least 1", file=sys.stderr)
        return 2
    run_dir = Path(args.run_dir).resolve()
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "up-config.json"
    cfg.save(config_path)
    summary_path = run_dir / "summary.json"
    stop = stop_event()
    children = plan(args, cfg, config_path, run_dir)
    started, started_wall = time.monotonic(), time.time()
    failed: str | None = None
    reason = "stopped"
    print(
        f"ncpdoom up: {args.actors} actors, model {cfg.model.name}, router {args.router}, run dir {run_dir}"
    )
    print(f"logs in {run_dir / 'logs'}; Ctrl-C stops everything (the learner checkpoints first)")
    try:
        for child in children:
            child.start()
            if child.role == "router":
                time.sleep(0.5)  # let it bind before the clients dial
        last_print = time.monotonic()
        while not stop.wait(0.5):
            for child in children:
                if child.running():
                    continue
                code = child.proc.returncode if child.proc else None
                if child.restarts >= args.restarts:
                    failed = f"{child.name} exited with {code} and was restarted {child.restarts} times"
                    break
                child.restarts += 1
                log.warning(
                    "%s exited with %s: restart %d of %d", child.name, code, child.restarts, args.restarts
                )
                child.stop()
                child.start()
            if failed:
                reason = failed
                break
            summary = read_summary(summary_path, since=started_wall)  # not an earlier run's
            now = time.monotonic()
            if summary is not None and now - last_print >= args.print_every:
                print(f"[{(now - started) / 60:5.1f} min] {format_line(summary)}", flush=True)
                last_print = now
            if reached(summary, args.until_score):
                reason = f"evaluation mean score reached {args.until_score}"
                break
            if args.max_minutes is not None and now - started >= 60 * args.max_minutes:
                reason = f"--max-minutes {args.max_minutes} reached"
                break
    finally:
        for role in STOP_ORDER:
            for child in children:
                if child.role == role:
                    child.stop()
    elapsed = time.monotonic() - started
    summary = read_summary(summary_path, since=started_wall)
    print(f"ncpdoom up: {reason} after {elapsed / 60:.1f} min")
    if summary is not None:
        print(format_line(summary))
        ev = summary["eval"]
        print(
            f"evaluation window: {ev['window_episodes']} episodes, success {ev['success_rate']}, "
            f"mean score {ev['mean_score']}, mean steps {ev['mean_steps']}"
        )
    if failed:
        print(f"ncpdoom up: FAILED: {failed}; see {run_dir / 'logs'}", file=sys.stderr)
        return 1
    return 0


def main() -> int:  # pragma: no cover - `ncpdoom up` is the entry point
    from services.bus import service_main

    return service_main("up", add_arguments, run)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
