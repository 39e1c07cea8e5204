"""Replay-ratio rate limiting, like Reverb's ``SampleToInsertRatio``: pure logic, no Zenoh, no torch.

The learner owes ``target`` sequence-steps of training for every environment step it receives
(``learn.replay_ratio``). When actors produce faster than it can train, nothing else slows them down
(niceness works on one host only), the achieved ratio falls and learning stalls. So the learner measures
its *excess*: environment steps received beyond what it has trained at the target,
``inserted - sampled / target``. Above ``error_buffer`` env steps it tells the actors to hold; they
run again once the excess is back under ``release_fraction * error_buffer`` (hysteresis, so the state
does not chatter at the threshold). It trains only while it owes samples (excess > 0), so it never
runs ahead of the target either. Inserts are free until learning has started (the replay holds
``replay.min_size`` sequences), like Reverb's ``min_size_to_sample``.

:class:`RatioLimiter` is the learner's side, :class:`PaceGate` the actor's: it obeys the newest pace
message and runs free when none has arrived for ``timeout_s`` (the learner is gone, or has no limiter);
the actor's own hold-experience-while-no-learner buffering then takes over. :class:`PaceFollower` feeds
a gate from the pace messages' bytes (the actor's shell subscribes it: services/runtime.py).
:class:`RatioWindow` measures the achieved ratio over a recent time window.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable

from common.wire import codec
from common.wire.admission import RejectCounter


class RatioLimiter:
    """Decides whether actors must hold, from the learner's inserted env steps and sampled steps.

    ``inserted`` and ``sampled`` are running totals (they may start above zero: a resumed run). When
    learning starts, at most ``error_buffer`` env steps of what is owed then stay owed; the rest is
    forgiven. Inserts before learning are free (Reverb's ``min_size_to_sample``), and a run resumed from
    a checkpoint that trained below the target must not hold every actor while the learner retrains
    one small replay for minutes.
    """

    def __init__(self, target: float, error_buffer: float, release_fraction: float = 0.5) -> None:
        if not target > 0 or not math.isfinite(target):
            raise ValueError(f"target replay ratio must be a positive number, got {target!r}")
        if not error_buffer >= 0 or not math.isfinite(error_buffer):
            raise ValueError(f"error buffer must be >= 0 env steps, got {error_buffer!r}")
        if not 0 <= release_fraction <= 1:
            raise ValueError(f"release fraction must be in [0, 1], got {release_fraction!r}")
        self.target = float(target)
        self.error_buffer = float(error_buffer)
        self.release_below = release_fraction * self.error_buffer
        self.learning = False
        self.offset = 0.0  # forgiven debt, env steps
        self.hold = False
        self.holds = 0  # times a hold began
        self.held_s = 0.0  # seconds spent holding
        self._last_t: float | None = None

    def raw_excess(self, inserted: float, sampled: float) -> float:
        return inserted - sampled / self.target

    def excess(self, inserted: float, sampled: float) -> float:
        """Env steps received beyond what was trained at the target (negative: the learner is ahead)."""
        return self.raw_excess(inserted, sampled) - self.offset

    def should_sample(self, inserted: float, sampled: float, learning: bool) -> bool:
        """The learner trains only once learning has started and while it owes samples."""
        return learning and self.excess(inserted, sampled) > 0

    def update(self, inserted: float, sampled: float, learning: bool, now: float | None = None) -> bool:
        """The hold state after these totals (``now``: monotonic seconds, for :attr:`held_s`)."""
        now = time.monotonic() if now is None else now
        if self._last_t is not None and self.hold:
            self.held_s += max(0.0, now - self._last_t)
        self._last_t = now
        if learning and not self.learning:
            self.learning = True
            self.offset = max(0.0, self.raw_excess(inserted, sampled) - self.error_buffer)
        if not self.learning:
            self.hold = False  # inserts are free until there is enough to learn from
            return False
        e = self.excess(inserted, sampled)
        if self.hold and e <= self.release_below:
            self.hold = False
        elif not self.hold and e > self.error_buffer:
            self.hold = True
            self.holds += 1
        return self.hold


class RatioWindow:
    """The achieved replay ratio (sampled / inserted) over the last ``window_s`` seconds."""

    def __init__(self, window_s: float = 30.0) -> None:
        self.window_s = window_s
        self._points: collections.deque[tuple[float, float, float]] = collections.deque()

    def add(self, now: float, inserted: float, sampled: float) -> None:
        self._points.append((now, inserted, sampled))
        while len(self._points) > 2 and now - self._points[1][0] >= self.window_s:
            self._points.popleft()  # keep one point at or beyond the window's start

    def ratio(self) -> float | None:
        """None until some env steps arrived within the window."""
        if len(self._points) < 2:
            return None
        (_, i0, s0), (_, i1, s1) = self._points[0], self._points[-1]
        return (s1 - s0) / (i1 - i0) if i1 > i0 else None


class PaceGate:
    """The actor's side: hold while the newest pace message says so, for at most ``timeout_s`` after it.

    Arrival times are this process's monotonic clock (never the sender's ``time``: hosts' clocks
    differ). Thread-safe: :meth:`offer` runs on a Zenoh thread, :meth:`holding` and :meth:`wait` on the
    actor's loop. No message yet means run free.
    """

    def __init__(self, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not timeout_s > 0:
            raise ValueError(f"pace timeout must be > 0 s, got {timeout_s!r}")
        self.timeout_s = timeout_s
        self._clock = clock
        self._cond = threading.Condition()
        self._hold = False
        self._arrived: float | None = None
        self.messages = 0

    def offer(self, hold: bool) -> None:
        with self._cond:
            self._hold = bool(hold)
            self._arrived = self._clock()
            self.messages += 1
            self._cond.notify_all()

    def holding(self) -> bool:
        with self._cond:
            return self._holding_locked()

    def _holding_locked(self) -> bool:
        if not self._hold or self._arrived is None:
            return False
        return self._clock() - self._arrived <= self.timeout_s

    @property
    def expired(self) -> bool:
        """A hold was the last word, but it is older than the timeout: the learner went quiet."""
        with self._cond:
            return self._hold and self._arrived is not None and not self._holding_locked()

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the next pace message; then :meth:`holding`."""
        with self._cond:
            if self._holding_locked():
                self._cond.wait(timeout_s)
            return self._holding_locked()


class PaceFollower:
    """The learner's pace messages into a :class:`PaceGate`; a malformed one is refused, counted and
    logged, and the gate keeps its last word. Also tells the loop when a hold starts, ends or lapses, for
    one log line each."""

    POLL_S = 0.05  # while held: the longest wait for the next pace message between two loop turns

    def __init__(
        self, timeout_s: float, rejects: RejectCounter, who: str, log: logging.Logger | None = None
    ) -> None:
        self.gate = PaceGate(timeout_s)
        self.rejects = rejects
        self.who = who
        self.log = log or logging.getLogger("ncpdoom.actor")
        self.held = False  # the loop's state at its last turn
        self.holds = 0

    def offer(self, payload: bytes) -> None:
        """One pace message's bytes (from a Zenoh thread: decode and hand over only)."""
        try:
            msg = codec.decode_pace(payload)
        except codec.WireError as exc:
            self.rejects.reject("pace", exc)
            return
        self.gate.offer(msg.hold)

    def hold(self) -> bool:
        """True while told to hold (the caller then skips stepping); waits up to POLL_S for news first."""
        held = self.gate.wait(self.POLL_S) if self.gate.holding() else False
        if held and not self.held:
            self.holds += 1
            self.log.debug("%s: the learner is behind its replay ratio: holding", self.who)
        elif self.held and not held and self.gate.expired:
            self.log.warning(
                "%s: told to hold, then no pace message for %.1f s: running free",
                self.who,
                self.gate.timeout_s,
            )
        self.held = held
        return held
