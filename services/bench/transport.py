"""``ncpdoom bench transport``: experience through the codec and Zenoh against raw Zenoh bytes of the
same size, and the latency of a weights broadcast to spawned receiver processes."""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import statistics
import threading
import time
from collections.abc import Callable
from functools import partial
from typing import Any

from common.config import Config
from common.wire import codec, keys
from services import procs
from services.bench.shared import (
    STOP_S,
    Result,
    format_table,
    net,
    progress,
    router,
    sizes,
    synthetic_sequences,
    with_fields,
)
from services.bus import free_tcp_endpoint, open_session

log = logging.getLogger("ncpdoom.bench")


def _state_size(cfg: Config) -> int:
    """The recurrent state the experience carries: the NCP's neurons, one motor neuron per action."""
    from common.agent.models import build_model

    return build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions).state_size


def _transport_child(role: str, endpoint: str, run: str, cfg_json: str, ident: str) -> None:
    """A spawned process: ``sink`` decodes experience (``codec``) or only takes the bytes (``raw``) and
    acks every message count; ``weights`` decodes and applies weights and acks each version."""
    logging.basicConfig(level=logging.WARNING)
    cfg = Config.model_validate(json.loads(cfg_json))
    prefix = f"{keys.run_prefix(run)}/bench"
    with open_session(net(endpoint, run)) as session:
        import zenoh

        ack = session.declare_publisher(f"{prefix}/ack/{ident}")
        if role == "sink":
            sub = session.declare_subscriber(f"{prefix}/data/*", zenoh.handlers.FifoChannel(64))
            counts = {"codec": 0, "raw": 0}
            state_size = _state_size(cfg)
            ack.put(json.dumps({"ready": ident}))
            for sample in sub:
                kind = str(sample.key_expr).rsplit("/", 1)[-1]
                payload = sample.payload.to_bytes()
                if kind == "stop":
                    break
                if kind == "codec":
                    geometry = {"seq_len": cfg.replay.seq_len, "frame_size": cfg.env.frame_size}
                    codec.decode_experience(
                        payload, state_size=state_size, num_actions=cfg.env.num_actions, **geometry
                    )
                counts[kind] += 1
                ack.put(json.dumps({"kind": kind, "count": counts[kind]}))
        else:
            from common.agent.models import build_model, state_dict_from_numpy, state_dict_to_numpy

            model = build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions).eval()
            expected = codec.tensor_spec(state_dict_to_numpy(model.state_dict()))
            sub = session.declare_subscriber(f"{prefix}/weights", zenoh.handlers.FifoChannel(8))
            ack.put(json.dumps({"ready": ident}))
            for sample in sub:
                payload = sample.payload.to_bytes()
                if not payload:
                    break
                msg = codec.decode_weights(
                    payload, model_name=cfg.model.name, scenario=cfg.env.scenario, expected=expected
                )
                model.load_state_dict(state_dict_from_numpy(msg.tensors))
                ack.put(json.dumps({"version": msg.version}))


def bench(args: argparse.Namespace, cfg: Config) -> Result:
    """Experience messages (``actor.send_sequences`` sequences each) from this process to a sink process
    through a router: encoded here and decoded (validated) there, against raw bytes of the same size;
    alternating rounds, each timed from the first put to the sink's ack of the last message. Then the
    latency of a weights broadcast: encode, put, and every receiver decoding and applying it."""
    import torch

    from common.agent.models import build_model, state_dict_to_numpy

    round_s, rounds = sizes(args, 2.0, 5, 0.1, 1)
    n_weights = 5 if args.quick else 30
    receivers = max(1, args.receivers)
    if cfg.model.name not in ("ncp", "cfc"):
        cfg = with_fields(cfg, model={"name": "ncp"})  # sequences carry the NCP's state
    run_name = f"bench-transport-{os.getpid()}"
    endpoint = free_tcp_endpoint()
    prefix = f"{keys.run_prefix(run_name)}/bench"
    state_size = _state_size(cfg)
    seqs = synthetic_sequences(
        cfg.actor.send_sequences,
        cfg.replay.seq_len,
        cfg.env.frame_size,
        state_size,
        num_actions=cfg.env.num_actions,
    )

    def encoded() -> bytes:
        return codec.encode_experience("bench", seqs, cfg.env.scenario)

    size = len(encoded())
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

    def applied_everywhere(version: int) -> bool:
        return all(any(a.get("version") == version for a in acks.get(f"w{i}", [])) for i in range(receivers))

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
    with router(endpoint), open_session(net(endpoint, run_name)) as session:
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
                    payload = encoded() if kind == "codec" else raw_payload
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
            for r in progress(range(rounds), "bench transport", "round"):
                for kind in ("codec", "raw") if r % 2 == 0 else ("raw", "codec"):
                    results[kind].append(n / phase(kind, n))
                    log.debug(
                        "transport round %d %s: %.0f msgs/s (%d messages)", r, kind, results[kind][-1], n
                    )
            session.put(f"{prefix}/data/stop", b"stop")
            # weights broadcast latency
            model = build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions)
            wpub = session.declare_publisher(f"{prefix}/weights", congestion_control=block)
            for version in range(1, n_weights + 1):
                with torch.no_grad():
                    for p in model.parameters():
                        p.add_(1e-3)  # new weights, as after training
                t0 = time.perf_counter()
                payload = codec.encode_weights(
                    version, cfg.model.name, state_dict_to_numpy(model.state_dict()), cfg.env.scenario
                )
                encode_s.append(time.perf_counter() - t0)
                wpub.put(payload)
                wait_for(partial(applied_everywhere, version), f"weights version {version}")
                latencies.append(time.perf_counter() - t0)
            wpub.put(b"")
            weights_size = len(payload)
        finally:
            for child in children:
                child.join(10.0)
                procs.stop(child, STOP_S, name=child.name)
            ack_sub.undeclare()
    codec_s = statistics.median(results["codec"])
    raw = statistics.median(results["raw"])
    lat = sorted(latencies)
    result = {
        "name": "transport",
        "scenario": cfg.env.scenario,
        "state_size": state_size,
        "message_bytes": size,
        "sequences_per_message": cfg.actor.send_sequences,
        "codec_msgs_per_s": codec_s,
        "codec_mb_per_s": codec_s * size / 1e6,
        "raw_msgs_per_s": raw,
        "raw_mb_per_s": raw * size / 1e6,
        "codec_env_steps_per_s": codec_s
        * cfg.actor.send_sequences
        * (cfg.replay.seq_len - cfg.replay.burn_in),
        "weights_bytes": weights_size,
        "weights_receivers": receivers,
        "weights_latency_ms": {
            "median": 1e3 * statistics.median(lat),
            "p90": 1e3 * lat[int(0.9 * (len(lat) - 1))],
            "max": 1e3 * lat[-1],
            "encode_median": 1e3 * statistics.median(encode_s),
        },
        "ratio": codec_s / raw,
    }
    rows = [
        ("experience, codec + Zenoh", codec_s, result["codec_mb_per_s"], result["ratio"]),
        ("raw bytes, Zenoh", raw, result["raw_mb_per_s"], 1.0),
    ]
    table = format_table(("side", "msgs/s", "MB/s", "vs raw"), rows)
    wl = result["weights_latency_ms"]
    table += (
        f"\n{size / 1e3:.0f} kB messages ({cfg.actor.send_sequences} sequences = "
        f"{result['codec_env_steps_per_s']:,.0f} env steps/s at the codec rate); weights "
        f"{weights_size / 1e3:.0f} kB to {receivers} receivers: median {wl['median']:.1f} ms, "
        f"p90 {wl['p90']:.1f} ms "
        f"(encode {wl['encode_median']:.1f} ms)"
    )
    return result, table
