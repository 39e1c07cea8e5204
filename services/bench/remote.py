"""``ncpdoom bench remote``: thin actors asking ``ncpdoom infer`` for every action (a Zenoh query per
step, or a put answered by a put) against actors that run the model themselves."""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from common.config import Config
from services import procs
from services.bench.shared import STOP_S, Result, format_table, progress, router, with_fields
from services.bus import free_tcp_endpoint

log = logging.getLogger("ncpdoom.bench")

REMOTE_MODES = ("local", "query", "pubsub")


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """Thin actors asking ``ncpdoom infer`` for every action (over a Zenoh query per step, or a put
    answered by a put) against actors that run the model themselves: actions/s per actor and the time
    each action took (remote: the whole round trip; local: the forward pass), with 1, 2 and 4 actors.

    Every actor is its own process with one game and ``--max-env-steps`` steps, all at nice 0; the modes
    take turns within each actor count and round. No learner runs: everyone acts on the initial weights
    (a step costs the same whatever the weights). Each actor times itself after a warm-up
    (:mod:`services.actor.steptiming`) and ``infer`` reports the batch sizes it used. The ratio is the faster
    remote transport's actions/s per actor over local's, at the largest actor count."""
    counts = [int(c) for c in (args.actors or "1,2,4").split(",") if c.strip()]
    steps = args.steps or (60 if args.quick else 1500)
    rounds = args.rounds or (1 if args.quick else 2)
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        plan = [(r, n, mode) for r in range(rounds) for n in counts for mode in REMOTE_MODES]
        for r, n, mode in progress(plan, "bench remote", "run"):
            where = Path(tmp) / f"r{r}-n{n}-{mode}"
            where.mkdir()
            runs.append({"round": r, "actors": n, "mode": mode, **_remote_run(cfg, where, n, mode, steps)})
            log.info("remote bench: %s", runs[-1])
    rows, summary = [], {}
    for n in counts:
        for mode in REMOTE_MODES:
            mine = [x for x in runs if x["actors"] == n and x["mode"] == mode]
            rate = statistics.mean(x["steps_per_s_per_actor"] for x in mine)
            p50 = statistics.mean(x["latency_ms_p50"] for x in mine)
            p99 = statistics.mean(x["latency_ms_p99"] for x in mine)
            batches: dict[str, int] = {}
            for x in mine:
                for size, count in (x.get("batch_sizes") or {}).items():
                    batches[size] = batches.get(size, 0) + count
            summary[f"{mode}-{n}"] = {
                "actors": n,
                "mode": mode,
                "steps_per_s_per_actor": rate,
                "steps_per_s_total": rate * n,
                "latency_ms_p50": p50,
                "latency_ms_p99": p99,
                "batch_sizes": batches,
                "fallbacks": sum(x.get("fallbacks", 0) for x in mine),
            }
            biggest = max((int(k) for k in batches), default=0)
            rows.append((n, mode, rate, rate * n, p50, p99, biggest if mode != "local" else "-"))
    top = counts[-1]
    local = summary[f"local-{top}"]["steps_per_s_per_actor"]
    best = max(("query", "pubsub"), key=lambda m: summary[f"{m}-{top}"]["steps_per_s_per_actor"])
    result = {
        "name": "remote",
        "steps_per_actor": steps,
        "rounds": rounds,
        "runs": runs,
        "summary": summary,
        "faster_transport": best,
        "ratio": summary[f"{best}-{top}"]["steps_per_s_per_actor"] / local if local else float("nan"),
    }
    header = ("actors", "inference", "actions/s/actor", "actions/s total", "p50 ms", "p99 ms", "max batch")
    table = format_table(header, rows)
    table += (
        f"\nlatency: remote = the round trip per step (actor -> infer -> actor); local = the forward pass."
        f"\nratio: remote over {best} / local, actions/s per actor with {top} actors"
    )
    return result, table


def _remote_run(cfg: Config, where: Path, n: int, mode: str, steps: int) -> dict[str, Any]:
    """One measurement: a router, ``infer`` (remote modes) and ``n`` actors of ``steps`` steps each."""
    endpoint = free_tcp_endpoint()
    run_name = f"bench-remote-{os.getpid()}"
    rcfg = with_fields(
        cfg,
        actor={"nice": 0, "envs": 1, "weights_timeout_s": 0.2},
        net={"connect": [endpoint], "run": run_name, "connect_timeout_s": 30.0},
    )
    cfg_path = where / "config.json"
    rcfg.save(cfg_path)
    base = [sys.executable, "-m"]
    with router(endpoint):
        started: list[tuple[str, subprocess.Popen]] = []
        try:
            if mode != "local":
                argv = [
                    *base,
                    "services.infer",
                    "--config",
                    str(cfg_path),
                    "--json",
                    str(where / "infer.json"),
                ]
                started.append(("infer", procs.start(argv, where / "infer.log")))
                procs.wait_until(
                    lambda: "infer ready" in (where / "infer.log").read_text(errors="replace"), "infer", 120
                )
            actors = []
            for i in range(n):
                argv = [*base, "services.actor", "--config", str(cfg_path), "--id", f"bench-{i}"]
                argv += ["--index", str(i), "--num-actors", str(n), "--max-env-steps", str(steps)]
                argv += ["--json", str(where / f"actor-{i}.json")]
                if mode != "local":
                    argv += ["--inference", "remote", "--remote-transport", mode]
                actors.append(procs.start(argv, where / f"actor-{i}.log"))
                started.insert(0, (f"actor-{i}", actors[-1]))  # the actors stop before infer
            for proc in actors:
                proc.wait(timeout=600)
        finally:
            for name, proc in started:
                procs.stop(proc, STOP_S, name=name)
    reports = []
    for i in range(n):
        path = where / f"actor-{i}.json"
        if not path.is_file():
            raise RuntimeError(
                f"bench remote: actor {i} ({mode}) wrote no report; its log:\n"
                + (where / f"actor-{i}.log").read_text(errors="replace")[-2000:]
            )
        reports.append(json.loads(path.read_text()))
    out: dict[str, Any] = {
        "steps_per_s_per_actor": statistics.mean(r["steps_per_s"] for r in reports),
        "latency_ms_p50": statistics.mean(r["latency_ms"]["p50"] for r in reports),
        "latency_ms_p99": statistics.mean(r["latency_ms"]["p99"] for r in reports),
        "fallbacks": sum(r.get("fallbacks", 0) for r in reports),
        "timeouts": sum(r.get("timeouts", 0) for r in reports),
    }
    if mode != "local" and (where / "infer.json").is_file():
        out["batch_sizes"] = json.loads((where / "infer.json").read_text())["batch_sizes"]
    return out
