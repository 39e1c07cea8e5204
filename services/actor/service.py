"""``ncpdoom actor``: a thin shell around :class:`common.acting.VectorActor`.

Receives weights (newest only, through a one-slot ring channel; the latest weights are queried at
start so a late joiner acts with them at once), steps its environments, publishes experience
(msgpack, congestion control BLOCK) and every finished episode (JSON), and beats its heartbeat.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from typing import TYPE_CHECKING

import zenoh

from common import keys, wire
from common.config import Config
from services.actor.preview import PreviewPublisher
from services.bus import Presence, bulk_publisher, json_publisher, open_session, process_id, stop_event

if TYPE_CHECKING:  # torch is imported only by local inference: a remote actor runs without it
    from common.acting import VectorActor
    from common.types import Sequence

log = logging.getLogger("ncpdoom.actor")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", default=None, help="actor id in the key space (default: actor-HOST-PID)")
    parser.add_argument("--index", type=int, default=0, help="this actor's index, for its exploration")
    parser.add_argument("--num-actors", type=int, default=1, help="actors in the run, for exploration spread")
    parser.add_argument("--eval", action="store_true", help="a dedicated evaluation actor (greedy only)")
    parser.add_argument("--seed", type=int, default=None, help="environment seed (default: from --index)")
    parser.add_argument("--max-steps", type=int, default=None, help="exit after this many env steps")
    parser.add_argument(
        "--inference",
        choices=("local", "remote"),
        default="local",
        help="local: run the model here; remote: only step the game and ask `ncpdoom infer` (no torch)",
    )
    parser.add_argument(
        "--remote-transport",
        choices=("query", "pubsub"),
        default="query",
        help="remote mode: a query per step, or a put on state/<actor>/obs answered on ai/<actor>/action",
    )


class WeightsInbox:
    """Decodes weight messages for one model and keeps only versions newer than the last applied."""

    def __init__(self, actor: VectorActor, model_name: str, rejects: wire.RejectCounter) -> None:
        from common.models import state_dict_to_numpy

        self.actor = actor
        self.model_name = model_name
        self.expected = wire.tensor_spec(state_dict_to_numpy(actor.model.state_dict()))
        self.gate = wire.VersionGate()
        self.rejects = rejects

    def offer(self, payload: bytes) -> bool:
        try:
            msg = wire.decode_weights(payload, model_name=self.model_name, expected=self.expected)
        except wire.WireError as exc:
            self.rejects.reject("weights", exc)
            return False
        if not self.gate.accept(msg.version):
            return False  # older than what we run
        from common.models import state_dict_from_numpy

        self.actor.load_weights(state_dict_from_numpy(msg.tensors), msg.version)
        log.debug("weights version %d applied", msg.version)
        return True


def fetch_latest_weights(session: zenoh.Session, run: str, inbox: WeightsInbox, timeout_s: float) -> bool:
    """Ask the learner's queryable for the current weights; False if nobody answered in time."""
    got = False
    for reply in session.get(keys.weights(run), timeout=timeout_s):
        if reply.ok is not None:
            got = inbox.offer(reply.ok.payload.to_bytes()) or got
    return got


def run(args: argparse.Namespace, cfg: Config) -> int:
    if args.inference == "remote":
        from services.actor.remote import run_remote

        return run_remote(args, cfg)
    import torch

    from common.acting import VectorActor

    torch.set_num_threads(cfg.actor.threads)
    if cfg.actor.nice:
        os.nice(cfg.actor.nice)  # on a shared machine the learner, not the actors, is the bottleneck
    run_name = cfg.net.run
    actor_id = args.id or process_id("actor")
    seed = args.seed if args.seed is not None else cfg.actor.seed + 1000 * (args.index + 1)
    stop = stop_event()
    actor = VectorActor(
        cfg,
        actor_id=actor_id,
        actor_index=args.index,
        num_actors=max(args.num_actors, args.index + 1),
        seed=seed,
        eval_only=args.eval,
    )
    rejects = wire.RejectCounter(log)
    inbox = WeightsInbox(actor, cfg.model.name, rejects)
    with open_session(cfg.net) as session:
        presence = Presence(session, run_name, "actor", actor_id)
        weights_sub = session.declare_subscriber(keys.weights(run_name), zenoh.handlers.RingChannel(1))
        experience_pub = bulk_publisher(session, keys.experience(run_name, actor_id))
        episode_pub = json_publisher(session, keys.episode(run_name, actor_id), block=True)
        preview = PreviewPublisher(session, run_name, actor_id, cfg.actor.preview_hz)  # off at 0 Hz
        if fetch_latest_weights(session, run_name, inbox, cfg.actor.weights_timeout_s):
            log.info("%s: started with weights version %d", actor_id, actor.policy_version)
        else:
            log.info("%s: no learner answered; acting with initial weights until some arrive", actor_id)
        pending: list[Sequence] = []
        last_send = rate_t = time.monotonic()
        rate_steps, steps_per_s = 0, 0.0
        try:
            while not stop.is_set():
                sample = weights_sub.try_recv()
                if sample is not None:
                    inbox.offer(sample.payload.to_bytes())
                preview.offer(actor)  # before step(): the frame, then the action chosen on it
                sequences, episodes = actor.step()
                pending += sequences
                now = time.monotonic()
                if pending and (
                    len(pending) >= cfg.actor.send_sequences or now - last_send >= cfg.actor.send_interval_s
                ):
                    experience_pub.put(wire.encode_experience(actor_id, pending))
                    pending, last_send = [], now
                for record in episodes:
                    episode_pub.put(wire.encode_episode(record))
                if now - rate_t >= 1.0:
                    steps_per_s = (actor.env_steps - rate_steps) / (now - rate_t)
                    rate_t, rate_steps = now, actor.env_steps
                presence.beat(
                    env_steps=actor.env_steps,
                    steps_per_s=steps_per_s,
                    episodes=actor.episodes,
                    policy_version=actor.policy_version,
                )
                if args.max_steps is not None and actor.env_steps >= args.max_steps:
                    break
            if pending:
                experience_pub.put(wire.encode_experience(actor_id, pending))
        finally:
            preview.close()
            presence.close()
            actor.close()
    log.info("%s: stopped after %d steps, %d episodes", actor_id, actor.env_steps, actor.episodes)
    return 0
