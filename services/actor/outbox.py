"""The actor's outgoing experience, without any transport: when to send it and when to hold it back.

While no learner is ready (its liveliness token absent: it died and ``up`` is restarting it, or the
router is down) the actor keeps playing and :class:`Outbox` holds its sequences in a bounded
:class:`ExperienceBuffer` (beyond ``capacity`` the oldest are dropped and counted); once a learner is
back, everything held goes at once. Otherwise it sends in batches of ``send_sequences`` or every
``send_interval_s``, whichever comes first. The shell asks :meth:`Outbox.step` once per loop turn and
sends :meth:`Outbox.batches` when it says so.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # common.sequences imports torch; the remote actor that imports this module runs without it
    from common.sequences import Sequence

FLUSH_SEQUENCES = 64  # sequences per message when sending (the wire allows 256)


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
