"""What a receiver does about messages it must not take: refuse exact repeats, count and log refusals.

:class:`ReplayFilter` refuses a payload seen before (a duplicate or a replay); :class:`RejectCounter`
counts refused messages by reason and logs them at a bounded rate, so a flood of bad messages costs a
log line per reason per period. Both are thread-safe (Zenoh callbacks run on its own threads).
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time

log = logging.getLogger("common.wire.codec")  # the logger these lines always went to


class ReplayFilter:
    """Remembers the digests of the last ``size`` payloads offered: an exact repeat is a replay.

    Every experience and episode message carries its send time, so two honest messages are never
    byte-equal; a repeat is a duplicate or a replay, and taking it again would inflate the replay
    buffer, the learner's step count or the monitor's figures. Memory is bounded (16-byte digests);
    a repeat older than ``size`` messages passes (for experience, the learner's policy-lag limit then
    bounds what it can do). Thread-safe.
    """

    def __init__(self, size: int = 4096) -> None:
        self._size = size
        self._seen: dict[bytes, None] = {}  # insertion-ordered: the oldest goes first
        self._lock = threading.Lock()

    def seen(self, payload: bytes | bytearray | memoryview) -> bool:
        """True if ``payload`` was offered before (within the window); else remember it and say False."""
        digest = hashlib.blake2b(payload, digest_size=16).digest()
        with self._lock:
            if digest in self._seen:
                return True
            self._seen[digest] = None
            if len(self._seen) > self._size:
                del self._seen[next(iter(self._seen))]
            return False


class RejectCounter:
    """Counts refused messages by reason (thread-safe) and logs them, one line per reason per period."""

    def __init__(
        self,
        logger: logging.Logger | None = None,
        log_every_s: float = 10.0,
        what: str = "rejected {} message",
    ) -> None:
        self._log = logger or log
        self._every = log_every_s
        self._what = what
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}

    def reject(self, reason: str, exc: BaseException | str | None = None) -> None:
        now = time.monotonic()
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
            self._unlogged[reason] = self._unlogged.get(reason, 0) + 1
            if now - self._last_log.get(reason, -math.inf) < self._every:
                return
            n, self._unlogged[reason] = self._unlogged[reason], 0
            self._last_log[reason] = now
        more = f" ({n} since the last report)" if n > 1 else ""
        self._log.warning("%s%s: %s", self._what.format(reason), more, exc if exc is not None else "")

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)
