"""The one "accept only newer weights" check (common/agent/weights_gate.py) and the models behind it."""

from __future__ import annotations

import threading

import pytest

from common.agent.inference import InferenceCore
from common.agent.weights_gate import WeightsGate
from common.config import load_config


def test_the_gate_accepts_only_newer_versions_and_peeking_does_not_move_it() -> None:
    gate = WeightsGate()
    assert gate.last == -1 and gate.newer(0) and gate.last == -1
    assert [gate.accept(v) for v in (0, 0, 3, 2, 3, 4)] == [True, False, True, False, False, True]
    assert gate.last == 4 and not gate.newer(4) and gate.newer(5)


def test_racing_threads_get_each_version_accepted_at_most_once() -> None:
    gate = WeightsGate()
    accepted: list[int] = []
    lock = threading.Lock()

    def offer(versions: range) -> None:
        for v in versions:
            if gate.accept(v):
                with lock:
                    accepted.append(v)

    threads = [threading.Thread(target=offer, args=(range(0, 2000, 1 + i % 3),)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(accepted) == len(set(accepted)) and gate.last == 1999 and max(accepted) == 1999


def test_a_model_behind_the_gate_loads_only_newer_weights_and_a_failed_load_leaves_the_gate() -> None:
    cfg = load_config(overrides={"model.name": "gru"}, environ={})
    core = InferenceCore(cfg)
    weights = {k: v.clone() for k, v in core.model.state_dict().items()}
    assert core.load_weights(weights, 3) and core.policy_version == 3 == core.weights_gate.last
    assert not core.load_weights(weights, 3) and not core.load_weights(weights, 2)
    with pytest.raises(RuntimeError):
        core.load_weights({"not.a.tensor.of.this.model": next(iter(weights.values()))}, 9)
    assert core.weights_gate.last == 3 and core.policy_version == 3  # v9 never ran
    assert core.load_weights(weights, 4) and core.policy_version == 4


class Clock:
    """A clock the test moves by hand (the gate's allowance grows with time)."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


EPOCH, OTHER = "a" * 32, "b" * 32


def test_another_epoch_is_followed_at_once_whatever_its_versions() -> None:
    gate = WeightsGate()
    assert gate.accept(40, EPOCH) and gate.epoch == EPOCH
    assert not gate.newer(3, EPOCH) and gate.newer(3, OTHER)  # a restarted learner starts low
    assert gate.accept(3, OTHER) and (gate.epoch, gate.last) == (OTHER, 3)
    assert not gate.accept(3, OTHER) and gate.accept(4, OTHER)
    assert gate.accept(2, EPOCH)  # back to the first learner's epoch: at once as well


def test_a_far_future_version_in_the_followed_epoch_is_refused_and_the_real_ones_go_on() -> None:
    clock = Clock()
    gate = WeightsGate(max_rate=10.0, max_jump=20, clock=clock)
    assert gate.accept(5, EPOCH)
    assert gate.offer(10**12, EPOCH) == (False, "too far") and gate.last == 5
    assert gate.offer(26, EPOCH).reason == "too far"  # 21 ahead, 20 allowed at once
    assert gate.offer(25, EPOCH) == (True, "newer")
    clock.now += 3.0  # three seconds later: 20 + 30 versions ahead are possible
    assert gate.allowance() == 50 and gate.accept(55, EPOCH)
    assert not gate.accept(106, EPOCH) and gate.accept(6, OTHER)  # a new epoch has no such bound


def test_a_version_never_continued_is_left_after_a_run_of_rising_versions_below_it() -> None:
    gate = WeightsGate(max_jump=1000)
    assert gate.accept(10, EPOCH) and gate.accept(900, EPOCH)  # within the bound: a forger's, say
    assert gate.offer(11, EPOCH) == (False, "old")
    assert gate.offer(9, EPOCH) == (False, "old")  # not rising: the run starts again
    assert gate.offer(12, EPOCH) == (False, "old") and gate.offer(900, EPOCH).reason == "repeat"
    verdict = gate.offer(13, EPOCH)  # 9, 12, 13: rising, RESUME_AFTER of them in a row
    assert verdict == (True, "resumed") and gate.accept(13, EPOCH) and gate.last == 13
    assert gate.accept(14, EPOCH) and not gate.newer(13, EPOCH)


def test_one_late_old_copy_moves_nothing() -> None:
    gate = WeightsGate()
    assert gate.accept(7, EPOCH)
    assert gate.offer(6, EPOCH) == (False, "old") and gate.offer(8, EPOCH) == (True, "newer")
    assert gate.accept(8, EPOCH) and gate.offer(7, EPOCH).reason == "old" and gate.last == 8


def test_the_inbox_counts_a_version_too_far_ahead_and_never_loads_it() -> None:
    from common.agent.models import state_dict_to_numpy
    from common.agent.weights_gate import WeightsInbox
    from common.wire import admission, codec

    cfg = load_config(overrides={"model.name": "gru"}, environ={})
    core = InferenceCore(cfg)
    rejects = admission.RejectCounter()
    inbox = WeightsInbox(core, "gru", rejects)
    tensors = state_dict_to_numpy(core.model.state_dict())
    assert inbox.offer(codec.encode_weights(4, "gru", tensors, epoch=EPOCH))
    assert not inbox.offer(codec.encode_weights(2**62, "gru", tensors, epoch=EPOCH))
    assert rejects.counts() == {"weights version": 1} and core.policy_version == 4
    assert inbox.offer(codec.encode_weights(5, "gru", tensors, epoch=EPOCH)) and core.policy_version == 5
    assert inbox.offer(codec.encode_weights(1, "gru", tensors, epoch=OTHER)) and core.policy_version == 1
    assert rejects.total == 1
