"""``ncpdoom actor``: a thin shell around :class:`common.agent.acting.VectorActor`.

Receives weights (newest only, through a one-slot ring channel; the latest weights are queried at
start so a late joiner acts with them at once), steps its environments, publishes experience
(msgpack, congestion control BLOCK) and every finished episode (JSON), and beats its heartbeat.

While no learner's liveliness token is present (the learner died and ``up`` is restarting it, or the
router is down) it keeps playing with the weights it has and holds its experience back in a bounded
buffer (``actor.buffer_sequences``; beyond it the oldest sequences are dropped and counted, in the log
and in its heartbeats), then sends what it holds once a learner is back: :class:`services.actor.outbox.Outbox`
decides, this shell only sends.

While the learner's replay-ratio limiter says hold (``ai/pace``, :class:`PaceFollower`), it stops
stepping its games but keeps receiving weights, sending what it has and beating its heartbeat; a hold
lapses after ``actor.pace_timeout_s`` without a pace message (the learner is gone or stuck).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import threading
import time
from typing import TYPE_CHECKING

import zenoh

from common.config import Config
from common.learning.pacing import PaceGate
from common.wire import admission, codec, keys
from services import procs
from services.actor.outbox import Outbox
from services.actor.preview import PreviewPublisher
from services.actor.steptiming import StepTimer
from services.bus import bulk_publisher, json_publisher, process_id
from services.runtime import Runtime

if TYPE_CHECKING:  # torch is imported only by local inference: a remote actor runs without it
    from common.wire.schema import EpisodeRecord

log = logging.getLogger("ncpdoom.actor")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", default=None, help="actor id in the key space (default: actor-HOST-PID)")
    parser.add_argument("--index", type=int, default=0, help="this actor's index, for its exploration")
    parser.add_argument("--num-actors", type=int, default=1, help="actors in the run, for exploration spread")
    parser.add_argument("--eval", action="store_true", help="a dedicated evaluation actor (greedy only)")
    parser.add_argument("--seed", type=int, default=None, help="environment seed (default: from --index)")
    parser.add_argument("--max-steps", type=int, default=None, help="exit after this many env steps")
    parser.add_argument(
        "--report",
        metavar="FILE",
        default=None,
        help="at exit, write steps/s and action latency (forward pass or round trip) as JSON",
    )
    parser.add_argument(
        "--inference",
        choices=("local", "remote"),
        default="local",
        help="local: run the model here; remote: only step the game and ask `ncpdoom infer` (no torch)",
    )
    parser.add_argument(
        "--remote-transport",
        choices=("pubsub", "query"),
        default="pubsub",
        help="remote mode: a put on state/<actor>/obs answered on ai/<actor>/action (the faster, see "
        "`ncpdoom bench remote`), or a Zenoh query per step",
    )


class LearnerWatch:
    """Follows the learners' liveliness tokens (``alive/learner/*``); :attr:`ready` once one has been
    present for ``settle_s`` (its subscriber, declared before its token, has then reached the router)."""

    def __init__(self, session: zenoh.Session, run: str, settle_s: float = 0.3) -> None:
        self.settle_s = settle_s
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._since: float | None = None  # monotonic time the first token of a streak appeared
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_role(run, keys.ROLE_LEARNER), self._on_token, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:  # a zenoh thread: bookkeeping only
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if not self._alive:
                    self._since = time.monotonic()
                self._alive.add(key)
            else:
                self._alive.discard(key)
                if not self._alive:
                    self._since = None

    @property
    def present(self) -> bool:
        with self._lock:
            return bool(self._alive)

    @property
    def ready(self) -> bool:
        with self._lock:
            return self._since is not None and time.monotonic() - self._since >= self.settle_s

    def wait_ready(self, timeout_s: float) -> bool:
        """:attr:`ready`, waiting up to ``timeout_s`` for a token that is present but not yet settled."""
        deadline = time.monotonic() + timeout_s
        while not self.ready and self.present and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.ready

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()


class PaceFollower:
    """The learner's pace messages (``ai/pace``) into a :class:`PaceGate`; a malformed one is refused,
    counted and logged, and the gate keeps its last word. Also tells the loop when a hold starts, ends or
    lapses, for one log line each."""

    POLL_S = 0.05  # while held: the longest wait for the next pace message between two loop turns

    def __init__(
        self, session: zenoh.Session, run: str, timeout_s: float, rejects: admission.RejectCounter, who: str
    ) -> None:
        self.gate = PaceGate(timeout_s)
        self.rejects = rejects
        self.who = who
        self.held = False  # the loop's state at its last turn
        self.holds = 0
        self._sub = session.declare_subscriber(keys.pace(run), self._on_pace)

    def _on_pace(self, sample: zenoh.Sample) -> None:  # a zenoh thread: decode and hand over only
        try:
            msg = codec.decode_pace(sample.payload.to_bytes())
        except codec.WireError as exc:
            self.rejects.reject("pace", exc)
            return
        self.gate.offer(msg.hold)

    def hold(self) -> bool:
        """True while told to hold (the caller then skips stepping); waits up to POLL_S for news first."""
        held = self.gate.wait(self.POLL_S) if self.gate.holding() else False
        if held and not self.held:
            self.holds += 1
            log.debug("%s: the learner is behind its replay ratio: holding", self.who)
        elif self.held and not held and self.gate.expired:
            log.warning(
                "%s: told to hold, then no pace message for %.1f s: running free",
                self.who,
                self.gate.timeout_s,
            )
        self.held = held
        return held

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()


def run(args: argparse.Namespace, cfg: Config) -> int:
    if args.inference == "remote":
        from services.actor.remote import run_remote

        return run_remote(args, cfg)
    import torch

    from common.agent.acting import VectorActor

    torch.set_num_threads(cfg.actor.threads)
    # before the engines and threads start (they inherit it): on a shared machine the learner sets the pace
    procs.lower_priority(cfg.actor.nice, cfg.actor.idle_priority)
    actor_id = args.id or process_id("actor")
    seed = args.seed if args.seed is not None else cfg.actor.seed + 1000 * (args.index + 1)
    runtime = Runtime(cfg, "actor", actor_id)
    actor = VectorActor(
        cfg,
        actor_id=actor_id,
        actor_index=args.index,
        num_actors=max(args.num_actors, args.index + 1),
        seed=seed,
        eval_only=args.eval,
    )
    rejects = admission.RejectCounter(log)
    with runtime:
        session, run_name = runtime.session, runtime.run
        presence = runtime.announce()
        weights = runtime.weights_feed(actor, rejects)
        experience_pub = bulk_publisher(session, keys.experience(run_name, actor_id))
        episode_pub = json_publisher(session, keys.episode(run_name, actor_id), block=True)
        preview = PreviewPublisher(session, run_name, actor_id, cfg.actor.preview_hz)  # off at 0 Hz
        learners = LearnerWatch(session, run_name)
        pace = PaceFollower(session, run_name, cfg.actor.pace_timeout_s, rejects, actor_id)
        if weights.fetch_latest(cfg.actor.weights_timeout_s):
            log.info("%s: started with weights version %d", actor_id, actor.policy_version)
        else:
            log.info("%s: no learner answered; acting with initial weights until some arrive", actor_id)
        outbox = Outbox(
            cfg.actor.buffer_sequences,
            cfg.actor.send_sequences,
            cfg.actor.send_interval_s,
            time.monotonic(),
            actor_id,
            log,
        )
        rate_t, rate_steps, steps_per_s = time.monotonic(), 0, 0.0
        timer = StepTimer()

        def send() -> None:
            for batch in outbox.batches():
                experience_pub.put(codec.encode_experience(actor_id, batch, cfg.env.scenario))

        try:
            while not runtime.stop.is_set():
                weights.poll()
                episodes: list[EpisodeRecord] = []
                if not pace.hold():  # held: the learner is behind; everything below still runs
                    preview.offer(actor)  # before step(): the frame, then the action chosen on it
                    sequences, episodes = actor.step()
                    timer.action_time(actor.act_seconds)
                    timer.stepped(cfg.actor.envs)
                    outbox.add(sequences)
                now = time.monotonic()
                if outbox.step(learners.ready, learners.present, now):
                    send()
                for record in episodes:
                    episode_pub.put(codec.encode_episode(record))
                if now - rate_t >= 1.0:
                    steps_per_s = (actor.env_steps - rate_steps) / (now - rate_t)
                    rate_t, rate_steps = now, actor.env_steps
                presence.beat(
                    env_steps=actor.env_steps,
                    steps_per_s=steps_per_s,
                    episodes=actor.episodes,
                    policy_version=actor.policy_version,
                    buffered=len(outbox),
                    dropped=outbox.dropped,
                    rejected_messages=rejects.total,
                    held=pace.held,
                )
                if args.max_steps is not None and actor.env_steps >= args.max_steps:
                    break
            # Stopped just after starting, a learner can be present but not settled yet: wait for it.
            if len(outbox) and learners.wait_ready(2 * learners.settle_s):
                send()
            else:
                outbox.lost()
        finally:
            pace.close()
            learners.close()
            preview.close()
            presence.close()
            actor.close()
    log.info(
        "%s: stopped after %d steps, %d episodes, %d sequences dropped, held %d times",
        actor_id,
        actor.env_steps,
        actor.episodes,
        outbox.dropped,
        pace.holds,
    )
    if args.report:
        timer.write(args.report, actor=actor_id, inference="local", envs=cfg.actor.envs)
    return 0
