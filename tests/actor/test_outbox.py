"""The actor's hold/flush state machine (services/actor/service.py), without Zenoh: when experience goes out,
when it is held back, what a full buffer drops and what the log says about it."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from common.sequences import Sequence
from services.actor.service import FLUSH_SEQUENCES, Outbox

LOG = logging.getLogger("test.outbox")


def seqs(first: int, n: int) -> list[Sequence]:
    """``n`` tiny sequences whose policy_version numbers them (``first`` .. ``first + n - 1``)."""
    return [
        Sequence(
            obs=np.zeros((3, 4, 4), np.uint8),
            actions=np.zeros(2, np.uint8),
            rewards=np.zeros(2, np.float32),
            terminated=np.zeros(2, bool),
            truncated=np.zeros(2, bool),
            mask=np.ones(2, bool),
            state=np.zeros(1, np.float32),
            first=False,
            policy_version=first + i,
        )
        for i in range(n)
    ]


def sent(box: Outbox, n: int = FLUSH_SEQUENCES) -> list[list[int]]:
    return [[s.policy_version for s in batch] for batch in box.batches(n)]


def test_with_a_learner_it_sends_a_full_batch_at_once_and_a_partial_one_after_the_interval() -> None:
    box = Outbox(capacity=100, send_sequences=4, send_interval_s=0.5, now=0.0, log=LOG)
    assert not box.step(ready=True, present=True, now=0.1)  # nothing buffered
    box.add(seqs(0, 3))
    assert not box.step(ready=True, present=True, now=0.2)  # 3 < 4 and within the interval
    box.add(seqs(3, 1))
    assert box.step(ready=True, present=True, now=0.3)  # 4: a full batch
    assert sent(box) == [[0, 1, 2, 3]] and len(box) == 0
    box.add(seqs(4, 1))
    assert not box.step(ready=True, present=True, now=0.7)  # 0.4 s since the last send
    assert box.step(ready=True, present=True, now=0.8)  # the interval passed: the one goes
    assert sent(box) == [[4]] and not box.holding and box.dropped == 0


def test_without_a_learner_it_holds_a_bounded_backlog_then_flushes_it_all_in_batches(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger=LOG.name)
    box = Outbox(capacity=10, send_sequences=2, send_interval_s=0.0, now=0.0, who="a7", log=LOG)
    for turn in range(7):  # 21 sequences while no learner lives: 11 of them dropped, oldest first
        box.add(seqs(3 * turn, 3))
        assert not box.step(ready=False, present=False, now=float(turn))
    assert box.holding and len(box) == 10 and box.dropped == 11
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings.count("a7: no learner alive: holding experience back (at most 10 sequences)") == 1
    full = [w for w in warnings if "buffer full" in w]
    assert full == [  # one line per doubling of the count, not one per drop
        "a7: buffer full: 2 oldest sequences dropped so far",
        "a7: buffer full: 5 oldest sequences dropped so far",
        "a7: buffer full: 11 oldest sequences dropped so far",
    ]
    assert not box.step(ready=False, present=True, now=8.0)  # a learner starting: present, not ready
    assert box.holding
    assert box.step(ready=True, present=True, now=9.0)
    assert not box.holding
    assert "a7: a learner is back: sending 10 held sequences (11 dropped so far)" in caplog.messages
    assert sent(box, 4) == [[11, 12, 13, 14], [15, 16, 17, 18], [19, 20]]  # the newest kept, in order


def test_a_learner_that_is_only_starting_is_waited_for_without_announcing_a_hold(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger=LOG.name)
    box = Outbox(capacity=10, send_sequences=1, send_interval_s=0.0, now=0.0, log=LOG)
    box.add(seqs(0, 2))
    assert not box.step(ready=False, present=True, now=1.0)  # its subscriber may not be reachable yet
    assert not box.holding and not caplog.records and len(box) == 2
    assert box.step(ready=True, present=True, now=1.5)
    assert sent(box) == [[0, 1]]


def test_at_stop_without_a_learner_the_held_sequences_are_reported_lost(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger=LOG.name)
    box = Outbox(capacity=10, send_sequences=5, send_interval_s=1.0, now=0.0, who="a1", log=LOG)
    box.lost()
    assert not caplog.records  # nothing held: nothing to say
    box.add(seqs(0, 3))
    box.lost()
    assert caplog.messages == ["a1: no learner alive: 3 held sequences lost"]
