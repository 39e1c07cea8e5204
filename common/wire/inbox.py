"""Bounded hand-offs from the threads that receive network messages to a service's main loop.

A Zenoh callback runs on one of Zenoh's threads and must neither block nor raise; what it receives
waits in one of these queues until the main loop takes it. Each queue is bounded twice: by the number
of messages and by their bytes, so that a flood of large messages cannot grow a process's memory past
what its configuration allows. A payload over its kind's limit (the decoder's own ``max_bytes``) is
dropped before it is queued, unread: the decoder would refuse it anyway, and holding it first is what
the bound is for. Every drop is counted by reason (:data:`OVERSIZE`, :data:`FULL`).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Mapping
from typing import Generic, Literal, TypeVar

T = TypeVar("T")

OVERSIZE = "oversize"  # over its kind's size limit: dropped unread
FULL = "queue full"  # the queue's count or byte bound was reached


class ByteQueue(Generic[T]):
    """A FIFO of items with a size each, bounded by ``max_items`` and ``max_bytes``.

    ``limits`` maps a kind to its largest acceptable size (a kind not in it: ``default_limit``); an item
    over it is dropped and counted as :data:`OVERSIZE`. When a bound would be passed, ``drop="oldest"``
    drops the oldest items until the new one fits (the newest data is kept: experience, observations),
    ``drop="newest"`` refuses the new one (what is queued keeps its order: episodes); either is counted
    as :data:`FULL`. With ``kind_share`` (``drop="newest"`` only), no kind may hold more than that share
    of ``max_bytes``: a flood of one kind leaves room for the others. Thread-safe; :meth:`offer` never
    blocks and never raises on a full queue.
    """

    def __init__(
        self,
        max_items: int,
        max_bytes: int,
        *,
        limits: Mapping[str, int] | None = None,
        default_limit: int | None = None,
        drop: Literal["oldest", "newest"] = "oldest",
        kind_share: float | None = None,
    ) -> None:
        if max_items < 1 or max_bytes < 1:
            raise ValueError(f"a queue needs room for something: {max_items} items, {max_bytes} bytes")
        if kind_share is not None and (drop != "newest" or not 0 < kind_share <= 1):
            raise ValueError(f"kind_share {kind_share} needs drop='newest' and a share in (0, 1]")
        self.max_items, self.max_bytes, self.drop = max_items, max_bytes, drop
        self.kind_bytes = max_bytes if kind_share is None else max(1, int(kind_share * max_bytes))
        self._by_kind: collections.Counter[str] = collections.Counter()  # kind -> bytes held
        self.limits = dict(limits or {})
        self.default_limit = max_bytes if default_limit is None else default_limit
        self._items: collections.deque[tuple[T, int, str]] = collections.deque()
        self._bytes = 0
        self._cond = threading.Condition()
        self.ready = threading.Event()  # set while something waits to be taken
        self._drops: collections.Counter[str] = collections.Counter()  # reason -> count
        self.peak_bytes = 0  # the most bytes ever held at once

    def limit(self, kind: str) -> int:
        return min(self.limits.get(kind, self.default_limit), self.max_bytes)

    def oversize(self, kind: str, size: int) -> bool:
        """True (and counted) when ``size`` is over ``kind``'s limit: check before copying a payload."""
        if size <= self.limit(kind):
            return False
        with self._cond:
            self._drops[OVERSIZE] += 1
        return True

    def offer(self, item: T, size: int, kind: str = "", *, check: bool = True) -> bool:
        """Queue ``item`` of ``size`` bytes; False if it was dropped: over ``kind``'s limit (unless
        ``check`` is False, for a caller that asked :meth:`oversize` before copying), or no room."""
        if check and self.oversize(kind, size):
            return False
        with self._cond:
            if self.drop == "newest" and (
                len(self._items) >= self.max_items
                or self._bytes + size > self.max_bytes
                or self._by_kind[kind] + size > self.kind_bytes
            ):
                self._drops[FULL] += 1
                return False
            while self._items and (len(self._items) >= self.max_items or self._bytes + size > self.max_bytes):
                self._take()
                self._drops[FULL] += 1
            self._items.append((item, size, kind))
            self._bytes += size
            self._by_kind[kind] += size
            self.peak_bytes = max(self.peak_bytes, self._bytes)
            self.ready.set()
            self._cond.notify()
        return True

    def _take(self) -> T:
        item, size, kind = self._items.popleft()
        self._bytes -= size
        self._by_kind[kind] -= size
        return item

    def drop_count(self, reason: str) -> None:
        """Count a drop decided elsewhere (a callback that failed to read its sample)."""
        with self._cond:
            self._drops[reason] += 1

    def drain(self, max_items: int | None = None) -> list[T]:
        """What is queued (at most ``max_items``), oldest first."""
        with self._cond:
            n = len(self._items) if max_items is None else min(max_items, len(self._items))
            out = [self._take() for _ in range(n)]
            if not self._items:
                self.ready.clear()
        return out

    def get(self, timeout: float) -> T | None:
        """The oldest item, waiting up to ``timeout`` seconds for one; None if none came."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._items:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            item = self._take()
            if not self._items:
                self.ready.clear()
            return item

    @property
    def dropped(self) -> int:
        """Every drop, whatever its reason."""
        with self._cond:
            return sum(self._drops.values())

    def drops(self) -> dict[str, int]:
        """reason -> count, both reasons always present."""
        with self._cond:
            return {OVERSIZE: self._drops[OVERSIZE], FULL: self._drops[FULL]}

    @property
    def nbytes(self) -> int:
        with self._cond:
            return self._bytes

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)
