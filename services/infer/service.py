"""``ncpdoom infer``: batched inference for remote actors, a thin shell around
:class:`common.agent.inference.InferenceCore`.

Takes per-step observations both as queries (answered on the query's key) and as puts on
``state/*/obs`` (answered on ``ai/<actor>/action``), gathers what arrives within ``infer.window_ms``
into one forward pass, replies, and publishes the completed sequences on each actor's experience key,
so the learner cannot tell them from a local actor's. Weights arrive like an actor's: the newest only,
queried at start.
"""

from __future__ import annotations

import argparse
import collections
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import zenoh

from common.agent.inference import InferenceCore
from common.config import Config
from common.learning.device import select_device
from common.wire import admission, codec, keys, limits
from common.wire.inbox import ByteQueue
from services import flags
from services.bus import MSGPACK, bulk_publisher
from services.runtime import ITEM_OVERHEAD, Runtime, queue_samples

log = logging.getLogger("ncpdoom.infer")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", default="infer-0", help="id in the key space")
    parser.add_argument("--device", default=None, help="auto (unset: CUDA if available), cpu or cuda[:N]")
    flags.add_json_flag(parser, "the batch sizes it used, at exit,", old=("--report",))


class Request:
    """One observation and how to answer it (a query, or a put answered on the action key)."""

    __slots__ = ("msg", "query")

    def __init__(self, msg: codec.ObsMsg, query: zenoh.Query | None) -> None:
        self.msg = msg
        self.query = query


def run(args: argparse.Namespace, cfg: Config) -> int:
    torch.set_num_threads(cfg.infer.threads)
    device = select_device(args.device or cfg.infer.device)
    log.info("infer device: %s", device.name)
    runtime = Runtime(cfg, "infer", args.id)
    core = InferenceCore(cfg, seed=cfg.actor.seed, device=device.device)
    rejects = admission.RejectCounter(log)
    batch_sizes: collections.Counter[int] = collections.Counter()
    pending: dict[str, list[Any]] = collections.defaultdict(list)
    experience_pubs: dict[str, zenoh.Publisher] = {}
    action_pubs: dict[str, zenoh.Publisher] = {}
    frame = cfg.env.frame_size
    with runtime:
        session, run_name = runtime.session, runtime.run
        presence = runtime.announce()
        weights = runtime.weights_feed(core, rejects)
        # Observations, queried or put, wait in one queue bounded in messages and bytes; one over the
        # decoder's limit is dropped unread, a query that does not fit finished unanswered (counted).
        inbound: ByteQueue[Inbound] = ByteQueue(
            cfg.infer.queue, limits.infer_queue_bytes(cfg), limits=limits.kind_limits(cfg), drop="newest"
        )
        queries = session.declare_queryable(keys.obs_all(run_name), obs_query_callback(inbound))
        puts = session.declare_subscriber(
            keys.obs_all(run_name),
            queue_samples(inbound, "obs", lambda sample, payload: (payload, None, str(sample.key_expr))),
        )
        if weights.fetch_latest(cfg.actor.weights_timeout_s):
            log.info("infer: weights version %d", core.policy_version)
        log.info("infer ready: model %s, batching window %.1f ms", cfg.model.name, cfg.infer.window_ms)
        last_log = last_evict = time.monotonic()
        try:
            while not runtime.stop.is_set():
                weights.poll()
                requests = gather(inbound, cfg, frame, rejects, core.active_actors(1.0))
                presence.beat(  # idle too: an infer with no actor to serve is alive, not hung
                    env_steps=core.env_steps,
                    policy_version=core.policy_version,
                    rejected_messages=rejects.total,
                    dropped=inbound.dropped,
                )
                if not requests:
                    continue
                batch_sizes[len(requests)] += 1
                replies, sequences = core.handle([r.msg for r in requests])
                for request, reply in zip(requests, replies, strict=True):
                    payload = codec.encode_action(reply)
                    if request.query is not None:
                        request.query.reply(request.query.key_expr, payload, encoding=MSGPACK)
                        request.query.drop()
                    else:
                        actor = request.msg.actor
                        if actor not in action_pubs:
                            action_pubs[actor] = session.declare_publisher(
                                keys.action(run_name, actor), encoding=MSGPACK
                            )
                        action_pubs[actor].put(payload)
                for actor, seqs in sequences.items():
                    pending[actor].extend(seqs)
                    if len(pending[actor]) >= cfg.actor.send_sequences:
                        if actor not in experience_pubs:
                            experience_pubs[actor] = bulk_publisher(session, keys.experience(run_name, actor))
                        experience = codec.encode_experience(actor, pending.pop(actor), cfg.env.scenario)
                        experience_pubs[actor].put(experience)
                now = time.monotonic()
                if now - last_log >= cfg.infer.report_every_s:
                    log.info("infer: %s", describe(batch_sizes, core))
                    last_log = now
                if now - last_evict >= 10.0:
                    for actor in core.evict_idle(cfg.infer.idle_evict_s):
                        pending.pop(actor, None)
                        for pubs in (experience_pubs, action_pubs):
                            if actor in pubs:
                                pubs.pop(actor).undeclare()
                    last_evict = now
        finally:
            queries.undeclare()
            puts.undeclare()
            presence.close()
    log.info("infer stopped: %s", describe(batch_sizes, core))
    if args.json:
        report = {"batches": sum(batch_sizes.values()), "batch_sizes": dict(sorted(batch_sizes.items()))}
        flags.write_json(args.json, report)
    return 0


Inbound = tuple[bytes, "zenoh.Query | None", str]  # an observation's payload, its query (None: a put), key


def obs_query_callback(inbound: ByteQueue[Inbound]) -> Callable[[zenoh.Query], None]:
    """A queryable callback into ``inbound``: a query over the obs limit, or that does not fit, is
    finished at once with no reply (counted); never raises into zenoh's thread."""

    def on_query(query: zenoh.Query) -> None:
        try:
            size = len(query.payload) if query.payload is not None else 0
            if inbound.oversize("obs", size):
                query.drop()
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            if not inbound.offer(
                (payload, query, str(query.key_expr)), size + ITEM_OVERHEAD, "obs", check=False
            ):
                query.drop()
        except Exception:
            inbound.drop_count("unreadable")

    return on_query


def gather(
    inbound: ByteQueue[Inbound],
    cfg: Config,
    frame: int,
    rejects: admission.RejectCounter,
    expected: set[str] | frozenset[str] = frozenset(),
) -> list[Request]:
    """Requests that arrive within the batching window (waits up to 50 ms for the first one).

    The window closes early once every actor in ``expected`` (those active a moment ago) has asked:
    no one else is coming, so waiting out the window would only add latency."""
    requests: list[Request] = []
    deadline = time.monotonic() + 0.05
    window_end: float | None = None
    while len(requests) < cfg.infer.max_batch:
        got = False
        for payload, q, key in inbound.drain(cfg.infer.max_batch - len(requests)):
            got = True
            if not _accept(requests, payload, q, frame, rejects, key) and q is not None:
                q.drop()  # refused: finish the query now, with no reply
        now = time.monotonic()
        if requests and window_end is None:
            window_end = now + cfg.infer.window_ms / 1000
        if window_end is not None and now >= window_end:
            break
        if requests and expected and expected <= {r.msg.actor for r in requests}:
            break
        if window_end is None and now >= deadline:
            break
        if not got:
            time.sleep(0.0002)
    return requests


def _accept(
    requests: list[Request],
    payload: bytes,
    query: zenoh.Query | None,
    frame: int,
    rejects: admission.RejectCounter,
    key: str | None = None,
) -> bool:
    try:
        msg = codec.decode_obs(payload, frame)
        if key is not None and keys.actor_of_obs(key) != msg.actor:  # one actor cannot speak for another
            raise codec.WireError(f"obs from actor {msg.actor!r} sent on {key}")
    except (codec.WireError, ValueError) as exc:
        rejects.reject("obs", exc)
        return False
    requests.append(Request(msg, query))
    return True


def describe(batch_sizes: collections.Counter[int], core: InferenceCore) -> str:
    total = sum(batch_sizes.values())
    mean = sum(k * v for k, v in batch_sizes.items()) / total if total else 0.0
    top = ", ".join(f"{k}x{v}" for k, v in sorted(batch_sizes.items())[-6:])
    return (
        f"{core.env_steps} steps, {len(core.slots)} actors, {total} batches (mean size {mean:.2f}; "
        f"largest sizes {top}), {core.duplicates} repeats, {core.restarted_states} states restarted, "
        f"weights v{core.policy_version}, max batch {max(batch_sizes, default=0)}, "
        f"p50 batch {float(np.median(list(batch_sizes.elements()))) if total else 0:.1f}"
    )
