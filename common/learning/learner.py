"""The learner's core, without any transport: what ``ncpdoom learner`` (services/learner/service.py)
wraps and ``ncpdoom bench learner`` drives directly.

:class:`LearnerCore` decodes and validates experience (a bad message is counted and logged and never
reaches replay; an exact repeat of a recent one is refused), refuses sequences played by weights older
than ``learn.max_policy_lag``, trains at the configured replay ratio, encodes weights, the pace message
of the replay-ratio limiter (``common/learning/pacing.py``) and the stats, and checkpoints; with
``learn.snapshot_every`` it also keeps a snapshot of the weights at each multiple of that many updates.
:class:`IngestQueue` is the bounded hand-off from the thread that receives experience to the loop that
ingests it.
"""

from __future__ import annotations

import collections
import logging
import secrets
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.agent.models import build_model, state_dict_to_numpy
from common.agent.weights_gate import new_epoch
from common.config import Config
from common.learning.checkpoint import (
    check_fits,
    check_scenario,
    checkpoint_dir,
    describe_latest,
    disk_problem,
    load_latest_checkpoint,
    load_version_mark,
    save_json,
    save_run_checkpoint,
    save_snapshot,
    save_version_mark,
)
from common.learning.device import select_device
from common.learning.drqn import DRQNLearner
from common.learning.pacing import RatioLimiter, RatioWindow
from common.learning.replay import ReplayFileError, SequenceReplay
from common.sequences import Sequence
from common.wire import admission, codec, schema
from common.wire.admission import ValueBounds
from common.wire.inbox import ByteQueue

log = logging.getLogger("ncpdoom.learner")

REPLAY_FILE = "replay.bin"  # in RUN_DIR/checkpoints/, beside the checkpoint written at the same stop


class IngestQueue(ByteQueue[bytes]):
    """Bounded hand-off of raw experience payloads from a receiving thread to the main loop: bounded by
    ``maxlen`` messages and ``max_bytes`` bytes (the oldest dropped first), a payload over ``limit``
    dropped unread; every drop counted by reason (common/wire/inbox.py), so memory stays bounded."""

    def __init__(self, maxlen: int, max_bytes: int | None = None, limit: int | None = None) -> None:
        super().__init__(maxlen, max_bytes or 2**62, default_limit=limit, drop="oldest")

    def put(self, payload: bytes) -> bool:
        return self.offer(payload, len(payload), "experience")


class LearnerCore:
    """The learner without any transport: experience in (:meth:`ingest`), updates at the replay ratio
    (:meth:`should_train`, :meth:`train_once`), weights, pace and stats messages out, checkpoints."""

    def __init__(self, cfg: Config, run_dir: Path) -> None:
        self.cfg = cfg
        self.run_dir = run_dir
        torch.manual_seed(cfg.learn.seed)
        torch.set_num_threads(cfg.learn.threads)
        self.device = select_device(cfg.learn.device)
        log.info("learner device: %s", self.device.name)
        online = build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions)
        self.state_size = online.state_size  # the recurrent state each sequence carries
        self.learner = DRQNLearner(
            online, cfg.learn, cfg.replay.burn_in, cfg.replay.priority_eta, device=self.device.device
        )
        self.replay = SequenceReplay.from_config(
            cfg.replay, cfg.env.frame_size, online.state_size, cfg.learn.seed, num_actions=cfg.env.num_actions
        )
        self.rejects = admission.RejectCounter(log)
        self.bounds = ValueBounds.from_config(cfg)  # rewards, states, priorities of this scenario and config
        self.nonfinite = 0  # sequences dropped from replay because their learning step was not finite
        self._nonfinite_log = admission.RejectCounter(log, 10.0, what="{}")  # one line per 10 s at most
        self.replays = admission.ReplayFilter()  # an exact repeat of a recent message is refused and counted
        self.env_steps = 0
        self.trained_steps = 0
        self.policy_version = 0
        self.epoch = new_epoch()  # each start a new one: actors follow it at once, whatever its versions
        self.stale = 0  # sequences refused for a policy lag above learn.max_policy_lag
        self.lags: collections.deque[int] = collections.deque(maxlen=512)
        self.last_metrics: dict[str, float] = {}
        self.limiter = RatioLimiter(cfg.learn.replay_ratio, cfg.learn.pace_error_buffer)
        self.ratio_window = RatioWindow(30.0)  # the achieved replay ratio, for stats and pace
        self._weights_payload: bytes | None = None
        self._weights_lock = threading.Lock()
        self.checkpoint_failures = 0  # checkpoints in a row the disk refused
        self.checkpoint_id: str | None = None  # of the checkpoint resumed from or last written
        self.snapshots = 0  # snapshots written by this core
        self.snapshot_failures = 0  # snapshots the disk refused (each logged; training goes on)
        self._snapshot_mark = 0  # the last multiple of learn.snapshot_every a snapshot was due at
        self._last_pace, self._held = -float("inf"), False  # what the actors were last told, and when
        self._stats_mark: tuple[float, int, int, float] | None = None  # (time, updates, trained, held_s)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._resume()

    def _resume(self) -> None:
        found = load_latest_checkpoint(self.run_dir, set_aside_damaged=True)  # this core writes the run
        mark = load_version_mark(self.run_dir)  # versions published after the last checkpoint, if any
        if found is None:
            self.policy_version = mark
            log.info("fresh run in %s%s", self.run_dir, f", versions continue above {mark}" if mark else "")
            return
        path, data = found
        check_scenario(path, data, self.cfg.env.scenario, "resume")  # before any weight is loaded
        check_fits(path, data, self.learner.online.state_dict(), self.cfg.to_dict(), "resume")
        self.learner.load_state_dict(dict(data))
        counters = data["counters"]
        checkpoint_id = counters.get("checkpoint_id")
        self.checkpoint_id = checkpoint_id if isinstance(checkpoint_id, str) else None
        self.env_steps = int(counters.get("env_steps", 0))
        self.trained_steps = int(counters.get("trained_steps", 0))
        self.policy_version = int(counters.get("policy_version", 0))
        log.info(
            "resumed from %s: %d updates, policy version %d", path, self.learner.updates, self.policy_version
        )
        if mark > self.policy_version:
            log.info("versions up to %d were published after that checkpoint: continuing above", mark)
            self.policy_version = mark
        every = self.cfg.learn.snapshot_every
        if every:  # the snapshots up to the resumed count were written before it: go on with the next
            self._snapshot_mark = self.learner.updates // every * every

    # -- experience -----------------------------------------------------------------------------

    def ingest(self, payloads: list[bytes]) -> int:
        t = self.cfg.replay.seq_len
        added = 0
        for payload in payloads:
            try:
                msg = codec.decode_experience(
                    payload,
                    seq_len=t,
                    frame_size=self.cfg.env.frame_size,
                    state_size=self.state_size,
                    num_actions=self.cfg.env.num_actions,
                )
            except codec.WireError as exc:
                self.rejects.reject("experience", exc)
                continue
            if msg.scenario != self.cfg.env.scenario:  # an actor started with another --scenario
                played, plays = msg.scenario, self.cfg.env.scenario
                self.rejects.reject(
                    "experience", f"from {msg.actor_id}: games of {played}, this run plays {plays}"
                )
                continue
            if self.replays.seen(payload):  # only valid messages are remembered: junk cannot flush it
                self.rejects.reject("experience replay", f"a repeat of a recent message from {msg.actor_id}")
                continue
            problem = self._out_of_bounds(msg.sequences)
            if problem is not None:  # well formed, but no game of this run plays it: refused whole
                reason, detail = problem
                self.rejects.reject(f"experience {reason}", f"from {msg.actor_id}: {detail}")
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
    def refused_ahead(self) -> int:
        """Experience messages refused as played by a version above this learner's: an actor follows a
        forged version (common/agent/weights_gate.py) until it sees a few rising versions below it."""
        return self.rejects.counts().get("experience future version", 0)

    def _out_of_bounds(self, seqs: list[Sequence]) -> tuple[str, str] | None:
        """(reason, detail) for the first sequence with a value out of this run's bounds, else None."""
        for i, seq in enumerate(seqs):
            if seq.policy_version > self.policy_version:
                return "future version", (
                    f"sequence {i} played by policy version {seq.policy_version}, "
                    f"above the learner's {self.policy_version}"
                )
            problem = self.bounds.experience_problem(seq.rewards, seq.state)
            if problem is not None:
                return problem[0], f"sequence {i}: {problem[1]}"
        return None

    @property
    def learning(self) -> bool:
        return len(self.replay) >= self.cfg.replay.min_size

    def should_train(self) -> bool:
        """Enough in replay, and fewer sequence-steps trained than replay_ratio per env step received."""
        return self.limiter.should_sample(self.env_steps, self.trained_steps, self.learning)

    def pace(self, now: float) -> schema.Pace:
        """Update the limiter with the counters; the message for the actors (hold is False without
        ``learn.rate_limit``)."""
        learning = self.learning
        self.ratio_window.add(now, self.env_steps, self.trained_steps)
        hold = self.limiter.update(self.env_steps, self.trained_steps, learning, now)
        return schema.Pace(
            hold=hold and self.cfg.learn.rate_limit,
            learning=learning,
            excess_steps=self.limiter.excess(self.env_steps, self.trained_steps),
            replay_ratio=self.ratio_window.ratio(),
            target=self.cfg.learn.replay_ratio,
        )

    def train_once(self) -> None:
        """One update. A batch whose loss, targets, gradient or priorities are not finite changes no
        weight: the sequences that made it so are dropped from replay (the whole batch when none of them
        can be told), counted in ``nonfinite`` and logged, and training goes on."""
        batch = self.replay.sample(self.cfg.learn.batch_size)
        metrics = self.learner.update(batch.on(self.device.device))
        indices = batch.indices.numpy()
        priorities = np.asarray(metrics["priorities"], dtype=np.float64)
        bad = np.asarray(metrics["nonfinite"], dtype=bool) | ~np.isfinite(priorities)
        skipped = bool(metrics["skipped"])
        if skipped and not bad.any():
            bad[:] = True  # the loss or the gradient, with every sequence's TD errors finite
        if bad.any():
            dropped = self.replay.drop(indices[bad])
            self.nonfinite += dropped
            self._nonfinite_log.reject(
                "non-finite learning step",
                f"{dropped} sequences dropped from replay ({int(bad.sum())} of the batch of "
                f"{batch.batch_size}), {'no update' if skipped else 'updated'}; {self.nonfinite} in all",
            )
        if self.cfg.replay.prioritized and not bad.all():
            good = ~bad
            self.replay.update_priorities(indices[good], np.minimum(priorities[good], self.bounds.priority))
        if skipped:
            return
        self.trained_steps += batch.batch_size * self.cfg.replay.seq_len
        self.last_metrics = {k: v for k, v in metrics.items() if isinstance(v, float)}
        self.snapshot_due()

    def snapshot_due(self) -> Path | None:
        """Write a snapshot when the update count has reached the next multiple of
        ``learn.snapshot_every`` (called after each update, so it holds the weights after exactly that
        many updates; after a step of several updates past a multiple, the file names the real count).
        The path written, else None: not due, or the disk refused it (logged and counted in
        ``snapshot_failures``; that multiple is not tried again, training goes on)."""
        every = self.cfg.learn.snapshot_every
        updates = self.learner.updates
        if not every or updates // every * every <= self._snapshot_mark:
            return None
        self._snapshot_mark = updates // every * every
        try:
            path = save_snapshot(self.run_dir, **self._state(), config=self.cfg.to_dict())
        except OSError as exc:
            self.snapshot_failures += 1
            log.error(
                "snapshot at %d updates not written to %s: %s; training goes on (%d snapshots failed)",
                updates,
                self.run_dir,
                disk_problem(exc),
                self.snapshot_failures,
            )
            return None
        self.snapshots += 1
        return path

    # -- weights --------------------------------------------------------------------------------

    def encode_weights(self) -> bytes:
        self.policy_version += 1
        save_version_mark(self.run_dir, self.policy_version)  # before anyone can see it: resume above it
        tensors = state_dict_to_numpy(self.learner.online.state_dict())
        cfg = self.cfg
        payload = codec.encode_weights(
            self.policy_version, cfg.model.name, tensors, cfg.env.scenario, epoch=self.epoch
        )
        with self._weights_lock:
            self._weights_payload = payload
        return payload

    def latest_weights(self) -> bytes | None:
        """The last weights message encoded (for a latest-weights query; None before the first)."""
        with self._weights_lock:
            return self._weights_payload

    def pace_due(self, now: float) -> schema.Pace | None:
        """Update the limiter (:meth:`pace`); the message to publish now, on a change of hold or every
        ``learn.pace_period_s``, else None."""
        pace = self.pace(now)
        if pace.hold == self._held and now - self._last_pace < self.cfg.learn.pace_period_s:
            return None
        self._last_pace, self._held = now, pace.hold
        return pace

    def stats_due(self, now: float, dropped: int = 0, oversize: int = 0) -> schema.LearnerStats | None:
        """The stats over the last second or more, once a second (None until one has passed; the
        first call starts the clock)."""
        mark = (now, self.learner.updates, self.trained_steps, self.limiter.held_s)
        if self._stats_mark is None:
            self._stats_mark = mark
            return None
        then, updates, trained, held_s = self._stats_mark
        dt = now - then
        if dt < 1.0:
            return None
        self._stats_mark = mark
        return self.stats(
            (self.learner.updates - updates) / dt,
            (self.trained_steps - trained) / dt,
            dropped=dropped,
            held_share=(self.limiter.held_s - held_s) / dt,
            oversize=oversize,
        )

    def stats(
        self,
        updates_per_s: float,
        samples_per_s: float,
        dropped: int = 0,
        held_share: float = 0.0,
        oversize: int = 0,
    ) -> schema.LearnerStats:
        m = self.last_metrics
        return schema.LearnerStats(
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
            nonfinite_sequences=self.nonfinite,
            skipped_updates=self.learner.skipped,
            reject_reasons=self.rejects.counts(),
            replay_ratio=self.ratio_window.ratio(),
            replay_ratio_target=self.cfg.learn.replay_ratio,
            actors_held=self.limiter.hold and self.cfg.learn.rate_limit,
            held_share=min(1.0, max(0.0, held_share)) if self.cfg.learn.rate_limit else 0.0,
            holds=self.limiter.holds if self.cfg.learn.rate_limit else 0,
            dropped_oversize=oversize,
        )

    def _state(self, checkpoint_id: str | None = None) -> dict[str, Any]:
        """The learner's state with this core's counters: a checkpoint's parts but its config."""
        state = self.learner.state_dict()
        state["counters"].update(
            env_steps=self.env_steps,
            trained_steps=self.trained_steps,
            policy_version=self.policy_version,
            scenario=self.cfg.env.scenario,
            num_actions=self.cfg.env.num_actions,
        )
        if checkpoint_id is not None:
            state["counters"]["checkpoint_id"] = checkpoint_id
        return state

    def checkpoint(self, final: bool = False) -> Path | None:
        """Write a checkpoint, then config.json; None when the disk refuses the checkpoint (a full disk):
        logged with the latest good checkpoint, which stays; training goes on and the next interval
        tries again. Nothing half-written is left (common/learning/checkpoint.py). Each checkpoint carries
        a fresh random id, which a replay file saved with it names (:meth:`save_replay`)."""
        checkpoint_id = secrets.token_hex(8)
        state = self._state(checkpoint_id)
        failed = self.checkpoint_failures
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
        self.checkpoint_id = checkpoint_id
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

    # -- replay over a graceful restart -----------------------------------------------------------

    @property
    def replay_path(self) -> Path:
        return checkpoint_dir(self.run_dir) / REPLAY_FILE

    def save_replay(self, checkpoint: Path | None) -> Path | None:
        """Write the replay beside ``checkpoint``, what :meth:`checkpoint` just returned, tied to it by
        its id; None (and no file) when that checkpoint was not written, ``replay.save_on_stop`` is off,
        the replay is empty, or the disk refuses (logged: the next start resumes from the checkpoint
        alone)."""
        path = self.replay_path
        if checkpoint is None or not self.cfg.replay.save_on_stop or not len(self.replay):
            return None
        assert self.checkpoint_id is not None  # set by the checkpoint just written
        started = time.monotonic()
        try:
            written = self.replay.save(path, tag=self.checkpoint_id)
        except OSError as exc:
            log.error(
                "replay not saved to %s: %s; the next start begins with an empty replay",
                path,
                disk_problem(exc),
            )
            return None
        log.info(
            "replay saved: %d sequences, %.1f MB to %s in %.1f s",
            len(self.replay),
            written / 1e6,
            path,
            time.monotonic() - started,
        )
        return path

    def restore_replay(self) -> int:
        """Load the replay saved at the stop that wrote the checkpoint this core resumed from; the file
        is then removed (it belongs to that one stop: after a later crash the learner resumes from its
        checkpoint alone). A file of another checkpoint, shape or a damaged one is logged and removed,
        never fatal. Returns the sequences restored (0: none)."""
        path = self.replay_path
        if not path.is_file():
            return 0
        started = time.monotonic()
        try:
            if self.checkpoint_id is None:
                raise ReplayFileError(f"{path}: no checkpoint resumed to tie it to")
            restored = self.replay.load(path, tag=self.checkpoint_id)
        except (ReplayFileError, OSError) as exc:
            log.warning("replay file ignored and removed (starting with an empty replay): %s", exc)
            restored = 0
        else:
            log.info(
                "replay restored: %d sequences from %s in %.1f s", restored, path, time.monotonic() - started
            )
        try:
            path.unlink()
        except OSError as exc:
            log.warning(
                "%s not removed (%s): a start before the next checkpoint may load it again", path, exc
            )
        return restored
