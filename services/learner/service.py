"""``ncpdoom learner``: a thin shell around :class:`common.learning.DRQNLearner` and the replay.

Experience arrives on a zenoh thread, which only appends the raw payload to a bounded queue (the
oldest message is dropped and counted when it is full, so memory stays bounded); the main loop
decodes and validates it (a bad message is counted and logged and never reaches replay), trains at
the configured replay ratio, publishes weights every ``learn.publish_every`` updates, answers
latest-weights queries, publishes stats once a second and checkpoints on an interval and at exit.

The replay-ratio limiter (``common/pacing.py``): when the env steps received run ahead of what it has
trained at ``learn.replay_ratio`` by ``learn.pace_error_buffer``, it tells the actors to hold on
``ai/pace`` (every ``learn.pace_period_s`` and at once on a change), wherever they run.
"""

from __future__ import annotations

import argparse
import collections
import logging
import threading
import time
from pathlib import Path

import numpy as np
import torch
import zenoh

from common import keys, wire
from common.checkpoint import (
    CheckpointError,
    describe_latest,
    disk_problem,
    load_latest_checkpoint,
    load_version_mark,
    save_json,
    save_run_checkpoint,
    save_version_mark,
)
from common.config import Config
from common.device import move_batch, select_device
from common.learning import DRQNLearner
from common.models import build_model, state_dict_to_numpy
from common.pacing import RatioLimiter, RatioWindow
from common.replay import SequenceReplay
from common.tb import LearnerBoard
from services.bus import MSGPACK, Presence, bulk_publisher, json_publisher, open_session, stop_event

log = logging.getLogger("ncpdoom.learner")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run-dir", default="runs/default", help="checkpoints and config live here")
    parser.add_argument("--id", default="learner", help="id in the key space")
    parser.add_argument("--max-updates", type=int, default=None, help="exit after this many updates")
    parser.add_argument("--device", default=None, help="auto (default: CUDA if available), cpu or cuda[:N]")


class Ingest:
    """Bounded hand-off from the zenoh callback thread to the main loop (drop-oldest, counted)."""

    def __init__(self, maxlen: int) -> None:
        self._queue: collections.deque[bytes] = collections.deque()
        self._maxlen = maxlen
        self._lock = threading.Lock()
        self.ready = threading.Event()
        self.dropped = 0

    def __call__(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            if len(self._queue) >= self._maxlen:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(payload)
        self.ready.set()

    def drain(self) -> list[bytes]:
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
            self.ready.clear()
        return items


class LearnerService:
    def __init__(self, cfg: Config, run_dir: Path) -> None:
        self.cfg = cfg
        self.run_dir = run_dir
        torch.manual_seed(cfg.learn.seed)
        torch.set_num_threads(cfg.learn.threads)
        self.device = select_device(cfg.learn.device)
        log.info("learner device: %s", self.device.name)
        online = build_model(cfg.model, cfg.env.frame_size)
        self.learner = DRQNLearner(
            online, cfg.learn, cfg.replay.burn_in, cfg.replay.priority_eta, device=self.device.device
        )
        self.replay = SequenceReplay.from_config(
            cfg.replay, cfg.env.frame_size, online.state_size, cfg.learn.seed
        )
        self.rejects = wire.RejectCounter(log)
        self.replays = wire.ReplayFilter()  # an exact repeat of a recent message is refused and counted
        self.env_steps = 0
        self.trained_steps = 0
        self.policy_version = 0
        self.stale = 0  # sequences refused for a policy lag above learn.max_policy_lag
        self.lags: collections.deque[int] = collections.deque(maxlen=512)
        self.last_metrics: dict[str, float] = {}
        self.limiter = RatioLimiter(cfg.learn.replay_ratio, cfg.learn.pace_error_buffer)
        self.ratio_window = RatioWindow(30.0)  # the achieved replay ratio, for stats and pace
        self._weights_payload: bytes | None = None
        self._weights_lock = threading.Lock()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._resume()

    def _resume(self) -> None:
        found = load_latest_checkpoint(self.run_dir)
        mark = load_version_mark(self.run_dir)  # versions published after the last checkpoint, if any
        if found is None:
            self.policy_version = mark
            log.info("fresh run in %s%s", self.run_dir, f", versions continue above {mark}" if mark else "")
            return
        path, data = found
        self.learner.load_state_dict(data)
        counters = data["counters"]
        self.env_steps = int(counters.get("env_steps", 0))
        self.trained_steps = int(counters.get("trained_steps", 0))
        self.policy_version = int(counters.get("policy_version", 0))
        log.info(
            "resumed from %s: %d updates, policy version %d", path, self.learner.updates, self.policy_version
        )
        if mark > self.policy_version:
            log.info("versions up to %d were published after that checkpoint: continuing above", mark)
            self.policy_version = mark

    # -- experience -----------------------------------------------------------------------------

    def ingest(self, payloads: list[bytes]) -> int:
        t = self.cfg.replay.seq_len
        added = 0
        for payload in payloads:
            try:
                msg = wire.decode_experience(
                    payload,
                    seq_len=t,
                    frame_size=self.cfg.env.frame_size,
                    state_size=self.learner.online.state_size,
                )
            except wire.WireError as exc:
                self.rejects.reject("experience", exc)
                continue
            if self.replays.seen(payload):  # only valid messages are remembered: junk cannot flush it
                self.rejects.reject("experience replay", f"a repeat of a recent message from {msg.actor_id}")
                continue
            max_lag = self.cfg.learn.max_policy_lag
            for seq in msg.sequences:
                lag = self.policy_version - seq.policy_version
                self.env_steps += seq.num_steps - (0 if seq.first else self.cfg.replay.burn_in)  # received
                self.lags.append(lag)
                if max_lag and lag > max_lag:
                    self.stale += 1  # played by weights too old to learn from: refused, counted
                    continue
                self.replay.add(seq)
                added += 1
        return added

    @property
    def learning(self) -> bool:
        return len(self.replay) >= self.cfg.replay.min_size

    def should_train(self) -> bool:
        """Enough in replay, and fewer sequence-steps trained than replay_ratio per env step received."""
        return self.limiter.should_sample(self.env_steps, self.trained_steps, self.learning)

    def pace(self, now: float) -> wire.Pace:
        """Update the limiter with the counters; the message for the actors (hold is False without
        ``learn.rate_limit``)."""
        learning = self.learning
        self.ratio_window.add(now, self.env_steps, self.trained_steps)
        hold = self.limiter.update(self.env_steps, self.trained_steps, learning, now)
        return wire.Pace(
            hold=hold and self.cfg.learn.rate_limit,
            learning=learning,
            excess_steps=self.limiter.excess(self.env_steps, self.trained_steps),
            replay_ratio=self.ratio_window.ratio(),
            target=self.cfg.learn.replay_ratio,
        )

    def train_once(self) -> None:
        batch = self.replay.sample(self.cfg.learn.batch_size)
        metrics = self.learner.update(move_batch(batch, self.device))
        if self.cfg.replay.prioritized:
            self.replay.update_priorities(batch.indices, metrics["priorities"])
        self.trained_steps += batch.batch_size * self.cfg.replay.seq_len
        self.last_metrics = {k: v for k, v in metrics.items() if isinstance(v, float)}

    # -- weights --------------------------------------------------------------------------------

    def encode_weights(self) -> bytes:
        self.policy_version += 1
        save_version_mark(self.run_dir, self.policy_version)  # before anyone can see it: resume above it
        tensors = state_dict_to_numpy(self.learner.online.state_dict())
        payload = wire.encode_weights(self.policy_version, self.cfg.model.name, tensors)
        with self._weights_lock:
            self._weights_payload = payload
        return payload

    def answer_query(self, query: zenoh.Query) -> None:
        with self._weights_lock:
            payload = self._weights_payload
        if payload is not None:
            query.reply(keys.weights(self.cfg.net.run), payload, encoding=MSGPACK)

    def stats(
        self, updates_per_s: float, samples_per_s: float, dropped: int = 0, held_share: float = 0.0
    ) -> wire.LearnerStats:
        m = self.last_metrics
        return wire.LearnerStats(
            updates=self.learner.updates,
            updates_per_s=updates_per_s,
            samples_per_s=samples_per_s,
            env_steps=self.env_steps,
            loss=m.get("loss"),
            mean_q=m.get("mean_q"),
            replay_size=len(self.replay),
            policy_version=self.policy_version,
            policy_lag=float(np.mean(self.lags)) if self.lags else None,
            rejected_messages=self.rejects.total,
            dropped_messages=dropped,
            device=self.device.name,
            stale_sequences=self.stale,
            replay_ratio=self.ratio_window.ratio(),
            replay_ratio_target=self.cfg.learn.replay_ratio,
            actors_held=self.limiter.hold and self.cfg.learn.rate_limit,
            held_share=min(1.0, max(0.0, held_share)) if self.cfg.learn.rate_limit else 0.0,
            holds=self.limiter.holds if self.cfg.learn.rate_limit else 0,
        )

    def checkpoint(self, final: bool = False) -> Path | None:
        """Write a checkpoint, then config.json; None when the disk refuses the checkpoint (a full disk):
        logged with the latest good checkpoint, which stays; training goes on and the next interval
        tries again. Nothing half-written is left (common/checkpoint.py)."""
        state = self.learner.state_dict()
        state["counters"].update(
            env_steps=self.env_steps, trained_steps=self.trained_steps, policy_version=self.policy_version
        )
        failed = getattr(self, "checkpoint_failures", 0)
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            path = save_run_checkpoint(self.run_dir, **state, config=self.cfg.to_dict())
        except OSError as exc:
            self.checkpoint_failures = failed + 1
            log.error(
                "checkpoint at %d updates not written to %s: %s; the latest good checkpoint is still %s; %s",
                self.learner.updates,
                self.run_dir,
                disk_problem(exc),
                describe_latest(self.run_dir),
                "stopping without it"
                if final
                else f"training goes on, next try in {self.cfg.learn.checkpoint_every_s:g} s",
            )
            return None
        if failed:
            log.info("checkpoint %s written: the disk took it again after %d failed tries", path, failed)
            self.checkpoint_failures = 0
        try:
            save_json(self.run_dir / "config.json", self.cfg.to_dict())  # atomic: never half a file
        except OSError as exc:
            log.warning(
                "%s not updated: %s (the checkpoint holds it too)",
                self.run_dir / "config.json",
                disk_problem(exc),
            )
        return path


def run(args: argparse.Namespace, cfg: Config) -> int:
    if args.device:
        cfg = cfg.model_copy(update={"learn": cfg.learn.model_copy(update={"device": args.device})})
    run_name = cfg.net.run
    try:
        service = LearnerService(cfg, Path(args.run_dir))
    except CheckpointError as exc:  # a damaged run directory: say so in one line, never train over it
        log.error("cannot resume from %s: %s", args.run_dir, exc)
        return 4
    board = LearnerBoard(args.run_dir)  # TensorBoard: RUN_DIR/tb/learner
    stop = stop_event()
    ingest = Ingest(cfg.learn.ingest_queue)
    with open_session(cfg.net) as session:
        weights_pub = bulk_publisher(session, keys.weights(run_name))
        stats_pub = json_publisher(session, keys.stats(run_name))
        pace_pub = json_publisher(session, keys.pace(run_name))
        queryable = session.declare_queryable(keys.weights(run_name), service.answer_query)
        subscriber = session.declare_subscriber(keys.experience_all(run_name), ingest)
        # The token last: actors holding experience back while no learner lived send it on seeing the
        # token, so the subscriber must already be there.
        presence = Presence(session, run_name, "learner", args.id, cfg.net.heartbeat_period_s)
        weights_pub.put(service.encode_weights())
        log.info(
            "learner up: model %s, replay %.0f MiB, policy version %d",
            cfg.model.name,
            service.replay.nbytes / 2**20,
            service.policy_version,
        )
        last_ckpt = last_stats = time.monotonic()
        last_pace, held = -float("inf"), False
        updates_mark, trained_mark, held_mark = service.learner.updates, service.trained_steps, 0.0
        try:
            while not stop.is_set():
                service.ingest(ingest.drain())
                now = time.monotonic()
                pace = service.pace(now)
                if pace.hold != held or now - last_pace >= cfg.learn.pace_period_s:
                    pace_pub.put(wire.encode_pace(pace))
                    last_pace, held = now, pace.hold
                if service.should_train():
                    service.train_once()
                    if service.learner.updates % cfg.learn.publish_every == 0:
                        weights_pub.put(service.encode_weights())
                else:
                    ingest.ready.wait(0.05)
                now = time.monotonic()
                if now - last_stats >= 1.0:
                    dt = now - last_stats
                    stats = service.stats(
                        (service.learner.updates - updates_mark) / dt,
                        (service.trained_steps - trained_mark) / dt,
                        dropped=ingest.dropped,
                        held_share=(service.limiter.held_s - held_mark) / dt,
                    )
                    stats_pub.put(wire.encode_stats(stats))
                    board.log(stats)
                    last_stats, updates_mark, trained_mark, held_mark = (
                        now,
                        service.learner.updates,
                        service.trained_steps,
                        service.limiter.held_s,
                    )
                presence.beat(env_steps=service.env_steps, policy_version=service.policy_version)
                if now - last_ckpt >= cfg.learn.checkpoint_every_s:
                    service.checkpoint()
                    last_ckpt = now
                if args.max_updates is not None and service.learner.updates >= args.max_updates:
                    break
        finally:
            # Let the actors run at once (they would after actor.pace_timeout_s); with no learner
            # token they then hold their experience back until one is back.
            pace_pub.put(wire.encode_pace(wire.Pace(hold=False, target=cfg.learn.replay_ratio)))
            subscriber.undeclare()
            queryable.undeclare()
            path = service.checkpoint(final=True)
            if path is not None:
                log.info(
                    "checkpoint %s (%d updates, version %d)",
                    path,
                    service.learner.updates,
                    service.policy_version,
                )
            presence.close()
            board.close()
    return 0
