"""SequenceReplay storage, circularity, sampling frequencies and importance weights; the sum tree."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.config import ReplayConfig
from common.learning.replay import SequenceReplay, SumTree, seq_priority
from common.sequences import Sequence

T, F, S = 4, 6, 3


def make_seq(i: int) -> Sequence:
    """Sequence number i: its frames, reward, state and version all carry i."""
    return Sequence(
        obs=np.full((T + 1, F, F), i % 256, np.uint8),
        actions=np.full(T, i % 3, np.uint8),
        rewards=np.full(T, float(i), np.float32),
        terminated=np.zeros(T, bool),
        truncated=np.zeros(T, bool),
        mask=np.ones(T, bool),
        state=np.full(S, float(i), np.float32),
        first=i % 2 == 0,
        policy_version=i,
    )


def replay(capacity: int = 4, **kw: object) -> SequenceReplay:
    return SequenceReplay(capacity, T, F, S, seed=0, **kw)  # type: ignore[arg-type]


def test_memory_reported_up_front_matches_the_arrays() -> None:
    r = replay(capacity=10)
    assert r.nbytes == SequenceReplay.memory_bytes(10, T, F, S)
    assert r.obs.nbytes == 10 * (T + 1) * F * F
    with pytest.raises(MemoryError, match=r"lower replay.capacity"):
        SequenceReplay(1000, 16, 85, 23, max_bytes=10**6)
    # The config's estimate: ~capacity * (T+1) * 7.2 KB.
    assert SequenceReplay.memory_bytes(4000, 16, 85, 23) == pytest.approx(4000 * 17 * 7225, rel=0.01)


def test_circular_overwrite_keeps_the_newest_capacity_sequences() -> None:
    r = replay(capacity=3)
    slots = [r.add(make_seq(i)) for i in range(5)]
    assert slots == [0, 1, 2, 0, 1]
    assert len(r) == 3 and r.added == 5 and r.pos == 2
    assert r.rewards[:, 0].tolist() == [3.0, 4.0, 2.0]
    assert r.policy_version.tolist() == [3, 4, 2]
    assert r.obs[:, 0, 0, 0].tolist() == [3, 4, 2]
    assert r.first.tolist() == [False, True, True]


def test_uniform_sample_returns_stored_sequences_with_unit_weights() -> None:
    r = replay(capacity=8, prioritized=False)
    for i in range(5):
        r.add(make_seq(i))
    b = r.sample(64)
    assert b.obs.shape == (64, T + 1, F, F) and b.obs.dtype == torch.uint8
    assert b.actions.dtype == torch.int64 and b.state.shape == (64, S)
    assert b.weights.tolist() == [1.0] * 64
    idx = b.indices.numpy()
    assert idx.min() >= 0 and idx.max() < 5 and len(set(idx.tolist())) == 5
    np.testing.assert_array_equal(b.rewards[:, 0].numpy(), idx.astype(np.float32))
    np.testing.assert_array_equal(b.state[:, 0].numpy(), idx.astype(np.float32))
    np.testing.assert_array_equal(b.actions[:, 0].numpy(), idx % 3)
    np.testing.assert_array_equal(b.first.numpy(), idx % 2 == 0)
    r.update_priorities(idx, np.ones(64))  # a no-op when uniform


def test_samples_are_reproducible_from_the_seed() -> None:
    a, b = replay(capacity=8), replay(capacity=8)
    for i in range(8):
        a.add(make_seq(i))
        b.add(make_seq(i))
    assert a.sample(16).indices.tolist() == b.sample(16).indices.tolist()


def test_empty_and_bad_input() -> None:
    r = replay()
    with pytest.raises(ValueError, match="empty"):
        r.sample(2)
    bad = make_seq(0)
    bad.state = np.zeros(S + 1, np.float32)
    with pytest.raises(ValueError, match="state: expected shape"):
        r.add(bad)
    r.add(make_seq(0))
    with pytest.raises(IndexError):
        r.update_priorities([3], [1.0])
    with pytest.raises(ValueError, match="finite"):
        r.update_priorities([0], [float("nan")])


@pytest.mark.parametrize("alpha", [1.0, 0.5])
def test_prioritised_frequencies_follow_priority_to_the_alpha(alpha: float) -> None:
    r = replay(capacity=4, priority_exponent=alpha)
    for i in range(4):
        r.add(make_seq(i))
    p = np.array([1.0, 2.0, 3.0, 4.0])
    r.update_priorities(np.arange(4), p)
    counts = np.zeros(4)
    for _ in range(200):
        counts += np.bincount(r.sample(100).indices.numpy(), minlength=4)
    expected = p**alpha / (p**alpha).sum()  # alpha=1: 0.1, 0.2, 0.3, 0.4
    np.testing.assert_allclose(counts / counts.sum(), expected, atol=0.01)


@pytest.mark.parametrize("beta", [1.0, 0.5])
def test_importance_weights_normalised_by_the_batch_max(beta: float) -> None:
    r = replay(capacity=4, priority_exponent=1.0, importance_exponent=beta)
    for i in range(4):
        r.add(make_seq(i))
    r.update_priorities(np.arange(4), [1.0, 2.0, 3.0, 4.0])
    b = r.sample(40)  # stratified: every slot appears
    # w_i = (N P_i)^-beta / max_j w_j = (p_min / p_i)^beta once the lowest priority is in the batch.
    expected = (1.0 / np.array([1.0, 2.0, 3.0, 4.0])) ** beta
    np.testing.assert_allclose(b.weights.numpy(), expected[b.indices.numpy()], rtol=1e-6)
    assert b.weights.max() == 1.0


def test_new_sequences_get_the_largest_stored_priority() -> None:
    r = replay(capacity=4)
    assert r.add(make_seq(0)) == 0
    assert r.priorities().tolist() == [1.0]  # nothing stored yet: 1
    for i in range(1, 4):
        r.add(make_seq(i))
    r.update_priorities(torch.arange(4), torch.tensor([0.5, 0.1, 0.3, 0.2]))
    r.add(make_seq(4))  # overwrites slot 0 (priority 0.5), and takes the max stored: 0.5
    assert r.priorities().tolist() == pytest.approx([0.5, 0.1, 0.3, 0.2])
    r.update_priorities([0], [0.05])
    r.add(make_seq(5), priority=2.0)  # explicit priority for slot 1
    assert r.priorities().tolist() == pytest.approx([0.05, 2.0, 0.3, 0.2])


def test_zero_priority_stays_drawable() -> None:
    r = replay(capacity=2, priority_exponent=1.0)
    r.add(make_seq(0))
    r.add(make_seq(1))
    r.update_priorities([0, 1], [0.0, 1.0])
    idx = np.concatenate([r.sample(50).indices.numpy() for _ in range(20)])
    assert set(idx.tolist()) <= {0, 1}
    assert (idx == 1).mean() > 0.99


def test_sample_only_draws_filled_slots() -> None:
    r = replay(capacity=16)  # 16 slots, 3 filled: the empty ones have zero mass
    for i in range(3):
        r.add(make_seq(i))
    idx = np.concatenate([r.sample(32).indices.numpy() for _ in range(20)])
    assert set(idx.tolist()) == {0, 1, 2}


def test_from_config() -> None:
    cfg = ReplayConfig(capacity=7, seq_len=T, burn_in=1, prioritized=False)
    r = SequenceReplay.from_config(cfg, frame_size=F, state_size=S)
    assert (r.capacity, r.seq_len, r.prioritized, r.tree) == (7, T, False, None)


@pytest.mark.parametrize("capacity", [1, 2, 5, 8, 13])
def test_sum_tree_matches_a_cumulative_sum(capacity: int) -> None:
    rng = np.random.default_rng(capacity)
    tree = SumTree(capacity)
    values = rng.random(capacity) * (rng.random(capacity) > 0.3)
    values[rng.integers(capacity)] = 0.5  # at least one positive leaf
    tree.set(np.arange(capacity), values)
    assert tree.total == pytest.approx(values.sum())
    u = rng.random(1000) * values.sum()
    expected = np.searchsorted(np.cumsum(values), u, side="right")
    np.testing.assert_array_equal(tree.find(u), expected)
    # The right edge never lands on an empty leaf.
    last = tree.find(np.array([np.nextafter(values.sum(), 0)]))[0]
    assert values[last] > 0
    tree.set(np.array([0, 0]), np.array([7.0, 3.0]))  # the last write wins
    assert tree.get(np.array([0]))[0] == 3.0
    assert tree.total == pytest.approx(values[1:].sum() + 3.0)


def test_seq_priority_by_hand() -> None:
    td = np.array([[1.0, 3.0, 9.0], [2.0, 2.0, 2.0], [5.0, 5.0, 5.0]])
    mask = np.array([[True, True, False], [True, True, True], [False, False, False]])
    # row 0: 0.9 * 3 + 0.1 * 2 = 2.9 (the masked 9 ignored); row 1: 2; row 2: nothing valid: 0
    np.testing.assert_allclose(seq_priority(td, mask, eta=0.9), [2.9, 2.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(seq_priority(torch.tensor(-td), torch.tensor(mask), 0.0), [2.0, 2.0, 0.0])
