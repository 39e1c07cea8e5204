"""The actor's view of the learner's liveliness (LearnerWatch), over two real peer sessions."""

from __future__ import annotations

import time

from processes import wait_for

from common.config import NetConfig
from common.wire import keys
from services import bus
from services.actor.service import LearnerWatch

RUN = "watchtest"


def test_a_present_learner_is_ready_once_settled_and_wait_ready_waits_for_it() -> None:
    endpoint = bus.free_tcp_endpoint()
    with (
        bus.open_session(NetConfig(run=RUN, listen=[endpoint]), mode="peer") as learner_side,
        bus.open_session(NetConfig(run=RUN, connect=[endpoint]), mode="peer") as actor_side,
    ):
        watch = LearnerWatch(actor_side, RUN, settle_s=0.5)
        try:
            t = time.monotonic()
            assert not watch.wait_ready(1.0), "ready with no learner at all"
            assert time.monotonic() - t < 0.5, "waited for a learner that is not there"
            token = learner_side.liveliness().declare_token(keys.alive(RUN, keys.ROLE_LEARNER, "l0"))
            wait_for(lambda: watch.present, "the learner's token seen", 10)
            assert not watch.ready, "settled at once"
            assert watch.wait_ready(2.0)
            token.undeclare()
            wait_for(lambda: not watch.present, "the learner's token gone", 10)
            assert not watch.ready
        finally:
            watch.close()
