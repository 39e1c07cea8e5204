"""Per-step timing of an actor, for ``ncpdoom bench remote`` (``--json FILE`` on actors and ``infer``).

Pure bookkeeping, no Zenoh: :class:`StepTimer` records how long each action took to decide (a local
forward pass, or a remote round trip) and the stepping rate after a warm-up, and writes one JSON report.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from services.flags import write_json

WARMUP_STEPS = 20  # the first steps (imports, first forward passes, connections) are not timed


class StepTimer:
    """Action latencies and steps per second, after the first :data:`WARMUP_STEPS` steps."""

    def __init__(self, warmup_steps: int = WARMUP_STEPS) -> None:
        self.warmup_steps = warmup_steps
        self.steps = 0
        self.latencies_s: list[float] = []
        self._t0: float | None = None
        self._timed_steps = 0

    def action_time(self, seconds: float) -> None:
        """One decision took ``seconds`` (warm-up steps are not kept)."""
        if self.steps >= self.warmup_steps:
            self.latencies_s.append(seconds)

    def stepped(self, n: int = 1) -> None:
        """``n`` environment steps were taken."""
        self.steps += n
        if self._t0 is None and self.steps >= self.warmup_steps:
            self._t0 = time.monotonic()
            self._timed_steps = self.steps
        self._t_end = time.monotonic()

    def report(self, **extra: Any) -> dict[str, Any]:
        timed = self.steps - self._timed_steps if self._t0 is not None else 0
        seconds = (self._t_end - self._t0) if self._t0 is not None else 0.0
        lat = np.asarray(self.latencies_s) * 1000.0
        return {
            "env_steps": self.steps,
            "timed_steps": timed,
            "timed_s": seconds,
            "steps_per_s": timed / seconds if seconds > 0 else float("nan"),
            "latency_ms": {
                "n": int(lat.size),
                "mean": float(lat.mean()) if lat.size else float("nan"),
                "p50": float(np.percentile(lat, 50)) if lat.size else float("nan"),
                "p90": float(np.percentile(lat, 90)) if lat.size else float("nan"),
                "p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            },
            **extra,
        }

    def write(self, path: str | Path, **extra: Any) -> dict[str, Any]:
        out = self.report(**extra)
        write_json(path, out)
        return out
