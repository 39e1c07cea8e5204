"""The one "accept only newer weights" check (common/weights_gate.py) and the models behind it."""

from __future__ import annotations

import threading

import pytest

from common.config import load_config
from common.inference import InferenceCore
from common.weights_gate import WeightsGate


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
