"""SequenceBuilder windows (overlap, stored state, padding, first flag) and Sequence.validate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import blank_sequence

from common.agent.acting import SequenceBuilder
from common.learning.replay import stack_sequences
from common.sequences import Sequence

F = 4  # frame side: the builder does not care, small keeps the tests fast
S = 2  # state size


def frame(i: int) -> np.ndarray:
    """Observation i of an episode: every pixel holds i, so a window's frames name their steps."""
    return np.full((F, F), i, dtype=np.uint8)


def state(i: int) -> np.ndarray:
    """The state before observation i."""
    return np.array([i, -i], dtype=np.float32)


def play(
    builder: SequenceBuilder, length: int, end: str = "terminated", versions: list[int] | None = None
) -> list[Sequence]:
    """Run one episode of ``length`` steps (action i % 3, reward i) ending by ``end`` at the last step."""
    builder.reset(frame(0), state(0))
    out: list[Sequence] = []
    for i in range(length):
        last = i == length - 1
        out += builder.step(
            action=i % 3,
            reward=float(i),
            terminated=last and end in ("terminated", "both"),
            truncated=last and end in ("truncated", "both"),
            next_obs=frame(i + 1),
            next_state=state(i + 1),
            policy_version=versions[i] if versions else 0,
        )
    return out


def steps_of(seq: Sequence) -> np.ndarray:
    """Episode step index of each of the sequence's steps (from the frame contents)."""
    return seq.obs[:-1, 0, 0].astype(int)


def test_windows_overlap_by_burn_in_and_store_state_before_first_obs() -> None:
    b = SequenceBuilder(seq_len=5, burn_in=2)
    seqs = play(b, 11)  # steps 0..10, terminated at 10: windows [0,5), [3,8), [6,11)
    assert [steps_of(s).tolist() for s in seqs] == [[0, 1, 2, 3, 4], [3, 4, 5, 6, 7], [6, 7, 8, 9, 10]]
    assert [s.first for s in seqs] == [True, False, False]
    for s, start in zip(seqs, (0, 3, 6), strict=True):
        np.testing.assert_array_equal(s.state, state(start))
        np.testing.assert_array_equal(s.obs[:, 0, 0], np.arange(start, start + 6))
        np.testing.assert_array_equal(s.rewards, np.arange(start, start + 5, dtype=np.float32))
        np.testing.assert_array_equal(s.actions, np.arange(start, start + 5) % 3)
        assert s.mask.all()
        s.validate(5, F, S)
    assert not seqs[0].terminated.any() and not seqs[1].terminated.any()
    assert seqs[2].terminated.tolist() == [False] * 4 + [True]
    assert not any(s.truncated.any() for s in seqs)


def test_final_partial_window_is_padded_with_the_last_frame() -> None:
    b = SequenceBuilder(seq_len=5, burn_in=2)
    seqs = play(b, 9, end="truncated")  # windows [0,5), [3,8), then [6,9) padded
    assert len(seqs) == 3
    last = seqs[2]
    assert last.mask.tolist() == [True, True, True, False, False]
    assert last.obs[:, 0, 0].tolist() == [6, 7, 8, 9, 9, 9]
    assert last.actions.tolist() == [0, 1, 2, 0, 0]
    assert last.rewards.tolist() == [6, 7, 8, 0, 0]
    assert last.truncated.tolist() == [False, False, True, False, False]
    assert not last.terminated.any() and not last.first
    np.testing.assert_array_equal(last.state, state(6))
    last.validate(5, F, S)


def test_episode_ending_on_a_window_boundary_emits_no_empty_window() -> None:
    b = SequenceBuilder(seq_len=5, burn_in=2)
    seqs = play(b, 8)  # [0,5), then [3,8) completes exactly at the terminal step
    assert [steps_of(s).tolist() for s in seqs] == [[0, 1, 2, 3, 4], [3, 4, 5, 6, 7]]
    assert seqs[1].mask.all() and seqs[1].terminated[-1]
    assert not b.active


def test_short_episode_is_one_padded_first_sequence() -> None:
    b = SequenceBuilder(seq_len=5, burn_in=2)
    (seq,) = play(b, 3, end="terminated")
    assert seq.first
    assert seq.mask.tolist() == [True, True, True, False, False]
    assert seq.terminated.tolist() == [False, False, True, False, False]
    assert seq.obs[:, 0, 0].tolist() == [0, 1, 2, 3, 3, 3]
    np.testing.assert_array_equal(seq.state, state(0))
    assert seq.num_steps == 3
    seq.validate(5, F, S)


@pytest.mark.parametrize(("seq_len", "burn_in"), [(5, 2), (4, 0), (6, 5), (3, 1)])
def test_every_step_is_trained_exactly_once(seq_len: int, burn_in: int) -> None:
    """Trained steps: real and past the burn-in, or all real steps of a first window."""
    for length in range(1, 3 * seq_len + 3):
        b = SequenceBuilder(seq_len, burn_in)
        seqs = play(b, length, end="terminated" if length % 2 else "truncated")
        trained: list[int] = []
        for s in seqs:
            s.validate(seq_len, F, S)
            keep = s.mask & ((np.arange(seq_len) >= burn_in) | s.first)
            trained += steps_of(s)[keep].tolist()
        assert sorted(trained) == list(range(length)), (length, trained)
        assert sum(s.first for s in seqs) == 1


def test_both_flags_count_as_terminated() -> None:
    b = SequenceBuilder(seq_len=4, burn_in=1)
    (seq,) = play(b, 2, end="both")
    assert seq.terminated.tolist() == [False, True, False, False]
    assert not seq.truncated.any()
    seq.validate(4, F, S)


def test_policy_version_is_the_lowest_in_the_window() -> None:
    b = SequenceBuilder(seq_len=4, burn_in=2)
    seqs = play(b, 6, versions=[7, 7, 8, 9, 9, 10])  # windows [0,4), [2,6)
    assert [s.policy_version for s in seqs] == [7, 8]


def test_step_needs_an_active_episode_and_reset_drops_a_partial_one() -> None:
    b = SequenceBuilder(seq_len=4, burn_in=1)
    with pytest.raises(RuntimeError, match="before reset"):
        b.step(0, 0.0, False, False, frame(1), state(1))
    play(b, 2)
    assert not b.active
    with pytest.raises(RuntimeError):
        b.step(0, 0.0, False, False, frame(1), state(1))
    b.reset(frame(0), state(0))
    assert b.step(1, 1.0, False, False, frame(1), state(1)) == []
    (seq,) = play(b, 2)  # reset inside play drops the unfinished step above
    assert seq.first and steps_of(seq)[:2].tolist() == [0, 1]


def test_builder_copies_its_inputs() -> None:
    b = SequenceBuilder(seq_len=2, burn_in=0)
    obs, st = frame(0), state(0)
    b.reset(obs, st)
    nxt = frame(1)
    obs[:] = 99
    st[:] = 99
    (seq,) = b.step(0, 0.0, True, False, nxt, state(1))
    nxt[:] = 99
    assert seq.obs[:, 0, 0].tolist() == [0, 1, 1]
    assert seq.state.tolist() == [0.0, 0.0]


def test_bad_builder_arguments() -> None:
    with pytest.raises(ValueError, match="burn_in"):
        SequenceBuilder(seq_len=4, burn_in=4)


def good_sequence(t: int = 4) -> Sequence:
    return blank_sequence(t, F, S, first=True)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"obs": np.zeros((5, F, F), np.float32)}, "obs: expected dtype uint8"),
        ({"obs": np.zeros((4, F, F), np.uint8)}, r"obs: expected shape \(5, 4, 4\)"),
        ({"actions": np.array([0, 1, 3, 0], np.uint8)}, "actions: expected values < 3"),
        ({"actions": np.zeros(4, np.int64)}, "actions: expected dtype uint8"),
        ({"rewards": np.array([0, np.nan, 0, 0], np.float32)}, "rewards: contains NaN"),
        ({"state": np.array([np.inf, 0], np.float32)}, "state: contains NaN"),
        ({"state": np.zeros(3, np.float32)}, r"state: expected shape \(2,\)"),
        ({"mask": np.array([True, False, True, False])}, "mask: real steps must form a prefix"),
        ({"mask": np.zeros(4, bool)}, "mask: a sequence needs at least one real step"),
        ({"mask": np.array([True, True, False, False])}, "mask: padding after step 1"),
        ({"terminated": np.array([True, False, False, False])}, "episode ends at step 0"),
        (
            {"terminated": np.array([0, 0, 0, 1], bool), "truncated": np.array([0, 0, 0, 1], bool)},
            "both set at step 3",
        ),
        ({"first": 1}, "first: expected a bool"),
        ({"policy_version": -1}, "policy_version: expected >= 0"),
        ({"policy_version": 1.5}, "policy_version: expected an int"),
        ({"rewards": [0.0] * 4}, "rewards: expected a numpy array"),
    ],
)
def test_validate_names_the_bad_field(change: dict, message: str) -> None:
    good_sequence().validate(4, F, S)
    seq = dataclasses.replace(good_sequence(), **change)
    with pytest.raises(ValueError, match=message):
        seq.validate(4, F, S)


def test_stack_sequences_builds_a_batch() -> None:
    seqs = play(SequenceBuilder(seq_len=5, burn_in=2), 9)
    batch = stack_sequences(seqs)
    assert batch.obs.shape == (3, 6, F, F) and batch.state.shape == (3, S)
    assert batch.actions.dtype.is_floating_point is False and str(batch.actions.dtype) == "torch.int64"
    assert batch.first.tolist() == [True, False, False]
    assert batch.weights.tolist() == [1.0, 1.0, 1.0]
    assert (batch.batch_size, batch.seq_len) == (3, 5)
