"""``ncpdoom bench fleet``: many light actors (recorded experience replayed at a real actor's rate, no
ViZDoom) against one real router, learner and monitor: what one learner ingests, what it drops, how
long the weights take to reach every actor, and the learner's and monitor's memory, swept over the
actor count (``--actors``, default 8,16,32,64) to find where one learner saturates.

How it works, per actor count (each with a fresh router, learner and monitor):

* Experience is recorded once per run of the benchmark: a real :class:`common.agent.acting.VectorActor`
  (real ViZDoom, the configured environments and model, initial weights) plays until it has produced
  ``--record`` messages of ``actor.send_sequences`` sequences each, encoded with
  :func:`common.wire.codec.encode_experience`.
* Light actors run as spawned processes, ``--sessions-per-process`` Zenoh sessions each (one session,
  one actor id, one thread). Each replays the recorded sequences in turn at the real actor's message
  rate (``experience_msgs_per_s`` of docs/perf/actor.json), stamped with the newest weights version it
  has received and encoded afresh with its own id (the learner refuses an exact repeat); it subscribes
  to the weights (decoded and validated like a real actor's, by the model's tensor spec), asks the
  learner for the latest ones at start, and beats its heartbeat with its figures.
* The learner runs with ``learn.rate_limit`` off: the replay-ratio limiter would hold the actors as
  soon as the learner falls behind, and the point is what it can ingest.
* Ingest is the learner's own count: its stats' ``env_steps`` (counted on decode, before the replay),
  turned into messages through the recorded messages' exact steps per message; drops and refusals are
  its ``dropped_messages`` (ingest queue overflow), ``rejected_messages`` and ``stale_sequences``.
* Weights latency: every weights message carries the learner's ``time.time()`` taken as it is encoded,
  just before the put. Each light actor stamps ``time.time()`` on entry to its subscriber's callback;
  one machine, one clock. Latency = arrival - that stamp, over every (version, actor) pair that
  arrived in the measuring window; the spread is the last arrival of a version minus its first.
* Memory: every 0.5 s the RSS of the router, learner, monitor and light-actor processes (psutil); at
  the end the kernel's peak (``VmHWM``) where Linux has it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import multiprocessing as mp
import os
import queue
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import psutil

from common.config import Config
from common.learning.pacing import PaceGate
from common.wire import admission, codec, keys, schema
from services import procs
from services.bench.shared import ROOT, STOP_S, Result, format_table, net, progress, router, with_fields
from services.bus import Presence, bulk_publisher, free_tcp_endpoint, open_session

log = logging.getLogger("ncpdoom.bench")

ACTOR_BENCH = ROOT / "docs" / "perf" / "actor.json"  # the real actor's measured message rate
DEFAULT_ACTORS = "8,16,32,64"
BEHIND_S = 1.0  # a light actor this far behind its schedule skips the sends it missed (counted)
SATURATED_INGEST = 0.9  # ingest below this share of what the actors offered: saturated
SATURATED_LATENCY = 3.0  # weights p99 above this many times the smallest fleet's: saturated
MiB = 2**20
T = TypeVar("T")


def actor_rate() -> dict[str, float]:
    """The real actor's experience messages/s and env steps/s, from the committed actor benchmark."""
    real = json.loads(ACTOR_BENCH.read_text())
    return {
        "msgs_per_s": float(real["experience_msgs_per_s"]),
        "env_steps_per_s": float(real["actor_median"]),
        "mb_per_s": float(real["experience_mb_per_s"]),
        "envs": int(real["envs"]),
    }


def record(cfg: Config, messages: int) -> list[bytes]:
    """Real experience: a VectorActor (real ViZDoom) plays until it has ``messages`` experience messages
    of ``actor.send_sequences`` sequences each."""
    from common.agent.acting import VectorActor

    per = cfg.actor.send_sequences
    actor = VectorActor(cfg, actor_id="recorder", actor_index=0, num_actors=1, seed=cfg.actor.seed + 7)
    seqs: list[Any] = []
    try:
        while len(seqs) < messages * per:
            got, _ = actor.step()
            seqs.extend(got)
    finally:
        actor.close()
    return [
        codec.encode_experience("recorder", seqs[i * per : (i + 1) * per], cfg.env.scenario)
        for i in range(messages)
    ]


def _geometry(cfg: Config, state_size: int) -> dict[str, int]:
    return {
        "seq_len": cfg.replay.seq_len,
        "frame_size": cfg.env.frame_size,
        "state_size": state_size,
        "num_actions": cfg.env.num_actions,
    }


def learner_steps(msg: codec.ExperienceMsg, burn_in: int) -> int:
    """The env steps a learner counts for one message (as :meth:`LearnerCore.ingest` does)."""
    return sum(s.num_steps - (0 if s.first else burn_in) for s in msg.sequences)


class LightActor:
    """One light actor on its own session: replays recorded sequences, follows the weights, beats."""

    def __init__(self, session: Any, p: dict[str, Any], actor_id: str, recorded: list[list[Any]]) -> None:
        import zenoh

        self.session, self.p, self.id, self.recorded = session, p, actor_id, recorded
        self.rejects = admission.RejectCounter(log)
        self.version = 0
        self.arrivals: list[tuple[int, float, float]] = []  # (version, learner's stamp, arrival)
        self.sends: list[tuple[float, int]] = []  # (time, bytes) of each put that returned
        self.failures: list[float] = []  # times of puts that raised
        self.skipped = 0  # sends given up for being more than BEHIND_S behind the schedule
        self.held: list[tuple[float, float]] = []  # (time, seconds) held by the replay-ratio limiter
        self.pace = PaceGate(p["pace_timeout_s"])
        self._lock = threading.Lock()
        run = p["run"]
        self.presence = Presence(session, run, keys.ROLE_ACTOR, actor_id, p["heartbeat_period_s"])
        self.pub = bulk_publisher(session, keys.experience(run, actor_id))
        self.sub = session.declare_subscriber(keys.weights(run), self._on_weights)
        self.pace_sub = session.declare_subscriber(keys.pace(run), self._on_pace)
        replies = session.get(
            keys.weights(run),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=p["weights_timeout_s"],
        )
        for reply in replies:  # the latest weights at start, as a real actor asks for them
            if reply.ok is not None:
                self._offer(reply.ok.payload.to_bytes(), None)

    def _decoded(self, kind: str, decode: Callable[..., T], payload: bytes, **checks: Any) -> T | None:
        """``decode(payload, **checks)``, or None with the refusal counted under ``kind``."""
        try:
            return decode(payload, **checks)
        except codec.WireError as exc:
            self.rejects.reject(kind, exc)
            return None

    def _on_weights(self, sample: Any) -> None:  # a zenoh thread
        arrived = time.time()
        self._offer(sample.payload.to_bytes(), arrived)

    def _on_pace(self, sample: Any) -> None:  # a zenoh thread
        msg = self._decoded("pace", codec.decode_pace, sample.payload.to_bytes())
        if msg is not None:
            self.pace.offer(msg.hold)

    def _offer(self, payload: bytes, arrived: float | None) -> None:
        p = self.p
        checks = {"model_name": p["model"], "scenario": p["scenario"], "expected": p["spec"]}
        msg = self._decoded("weights", codec.decode_weights, payload, **checks)
        if msg is None:
            return
        with self._lock:
            if arrived is not None:
                self.arrivals.append((msg.version, msg.sent_time, arrived))
            self.version = max(self.version, msg.version)

    def loop(self, stop: Any, phase: float) -> None:
        """Send at the real actor's rate until ``stop`` is set; beat the heartbeat all along."""
        import zenoh

        p = self.p
        period = 1.0 / p["rate"]
        steps = p["steps_per_message"]
        next_t = time.monotonic() + phase * period
        k = sent_steps = 0
        while not stop.is_set():
            now = time.monotonic()
            self.presence.beat(
                env_steps=sent_steps,
                steps_per_s=p["rate"] * steps,
                policy_version=self.version,
                rejected_messages=self.rejects.total,
                held=self.pace.holding(),
            )
            if self.pace.holding():  # a real actor stops stepping: no experience, nothing to catch up
                self.pace.wait(0.05)
                self.held.append((time.time(), time.monotonic() - now))
                next_t = max(next_t, time.monotonic())
                continue
            if now < next_t:
                stop.wait(min(next_t - now, 0.2))
                continue
            if now - next_t > BEHIND_S:
                missed = int((now - next_t) / period)
                self.skipped += missed
                next_t += missed * period
            batch = self.recorded[k % len(self.recorded)]
            with self._lock:
                version = self.version
            seqs = [dataclasses.replace(s, policy_version=version) for s in batch]
            payload = codec.encode_experience(self.id, seqs, p["scenario"])
            try:
                self.pub.put(payload)
            except zenoh.ZError:
                self.failures.append(time.time())
            else:
                self.sends.append((time.time(), len(payload)))
                sent_steps += steps
            k += 1
            next_t += period

    def report(self) -> dict[str, Any]:
        with self._lock:
            arrivals = list(self.arrivals)
        return {
            "id": self.id,
            "sends": self.sends,
            "failures": self.failures,
            "skipped": self.skipped,
            "held": self.held,
            "arrivals": arrivals,
            "rejected": self.rejects.total,
        }

    def close(self) -> None:
        import zenoh

        with contextlib.suppress(zenoh.ZError):
            self.sub.undeclare()
            self.pace_sub.undeclare()
        self.presence.close()


def _light_process(p: dict[str, Any], ids: list[str], ready: Any, stop: Any, out: str) -> None:
    """A spawned process of light actors, one session and one thread each; writes their report to
    ``out`` after ``stop``."""
    logging.basicConfig(level=logging.WARNING)
    payloads = [Path(f).read_bytes() for f in p["recorded"]]
    geometry = p["geometry"]
    recorded = [codec.decode_experience(x, **geometry).sequences for x in payloads]
    sessions = [open_session(net(p["endpoint"], p["run"])) for _ in ids]
    actors: list[LightActor] = []
    try:
        actors = [LightActor(s, p, i, recorded) for s, i in zip(sessions, ids, strict=True)]
        ready.put(len(actors))
        threads = [
            threading.Thread(target=a.loop, args=(stop, (p["first"] + j) / p["total"]), daemon=True)
            for j, a in enumerate(actors)
        ]
        for t in threads:
            t.start()
        stop.wait()
        for t in threads:
            t.join(30.0)
        Path(out).write_text(json.dumps([a.report() for a in actors]))
    finally:
        for a in actors:
            a.close()
        for s in sessions:
            with contextlib.suppress(Exception):
                s.close()


class Sampler:
    """The RSS (every ``period_s``) and CPU time of named processes, on a thread."""

    def __init__(self, period_s: float = 0.5) -> None:
        self.period_s = period_s
        self.procs: dict[str, list[psutil.Process]] = {}
        self.peak: dict[str, int] = {}  # role -> the largest RSS sampled (bytes), summed over its processes
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def add(self, role: str, pid: int) -> None:
        self.procs.setdefault(role, []).append(psutil.Process(pid))

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def sample(self) -> None:
        for role, ps in list(self.procs.items()):
            total = 0
            for proc in ps:
                with contextlib.suppress(psutil.Error):
                    total += proc.memory_info().rss
            self.peak[role] = max(self.peak.get(role, 0), total)

    def cpu(self) -> dict[str, float]:
        """CPU seconds (user + system) used so far, by role."""
        out: dict[str, float] = {}
        for role, ps in self.procs.items():
            for proc in ps:
                with contextlib.suppress(psutil.Error):
                    t = proc.cpu_times()
                    out[role] = out.get(role, 0.0) + t.user + t.system
        return out

    def hwm(self) -> dict[str, int]:
        """The kernel's peak RSS (VmHWM, bytes) by role, where /proc has it."""
        out: dict[str, int] = {}
        for role, ps in self.procs.items():
            for proc in ps:
                with contextlib.suppress(OSError, ValueError):
                    for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
                        if line.startswith("VmHWM:"):
                            out[role] = out.get(role, 0) + int(line.split()[1]) * 1024
        return out

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)


def _busy_s() -> float:
    """CPU seconds the whole machine has spent busy (every core, every process: user, system, nice)."""
    t = psutil.cpu_times()
    return float(sum(t) - t.idle - getattr(t, "iowait", 0.0))


def _pct(xs: list[float], q: float) -> float | None:
    return float(np.percentile(xs, q)) if xs else None


def _window_rate(samples: list[tuple[float, Any]], w0: float, w1: float, field: str) -> tuple[float, float]:
    """(rate/s, delta) of a cumulative stats field between the first sample at or after ``w0`` and the
    last at or before ``w1``; (nan, nan) with fewer than two."""
    inside = [(t, s) for t, s in samples if w0 <= t <= w1]
    if len(inside) < 2 or inside[-1][0] <= inside[0][0]:
        return float("nan"), float("nan")
    delta = float(getattr(inside[-1][1], field) - getattr(inside[0][1], field))
    return delta / (inside[-1][0] - inside[0][0]), delta


@dataclasses.dataclass
class Replay:
    """The recorded experience and how the light actors replay it."""

    files: list[Path]  # one encoded experience message each
    steps_per_message: float  # env steps the learner counts per message (mean over the files)
    message_bytes: float
    rate: float  # messages/s per light actor
    spec: dict[str, Any]  # the model's tensor spec, to validate the weights by
    state_size: int


def fleet_run(
    cfg: Config, where: Path, n: int, per_process: int, rec: Replay, measure_s: float, warmup_s: float
) -> dict[str, Any]:
    """One actor count: router, learner, monitor and ``n`` light actors; the figures of the window."""
    steps_per_message, message_bytes = rec.steps_per_message, rec.message_bytes
    endpoint = free_tcp_endpoint()
    run_name = f"bench-fleet-{os.getpid()}-{n}"
    rcfg = with_fields(cfg, net={"connect": [endpoint], "run": run_name, "connect_timeout_s": 60.0})
    cfg_path = where / "config.json"
    rcfg.save(cfg_path)
    base = [sys.executable, "-m"]
    stats: list[tuple[float, schema.LearnerStats]] = []
    sampler = Sampler()
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Queue(), ctx.Event()
    groups = [list(range(i, min(n, i + per_process))) for i in range(0, n, per_process)]
    p = {
        "endpoint": endpoint,
        "run": run_name,
        "model": rcfg.model.name,
        "scenario": rcfg.env.scenario,
        "spec": rec.spec,
        "geometry": _geometry(rcfg, rec.state_size),
        "recorded": [str(f) for f in rec.files],
        "rate": rec.rate,
        "steps_per_message": steps_per_message,
        "heartbeat_period_s": rcfg.net.heartbeat_period_s,
        "weights_timeout_s": rcfg.actor.weights_timeout_s,
        "pace_timeout_s": rcfg.actor.pace_timeout_s,
        "total": n,
    }
    children: list[Any] = []
    started: list[tuple[str, Any]] = []
    load0 = os.getloadavg()[0]
    with router(endpoint) as router_proc, open_session(net(endpoint, run_name)) as session:
        sampler.add("router", router_proc.pid)

        def on_stats(sample: Any) -> None:
            with contextlib.suppress(codec.WireError):
                stats.append((time.time(), codec.decode_stats(sample.payload.to_bytes())))

        stats_sub = session.declare_subscriber(keys.stats(run_name), on_stats)
        try:
            learner_log = where / "learner.log"
            argv = [*base, "services.learner", "--config", str(cfg_path), "--run-dir", str(where / "run")]
            started.append(("learner", procs.start(argv, learner_log)))
            sampler.add("learner", started[-1][1].pid)
            argv = [*base, "services.monitor", "--config", str(cfg_path), "--http-port", "0"]
            argv += ["--run-dir", str(where / "monitor")]
            started.append(("monitor", procs.start(argv, where / "monitor.log")))
            sampler.add("monitor", started[-1][1].pid)
            sampler.start()
            procs.wait_until(
                lambda: "learner up" in learner_log.read_text(errors="replace"), "the learner", 300
            )
            for g, ids in enumerate(groups):
                names = [f"light-{i}" for i in ids]
                out = str(where / f"actors-{g}.json")
                child = ctx.Process(
                    target=_light_process, args=({**p, "first": ids[0]}, names, ready, stop, out)
                )
                child.start()
                children.append((child, out))
                assert child.pid is not None  # started
                sampler.add("actors", child.pid)
            got = 0
            deadline = time.monotonic() + 300
            while got < n:
                with contextlib.suppress(queue.Empty):
                    got += ready.get(timeout=1.0)
                if dead := [c.name for c, _ in children if not c.is_alive()]:
                    raise RuntimeError(f"bench fleet: light-actor processes {dead} exited before ready")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"bench fleet: {got} of {n} light actors ready after 300 s")
            time.sleep(warmup_s)
            w0, cpu0, busy0 = time.time(), sampler.cpu(), _busy_s()
            time.sleep(measure_s)
            w1, cpu1, busy1 = time.time(), sampler.cpu(), _busy_s()
            sampler.sample()
            hwm = sampler.hwm()
            summary_path = where / "monitor" / "summary.json"
            summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
        finally:
            stop.set()
            for child, _ in children:
                child.join(60.0)
                procs.stop(child, STOP_S, name=child.name)
            for name, proc in reversed(started):
                procs.stop(proc, STOP_S, name=name)
            sampler.close()
            stats_sub.undeclare()
    reports = []
    for child, out in children:
        if not Path(out).is_file():
            raise RuntimeError(f"bench fleet: light-actor process {child.name} wrote no report")
        reports.extend(json.loads(Path(out).read_text()))
    span = w1 - w0
    sends = [(t, b) for r in reports for t, b in r["sends"] if w0 <= t <= w1]
    failures = sum(1 for r in reports for t in r["failures"] if w0 <= t <= w1)
    steps_s, _ = _window_rate(stats, w0, w1, "env_steps")
    _, dropped = _window_rate(stats, w0, w1, "dropped_messages")
    _, rejected = _window_rate(stats, w0, w1, "rejected_messages")
    stale_s, _ = _window_rate(stats, w0, w1, "stale_sequences")
    updates_s, _ = _window_rate(stats, w0, w1, "updates")
    ingest_msgs = steps_s / steps_per_message
    seqs_s = ingest_msgs * cfg.actor.send_sequences - stale_s
    offered = len(sends) / span
    latencies: list[float] = []
    by_version: dict[int, list[float]] = {}
    for r in reports:
        for version, sent, arrived in r["arrivals"]:
            if w0 <= arrived <= w1:
                latencies.append(1e3 * (arrived - sent))
                by_version.setdefault(version, []).append(arrived)
    spreads = [1e3 * (max(a) - min(a)) for a in by_version.values() if len(a) == n]
    complete = sum(1 for a in by_version.values() if len(a) == n)
    last = stats[-1][1] if stats else None
    cpu = {role: (cpu1.get(role, 0.0) - cpu0.get(role, 0.0)) / span for role in cpu1}
    busy = (busy1 - busy0) / span
    actors_seen = summary.get("actors_alive")
    return {
        "actors": n,
        "processes": len(groups),
        "sessions_per_process": max(len(g) for g in groups),
        "window_s": span,
        "offered_msgs_per_s": offered,
        "offered_mb_per_s": sum(b for _, b in sends) / span / 1e6,
        "target_msgs_per_s": n * rec.rate,
        "rate_limit": cfg.learn.rate_limit,
        "ingest_env_steps_per_s": steps_s,
        "ingest_msgs_per_s": ingest_msgs,
        "ingest_mb_per_s": ingest_msgs * message_bytes / 1e6,
        "ingest_sequences_per_s_accepted": seqs_s,
        "ingest_share": ingest_msgs / offered if offered else float("nan"),
        "learner_updates_per_s": updates_s,
        "learner_dropped": dropped,
        "learner_rejected": rejected,
        "learner_stale_per_s": stale_s,
        "learner_dropped_total": last.dropped_messages if last else None,
        "learner_stats_in_window": sum(1 for t, _ in stats if w0 <= t <= w1),
        "learner_env_steps_total": last.env_steps if last else 0,
        "weights_arrivals_total": sum(len(r["arrivals"]) for r in reports),
        "actors_held_s_total": sum(d for r in reports for _, d in r["held"]),
        "learner_replay_size": last.replay_size if last else None,
        "replay_min_size": cfg.replay.min_size,
        "learner_rejected_total": last.rejected_messages if last else None,
        "actor_send_failures": failures,
        "actor_sends_skipped": sum(r["skipped"] for r in reports),
        "actor_weights_rejected": sum(r["rejected"] for r in reports),
        "weights_versions": len(by_version),
        "weights_versions_complete": complete,
        "weights_latency_ms": {
            "samples": len(latencies),
            "p50": _pct(latencies, 50),
            "p99": _pct(latencies, 99),
            "max": max(latencies) if latencies else None,
        },
        "weights_spread_ms": {"p50": _pct(spreads, 50), "p99": _pct(spreads, 99)},
        "rss_peak_mb": {role: b / MiB for role, b in sampler.peak.items()},
        "rss_hwm_mb": {role: b / MiB for role, b in hwm.items()},
        "cpu_cores": cpu,
        "machine_busy_cores": busy,
        "others_busy_cores": max(0.0, busy - sum(cpu.values())),
        "actors_held_share": sum(d for r in reports for t, d in r["held"] if w0 <= t <= w1) / (n * span),
        "monitor_actors_alive": actors_seen,
        "monitor_dropped": (summary.get("monitor") or {}).get("dropped_messages"),
        "load_1min": [load0, os.getloadavg()[0]],
    }


def saturation(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The first actor count at which ingest falls under SATURATED_INGEST of what was offered, the
    learner drops or refuses messages, actors fail to send, or the weights' p99 climbs past
    SATURATED_LATENCY times the smallest fleet's; None if none did."""
    base = runs[0]["weights_latency_ms"]["p99"]
    for r in runs:
        reasons = []
        if not r["ingest_share"] >= SATURATED_INGEST:
            reasons.append("ingest")
        if (r["learner_dropped"] or 0) > 0 or (r["learner_rejected"] or 0) > 0:
            reasons.append("drops")
        if r["actor_send_failures"] or r["actor_sends_skipped"]:
            reasons.append("send")
        p99 = r["weights_latency_ms"]["p99"]
        if base is not None and p99 is not None and p99 > SATURATED_LATENCY * base:
            reasons.append("latency")
        if reasons:
            return {"actors": r["actors"], "reasons": reasons}
    return {"actors": None, "reasons": []}


def command(args: argparse.Namespace, counts: list[int], per_process: int) -> str:
    """The command line that gives this result (the docs print it)."""
    parts = ["ncpdoom bench fleet", f"--actors {','.join(map(str, counts))}"]
    parts.append(f"--sessions-per-process {per_process}")
    if args.seconds is not None:
        parts.append(f"--seconds {args.seconds:g}")
    if args.quick:
        parts.append("--quick")
    if getattr(args, "config", None):
        parts.append(f"--config {args.config}")
    parts += [f"--set {o}" for o in getattr(args, "overrides", None) or []]
    if getattr(args, "scenario", None):
        parts.append(f"--scenario {args.scenario}")
    if args.json:
        parts.append(f"--json {args.json}")
    return " ".join(parts)


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """Sweep the actor count; see the module's docstring for what is measured and how."""
    from common.agent.models import build_model, state_dict_to_numpy

    counts = [int(c) for c in (args.actors or ("4" if args.quick else DEFAULT_ACTORS)).split(",") if c]
    per_process = max(1, args.sessions_per_process)
    measure_s = args.seconds if args.seconds is not None else (3.0 if args.quick else 30.0)
    warmup_s = 1.0 if args.quick else 5.0
    n_record = 4 if args.quick else 32
    if args.quick:
        cfg = with_fields(
            cfg, actor={"envs": 2}, replay={"min_size": 8, "capacity": 512}, learn={"publish_every": 1}
        )
    free = with_fields(cfg, learn={"rate_limit": False})  # the sweep: what the learner can ingest
    real = actor_rate()
    model = build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions)
    spec = codec.tensor_spec(state_dict_to_numpy(model.state_dict()))
    state_size = model.state_size
    runs = []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-fleet-") as tmp:
        t0 = time.monotonic()
        payloads = record(cfg, n_record)
        record_s = time.monotonic() - t0
        files = []
        for i, payload in enumerate(payloads):
            files.append(Path(tmp) / f"recorded-{i}.msgpack")
            files[-1].write_bytes(payload)
        msgs = [codec.decode_experience(x, **_geometry(cfg, state_size)) for x in payloads]
        steps_per_message = float(np.mean([learner_steps(m, cfg.replay.burn_in) for m in msgs]))
        message_bytes = float(np.mean([len(x) for x in payloads]))
        rec = Replay(files, steps_per_message, message_bytes, real["msgs_per_s"], spec, state_size)
        # the sweep with the limiter off, then the largest fleet once more as configured (limiter on by
        # default: the actors are held to what the learner trains)
        plan = [(n, free) for n in counts] + [(counts[-1], cfg)]
        for i, (n, run_cfg) in enumerate(progress(plan, "bench fleet", "fleet")):
            where = Path(tmp) / f"run-{i}-actors-{n}"
            where.mkdir()
            runs.append(fleet_run(run_cfg, where, n, per_process, rec, measure_s, warmup_s))
            log.info("fleet bench: %s", runs[-1])
    runs, deployed = runs[:-1], runs[-1]
    sat = saturation(runs)
    best = max(runs, key=lambda r: r["ingest_msgs_per_s"] if math.isfinite(r["ingest_msgs_per_s"]) else -1)
    result = {
        "name": "fleet",
        "command": command(args, counts, per_process),
        "actor_rate": real,
        "actor_rate_source": ACTOR_BENCH.relative_to(ROOT).as_posix(),
        "recorded_messages": n_record,
        "record_s": record_s,
        "message_bytes": message_bytes,
        "sequences_per_message": cfg.actor.send_sequences,
        "steps_per_message": steps_per_message,
        "measure_s": measure_s,
        "behind_s": BEHIND_S,
        "saturated_below_ingest_share": SATURATED_INGEST,
        "saturated_above_p99_times": SATURATED_LATENCY,
        "warmup_s": warmup_s,
        "rate_limit_configured": cfg.learn.rate_limit,
        "replay_ratio": cfg.learn.replay_ratio,
        "learner_device": cfg.learn.device,
        "ingest_queue": cfg.learn.ingest_queue,
        "publish_every": cfg.learn.publish_every,
        "runs": runs,
        "deployed": deployed,
        "saturation": sat,
        "max_ingest_msgs_per_s": best["ingest_msgs_per_s"],
        "max_ingest_mb_per_s": best["ingest_mb_per_s"],
        "ratio": runs[-1]["ingest_share"],
    }
    rows = []
    for r in [*runs, deployed]:
        lat = r["weights_latency_ms"]
        rows.append(
            (
                f"{r['actors']}{' (limiter)' if r['rate_limit'] else ''}",
                r["offered_msgs_per_s"],
                r["ingest_msgs_per_s"],
                r["ingest_mb_per_s"],
                r["ingest_sequences_per_s_accepted"],
                r["learner_dropped"],
                r["actor_send_failures"] + r["actor_sends_skipped"],
                "-" if lat["p50"] is None else f"{lat['p50']:.1f}",
                "-" if lat["p99"] is None else f"{lat['p99']:.1f}",
                r["rss_peak_mb"].get("learner", float("nan")),
                r["rss_peak_mb"].get("monitor", float("nan")),
            )
        )
    header = (
        "actors",
        "offered msg/s",
        "ingest msg/s",
        "MB/s",
        "seq/s",
        "dropped",
        "send fail+skip",
        "w p50 ms",
        "w p99 ms",
        "learner MiB",
        "monitor MiB",
    )
    table = format_table(header, rows)
    where_sat = sat["actors"]
    table += (
        f"\n{message_bytes / 1e3:.0f} kB messages at {real['msgs_per_s']:.1f} msg/s per actor "
        f"({result['actor_rate_source']}); saturates at "
        + (f"{where_sat} actors ({', '.join(sat['reasons'])})" if where_sat else "none of these counts")
        + "\nratio: ingest / offered at the largest count"
    )
    return result, table
