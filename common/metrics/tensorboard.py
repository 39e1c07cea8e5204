"""TensorBoard scalars: the one table of tag names, and the writers.

``tensorboard --logdir RUN_DIR`` then shows two runs side by side:

* ``RUN_DIR/tb/learner`` (:class:`LearnerBoard`, written by the learner; x axis: gradient updates),
* ``RUN_DIR/tb/monitor`` (``services/monitor/board.py``, written by the monitor; x axis: env steps).

The tags are fixed here and listed in docs/dashboard.md; writing a tag that is not in its table is a
bug and raises. A failed write (disk full) is logged, rate-limited, and never raised: TensorBoard is a
view of the run, not part of it.

Both write through tensorboard's own ``EventFileWriter`` (the writer torch's ``SummaryWriter`` wraps; the
event files are the same), so neither the monitor nor this module needs torch. It is imported when a
board opens, not when this module is imported.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from common.wire import admission, schema

log = logging.getLogger(__name__)

LEARNER_DIR = "tb/learner"
MONITOR_DIR = "tb/monitor"

# tag -> meaning. Learner scalars are stepped by gradient updates.
LEARNER_TAGS: dict[str, str] = {
    "learner/loss": "mean loss over the last stats period",
    "learner/mean_q": "mean Q-value over the last stats period",
    "learner/updates_per_s": "gradient updates per second",
    "learner/samples_per_s": "sequence-steps trained per second",
    "learner/replay_size": "sequences in replay",
    "learner/env_steps": "environment steps received",
    "learner/policy_version": "latest published weights version",
    "learner/policy_lag": "mean (learner version - acting version) of recent sequences",
    "learner/replay_ratio": "achieved replay ratio: sequence-steps trained per env step received, last 30 s",
    "learner/held_share": "share of the last stats period the replay-ratio limiter held the actors",
    "learner/holds": "holds the replay-ratio limiter began since the learner started",
}

# tag -> meaning. Monitor scalars are stepped by the run's environment steps.
MONITOR_TAGS: dict[str, str] = {
    "train/success_rate": "share of successes in the rolling window of training episodes",
    "train/mean_steps": "mean agent steps per training episode (window)",
    "train/mean_score": "mean game score of training episodes (window)",
    "train/mean_kills": "mean kills per training episode (window)",
    "train/mean_health": "mean health at the end of training episodes (window)",
    "eval/success_rate": "share of successes in the rolling window of evaluation (greedy) episodes",
    "eval/mean_steps": "mean agent steps per evaluation episode (window)",
    "eval/mean_score": "mean game score of evaluation episodes (window)",
    "eval/mean_kills": "mean kills per evaluation episode (window)",
    "eval/mean_health": "mean health at the end of evaluation episodes (window)",
    "env/steps_per_s": "environment steps per second, all actors",
    "env/actors_alive": "actors alive (token present, heartbeats fresh)",
}


class EventWriter:
    """Scalars through tensorboard's ``EventFileWriter`` (no torch): ``add_scalar``, ``flush``, ``close``."""

    def __init__(self, log_dir: str | Path, flush_secs: int = 10) -> None:
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = event_pb2.Event, summary_pb2.Summary
        self._writer = EventFileWriter(str(log_dir), flush_secs=flush_secs)

    def add_scalar(self, tag: str, value: float, global_step: int, walltime: float | None = None) -> None:
        summary = self._summary(value=[self._summary.Value(tag=tag, simple_value=value)])
        wall = time.time() if walltime is None else walltime
        self._writer.add_event(self._event(wall_time=wall, step=global_step, summary=summary))

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class ScalarBoard:
    """A writer restricted to one tag table; ``None`` and non-finite values are skipped."""

    def __init__(self, log_dir: str | Path, tags: Mapping[str, str], flush_secs: int = 10) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.tags = tags
        self._writer: Any
        self._writer = EventWriter(self.log_dir, flush_secs)
        self._errors = admission.RejectCounter(log, 60.0, what="{} failed")

    def add(self, values: Mapping[str, float | int | None], step: int, wall_time: float | None = None) -> int:
        """Write every finite value at ``step``; returns how many were written."""
        unknown = sorted(set(values) - set(self.tags))
        if unknown:
            raise ValueError(
                f"TensorBoard tags {unknown} are not in the table (common/metrics/tensorboard.py)"
            )
        if self._writer is None:
            return 0
        n = 0
        for tag, value in values.items():
            if value is None or isinstance(value, bool) or not math.isfinite(float(value)):
                continue
            try:
                self._writer.add_scalar(tag, float(value), global_step=int(step), walltime=wall_time)
                n += 1
            except Exception as exc:  # disk full, a closed writer: never take the process down
                self._errors.reject("tensorboard write", exc)
        return n

    def flush(self) -> None:
        if self._writer is not None:
            self._guarded("tensorboard flush", self._writer.flush)

    def close(self) -> None:
        if self._writer is not None:
            self._guarded("tensorboard close", self._writer.close)
            self._writer = None

    def _guarded(self, reason: str, call: Callable[[], object]) -> None:
        """``call()``, a failure counted and logged (throttled), never raised: as in :meth:`add`."""
        try:
            call()
        except Exception as exc:
            self._errors.reject(reason, exc)


def learner_scalars(stats: schema.LearnerStats) -> dict[str, float | int | None]:
    """The :data:`LEARNER_TAGS` values of one stats message."""
    return {
        "learner/loss": stats.loss,
        "learner/mean_q": stats.mean_q,
        "learner/updates_per_s": stats.updates_per_s,
        "learner/samples_per_s": stats.samples_per_s,
        "learner/replay_size": stats.replay_size,
        "learner/env_steps": stats.env_steps,
        "learner/policy_version": stats.policy_version,
        "learner/policy_lag": stats.policy_lag,
        "learner/replay_ratio": stats.replay_ratio,
        "learner/held_share": stats.held_share,
        "learner/holds": stats.holds,
    }


class LearnerBoard(ScalarBoard):
    """The learner's scalars in ``RUN_DIR/tb/learner``: call :meth:`log` with each stats message."""

    def __init__(self, run_dir: str | Path, flush_secs: int = 10) -> None:
        super().__init__(Path(run_dir) / LEARNER_DIR, LEARNER_TAGS, flush_secs)
        self._last_step: int | None = None

    def log(self, stats: schema.LearnerStats, step: int | None = None) -> int:
        """Write one stats message at ``step`` (default: its update count); returns values written.

        A message at the step already written (no update since, e.g. while replay fills) is skipped,
        so TensorBoard does not stack points on one step.
        """
        step = stats.updates if step is None else step
        if step == self._last_step:
            return 0
        self._last_step = step
        return self.add(learner_scalars(stats), step, stats.time)
