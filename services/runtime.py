"""What every service shell needs around its transport-free core: its Zenoh session, its presence
(liveliness token and heartbeats), the weights feed, the learner's pace and shutdown on SIGTERM/SIGINT.

Services meet only over Zenoh: what two of them share lives here, in :mod:`services.bus` or in
``common/``, never in another service's package (``tests/test_layers.py`` checks it).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from types import TracebackType
from typing import TypeVar

import zenoh

from common.agent.weights_gate import WeightsInbox, WeightsTarget
from common.config import Config
from common.learning.pacing import PaceFollower
from common.wire import admission, keys
from common.wire.inbox import ByteQueue
from common.wire.limits import session_max_message_bytes
from services.bus import Presence, ask, open_session
from services.procs import stop_event

log = logging.getLogger("ncpdoom.runtime")

T = TypeVar("T")
ITEM_OVERHEAD = 256  # bytes a queued item costs beyond its payload (the Python objects around it)


def raw_payload(sample: zenoh.Sample, payload: bytes) -> bytes:
    """The item :func:`queue_samples` queues where the payload alone matters."""
    return payload


def queue_samples(
    queue: ByteQueue[T], kind: str, item: Callable[[zenoh.Sample, bytes], T]
) -> Callable[[zenoh.Sample], None]:
    """A subscriber callback into ``queue``: a payload over ``kind``'s limit is dropped unread, anything
    else copied, made an ``item`` and queued (or dropped when the queue is full); every drop counted,
    nothing raised into zenoh's thread."""

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            if queue.oversize(kind, len(sample.payload)):
                return
            payload = sample.payload.to_bytes()
            queue.offer(item(sample, payload), len(payload) + ITEM_OVERHEAD, kind, check=False)
        except Exception:
            queue.drop_count("unreadable")

    return on_sample


def fetch_latest_weights(
    session: zenoh.Session,
    run: str,
    inbox: WeightsInbox,
    timeout_s: float,
    stop: threading.Event | None = None,
) -> bool:
    """Ask the learner's queryable for the current weights; False if nobody answered in time (or
    ``stop`` was set first: the wait ends at once)."""
    got = False
    # Every queryable, every reply: a fake one (on a router without access rules) can neither shadow
    # the learner's nor win a consolidation; what it sends is refused and counted, the gate keeps the newest.
    replies = ask(
        session.get,
        keys.weights(run),
        timeout_s,
        stop,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    for reply in replies:
        if reply.ok is not None:
            got = inbox.offer(reply.ok.payload.to_bytes()) or got
    return got


class WeightsFeed:
    """The learner's weights into a model: the newest only (a one-slot ring), the latest queried at start
    so a late joiner acts with them at once."""

    def __init__(
        self, session: zenoh.Session, run: str, inbox: WeightsInbox, stop: threading.Event | None = None
    ) -> None:
        self.session = session
        self.run = run
        self.inbox = inbox
        self.stop = stop
        self._sub = session.declare_subscriber(keys.weights(run), zenoh.handlers.RingChannel(1))

    def fetch_latest(self, timeout_s: float) -> bool:
        """Query the learner for its current weights; False if nobody answered in time or on a stop."""
        return fetch_latest_weights(self.session, self.run, self.inbox, timeout_s, self.stop)

    def poll(self) -> bool:
        """Apply the newest weights message that arrived since the last call, if any; True if applied."""
        sample = self._sub.try_recv()
        return sample is not None and self.inbox.offer(sample.payload.to_bytes())

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()


class Runtime:
    """One shell's Zenoh surroundings. Create it early (it installs the stop handlers, so a SIGTERM
    while the core starts up stops the loop rather than the process), then ``with runtime:`` opens the
    session; :meth:`announce` declares the presence when the shell is ready to be seen."""

    def __init__(self, cfg: Config, role: str, id: str) -> None:
        self.cfg = cfg
        self.run = cfg.net.run
        self.role, self.id = role, id
        self.stop: threading.Event = stop_event()
        self._session: zenoh.Session | None = None
        self._presence: Presence | None = None
        self._feeds: list[WeightsFeed] = []
        self._subscribers: list[zenoh.Subscriber[None]] = []
        self._if_never_open: list[Callable[[], object]] = []

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the runtime's session is open only inside `with runtime:`")
        return self._session

    def close_if_never_open(self, close: Callable[[], object]) -> None:
        """Call ``close`` (a game's, say) if the session never opens: the wait for the router ended by
        a stop, a timeout or a refused login, so the ``with`` body that would close it never runs."""
        self._if_never_open.append(close)

    def __enter__(self) -> Runtime:
        # a stop while it waits for the router: bus.Stopped, which the bootstrap makes one line and exit 0
        try:
            self._session = open_session(
                self.cfg.net, max_message_bytes=session_max_message_bytes(self.cfg), stop=self.stop
            )
        except BaseException:
            for close in self._if_never_open:
                try:
                    close()
                except Exception:
                    log.exception("closing after the session failed to open")
            raise
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        for feed in self._feeds:
            feed.close()
        for sub in self._subscribers:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        if self._presence is not None:
            self._presence.close()
        if self._session is not None:
            with contextlib.suppress(zenoh.ZError):
                self._session.close()
            self._session = None

    def announce(self) -> Presence:
        """Declare this process's liveliness token and heartbeat publisher (closed on exit)."""
        self._presence = Presence(self.session, self.run, self.role, self.id, self.cfg.net.heartbeat_period_s)
        return self._presence

    def weights_feed(self, target: WeightsTarget, rejects: admission.RejectCounter) -> WeightsFeed:
        """Subscribe ``target`` to the run's weights (closed on exit)."""
        cfg = self.cfg
        feed = WeightsFeed(
            self.session, self.run, WeightsInbox(target, cfg.model.name, rejects, cfg.env.scenario), self.stop
        )
        self._feeds.append(feed)
        return feed

    def follow_pace(self, rejects: admission.RejectCounter, who: str) -> PaceFollower:
        """Follow the learner's replay-ratio pace (``ai/pace``; unsubscribed on exit)."""
        pace = PaceFollower(self.cfg.actor.pace_timeout_s, rejects, who)

        def on_pace(sample: zenoh.Sample) -> None:
            pace.offer(sample.payload.to_bytes())

        self._subscribers.append(self.session.declare_subscriber(keys.pace(self.run), on_pace))
        return pace
