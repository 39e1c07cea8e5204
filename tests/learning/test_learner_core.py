"""The learner's transport-free core (common/learning/learner.py): ingest into replay, the pace and stats
it publishes and when, and the bounded hand-off from the receiving thread. No Zenoh: the service
(services/learner/service.py) only wires these to keys."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import pytest
from helpers import random_sequences

from common.config import load_config
from common.learning.learner import IngestQueue, LearnerCore
from common.wire import codec


def tiny(**learn: Any) -> Any:
    over = {
        "model.name": "gru",
        "replay.seq_len": 4,
        "replay.burn_in": 1,
        "replay.capacity": 200,
        "replay.min_size": 1,
        "learn.batch_size": 2,
        "learn.replay_ratio": 2.0,
        "learn.pace_error_buffer": 20.0,
        "learn.pace_period_s": 0.5,
        "learn.device": "cpu",
        **{f"learn.{k}": v for k, v in learn.items()},
    }
    return load_config(overrides=over, environ={})


def test_the_ingest_queue_is_bounded_drops_the_oldest_and_signals_the_loop() -> None:
    q = IngestQueue(3)
    assert not q.ready.is_set() and q.drain() == []

    def receive() -> None:  # what the zenoh callback thread does
        for i in range(5):
            q.put(bytes([i]))

    t = threading.Thread(target=receive)
    t.start()
    assert q.ready.wait(5.0)
    t.join()
    assert q.drain() == [b"\x02", b"\x03", b"\x04"] and q.dropped == 2 and not q.ready.is_set()


def test_the_core_ingests_trains_and_says_when_to_publish_pace_and_stats(tmp_path: Path) -> None:
    cfg = tiny()
    core = LearnerCore(cfg, tmp_path)
    s = core.state_size
    assert core.latest_weights() is None
    payload = core.encode_weights()
    assert core.latest_weights() == payload and codec.decode_weights(payload, model_name="gru").version == 1
    pace = core.pace_due(0.0)
    assert pace is not None and not pace.hold  # the first is always due
    assert (
        core.ingest([codec.encode_experience("a0", random_sequences(4, cfg, s, seed=1))]) == 4
    )  # 12 env steps
    assert core.pace_due(0.1) is None  # learning now, within the buffer: no change, within the period
    good = codec.encode_experience(
        "a0", random_sequences(10, cfg, s)
    )  # 42 env steps: beyond the buffer of 20
    assert core.ingest([good, b"junk", good]) == 10  # the junk and the repeat refused, counted
    assert core.rejects.total == 2 and core.env_steps == 42
    pace = core.pace_due(0.2)
    assert pace is not None and pace.hold  # a change: due at once
    assert core.pace_due(0.3) is None
    assert (again := core.pace_due(0.8)) is not None and again.hold  # the period passed
    assert core.stats_due(1.0) is None  # starts the clock
    while core.should_train():
        core.train_once()
    assert core.learner.updates > 0
    assert core.stats_due(1.5) is None
    stats = core.stats_due(3.0, dropped=7)
    assert stats is not None and stats.dropped_messages == 7 and stats.env_steps == 42
    assert stats.updates_per_s == pytest.approx(core.learner.updates / 2.0)
    assert stats.samples_per_s == pytest.approx(core.trained_steps / 2.0)
    assert stats.rejected_messages == 2 and stats.replay_size == 14
    assert core.stats_due(3.5) is None
    assert core.checkpoint() is not None
    again_core = LearnerCore(cfg, tmp_path)  # resumes: counters and versions continue
    assert again_core.env_steps == 42 and again_core.policy_version == 1
    assert again_core.learner.updates == core.learner.updates
