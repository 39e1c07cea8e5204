"""``ncpdoom bench learner``: the learner's own loop against the bare model, or (``--device``) the
update step on a GPU against the same on the CPU.

Both drive ``LearnerCore`` in this process, without Zenoh: its ingest, replay and update run as
they do in the service.
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common import benchmarks, wire
from common.config import Config
from services.bench.shared import Result, progress, sizes, with_fields


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """The learner's own loop (``LearnerCore``: ingest and decode of experience at the configured
    replay ratio, replay sampling, the double-DQN update, priority updates, a weights encoding every
    ``publish_every`` updates; no Zenoh) against the bare model on batches sampled from the same
    replay: online forward (train mode) + target forward (no gradients) + backward of the mean Q.
    With ``--device``: :func:`bench_devices` instead."""

    from common.learner_core import LearnerCore
    from common.types import Batch

    if args.device:
        return bench_devices(args, cfg)

    round_s, rounds = sizes(args, 3.0, 5, 0.05, 1)
    if args.quick:
        cfg = with_fields(cfg, learn={"batch_size": 2}, replay={"min_size": 4, "capacity": 64, "seq_len": 4})
    lc, rc = cfg.learn, cfg.replay
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        service = LearnerCore(cfg, Path(tmp))
        state_size = service.learner.online.state_size
        per_msg = cfg.actor.send_sequences
        seqs = benchmarks.synthetic_sequences(
            8 * per_msg, rc.seq_len, cfg.env.frame_size, state_size, num_actions=cfg.env.num_actions
        )
        state = {"credit": 0.0}
        sent = {"messages": 0}

        def payload() -> bytes:
            """A fresh message (the learner refuses exact repeats), played by the current weights."""
            i = sent["messages"] % (len(seqs) // per_msg)
            sent["messages"] += 1
            batch = seqs[i * per_msg : (i + 1) * per_msg]
            for seq in batch:
                seq.policy_version = service.policy_version
            return wire.encode_experience("bench", batch, cfg.env.scenario)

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
        bare_step = _bare_step(online, target, batches, bare_state)
        # the same bare step with the reference layers (ncps LTC, plain conv and pool): before/after
        ref_online = benchmarks.reference_model(online, cfg.model)
        ref_target = benchmarks.reference_model(target, cfg.model).requires_grad_(False).eval()
        reference_step = _bare_step(ref_online, ref_target, batches, bare_state)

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
    result: dict[str, Any] = {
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


def _bare_step(online: Any, target: Any, batches: list[Any], state: dict[str, int]) -> Callable[[], None]:
    """The bare model's update work on the next batch: online forward (train mode), target forward
    (no gradients), backward of the mean Q; ``state["i"]`` counts the batches taken."""
    import torch

    def step() -> None:
        batch = batches[state["i"] % len(batches)]
        state["i"] += 1
        online.train()
        q, _ = online(batch.obs, batch.state)
        with torch.no_grad():
            target(batch.obs, batch.state)
        online.zero_grad(set_to_none=True)
        q.mean().backward()

    return step


def bench_devices(args: argparse.Namespace, cfg: Config) -> Result:
    """The learner's update step (``LearnerCore.train_once``: replay sampling, the batch moved to the
    device through pinned memory, the double-DQN update, the priority write-back; a weights encoding
    from a CPU copy every ``publish_every`` updates) on ``--device`` against the same on the CPU, in
    alternating rounds, for each of ``--models``; peak GPU memory of each model's GPU side. Without a
    GPU (``--device auto`` on a CPU machine) only the CPU side runs, and the result says so."""
    import torch

    from common.device import DeviceError, select_device
    from common.learner_core import LearnerCore

    try:
        choice = select_device(args.device)
    except DeviceError as exc:
        raise SystemExit(f"ncpdoom bench learner: {exc}") from None
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    round_s, rounds = sizes(args, 3.0, 5, 0.05, 1)
    if args.quick:
        cfg = with_fields(cfg, learn={"batch_size": 2}, replay={"min_size": 4, "capacity": 64, "seq_len": 4})
    sides = {"cpu": "cpu"} if not choice.is_cuda else {"cpu": "cpu", "gpu": str(choice.device)}
    lc, rc = cfg.learn, cfg.replay
    per_update = lc.batch_size * rc.seq_len
    results: dict[str, Any] = {}
    rows = []
    with tempfile.TemporaryDirectory(prefix="ncpdoom-bench-") as tmp:
        for model in progress(models, "bench learner", "model"):
            services: dict[str, LearnerCore] = {}
            for side, spec in sides.items():
                scfg = with_fields(cfg, model={"name": model}, learn={"device": spec})
                svc = LearnerCore(scfg, Path(tmp) / f"{model}-{side}")
                seqs = benchmarks.synthetic_sequences(
                    max(rc.min_size, 4 * lc.batch_size),
                    rc.seq_len,
                    cfg.env.frame_size,
                    svc.learner.online.state_size,
                    num_actions=cfg.env.num_actions,
                )
                per_msg = cfg.actor.send_sequences
                for i in range(0, len(seqs), per_msg):
                    svc.ingest(
                        [wire.encode_experience(f"bench-{i}", seqs[i : i + per_msg], cfg.env.scenario)]
                    )
                services[side] = svc
            if choice.is_cuda:
                torch.cuda.reset_peak_memory_stats(choice.device)

            def step(svc: LearnerCore) -> Callable[[], None]:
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
