"""``ncpdoom actor``: a thin shell around :class:`common.agent.acting.VectorActor`.

One loop turn: :meth:`VectorActor.step` plays one step in every game (common/env/doom.py) and returns
the sequences that step completed (common/sequences.py); :class:`Outbox` holds them or says send, and
the loop encodes them (common/wire/codec.py) onto the run's experience key with congestion control
BLOCK. It also receives weights (newest only, through a one-slot ring channel; the latest weights are
queried at start so a late joiner acts with them at once), publishes every finished episode (JSON) and
beats its heartbeat.

While no learner's liveliness token is present (the learner died and ``up`` is restarting it, or the
router is down) it keeps playing with the weights it has and holds its experience back in a bounded
buffer (``actor.buffer_sequences``; beyond it the oldest sequences are dropped and counted, in the log
and in its heartbeats), then sends what it holds once a learner is back: :class:`Outbox` decides, the
loop only sends.

While the learner's replay-ratio limiter says hold (``ai/pace``,
:class:`common.learning.pacing.PaceFollower`), it stops stepping its games but keeps receiving weights,
sending what it has and beating its heartbeat; a hold lapses after ``actor.pace_timeout_s`` without a
pace message (the learner is gone or stuck).

``--inference remote`` runs services/actor/remote.py instead: no torch, one game, the actions asked of
``ncpdoom infer``. This module imports no torch itself, so that thin install can import it.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import logging
import threading
import time
from collections.abc import Iterator

import zenoh

from common.config import Config
from common.sequences import Sequence
from common.wire import admission, codec, keys
from common.wire.schema import EpisodeRecord
from services import flags, procs
from services.actor.preview import PreviewPublisher
from services.actor.steptiming import StepTimer
from services.bus import bulk_publisher, json_publisher, process_id
from services.runtime import Runtime

log = logging.getLogger("ncpdoom.actor")
FLUSH_SEQUENCES = 64  # sequences per message when sending (the wire allows 256)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", default=None, help="actor id in the key space (unset: actor-HOST-PID)")
    parser.add_argument("--index", type=int, default=0, help="this actor's index, for its exploration")
    parser.add_argument("--num-actors", type=int, default=1, help="actors in the run, for exploration spread")
    parser.add_argument("--eval", action="store_true", help="a dedicated evaluation actor (greedy only)")
    parser.add_argument("--seed", type=int, default=None, help="environment seed (unset: from --index)")
    parser.add_argument(
        "--max-env-steps",
        type=int,
        default=None,
        metavar="N",
        help="exit after N environment steps in all (every env of this actor counted)",
    )
    flags.add_alias(parser, "--max-steps", "--max-env-steps")
    flags.add_json_flag(
        parser, "steps/s and action latency (forward pass or round trip) at exit", old=("--report",)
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


# The actor's outgoing experience, without any transport: when to send it and when to hold it back. While
# no learner is ready the Outbox holds sequences in a bounded ExperienceBuffer (beyond its capacity the
# oldest are dropped and counted); once a learner is back, everything held goes at once. Otherwise it
# sends in batches of ``send_sequences`` or every ``send_interval_s``, whichever comes first.


class ExperienceBuffer:
    """Sequences waiting to be sent: at most ``capacity``; beyond it the oldest are dropped and counted."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._seqs: collections.deque[Sequence] = collections.deque()
        self.dropped = 0

    def add(self, sequences: list[Sequence]) -> int:
        """Append; returns how many old sequences this dropped."""
        before = self.dropped
        for seq in sequences:
            if len(self._seqs) >= self.capacity:
                self._seqs.popleft()
                self.dropped += 1
            self._seqs.append(seq)
        return self.dropped - before

    def take(self, n: int) -> list[Sequence]:
        """The oldest ``n`` (or fewer), removed."""
        return [self._seqs.popleft() for _ in range(min(n, len(self._seqs)))]

    def __len__(self) -> int:
        return len(self._seqs)


class Outbox:
    """The hold/flush state machine around an :class:`ExperienceBuffer` (one log line per change)."""

    def __init__(
        self,
        capacity: int,
        send_sequences: int,
        send_interval_s: float,
        now: float,
        who: str = "actor",
        log: logging.Logger | None = None,
    ) -> None:
        self.buffer = ExperienceBuffer(capacity)
        self.send_sequences = send_sequences
        self.send_interval_s = send_interval_s
        self.who = who
        self.log = log or logging.getLogger("ncpdoom.actor")
        self.holding = False  # experience held back: no learner alive
        self.last_send = now
        self._next_drop_log = 1

    @property
    def dropped(self) -> int:
        return self.buffer.dropped

    def __len__(self) -> int:
        return len(self.buffer)

    def add(self, sequences: list[Sequence]) -> None:
        """Buffer new sequences; a full buffer drops its oldest, logged once per doubling of the count."""
        if self.buffer.add(sequences) and self.buffer.dropped >= self._next_drop_log:
            self.log.warning("%s: buffer full: %d oldest sequences dropped so far", self.who, self.dropped)
            self._next_drop_log = 2 * self.dropped

    def step(self, ready: bool, present: bool, now: float) -> bool:
        """One loop turn's decision: True when the caller should send everything buffered now.

        ``ready``: a learner's token has been present long enough for its subscriber to be reachable;
        ``present``: a token is there at all (a learner that is just starting is present, not ready:
        its experience is kept, but holding is not announced)."""
        if not ready:
            if not self.holding and not present:
                self.log.warning(
                    "%s: no learner alive: holding experience back (at most %d sequences)",
                    self.who,
                    self.buffer.capacity,
                )
                self.holding = True
            return False
        if self.holding:
            self.log.info(
                "%s: a learner is back: sending %d held sequences (%d dropped so far)",
                self.who,
                len(self),
                self.dropped,
            )
            self.holding = False
        elif not len(self) or (
            len(self) < self.send_sequences and now - self.last_send < self.send_interval_s
        ):
            return False
        self.last_send = now
        return True

    def batches(self, n: int = FLUSH_SEQUENCES) -> Iterator[list[Sequence]]:
        """Everything buffered, oldest first, ``n`` sequences at a time (removed as they are yielded)."""
        while len(self.buffer):
            yield self.buffer.take(n)

    def lost(self) -> None:
        """At stop with no learner to send to: say how many held sequences are lost."""
        if len(self):
            self.log.warning("%s: no learner alive: %d held sequences lost", self.who, len(self))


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
    runtime.close_if_never_open(actor.close)  # its engines, should the wait for a router end it
    rejects = admission.RejectCounter(log)
    with runtime:
        session, run_name = runtime.session, runtime.run
        presence = runtime.announce()
        weights = runtime.weights_feed(actor, rejects)
        experience_pub = bulk_publisher(session, keys.experience(run_name, actor_id))
        episode_pub = json_publisher(session, keys.episode(run_name, actor_id), block=True)
        preview = PreviewPublisher(session, run_name, actor_id, cfg.actor.preview_hz)  # off at 0 Hz
        learners = LearnerWatch(session, run_name)
        pace = runtime.follow_pace(rejects, actor_id)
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
                if args.max_env_steps is not None and actor.env_steps >= args.max_env_steps:
                    break
            # Stopped just after starting, a learner can be present but not settled yet: wait for it.
            if len(outbox) and learners.wait_ready(2 * learners.settle_s):
                send()
            else:
                outbox.lost()
        finally:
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
    if args.json:
        timer.write(args.json, actor=actor_id, inference="local", envs=cfg.actor.envs)
    return 0
