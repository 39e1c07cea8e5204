"""``ncpdoom up``: the whole service on one machine, each part its own OS process.

Starts a router, the learner, N actors and the monitor as ``python -m services.<role>`` (exec'd
children, never forked interpreters with a live Zenoh session; ``up`` itself opens no session),
supervises them (a child that dies is restarted up to ``--restarts`` times; so is an actor that the
monitor's summary shows ``hung``: its token held but its heartbeats stale, e.g. blocked on a stopped
ViZDoom engine, which liveliness alone never catches; it is SIGKILLed with its engines), prints the
monitor's summary line, and stops everything in order (actors, learner — which checkpoints —, monitor,
router) on Ctrl-C, SIGTERM, ``--until-score`` or ``--max-minutes``. Run it again with the same
``--run-dir`` to resume. The learner's replay-ratio limiter (``common/learning/pacing.py``, ``ai/pace``) keeps
the actors from running ahead of it, on one host or many; on one host it cannot stop their engines from
taking the learner's core while they run, so ``up`` also starts the actors at the lowest priority,
niceness 19 (:data:`ACTOR_NICE`) and Linux's SCHED_IDLE (``actor.idle_priority``), unless either is set:
the learner gets the CPU it asks for and the actors the rest.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from common.config import MODEL_NAMES, Config
from common.metrics.run_metrics import format_line, score_decimals
from common.rundir import FINAL_EXITS
from common.wire import codec
from common.wire.schema import Summary
from services import bus, procs
from services.bus import DEFAULT_ROUTER_ENDPOINT

log = logging.getLogger("ncpdoom.up")
STOP_ORDER = ("actor", "infer", "learner", "monitor", "router")
# How much older than the moment `up` read it a new summary.json can be: `up` reads it every 0.5 s.
SUMMARY_SLACK_S = 1.0
ACTOR_NICE = 19  # the actors' niceness under `up` unless actor.nice is set (docs/performance.md, scaling)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--actors", type=int, default=2, help="actor processes")
    parser.add_argument("--eval-actor", action="store_true", help="add a dedicated greedy evaluation actor")
    parser.add_argument(
        "--inference",
        choices=("local", "remote"),
        default="local",
        help="remote: thin actors + one batched `ncpdoom infer` process (the paper's State/AI split)",
    )
    parser.add_argument("--model", choices=MODEL_NAMES, help="recurrent head (unset: the config's, ncp)")
    parser.add_argument("--run-dir", default="runs/default", help="checkpoints, logs, summary.json")
    parser.add_argument(
        "--router",
        default=DEFAULT_ROUTER_ENDPOINT,
        metavar="ENDPOINT",
        help="where the router listens (every child connects there: up sets their --connect/--listen)",
    )
    parser.add_argument(
        "--until-score",
        type=float,
        default=None,
        help="stop once the full evaluation window's mean score reaches this",
    )
    parser.add_argument("--max-minutes", type=float, default=None, help="stop after this many wall minutes")
    parser.add_argument(
        "--max-updates",
        type=int,
        default=None,
        help="stop once the learner has made this many updates in all (a budget in updates, exact)",
    )
    parser.add_argument(
        "--final-eval-tests",
        type=int,
        default=5,
        metavar="N",
        help="after a stop by --until-score, --max-minutes or --max-updates: the paper's protocol (N tests "
        "x 30 greedy episodes, clean) on the final checkpoint -> RUN_DIR/final-eval.json (0: none)",
    )
    parser.add_argument("--restarts", type=int, default=3, help="restarts allowed per service")
    parser.add_argument("--print-every", type=float, default=5.0, help="seconds between progress lines")
    parser.add_argument(
        "--secure",
        action="store_true",
        help="router with user/password login and access rules; fresh per-role passwords in RUN_DIR/secrets",
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="let a --router other machines reach (e.g. tcp/0.0.0.0:7447) run with no login and no "
        "access rules (without it, such a --router needs --secure)",
    )


@dataclass
class Child:
    name: str
    role: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    started_at: float = 0.0  # time.monotonic() of the last start

    def start(self) -> None:
        # its own process group: Ctrl-C reaches only `up`, which stops the children in order, and a
        # stop reaps what the child left (engines); the same session, so the scheduler weighs any
        # actor.nice against the learner (autogroups)
        self.proc = procs.start(self.argv, self.log_path, die_with_parent=True)
        self.started_at = time.monotonic()
        log.info("started %-10s pid %d  (%s)", self.name, self.proc.pid, " ".join(self.argv[1:]))

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 20.0) -> None:
        """SIGTERM, wait up to ``timeout_s`` (0: SIGKILL at once, for a hung child), SIGKILL its group."""
        if self.proc is not None:
            procs.stop(self.proc, timeout_s, name=self.name)


def last_line(path: Path) -> str:
    """The last line a child logged (what a service that cannot start says)."""
    try:
        lines = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return f"(no {path})"
    return lines[-1] if lines else f"(nothing in {path})"


def actor_priority(cfg: Config) -> tuple[int, bool]:
    """The niceness and SCHED_IDLE ``up`` runs its actors at: :data:`ACTOR_NICE` and SCHED_IDLE, unless
    the config sets ``actor.nice`` or ``actor.idle_priority`` (then the config's own two)."""
    if {"nice", "idle_priority"} & cfg.actor.model_fields_set:
        return cfg.actor.nice, cfg.actor.idle_priority
    return ACTOR_NICE, True


def plan(args: argparse.Namespace, cfg: Config, config_path: Path, run_dir: Path) -> list[Child]:
    py = sys.executable
    common = ["--config", str(config_path), "--connect", args.router]
    logs = run_dir / "logs"
    max_updates = getattr(args, "max_updates", None)
    learner_budget = ["--max-updates", str(max_updates)] if max_updates is not None else []
    children = [
        Child(  # the run's config too: the largest message it lets through follows from it
            "router",
            "router",
            [py, "-m", "services.router", "--config", str(config_path), "--listen", args.router]
            + (["--insecure"] if getattr(args, "insecure", False) else []),
            logs / "router.log",
        ),
        Child(
            "learner",
            "learner",
            [py, "-m", "services.learner", *common, "--run-dir", str(run_dir), *learner_budget],
            logs / "learner.log",
        ),
    ]
    n = args.actors
    remote = getattr(args, "inference", "local") == "remote"
    # Every process is local: the actors (and their engines) yield the CPU to the learner, which sets
    # the pace; a user's own priority setting wins.
    actor_common = [*common]
    nice, idle = actor_priority(cfg)
    if (nice, idle) != (cfg.actor.nice, cfg.actor.idle_priority):
        actor_common += ["--set", f"actor.nice={nice}", "--set", f"actor.idle_priority={str(idle).lower()}"]
    if remote:
        children.append(Child("infer", "infer", [py, "-m", "services.infer", *common], logs / "infer.log"))
    for i in range(n):
        argv = [py, "-m", "services.actor", *actor_common, "--id", f"actor-{i}", "--index", str(i)]
        argv += ["--num-actors", str(n), "--inference", "remote" if remote else "local"]
        children.append(Child(f"actor-{i}", "actor", argv, logs / f"actor-{i}.log"))
    if args.eval_actor:
        argv = [py, "-m", "services.actor", *actor_common, "--id", "eval-0", "--eval", "--seed", "999"]
        children.append(Child("eval-0", "actor", argv, logs / "eval-0.log"))
    children.append(
        Child(
            "monitor",
            "monitor",
            [py, "-m", "services.monitor", *common, "--run-dir", str(run_dir)],
            logs / "monitor.log",
        )
    )
    if getattr(args, "secure", False):
        secure(children, run_dir / "secrets")
    return children


def secure(children: list[Child], secrets_dir: Path) -> None:
    """Log every child in as its role, with only that role's password file; the router checks them."""
    from services.security import password_path

    for child in children:
        if child.role == "router":
            child.argv += ["--secure", "--credentials", str(secrets_dir)]
        else:
            own = password_path(secrets_dir, child.role)
            child.argv += ["--user", child.role, "--password-file", str(own)]


def read_summary(path: Path, since: float = 0.0) -> Summary | None:
    """summary.json as the checked :class:`~common.wire.schema.Summary`, or None if it is missing,
    unreadable, malformed or older than ``since`` (unix s)."""
    try:
        summary = codec.decode_summary_model(path.read_bytes())
    except (OSError, codec.WireError):
        return None
    return summary if summary.time >= since else None


class SummaryWatch:
    """summary.json as ``up`` sees it. A summary is dated by the moment ``up`` first read it
    (``time.monotonic()``), never by its own ``time``: that is the monitor's wall clock, and a step of it
    must neither make ``up`` kill an actor nor make it ignore the monitor. The summary present when the
    watch starts is an earlier run's: it is never returned."""

    def __init__(self, path: Path) -> None:
        self.path = path
        first = read_summary(path)
        self._last: float | None = first.time if first is not None else None
        self.summary: Summary | None = None  # the newest summary of this run
        self.seen_at: float | None = None  # when `up` first read it (monotonic)

    def poll(self, now: float) -> Summary | None:
        """Read the file; the newest summary of this run (``now``: monotonic)."""
        got = read_summary(self.path)
        if got is not None and got.time != self._last:
            self._last, self.summary, self.seen_at = got.time, got, now
        return self.summary


def hung_children(
    summary: Summary | None,
    children: list[Child],
    now: float,
    stale_after_s: float,
    seen_at: float | None = None,
) -> list[tuple[Child, float]]:
    """The running actor children that a fresh summary shows ``hung``, each with how long it has been
    silent. ``now``, ``seen_at`` (when ``up`` first read ``summary``; default ``now``) and the children's
    ``started_at`` are monotonic seconds: no wall clock decides a restart.

    A child started less than ``stale_after_s`` before the summary was built is never hung: the state
    could be its previous incarnation's (and a new one cannot have stale heartbeats yet); the summary
    was built at most :data:`SUMMARY_SLACK_S` before ``up`` read it. A summary read more than
    ``stale_after_s`` ago (the monitor itself is down or stuck) is not acted upon.
    """
    seen_at = now if seen_at is None else seen_at
    if summary is None or now - seen_at > stale_after_s:
        return []
    found = []
    for child in children:
        entry = summary.actors.get(child.name)
        if child.role != "actor" or entry is None or entry.state != "hung":
            continue
        if child.running() and seen_at - SUMMARY_SLACK_S - child.started_at > stale_after_s:
            # both times are the monitor's wall clock: their difference survives a step of it
            silent = summary.time - entry.last_seen if entry.last_seen is not None else stale_after_s
            found.append((child, max(0.0, silent) + now - seen_at))
    return found


def wait_listening(
    endpoint: str, child: Child, timeout_s: float = 10.0, stop: threading.Event | None = None
) -> bool:
    """Until a TCP endpoint (``tcp/HOST:PORT``) accepts connections, ``child`` died, ``stop`` was set or
    ``timeout_s`` passed (then the clients' own connect timeout takes over); True if it listens."""
    if procs.tcp_address(endpoint) is None:
        return False

    def settled() -> str | None:
        if procs.listening(endpoint):
            return "listening"
        if stop is not None and stop.is_set():
            return "stopped"
        return None if child.running() else "died"

    try:
        return procs.wait_until(settled, f"{endpoint} to listen", timeout_s) == "listening"
    except procs.WaitTimeout:
        return False


def reached(summary: Summary | None, until_score: float | None) -> bool:
    if summary is None or until_score is None:
        return False
    score = summary.eval.mean_score
    return summary.eval.window_full and score is not None and score >= until_score


def run(args: argparse.Namespace, cfg: Config) -> int:
    if args.actors < 1:
        print("up: --actors must be at least 1", file=sys.stderr)
        return 2
    secure, insecure = getattr(args, "secure", False), getattr(args, "insecure", False)
    if secure and insecure:
        print("up: --secure and --insecure contradict each other: give one", file=sys.stderr)
        return 2
    if bus.exposed([args.router]) and not (secure or insecure):
        print(
            f"up: refusing a router on {args.router} without --secure: other machines could publish "
            "weights and read everything; add --secure, use tcp/127.0.0.1, or pass --insecure",
            file=sys.stderr,
        )
        return 2
    run_dir = Path(args.run_dir).resolve()
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "up-config.json"
    cfg.save(config_path)
    if getattr(args, "secure", False):
        from services.security import generate_secrets

        # fresh each start: the router and every child get them anew; viewer.json5 dials this router
        generate_secrets(run_dir / "secrets", viewer_endpoint=args.router)
    summary_path = run_dir / "summary.json"
    watch = SummaryWatch(summary_path)  # before any child: what is there now is an earlier run's
    stop = procs.stop_event()
    children = plan(args, cfg, config_path, run_dir)
    started = time.monotonic()
    failed: str | None = None
    reason = "stopped"
    budget_spent = False  # stopped by --until-score, --max-minutes or --max-updates (not Ctrl-C)
    print(
        f"ncpdoom up: {args.actors} actors, scenario {cfg.env.scenario}, model {cfg.model.name}, "
        f"router {args.router}, run dir {run_dir}"
    )
    print(f"logs in {run_dir / 'logs'}; Ctrl-C stops everything (the learner checkpoints first)")
    try:
        for child in children:
            if stop.is_set():  # stopped while starting them: start no more
                break
            child.start()
            if child.role == "router":
                wait_listening(args.router, child, stop=stop)  # let it bind before the clients dial
        last_print = time.monotonic()
        while not stop.wait(0.5):
            for child in children:
                if child.running():
                    continue
                code = child.proc.returncode if child.proc else None
                if child.role == "learner" and code == 0 and args.max_updates is not None:
                    reason = f"--max-updates {args.max_updates} reached"
                    budget_spent = True
                    break
                if child.role == "learner" and code in FINAL_EXITS:  # a lock held, a misfit checkpoint
                    failed = f"{child.name} exited with {code}, not restarted: {last_line(child.log_path)}"
                    break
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
            if budget_spent:
                break
            summary = watch.poll(time.monotonic())
            stale_s = cfg.monitor.stale_after_s
            for child, quiet in hung_children(summary, children, time.monotonic(), stale_s, watch.seen_at):
                silent = f"{quiet:.0f} s"
                if child.restarts >= args.restarts:
                    failed = f"{child.name} hung and was restarted {child.restarts} times"
                    break
                child.restarts += 1
                log.warning(
                    "%s hung (token held, no heartbeat for %s): SIGKILL with its engines, restart %d of %d",
                    child.name,
                    silent,
                    child.restarts,
                    args.restarts,
                )
                child.stop(timeout_s=0)  # SIGTERM cannot reach a main thread stuck in the engine
                child.start()
            if failed:
                reason = failed
                break
            now = time.monotonic()
            if summary is not None and now - last_print >= args.print_every:
                print(f"[{(now - started) / 60:5.1f} min] {format_line(summary)}", flush=True)
                last_print = now
            if reached(summary, args.until_score):
                reason = (
                    f"evaluation mean score reached {args.until_score} (the rolling window: a stopping rule)"
                )
                budget_spent = True
                break
            if args.max_minutes is not None and now - started >= 60 * args.max_minutes:
                reason = f"--max-minutes {args.max_minutes} reached"
                budget_spent = True
                break
    finally:
        for role in STOP_ORDER:
            for child in children:
                if child.role == role:
                    child.stop()
    elapsed = time.monotonic() - started
    summary = watch.poll(time.monotonic())
    print(f"ncpdoom up: {reason} after {elapsed / 60:.1f} min")
    if summary is not None:
        print(format_line(summary))
        ev = summary.eval
        print(
            f"evaluation window: {ev.window_episodes} episodes, success {ev.success_rate}, "
            f"mean score {ev.mean_score}, mean steps {ev.mean_steps}"
        )
    if failed:
        print(f"ncpdoom up: FAILED: {failed}; see {run_dir / 'logs'}", file=sys.stderr)
        return 1
    if budget_spent and args.final_eval_tests > 0:
        return final_evaluation(run_dir, args.final_eval_tests, stop)
    return 0


FINAL_EVAL = "final-eval.json"
FINAL_EVAL_SEED = 12345  # the paper-protocol seeds of `ncpdoom eval`: no actor plays them in training


def final_evaluation(run_dir: Path, tests: int, stop: threading.Event | None = None) -> int:
    """The paper's protocol on the final checkpoint, clean, in a child ``ncpdoom eval`` (``up`` itself
    stays torch-free): the unbiased figure of the run, unlike the rolling window that stopped it.
    A stop (SIGTERM, Ctrl-C) ends it at once: the child stopped, no figure, exit 0 as any stop of ``up``."""
    checkpoint = (
        run_dir / "checkpoints" / "latest.pt"
    )  # common.learning.checkpoint's layout (that module needs torch)
    out = run_dir / FINAL_EVAL
    if not checkpoint.is_file():
        print(f"ncpdoom up: no checkpoint at {checkpoint}: no final evaluation", file=sys.stderr)
        return 1
    print(f"ncpdoom up: final evaluation of {checkpoint}: {tests} x 30 greedy episodes, clean")
    argv = [sys.executable, "-m", "services.cli", "eval", "--checkpoint", str(checkpoint)]
    argv += ["--tests", str(tests), "--episodes", "30", "--seed", str(FINAL_EVAL_SEED), "--json", str(out)]
    out.unlink(missing_ok=True)  # never report an earlier run's figure
    # its own process group: Ctrl-C reaches `up` only, which stops it (and its engines) itself
    child = procs.start(argv, None, stderr=None, die_with_parent=True)
    while child.poll() is None:
        if stop is None:
            child.wait()
        elif stop.wait(0.2):
            procs.stop(child, name="the final evaluation")
            print(f"ncpdoom up: stopped by {bus.stop_name(stop)}: no final evaluation", file=sys.stderr)
            return 0
    code = child.returncode
    try:
        if code != 0:
            raise ValueError("ncpdoom eval failed")
        report = json.loads(out.read_text())
        o, spread = report["overall"], report["spread"]
    except (OSError, ValueError, KeyError) as exc:
        print(f"ncpdoom up: the final evaluation failed (exit {code}): {exc}", file=sys.stderr)
        return 1
    d = score_decimals(o["mean_score"])
    std = "-" if spread["mean_score"] is None else f"{spread['mean_score']:.{d}f}"
    print(
        f"final evaluation ({FINAL_EVAL}, {o['episodes']} episodes): success {o['success_rate']:.3f}, "
        f"mean score {o['mean_score']:.{d}f} ± {std} (sample std of the {tests} test means), "
        f"mean steps {o['mean_steps']:.2f}"
    )
    return 0


def main() -> int:  # pragma: no cover - `ncpdoom up` is the entry point
    from services.cli import service_main

    return service_main("up", add_arguments, run)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
