"""The monitor's TensorBoard scalars (``RUN_DIR/tb/monitor``; tags: ``MONITOR_TAGS`` in
common/metrics/tensorboard.py).

One point per tag per published summary at most every ``min_period_s``, stepped by the run's
environment steps, and only when they advanced (a stalled run does not stack points on one step).
Written through tensorboard's own event writer, so the monitor never imports torch.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from common.metrics import tensorboard


def summary_scalars(summary: dict[str, Any]) -> dict[str, float | int | None]:
    """The :data:`common.metrics.tensorboard.MONITOR_TAGS` values of one summary (None where unknown yet)."""
    out: dict[str, float | int | None] = {}
    for mode in ("train", "eval"):
        figures = summary[mode]
        out[f"{mode}/success_rate"] = figures["success_rate"]
        out[f"{mode}/mean_steps"] = figures["mean_steps"]
        out[f"{mode}/mean_score"] = figures["mean_score"]
        out[f"{mode}/mean_kills"] = figures.get("mean_kills")  # absent from an older monitor's summary
        out[f"{mode}/mean_health"] = figures.get("mean_health")
    out["env/steps_per_s"] = summary["env_steps_per_s"]
    out["env/actors_alive"] = summary["actors_alive"]
    return out


class MonitorBoard(tensorboard.ScalarBoard):
    """Writes :func:`summary_scalars` of the summaries it is given to ``RUN_DIR/tb/monitor``."""

    def __init__(self, run_dir: str | Path, min_period_s: float = 1.0, flush_secs: int = 10) -> None:
        super().__init__(Path(run_dir) / tensorboard.MONITOR_DIR, tensorboard.MONITOR_TAGS, flush_secs)
        self.min_period_s = min_period_s
        self._last_step = -1
        self._last_time = -float("inf")

    def log(self, summary: dict[str, Any]) -> int:
        """Write one summary's scalars if the run advanced and ``min_period_s`` passed; values written."""
        step, now = int(summary["env_steps"]), time.monotonic()
        if step <= self._last_step or now - self._last_time < self.min_period_s:
            return 0
        self._last_step, self._last_time = step, now
        return self.add(summary_scalars(summary), step, summary["time"])
