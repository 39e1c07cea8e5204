"""``ncpdoom learner``: a thin shell around :class:`common.learning.learner.LearnerCore`.

Experience arrives on a zenoh thread, which drops a payload over the decoder's size limit unread and
appends any other to a queue bounded in messages and bytes (:class:`~common.learning.learner.IngestQueue`:
the oldest is dropped when it is full; both drops counted in the stats, so memory stays bounded); the
main loop hands it to the core, which decodes and validates it (a bad
message is counted and logged and never reaches replay) and trains at the configured replay ratio.
This shell publishes weights every ``learn.publish_every`` updates (and every ``learn.republish_s``
while experience played by a version above its own is refused), answers latest-weights queries,
publishes stats once a second and checkpoints on an interval and at exit.

The replay-ratio limiter (``common/learning/pacing.py``): when the env steps received run ahead of what it has
trained at ``learn.replay_ratio`` by ``learn.pace_error_buffer``, it tells the actors to hold on
``ai/pace`` (every ``learn.pace_period_s`` and at once on a change), wherever they run.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import zenoh

from common.config import Config
from common.learning.checkpoint import CheckpointError, CheckpointMisfit
from common.learning.learner import IngestQueue, LearnerCore
from common.metrics.tensorboard import LearnerBoard
from common.rundir import EXIT_CANNOT_RESUME, EXIT_LOCKED, EXIT_MISFIT, RunDirLock, RunDirLocked
from common.wire import codec, keys, limits, schema
from common.wire.inbox import OVERSIZE
from services.bus import MSGPACK, bulk_publisher, json_publisher
from services.runtime import Runtime, queue_samples, raw_payload

log = logging.getLogger("ncpdoom.learner")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run-dir", default="runs/default", help="checkpoints and config live here")
    parser.add_argument("--id", default="learner", help="id in the key space")
    parser.add_argument("--max-updates", type=int, default=None, help="exit after this many updates")
    parser.add_argument("--device", default=None, help="auto (unset: CUDA if available), cpu or cuda[:N]")


class LearnerService(LearnerCore):
    """The core plus what needs Zenoh: answering latest-weights queries."""

    def answer_query(self, query: zenoh.Query) -> None:
        payload = self.latest_weights()
        if payload is not None:
            query.reply(keys.weights(self.cfg.net.run), payload, encoding=MSGPACK)


def lock_run_dir(run_dir: Path) -> RunDirLock | None:
    """This learner's lock on its run directory (common/rundir.py); None, after one line naming the
    holder, when another process holds it. A filesystem without locks gets a warning, not a refusal."""
    lock = RunDirLock(run_dir, "ncpdoom learner")
    try:
        return lock.acquire()
    except RunDirLocked as exc:
        log.error("%s; stop it first, or give this learner another --run-dir", exc)
        return None
    except OSError as exc:
        log.warning("%s not locked (%s): nothing stops a second learner on this run", lock.path, exc)
        return lock


def open_run(cfg: Config, run_dir: Path) -> LearnerService | int:
    """The learner resumed from ``run_dir``, its replay restored if it was saved at a graceful stop;
    else the exit status, after one line: a checkpoint of another model, or none that loads."""
    try:
        service = LearnerService(cfg, run_dir)
    except CheckpointMisfit as exc:
        log.error("cannot resume from %s: %s", run_dir, exc)
        return EXIT_MISFIT
    except CheckpointError as exc:  # a damaged run directory: say so in one line, never train over it
        log.error("cannot resume from %s: %s", run_dir, exc)
        return EXIT_CANNOT_RESUME
    service.restore_replay()
    return service


def run(args: argparse.Namespace, cfg: Config) -> int:
    if args.device:
        cfg = cfg.model_copy(update={"learn": cfg.learn.model_copy(update={"device": args.device})})
    lock = lock_run_dir(Path(args.run_dir))
    if lock is None:
        return EXIT_LOCKED
    with lock:
        return serve(args, cfg)


def serve(args: argparse.Namespace, cfg: Config) -> int:
    service = open_run(cfg, Path(args.run_dir))
    if isinstance(service, int):
        return service
    board = LearnerBoard(args.run_dir)  # TensorBoard: RUN_DIR/tb/learner
    runtime = Runtime(cfg, "learner", args.id)
    bounds = limits.kind_limits(cfg, service.state_size)
    ingest = IngestQueue(
        cfg.learn.ingest_queue, limits.ingest_queue_bytes(cfg, service.state_size), bounds["experience"]
    )
    with runtime:
        session, run_name = runtime.session, runtime.run
        weights_pub = bulk_publisher(session, keys.weights(run_name))
        stats_pub = json_publisher(session, keys.stats(run_name))
        pace_pub = json_publisher(session, keys.pace(run_name))
        queryable = session.declare_queryable(keys.weights(run_name), service.answer_query)
        subscriber = session.declare_subscriber(
            keys.experience_all(run_name),
            queue_samples(ingest, "experience", raw_payload),
        )
        # The token last: actors holding experience back while no learner lived send it on seeing the
        # token, so the subscriber must already be there.
        presence = runtime.announce()
        weights_pub.put(service.encode_weights())
        last_weights, ahead_seen = time.monotonic(), service.refused_ahead
        log.info(
            "learner up: model %s, replay %.0f MiB, policy version %d, epoch %s",
            cfg.model.name,
            service.replay.nbytes / 2**20,
            service.policy_version,
            service.epoch,
        )
        last_ckpt = time.monotonic()
        service.stats_due(last_ckpt)  # starts the stats clock
        graceful = False  # the loop ended by a stop or --max-updates, not by an exception
        try:
            while not runtime.stop.is_set():
                service.ingest(ingest.drain())
                if (pace := service.pace_due(time.monotonic())) is not None:
                    pace_pub.put(codec.encode_pace(pace))
                trained = service.should_train()
                if trained:
                    service.train_once()
                else:
                    ingest.ready.wait(0.05)
                now = time.monotonic()
                # Every publish_every updates; and, trained or not, every republish_s while experience
                # played by a version above this learner's is refused: an actor that took a forged
                # version within reach leaves it only after a few rising versions below it, which a
                # learner refusing all its experience would otherwise never train to publish.
                if (trained and service.learner.updates % cfg.learn.publish_every == 0) or (
                    service.refused_ahead > ahead_seen and now - last_weights >= cfg.learn.republish_s
                ):
                    weights_pub.put(service.encode_weights())
                    last_weights, ahead_seen = now, service.refused_ahead
                if (stats := service.stats_due(now, ingest.dropped, ingest.drops()[OVERSIZE])) is not None:
                    stats_pub.put(codec.encode_stats(stats))
                    board.log(stats)
                presence.beat(env_steps=service.env_steps, policy_version=service.policy_version)
                if now - last_ckpt >= cfg.learn.checkpoint_every_s:
                    service.checkpoint()
                    last_ckpt = now
                if args.max_updates is not None and service.learner.updates >= args.max_updates:
                    break
            graceful = True
        finally:
            # Let the actors run at once (they would after actor.pace_timeout_s); with no learner
            # token they then hold their experience back until one is back.
            pace_pub.put(codec.encode_pace(schema.Pace(hold=False, target=cfg.learn.replay_ratio)))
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
            if graceful:  # after the token: actors hold their experience back meanwhile
                service.save_replay(path)
            board.close()
    return 0
