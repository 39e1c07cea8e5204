"""``ncpdoom bench NAME``: benchmarks that measure a ratio side by side in one run.

``ltc`` (the fast LTC against ncps's), ``actor`` (the full actor process against bare ViZDoom),
``learner`` (the learner's update loop against the bare model forward+backward), ``transport`` (codec +
Zenoh against raw Zenoh bytes; weights broadcast latency), ``scaling`` (1, 2, 4 actors through ``ncpdoom
up``), ``solve`` (wall time and steps until the evaluation score reaches 70, per seed and model) and
``noise`` (the noise std each frame source leaves on the network's input; its env step time).
Each prints a table and, with ``--json OUT``, writes ``{"name", ..., "ratio"}``. ``--quick`` shrinks
every size so that a run takes seconds (what tests/test_bench.py runs); the real figures come from the
default sizes. docs/performance.md has the results and the commands.

The measuring code without Zenoh lives in :mod:`common.benchmarks`. Processes are started with exec
(``python -m services.<role>``) or multiprocessing's spawn, never forked with a live Zenoh session.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import multiprocessing as mp
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from common import benchmarks, keys, wire
from common.config import MODEL_NAMES, Config, NetConfig
from services.bus import free_tcp_endpoint, open_session

log = logging.getLogger("ncpdoom.bench")

NAMES = ("ltc", "actor", "learner", "transport", "scaling", "solve", "remote", "noise")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=NAMES, help="which benchmark")
    parser.add_argument("--json", metavar="OUT", help="write the result as JSON here")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks the plumbing in seconds")
    parser.add_argument("--seconds", type=float, default=None, help="measuring time per side and round")
    parser.add_argument("--rounds", type=int, default=None, help="alternating rounds per side")
    parser.add_argument("--actors", default="1,2,4", help="scaling, remote: actor counts (default 1,2,4)")
    parser.add_argument("--steps", type=int, default=None, help="remote: env steps per actor and run")
    parser.add_argument(
        "--device",
        default=None,
        help="learner: time the update on this device (auto, cpu, cuda[:N]) against the CPU, for --models",
    )
    parser.add_argument(
        "--models", default="ncp,gru", help="solve, learner --device: models (default ncp,gru)"
    )
    parser.add_argument("--seeds", type=int, default=3, help="solve: seeds per model (default 3)")
    parser.add_argument(
        "--first-seed", type=int, default=0, help="solve: the first seed (default 0; seeds count up from it)"
    )
    parser.add_argument("--max-minutes", type=float, default=None, help="solve/scaling: wall time per run")
    parser.add_argument("--score", type=float, default=70.0, help="solve: evaluation mean score to reach")
    parser.add_argument("--receivers", type=int, default=2, help="transport: weight receivers ('actors')")


def run(args: argparse.Namespace, cfg: Config) -> int:
    import torch

    torch.set_num_threads(cfg.learn.threads)
    runner = {
        "ltc": bench_ltc,
        "actor": bench_actor,
        "learner": bench_learner,
        "transport": bench_transport,
        "scaling": bench_scaling,
        "solve": bench_solve,
        "remote": bench_remote,
        "noise": bench_noise,
    }[args.name]
    result, table = runner(args, cfg)
    result["machine"] = benchmarks.machine()
    result["quick"] = bool(args.quick)
    result["config"] = {"model": cfg.model.name, "ltc_impl": cfg.model.ltc_impl, "envs": cfg.actor.envs}
    print(table)
    print(f"{args.name}: ratio {result['ratio']:.3f}" if result.get("ratio") is not None else args.name)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2, default=float) + "\n")
    return 0


Result = tuple[dict[str, Any], str]


def _sizes(args: argparse.Namespace, seconds: float, rounds: int, quick_s: float, quick_r: int) -> tuple:
    if args.quick:
        seconds, rounds = quick_s, quick_r
    return (args.seconds if args.seconds is not None else seconds, args.rounds or rounds)


# --------------------------------------------------------------------------------------------- noise


def bench_noise(args: argparse.Namespace, cfg: Config) -> Result:
    """The noise test's frame sources: noise std at the network's input, and the env step time."""
    round_s, rounds = _sizes(args, 0.5, 5, 0.02, 1)
    result = benchmarks.noise_benchmark(frames=20 if args.quick else 400, rounds=rounds, round_s=round_s)
    return result, benchmarks.noise_table(result)


# --------------------------------------------------------------------------------------------- ltc


def bench_ltc(args: argparse.Namespace, cfg: Config) -> Result:
    round_s, rounds = _sizes(args, 0.4, 7, 0.02, 1)
    result = benchmarks.ltc_benchmark(
        cfg,
        inference_batches=(1, 16) if args.quick else (1, 2, 4, 8, 16),
        train_batch=4 if args.quick else 32,
        seq_lens=[3] if args.quick else [cfg.replay.seq_len + 1, 16],
        rounds=rounds,
        round_s=round_s,
    )
    return result, benchmarks.ltc_table(result)


# --------------------------------------------------------------------------------------------- helpers


@contextlib.contextmanager
def _router(endpoint: str) -> Iterator[subprocess.Popen]:
    """A router process on ``endpoint`` for the duration of the block."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.router", "--listen", endpoint],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        yield proc
    finally:
        _stop(proc)


def _stop(proc: subprocess.Popen | mp.process.BaseProcess, timeout_s: float = 15.0) -> None:
    """SIGTERM this one child (by its pid), then SIGKILL it if it does not exit."""
    if isinstance(proc, subprocess.Popen):
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return
    if proc.is_alive():
        proc.terminate()
        proc.join(timeout_s)
        if proc.is_alive():
            proc.kill()
            proc.join()


def _net(endpoint: str, run: str) -> NetConfig:
    return NetConfig(run=run, connect=[endpoint], connect_timeout_s=20.0)


def _with(cfg: Config, **sections: dict[str, Any]) -> Config:
    """``cfg`` with some fields of some sections replaced (validated)."""
    data = cfg.to_dict()
    for section, fields in sections.items():
        data[section].update(fields)
    return Config.model_validate(data)


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.05) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"bench: timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)


# --------------------------------------------------------------------------------------------- actor


def bench_actor(args: argparse.Namespace, cfg: Config) -> Result:
    """The real actor process (``python -m services.actor``, publishing to a Zenoh subscriber in this
    process) against bare ViZDoom stepped here, with the same resolution, frame skip and number of
    games, in alternating phases: raw, actor, raw, actor, ..., raw. Between its phases the actor is
    paused (SIGSTOP), so the two sides never share the CPU. The actor's rate comes from its own
    heartbeats (sender-timed step counts) inside each phase; the ratio is the median actor phase over
    the median raw phase."""
    import psutil

    phase_s, rounds = _sizes(args, 6.0, 5, 3.0, 1)
    n_envs = cfg.actor.envs
    run_name = f"bench-actor-{os.getpid()}"
    actor_id = "bench-actor-0"
    endpoint = free_tcp_endpoint()
    # nice 0: the raw side runs at this process's priority; the actor must too for a fair ratio.
    acfg = _with(
        cfg,
        actor={"nice": 0, "weights_timeout_s": 0.5},
        net={"connect": [endpoint], "run": run_name, "connect_timeout_s": 20.0},
    )
    beats: list[tuple[float, int]] = []
    exp = {"messages": 0, "bytes": 0}
    lock = threading.Lock()

    def on_beat(sample: Any) -> None:
        try:
            hb = wire.decode_heartbeat(sample.payload.to_bytes())
        except wire.WireError:
            return
        with lock:
            beats.append((hb.time, hb.env_steps))

    def on_experience(sample: Any) -> None:
        n = len(sample.payload.to_bytes())
        with lock:
            exp["messages"] += 1
            exp["bytes"] += n

    raw = benchmarks.RawDoom(cfg.env, n_envs, seed=1)
    raw_rates: list[float] = []
    actor_rates: list[float] = []
    cpu = {"python": 0.0, "engines": 0.0}
    actor_s = 0.0
    exp_total = {"messages": 0, "bytes": 0}
    try:
        with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp, _router(endpoint):
            cfg_path = Path(tmp) / "actor.json"
            acfg.save(cfg_path)
            with open_session(_net(endpoint, run_name)) as session:
                subs = [
                    session.declare_subscriber(keys.heartbeat(run_name, "actor", actor_id), on_beat),
                    session.declare_subscriber(keys.experience(run_name, actor_id), on_experience),
                ]
                # the actor holds its experience back while no learner is alive: this process stands in
                token = session.liveliness().declare_token(keys.alive(run_name, keys.ROLE_LEARNER, "bench"))
                argv = [sys.executable, "-m", "services.actor", "--config", str(cfg_path), "--id", actor_id]
                proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, cwd=tmp)
                ps = psutil.Process(proc.pid)
                try:
                    _wait(lambda: any(s > 0 for _, s in beats), 120.0, "the actor's first steps")
                    time.sleep(2.0 if args.quick else 4.0)  # warm-up
                    os.kill(proc.pid, signal.SIGSTOP)
                    for _ in range(rounds):
                        raw_rates.append(raw.run(phase_s)["steps_per_s"])
                        with lock:
                            exp0 = dict(exp)
                        cpu0 = _tree_cpu(ps)
                        t0 = time.time()
                        os.kill(proc.pid, signal.SIGCONT)
                        time.sleep(phase_s)
                        os.kill(proc.pid, signal.SIGSTOP)
                        t1 = time.time()
                        cpu1 = _tree_cpu(ps)
                        time.sleep(0.3)  # the last beats of the phase arrive
                        with lock:
                            inside = [b for b in beats if t0 + 0.05 < b[0] < t1]
                            exp1 = dict(exp)
                        if len(inside) >= 2 and inside[-1][0] > inside[0][0]:
                            span = inside[-1][0] - inside[0][0]
                            actor_rates.append((inside[-1][1] - inside[0][1]) / span)
                        for k in cpu:
                            cpu[k] += cpu1[k] - cpu0[k]
                        for k in exp_total:
                            exp_total[k] += exp1[k] - exp0[k]
                        actor_s += t1 - t0
                    raw_rates.append(raw.run(phase_s)["steps_per_s"])
                finally:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(proc.pid, signal.SIGCONT)
                    _stop(proc)
                    for entity in [*subs, token]:
                        entity.undeclare()
    finally:
        raw.close()
    if not actor_rates:
        raise RuntimeError("bench actor: no actor phase had two heartbeats; use longer --seconds")
    actor_rate = statistics.median(actor_rates)
    raw_rate = statistics.median(raw_rates)
    result = {
        "name": "actor",
        "envs": n_envs,
        "resolution": cfg.env.resolution,
        "frame_skip": cfg.env.frame_skip,
        "phase_s": phase_s,
        "raw_steps_per_s": raw_rates,
        "actor_steps_per_s": actor_rates,
        "raw_median": raw_rate,
        "actor_median": actor_rate,
        "experience_msgs_per_s": exp_total["messages"] / actor_s,
        "experience_mb_per_s": exp_total["bytes"] / actor_s / 1e6,
        "actor_cpu": {k: v / actor_s for k, v in cpu.items()},
        "ratio": actor_rate / raw_rate,
        "goal": {"ratio_at_least": 0.7},
    }
    rows = [("raw ViZDoom", *raw_rates), ("actor process", *actor_rates)]
    width = max(len(raw_rates), len(actor_rates))
    rows = [(*r, *([None] * (width + 1 - len(r)))) for r in rows]
    header = ("side", *(f"phase {i + 1}" for i in range(width)))
    table = benchmarks.format_table(header, rows)
    c = result["actor_cpu"]
    table += (
        f"\nenv steps/s; medians: actor {actor_rate:,.0f}, raw {raw_rate:,.0f}, ratio {result['ratio']:.3f}. "
        f"{n_envs} envs, {cfg.env.resolution}, frame skip {cfg.env.frame_skip}; actor CPU per wall second: "
        f"python {c['python']:.2f}, engines {c['engines']:.2f}; experience "
        f"{result['experience_msgs_per_s']:.1f} msg/s, {result['experience_mb_per_s']:.2f} MB/s"
    )
    return result, table


def _tree_cpu(ps: Any) -> dict[str, float]:
    """CPU seconds of a process (user+system) and of its live children (the ViZDoom engines)."""
    own = ps.cpu_times()
    kids = 0.0
    for child in ps.children(recursive=True):
        with contextlib.suppress(Exception):
            t = child.cpu_times()
            kids += t.user + t.system
    return {"python": own.user + own.system, "engines": kids}


# --------------------------------------------------------------------------------------------- learner


def bench_learner(args: argparse.Namespace, cfg: Config) -> Result:
    """The learner's own loop (``LearnerService``: ingest and decode of experience at the configured
    replay ratio, replay sampling, the double-DQN update, priority updates, a weights encoding every
    ``publish_every`` updates; no Zenoh) against the bare model on batches sampled from the same
    replay: online forward (train mode) + target forward (no gradients) + backward of the mean Q.
    With ``--device``: :func:`bench_learner_devices` instead."""
    import torch

    from common.types import Batch
    from services.learner.service import LearnerService

    if args.device:
        return bench_learner_devices(args, cfg)

    round_s, rounds = _sizes(args, 3.0, 5, 0.05, 1)
    if args.quick:
        cfg = _with(cfg, learn={"batch_size": 2}, replay={"min_size": 4, "capacity": 64, "seq_len": 4})
    lc, rc = cfg.learn, cfg.replay
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        service = LearnerService(cfg, Path(tmp))
        state_size = service.learner.online.state_size
        per_msg = cfg.actor.send_sequences
        seqs = benchmarks.synthetic_sequences(8 * per_msg, rc.seq_len, cfg.env.frame_size, state_size)
        state = {"credit": 0.0, "msg": 0}

        def payload() -> bytes:
            """A fresh message (the learner refuses exact repeats), played by the current weights."""
            i = state["msg"] % (len(seqs) // per_msg)
            state["msg"] += 1
            batch = seqs[i * per_msg : (i + 1) * per_msg]
            for seq in batch:
                seq.policy_version = service.policy_version
            return wire.encode_experience("bench", batch)

        fill = max(rc.min_size, 4 * lc.batch_size)
        while len(service.replay) < fill:
            if not service.ingest([payload()]):
                raise RuntimeError("bench learner: the learner refuses the synthetic experience")
        new_steps_per_msg = per_msg * (rc.seq_len - rc.burn_in)
        msgs_per_update = lc.batch_size * rc.seq_len / lc.replay_ratio / new_steps_per_msg

        def learner_step() -> None:
            state["credit"] += msgs_per_update
            while state["credit"] >= 1.0:
                service.ingest([payload()])  # encoding included: ~0.2 ms a message, <1% of an update
                state["credit"] -= 1.0
            service.train_once()
            if service.learner.updates % lc.publish_every == 0:
                service.encode_weights()

        batches: list[Batch] = [service.replay.sample(lc.batch_size) for _ in range(16)]
        online, target = service.learner.online, service.learner.target
        bare_state = {"i": 0}

        def bare_step() -> None:
            batch = batches[bare_state["i"] % len(batches)]
            bare_state["i"] += 1
            online.train()
            q, _ = online(batch.obs, batch.state)
            with torch.no_grad():
                target(batch.obs, batch.state)
            online.zero_grad(set_to_none=True)
            q.mean().backward()

        # the same bare step with the reference layers (ncps LTC, plain conv and pool): before/after
        ref_online = benchmarks.reference_model(online, cfg.model)
        ref_target = benchmarks.reference_model(target, cfg.model).requires_grad_(False).eval()

        def reference_step() -> None:
            batch = batches[bare_state["i"] % len(batches)]
            bare_state["i"] += 1
            ref_online.train()
            q, _ = ref_online(batch.obs, batch.state)
            with torch.no_grad():
                ref_target(batch.obs, batch.state)
            ref_online.zero_grad(set_to_none=True)
            q.mean().backward()

        timing = benchmarks.interleave(
            {"learner": learner_step, "bare": bare_step, "reference": reference_step},
            rounds=rounds,
            round_s=round_s,
            warmup=1,
        )
    steps = lc.batch_size * rc.seq_len  # sequence-steps trained per update
    learner_rate = steps / timing["learner"].wall_s
    bare_rate = steps / timing["bare"].wall_s
    ratio = learner_rate / bare_rate
    result = {
        "name": "learner",
        "batch_size": lc.batch_size,
        "seq_len": rc.seq_len,
        "replay_ratio": lc.replay_ratio,
        "learner_seq_steps_per_s": learner_rate,
        "bare_seq_steps_per_s": bare_rate,
        "learner_ms_per_update": 1e3 * timing["learner"].wall_s,
        "bare_ms_per_update": 1e3 * timing["bare"].wall_s,
        "cpu_ratio": timing["bare"].cpu_s / timing["learner"].cpu_s,
        "overhead": 1.0 - ratio,
        "supports_env_steps_per_s": learner_rate / lc.replay_ratio,
        "reference_bare_ms_per_update": 1e3 * timing["reference"].wall_s,
        "speedup_vs_reference_layers": timing["reference"].wall_s / timing["bare"].wall_s,
        "ratio": ratio,
        "goal": {"overhead_at_most": 0.15},
    }
    ref_rate = steps / timing["reference"].wall_s
    rows = [
        ("learner loop", 1e3 * timing["learner"].wall_s, learner_rate, ratio),
        ("bare forward+backward", 1e3 * timing["bare"].wall_s, bare_rate, 1.0),
        ("bare, reference layers", 1e3 * timing["reference"].wall_s, ref_rate, ref_rate / bare_rate),
    ]
    table = benchmarks.format_table(("side", "ms/update", "seq-steps/s", "vs bare"), rows)
    table += (
        f"\nbatch {lc.batch_size} x {rc.seq_len} steps, model {cfg.model.name} ({cfg.model.ltc_impl} LTC); "
        f"learner overhead {100 * result['overhead']:.1f}%; at replay ratio {lc.replay_ratio:g} it keeps up "
        f"with {result['supports_env_steps_per_s']:.0f} env steps/s of actors.\nThe fast layers make the "
        f"bare step {result['speedup_vs_reference_layers']:.2f}x faster than the reference layers "
        "(ncps LTC, plain conv/pool)"
    )
    return result, table


def bench_learner_devices(args: argparse.Namespace, cfg: Config) -> Result:
    """The learner's update step (``LearnerService.train_once``: replay sampling, the batch moved to the
    device through pinned memory, the double-DQN update, the priority write-back; a weights encoding
    from a CPU copy every ``publish_every`` updates) on ``--device`` against the same on the CPU, in
    alternating rounds, for each of ``--models``; peak GPU memory of each model's GPU side. Without a
    GPU (``--device auto`` on a CPU machine) only the CPU side runs, and the result says so."""
    import torch

    from common.device import DeviceError, select_device
    from services.learner.service import LearnerService

    try:
        choice = select_device(args.device)
    except DeviceError as exc:
        raise SystemExit(f"ncpdoom bench learner: {exc}") from None
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    round_s, rounds = _sizes(args, 3.0, 5, 0.05, 1)
    if args.quick:
        cfg = _with(cfg, learn={"batch_size": 2}, replay={"min_size": 4, "capacity": 64, "seq_len": 4})
    sides = {"cpu": "cpu"} if not choice.is_cuda else {"cpu": "cpu", "gpu": str(choice.device)}
    lc, rc = cfg.learn, cfg.replay
    per_update = lc.batch_size * rc.seq_len
    results: dict[str, Any] = {}
    rows = []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        for model in models:
            services: dict[str, LearnerService] = {}
            for side, spec in sides.items():
                scfg = _with(cfg, model={"name": model}, learn={"device": spec})
                svc = LearnerService(scfg, Path(tmp) / f"{model}-{side}")
                seqs = benchmarks.synthetic_sequences(
                    max(rc.min_size, 4 * lc.batch_size),
                    rc.seq_len,
                    cfg.env.frame_size,
                    svc.learner.online.state_size,
                )
                per_msg = cfg.actor.send_sequences
                for i in range(0, len(seqs), per_msg):
                    svc.ingest([wire.encode_experience(f"bench-{i}", seqs[i : i + per_msg])])
                services[side] = svc
            if choice.is_cuda:
                torch.cuda.reset_peak_memory_stats(choice.device)

            def step(svc: LearnerService) -> Callable[[], None]:
                def once() -> None:
                    svc.train_once()
                    if svc.learner.updates % lc.publish_every == 0:
                        svc.encode_weights()
                    if svc.device.is_cuda:
                        torch.cuda.synchronize(svc.device.device)

                return once

            timing = benchmarks.interleave(
                {side: step(svc) for side, svc in services.items()}, rounds=rounds, round_s=round_s, warmup=3
            )
            entry: dict[str, Any] = {}
            for side, svc in services.items():
                wall = timing[side].wall_s
                entry[side] = {
                    "device": svc.device.name,
                    "ms_per_update": 1e3 * wall,
                    "updates_per_s": 1.0 / wall,
                    "seq_steps_per_s": per_update / wall,
                }
                rows.append((model, side, svc.device.name, 1e3 * wall, 1.0 / wall, per_update / wall))
            if choice.is_cuda:
                entry["gpu"]["peak_memory_mib"] = torch.cuda.max_memory_allocated(choice.device) / 2**20
                entry["speedup"] = timing["cpu"].wall_s / timing["gpu"].wall_s
            results[model] = entry
    speedups = [e["speedup"] for e in results.values() if "speedup" in e]
    result = {
        "name": "learner",
        "compare": "devices",
        "device": choice.name,
        "gpu": choice.is_cuda,
        "batch_size": lc.batch_size,
        "seq_len": rc.seq_len,
        "models": results,
        "ratio": min(speedups) if speedups else None,
    }
    table = benchmarks.format_table(
        ("model", "side", "device", "ms/update", "updates/s", "seq-steps/s"), rows
    )
    if choice.is_cuda:
        peaks = ", ".join(f"{m} {e['gpu']['peak_memory_mib']:.0f} MiB" for m, e in results.items())
        table += f"\npeak GPU memory: {peaks}\nratio: the smallest GPU-over-CPU speedup of the models"
    else:
        table += "\nno GPU here: only the CPU side ran (ratio: none)"
    table += (
        f"\nbatch {lc.batch_size} x {rc.seq_len} sequence-steps per update, float32 (TF32 allowed on GPU)"
    )
    return result, table


# --------------------------------------------------------------------------------------------- transport


def _transport_child(role: str, endpoint: str, run: str, cfg_json: str, ident: str) -> None:
    """A spawned process: ``sink`` decodes experience (``codec``) or only takes the bytes (``raw``) and
    acks every message count; ``weights`` decodes and applies weights and acks each version."""
    logging.basicConfig(level=logging.WARNING)
    cfg = Config.model_validate(json.loads(cfg_json))
    prefix = f"{keys.run_prefix(run)}/bench"
    with open_session(_net(endpoint, run)) as session:
        import zenoh

        ack = session.declare_publisher(f"{prefix}/ack/{ident}")
        if role == "sink":
            sub = session.declare_subscriber(f"{prefix}/data/*", zenoh.handlers.FifoChannel(64))
            counts = {"codec": 0, "raw": 0}
            ack.put(json.dumps({"ready": ident}))
            for sample in sub:
                kind = str(sample.key_expr).rsplit("/", 1)[-1]
                payload = sample.payload.to_bytes()
                if kind == "stop":
                    break
                if kind == "codec":
                    wire.decode_experience(
                        payload, seq_len=cfg.replay.seq_len, frame_size=cfg.env.frame_size, state_size=23
                    )
                counts[kind] += 1
                ack.put(json.dumps({"kind": kind, "count": counts[kind]}))
        else:
            from common.models import build_model, state_dict_from_numpy, state_dict_to_numpy

            model = build_model(cfg.model, cfg.env.frame_size).eval()
            expected = wire.tensor_spec(state_dict_to_numpy(model.state_dict()))
            sub = session.declare_subscriber(f"{prefix}/weights", zenoh.handlers.FifoChannel(8))
            ack.put(json.dumps({"ready": ident}))
            for sample in sub:
                payload = sample.payload.to_bytes()
                if not payload:
                    break
                msg = wire.decode_weights(payload, model_name=cfg.model.name, expected=expected)
                model.load_state_dict(state_dict_from_numpy(msg.tensors))
                ack.put(json.dumps({"version": msg.version}))


def bench_transport(args: argparse.Namespace, cfg: Config) -> Result:
    """Experience messages (``actor.send_sequences`` sequences each) from this process to a sink process
    through a router: encoded here and decoded (validated) there, against raw bytes of the same size;
    alternating rounds, each timed from the first put to the sink's ack of the last message. Then the
    latency of a weights broadcast: encode, put, and every receiver decoding and applying it."""
    import torch

    from common.models import build_model, state_dict_to_numpy

    round_s, rounds = _sizes(args, 2.0, 5, 0.1, 1)
    n_weights = 5 if args.quick else 30
    receivers = max(1, args.receivers)
    if cfg.model.name not in ("ncp", "cfc"):
        cfg = _with(cfg, model={"name": "ncp"})  # the sink validates a 23-unit state
    run_name = f"bench-transport-{os.getpid()}"
    endpoint = free_tcp_endpoint()
    prefix = f"{keys.run_prefix(run_name)}/bench"
    seqs = benchmarks.synthetic_sequences(
        cfg.actor.send_sequences, cfg.replay.seq_len, cfg.env.frame_size, 23
    )
    size = len(wire.encode_experience("bench", seqs))
    raw_payload = os.urandom(size)
    acks: dict[str, list[dict[str, Any]]] = {}
    cond = threading.Condition()

    def on_ack(sample: Any) -> None:
        who = str(sample.key_expr).rsplit("/", 1)[-1]
        with cond:
            acks.setdefault(who, []).append(json.loads(sample.payload.to_bytes()))
            cond.notify_all()

    def wait_for(pred: Callable[[], bool], what: str, timeout_s: float = 120.0) -> None:
        with cond:
            if not cond.wait_for(pred, timeout_s):
                raise TimeoutError(f"bench transport: timed out waiting for {what}")

    ctx = mp.get_context("spawn")
    cfg_json = json.dumps(cfg.to_dict())
    children = [ctx.Process(target=_transport_child, args=("sink", endpoint, run_name, cfg_json, "sink"))]
    children += [
        ctx.Process(target=_transport_child, args=("weights", endpoint, run_name, cfg_json, f"w{i}"))
        for i in range(receivers)
    ]
    results: dict[str, list[float]] = {"codec": [], "raw": []}
    latencies: list[float] = []
    encode_s: list[float] = []
    with _router(endpoint), open_session(_net(endpoint, run_name)) as session:
        import zenoh

        ack_sub = session.declare_subscriber(f"{prefix}/ack/*", on_ack)
        for child in children:
            child.start()
        try:
            names = ["sink"] + [f"w{i}" for i in range(receivers)]
            wait_for(lambda: all(any("ready" in a for a in acks.get(n, [])) for n in names), "the receivers")
            block = zenoh.CongestionControl.BLOCK
            pubs = {
                k: session.declare_publisher(f"{prefix}/data/{k}", congestion_control=block) for k in results
            }
            sent = {"codec": 0, "raw": 0}

            def phase(kind: str, n: int) -> float:
                t0 = time.perf_counter()
                for _ in range(n):
                    payload = wire.encode_experience("bench", seqs) if kind == "codec" else raw_payload
                    pubs[kind].put(payload)
                sent[kind] += n
                target = sent[kind]
                wait_for(
                    lambda: any(a.get("kind") == kind and a["count"] >= target for a in acks.get("sink", [])),
                    f"the sink's {kind} acks",
                )
                return time.perf_counter() - t0

            # warm up both paths (the sink's first decode imports torch), then size a round from a
            # codec burst (the slower side)
            phase("raw", 5)
            phase("codec", 5)
            probe = 10 if args.quick else 50
            n = max(5, int(round_s / max(phase("codec", probe) / probe, 1e-6)))
            for r in range(rounds):
                for kind in ("codec", "raw") if r % 2 == 0 else ("raw", "codec"):
                    results[kind].append(n / phase(kind, n))
                    log.debug(
                        "transport round %d %s: %.0f msgs/s (%d messages)", r, kind, results[kind][-1], n
                    )
            session.put(f"{prefix}/data/stop", b"stop")
            # weights broadcast latency
            model = build_model(cfg.model, cfg.env.frame_size)
            wpub = session.declare_publisher(f"{prefix}/weights", congestion_control=block)
            for version in range(1, n_weights + 1):
                with torch.no_grad():
                    for p in model.parameters():
                        p.add_(1e-3)  # new weights, as after training
                t0 = time.perf_counter()
                payload = wire.encode_weights(
                    version, cfg.model.name, state_dict_to_numpy(model.state_dict())
                )
                encode_s.append(time.perf_counter() - t0)
                wpub.put(payload)
                wait_for(
                    lambda v=version: all(
                        any(a.get("version") == v for a in acks.get(f"w{i}", [])) for i in range(receivers)
                    ),
                    f"weights version {version}",
                )
                latencies.append(time.perf_counter() - t0)
            wpub.put(b"")
            weights_size = len(payload)
        finally:
            for child in children:
                child.join(10.0)
                _stop(child)
            ack_sub.undeclare()
    codec = statistics.median(results["codec"])
    raw = statistics.median(results["raw"])
    lat = sorted(latencies)
    result = {
        "name": "transport",
        "message_bytes": size,
        "sequences_per_message": cfg.actor.send_sequences,
        "codec_msgs_per_s": codec,
        "codec_mb_per_s": codec * size / 1e6,
        "raw_msgs_per_s": raw,
        "raw_mb_per_s": raw * size / 1e6,
        "codec_env_steps_per_s": codec * cfg.actor.send_sequences * (cfg.replay.seq_len - cfg.replay.burn_in),
        "weights_bytes": weights_size,
        "weights_receivers": receivers,
        "weights_latency_ms": {
            "median": 1e3 * statistics.median(lat),
            "p90": 1e3 * lat[int(0.9 * (len(lat) - 1))],
            "max": 1e3 * lat[-1],
            "encode_median": 1e3 * statistics.median(encode_s),
        },
        "ratio": codec / raw,
    }
    rows = [
        ("experience, codec + Zenoh", codec, result["codec_mb_per_s"], result["ratio"]),
        ("raw bytes, Zenoh", raw, result["raw_mb_per_s"], 1.0),
    ]
    table = benchmarks.format_table(("side", "msgs/s", "MB/s", "vs raw"), rows)
    wl = result["weights_latency_ms"]
    table += (
        f"\n{size / 1e3:.0f} kB messages ({cfg.actor.send_sequences} sequences = "
        f"{result['codec_env_steps_per_s']:,.0f} env steps/s at the codec rate); weights "
        f"{weights_size / 1e3:.0f} kB to {receivers} receivers: median {wl['median']:.1f} ms, "
        f"p90 {wl['p90']:.1f} ms "
        f"(encode {wl['encode_median']:.1f} ms)"
    )
    return result, table


# --------------------------------------------------------------------------------------------- up runs


def _up(
    cfg: Config,
    run_dir: Path,
    actors: int,
    max_minutes: float,
    extra: list[str],
    poll: Callable[[dict], None],
    final: bool = False,
) -> tuple[int, float]:
    """Run ``ncpdoom up`` as a child process; ``poll`` sees summary.json about once a second (and, with
    ``final``, once more after ``up`` has stopped)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = run_dir / "bench-config.json"
    cfg.save(cfg_path)
    argv = [
        sys.executable,
        "-m",
        "services.up",
        "--config",
        str(cfg_path),
        "--actors",
        str(actors),
        "--max-minutes",
        str(max_minutes),
        "--run-dir",
        str(run_dir),
        "--router",
        free_tcp_endpoint(),
        "--print-every",
        "1e9",
        *extra,
    ]
    t0 = time.monotonic()
    with open(run_dir / "bench-up.log", "ab") as out:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        try:
            summary = run_dir / "summary.json"
            while proc.poll() is None:
                time.sleep(1.0)
                with contextlib.suppress(OSError, ValueError):
                    poll(json.loads(summary.read_text()))
        finally:
            _stop(proc, timeout_s=60.0)
    wall = time.monotonic() - t0
    if final:
        with contextlib.suppress(OSError, ValueError):
            poll(json.loads((run_dir / "summary.json").read_text()))  # the monitor's last word
    return proc.returncode, wall


def bench_scaling(args: argparse.Namespace, cfg: Config) -> Result:
    """``ncpdoom up`` with 1, 2 and 4 actors in turn, each for ``--max-minutes``: total env steps/s and
    the learner's trained sequence-steps/s over the steady part of each run (after the first third),
    the replay ratio that makes (against ``learn.replay_ratio``) and the share of that time the
    learner's replay-ratio limiter held the actors."""
    counts = [int(c) for c in args.actors.split(",") if c.strip()]
    minutes = args.max_minutes or (0.4 if args.quick else 2.0)
    if args.quick:
        cfg = _with(cfg, replay={"min_size": 8, "capacity": 256})
    rows, runs = [], []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        for n in counts:
            samples: list[tuple[float, int, float, float | None]] = []

            def poll(summary: dict, samples: list = samples) -> None:
                ln = summary.get("learner") or {}
                held = ln.get("held_share")
                samples.append(
                    (summary["time"], int(summary["env_steps"]), float(ln.get("updates") or 0), held)
                )

            code, wall = _up(cfg, Path(tmp) / f"actors-{n}", n, minutes, [], poll)
            steady = [s for s in samples if s[0] >= samples[0][0] + (samples[-1][0] - samples[0][0]) / 3]
            if len(steady) >= 2 and steady[-1][0] > steady[0][0]:
                dt = steady[-1][0] - steady[0][0]
                steps_s = (steady[-1][1] - steady[0][1]) / dt
                updates_s = (steady[-1][2] - steady[0][2]) / dt
            else:
                steps_s = updates_s = float("nan")
            trained_s = updates_s * cfg.learn.batch_size * cfg.replay.seq_len
            shares = [s[3] for s in steady if s[3] is not None]
            held_share = statistics.fmean(shares) if shares else float("nan")
            runs.append(
                {
                    "actors": n,
                    "exit_code": code,
                    "wall_s": wall,
                    "env_steps_per_s": steps_s,
                    "env_steps_per_s_per_actor": steps_s / n,
                    "learner_updates_per_s": updates_s,
                    "learner_seq_steps_per_s": trained_s,
                    "replay_ratio_achieved": trained_s / steps_s if steps_s else float("nan"),
                    "actors_held_share": held_share,
                }
            )
            rows.append(
                (n, steps_s, steps_s / n, updates_s, trained_s, runs[-1]["replay_ratio_achieved"], held_share)
            )
    base = runs[0]["env_steps_per_s"]
    result = {
        "name": "scaling",
        "minutes_per_run": minutes,
        "runs": runs,
        "replay_ratio_target": cfg.learn.replay_ratio,
        "rate_limit": cfg.learn.rate_limit,
        "pace_error_buffer": cfg.learn.pace_error_buffer,
        "actor_nice": cfg.actor.nice,
        "ratio": runs[-1]["env_steps_per_s"] / base if base else float("nan"),
    }
    header = (
        "actors",
        "env steps/s",
        "per actor",
        "updates/s",
        "trained seq-steps/s",
        "replay ratio",
        "held share",
    )
    table = benchmarks.format_table(header, rows)
    table += (
        f"\nratio: env steps/s with {counts[-1]} actors over {counts[0]} "
        f"(target replay ratio {cfg.learn.replay_ratio:g})"
    )
    return result, table


def bench_solve(args: argparse.Namespace, cfg: Config) -> Result:
    """For each model and seed, ``ncpdoom up --until-score SCORE`` (with a greedy evaluation actor):
    the wall time and env steps until the evaluation window's mean score reaches it, or the
    ``--max-minutes`` budget runs out."""
    models = [m for m in args.models.split(",") if m.strip()]
    for m in models:
        if m not in MODEL_NAMES:
            raise SystemExit(f"bench solve: unknown model {m!r}")
    minutes = args.max_minutes or (0.3 if args.quick else 30.0)
    seeds = 1 if args.quick else args.seeds
    runs, rows = [], []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        for model in models:
            first = getattr(args, "first_seed", 0)
            for seed in range(first, first + seeds):
                mcfg = _with(
                    cfg,
                    model={"name": model},
                    learn={"seed": seed},
                    actor={"seed": seed},
                )
                last: dict[str, Any] = {}
                extra = ["--eval-actor", "--until-score", str(args.score)]
                run_dir = Path(tmp) / f"{model}-{seed}"
                code, wall = _up(mcfg, run_dir, 2, minutes, extra, last.update, final=True)
                ev = last.get("eval", {})
                log_text = (run_dir / "bench-up.log").read_text(errors="replace")
                solved = "evaluation mean score reached" in log_text or (
                    bool(ev.get("window_full")) and (ev.get("mean_score") or -1e9) >= args.score
                )
                runs.append(
                    {
                        "model": model,
                        "seed": seed,
                        "solved": solved,
                        "wall_s": wall,
                        "env_steps": last.get("env_steps"),
                        "eval_mean_score": ev.get("mean_score"),
                        "exit_code": code,
                    }
                )
                rows.append((model, seed, solved, wall, last.get("env_steps"), ev.get("mean_score")))
    medians = {}
    for model in models:
        solved = [r["wall_s"] for r in runs if r["model"] == model and r["solved"]]
        medians[model] = statistics.median(solved) if solved else float("nan")
    ratio = medians[models[0]] / medians[models[1]] if len(models) > 1 and medians[models[1]] else None
    result = {
        "name": "solve",
        "score": args.score,
        "max_minutes": minutes,
        "runs": runs,
        "median_wall_s_solved": medians,
        "ratio": ratio if ratio == ratio else None,  # NaN (nothing solved) -> None
    }
    table = benchmarks.format_table(("model", "seed", "solved", "wall s", "env steps", "eval score"), rows)
    if len(models) > 1:
        table += f"\nratio: median wall time to solve, {models[0]} over {models[1]}"
    return result, table


# --------------------------------------------------------------------------------------------- remote

REMOTE_MODES = ("local", "query", "pubsub")


def bench_remote(args: argparse.Namespace, cfg: Config) -> Result:
    """Thin actors asking ``ncpdoom infer`` for every action (over a Zenoh query per step, or a put
    answered by a put) against actors that run the model themselves: actions/s per actor and the time
    each action took (remote: the whole round trip; local: the forward pass), with 1, 2 and 4 actors.

    Every actor is its own process with one game and ``--max-steps`` steps, all at nice 0; the modes
    take turns within each actor count and round. No learner runs: everyone acts on the initial weights
    (a step costs the same whatever the weights). Each actor times itself after a warm-up
    (:mod:`common.steptiming`) and ``infer`` reports the batch sizes it used. The ratio is the faster
    remote transport's actions/s per actor over local's, at the largest actor count."""
    counts = [int(c) for c in args.actors.split(",") if c.strip()]
    steps = args.steps or (60 if args.quick else 1500)
    rounds = args.rounds or (1 if args.quick else 2)
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        for r in range(rounds):
            for n in counts:
                for mode in REMOTE_MODES:
                    where = Path(tmp) / f"r{r}-n{n}-{mode}"
                    where.mkdir()
                    runs.append(
                        {"round": r, "actors": n, "mode": mode, **_remote_run(cfg, where, n, mode, steps)}
                    )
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
    table = benchmarks.format_table(header, rows)
    table += (
        f"\nlatency: remote = the round trip per step (actor -> infer -> actor); local = the forward pass."
        f"\nratio: remote over {best} / local, actions/s per actor with {top} actors"
    )
    return result, table


def _remote_run(cfg: Config, where: Path, n: int, mode: str, steps: int) -> dict[str, Any]:
    """One measurement: a router, ``infer`` (remote modes) and ``n`` actors of ``steps`` steps each."""
    endpoint = free_tcp_endpoint()
    run_name = f"bench-remote-{os.getpid()}"
    rcfg = _with(
        cfg,
        actor={"nice": 0, "envs": 1, "weights_timeout_s": 0.2},
        net={"connect": [endpoint], "run": run_name, "connect_timeout_s": 30.0},
    )
    cfg_path = where / "config.json"
    rcfg.save(cfg_path)
    base = [sys.executable, "-m"]
    with _router(endpoint):
        infer = None
        if mode != "local":
            argv = [*base, "services.infer", "--config", str(cfg_path), "--report", str(where / "infer.json")]
            with open(where / "infer.log", "wb") as out:
                infer = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
            _wait(lambda: "infer ready" in (where / "infer.log").read_text(errors="replace"), 120, "infer")
        actors = []
        for i in range(n):
            argv = [
                *base,
                "services.actor",
                "--config",
                str(cfg_path),
                "--id",
                f"bench-{i}",
                "--index",
                str(i),
            ]
            argv += [
                "--num-actors",
                str(n),
                "--max-steps",
                str(steps),
                "--report",
                str(where / f"actor-{i}.json"),
            ]
            if mode != "local":
                argv += ["--inference", "remote", "--remote-transport", mode]
            with open(where / f"actor-{i}.log", "wb") as out:
                actors.append(
                    subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
                )
        try:
            for proc in actors:
                proc.wait(timeout=600)
        finally:
            for proc in actors:
                _stop(proc)
            if infer is not None:
                _stop(infer)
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
    if infer is not None and (where / "infer.json").is_file():
        out["batch_sizes"] = json.loads((where / "infer.json").read_text())["batch_sizes"]
    return out
