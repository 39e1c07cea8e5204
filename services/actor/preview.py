"""The actor's dashboard preview: now and then, one frame, the action taken on it and its Q-values.

Off by default (``actor.preview_hz = 0``): then nothing is declared and :meth:`PreviewPublisher.offer`
returns at its first line, so it costs nothing. When on, it sends at most ``preview_hz`` messages a
second on ``ncpdoom/<run>/state/<actor>/preview`` (msgpack, ``encode_preview`` in common/wire/codec.py)
with congestion control DROP: a preview is never worth waiting for.

Call :meth:`~PreviewPublisher.offer` once per loop, *before* ``actor.step()``: it sends the frame it
captured on the previous call together with the action and Q-values ``step()`` then chose on it
(``VectorActor.last_actions`` / ``last_q``), and, when one is due, captures the current frame. It
prefers an environment playing an evaluation (greedy) episode.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
import zenoh

from common.wire import admission, codec, keys
from common.wire.schema import Mode
from services.bus import MSGPACK

log = logging.getLogger("ncpdoom.actor.preview")


class PreviewSource(Protocol):
    """What the publisher reads of an actor (common.agent.acting.VectorActor has it all)."""

    actor_id: str
    obs: np.ndarray  # [n, H, W] uint8: the frames the next actions will be chosen on
    modes: list[Mode]  # "train"/"eval" per environment
    policy_version: int
    last_q: np.ndarray | None  # [n, actions] of the last step
    last_actions: np.ndarray | None  # [n]


class PreviewPublisher:
    """At most ``hz`` previews a second on ``state/<actor>/preview``; ``hz == 0``: nothing at all."""

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        actor_id: str,
        hz: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.enabled = hz > 0
        self.period_s = 1.0 / hz if self.enabled else float("inf")
        self.sent = 0
        self._clock = clock
        self._next = 0.0
        self._captured: tuple[int, str, np.ndarray] | None = None
        self._errors = admission.RejectCounter(log, 30.0, what="{} failed")
        self._pub: zenoh.Publisher | None = None
        if self.enabled:
            self._pub = session.declare_publisher(
                keys.preview(run, actor_id), encoding=MSGPACK, congestion_control=zenoh.CongestionControl.DROP
            )

    def offer(self, actor: PreviewSource) -> None:
        """Once per loop, before ``actor.step()``: send the last capture, capture anew when due."""
        if not self.enabled:
            return
        if self._captured is not None:
            self._send(actor, *self._captured)
            self._captured = None
        now = self._clock()
        if now >= self._next:
            self._next = max(self._next + self.period_s, now)
            i = actor.modes.index("eval") if "eval" in actor.modes else 0
            self._captured = (i, actor.modes[i], actor.obs[i].copy())

    def _send(self, actor: PreviewSource, i: int, mode: str, frame: np.ndarray) -> None:
        if actor.last_q is None or actor.last_actions is None or self._pub is None:
            return
        try:
            msg = codec.Preview(
                actor=actor.actor_id,
                frame=frame,
                action=int(actor.last_actions[i]),
                q=tuple(float(v) for v in actor.last_q[i]),
                mode=mode,  # type: ignore[arg-type]
                env=i,
                policy_version=int(actor.policy_version),
            )
            self._pub.put(codec.encode_preview(msg))
            self.sent += 1
        except (ValueError, zenoh.ZError) as exc:  # never let the dashboard stop an actor
            self._errors.reject("preview", exc)

    def close(self) -> None:
        if self._pub is not None:
            with contextlib.suppress(zenoh.ZError):  # the session may be closed already
                self._pub.undeclare()
            self._pub = None
