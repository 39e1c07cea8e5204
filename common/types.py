"""The data that crosses module (and process) boundaries: one experience sequence and one training batch.

A :class:`Sequence` is what an actor's :class:`~common.sequences.SequenceBuilder` emits, what the wire
codec carries and what :class:`~common.replay.SequenceReplay` stores. A :class:`Batch` is what the
replay samples and what :func:`~common.learning.drqn_loss` consumes.

Indexing convention (T = ``replay.seq_len``): step ``t`` in ``[0, T)`` saw ``obs[t]``, took
``actions[t]``, got ``rewards[t]`` and led to ``obs[t + 1]``; ``state`` is the acting network's
recurrent state *before* ``obs[0]``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

NUM_ACTIONS = 3


@dataclass(slots=True)
class Sequence:
    """One fixed-length experience sequence of ``T`` steps from one environment.

    ``mask`` is a prefix of True (real steps) followed by False (padding after the episode end); a
    padded step has action 0, reward 0, no end flag, and its observations repeat the last real frame.
    At most one step ends the episode and it is the last real one: ``terminated`` (no bootstrap past
    it) or ``truncated`` (the time limit: bootstrap from ``obs[t + 1]``), never both.
    """

    obs: np.ndarray  # uint8 [T+1, H, W]
    actions: np.ndarray  # uint8 [T]
    rewards: np.ndarray  # float32 [T]
    terminated: np.ndarray  # bool [T]
    truncated: np.ndarray  # bool [T]
    mask: np.ndarray  # bool [T]
    state: np.ndarray  # float32 [S], the recurrent state before obs[0]
    first: bool  # starts at the episode start: its burn-in steps are trained too
    policy_version: int  # the oldest policy version that chose an action in this window

    @property
    def seq_len(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_steps(self) -> int:
        """Real (unpadded) steps."""
        return int(self.mask.sum())

    def validate(
        self, seq_len: int, frame_size: int, state_size: int, num_actions: int = NUM_ACTIONS
    ) -> None:
        """Raise ValueError naming the first bad field; cheap (no pass over the frames' pixels)."""
        t = seq_len
        _check_array("obs", self.obs, np.uint8, (t + 1, frame_size, frame_size))
        _check_array("actions", self.actions, np.uint8, (t,))
        _check_array("rewards", self.rewards, np.float32, (t,))
        _check_array("terminated", self.terminated, np.bool_, (t,))
        _check_array("truncated", self.truncated, np.bool_, (t,))
        _check_array("mask", self.mask, np.bool_, (t,))
        _check_array("state", self.state, np.float32, (state_size,))
        if not isinstance(self.first, bool | np.bool_):
            raise ValueError(f"first: expected a bool, got {type(self.first).__name__}")
        if isinstance(self.policy_version, bool) or not isinstance(self.policy_version, int | np.integer):
            raise ValueError(f"policy_version: expected an int, got {type(self.policy_version).__name__}")
        if self.policy_version < 0:
            raise ValueError(f"policy_version: expected >= 0, got {self.policy_version}")
        if self.actions.size and int(self.actions.max()) >= num_actions:
            raise ValueError(f"actions: expected values < {num_actions}, got max {int(self.actions.max())}")
        if not np.isfinite(self.rewards).all():
            raise ValueError("rewards: contains NaN or infinity")
        if not np.isfinite(self.state).all():
            raise ValueError("state: contains NaN or infinity")
        n = self.num_steps
        if n == 0:
            raise ValueError("mask: a sequence needs at least one real step")
        if not self.mask[:n].all():
            raise ValueError("mask: real steps must form a prefix (True... then False...)")
        both = self.terminated & self.truncated
        if both.any():
            raise ValueError(f"terminated/truncated: both set at step {int(np.argmax(both))}")
        ends = self.terminated | self.truncated
        if (ends & ~self.mask).any():
            raise ValueError("terminated/truncated: set on a padded step")
        if ends[: n - 1].any():
            raise ValueError(
                f"terminated/truncated: episode ends at step {int(np.argmax(ends))} before "
                f"the last real step {n - 1}"
            )
        if n < t and not ends[n - 1]:
            raise ValueError(f"mask: padding after step {n - 1}, which does not end the episode")


def _check_array(name: str, value: object, dtype: type, shape: tuple[int, ...]) -> None:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array, got {type(value).__name__}")
    if value.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {np.dtype(dtype)}, got {value.dtype}")
    if value.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {value.shape}")


class Batch(NamedTuple):
    """B sequences as torch tensors, as sampled from replay."""

    obs: torch.Tensor  # uint8 [B, T+1, H, W]
    actions: torch.Tensor  # int64 [B, T]
    rewards: torch.Tensor  # float32 [B, T]
    terminated: torch.Tensor  # bool [B, T]
    truncated: torch.Tensor  # bool [B, T]
    mask: torch.Tensor  # bool [B, T]
    state: torch.Tensor  # float32 [B, S]
    first: torch.Tensor  # bool [B]
    weights: torch.Tensor  # float32 [B], importance weights (ones when sampling is uniform)
    indices: torch.Tensor  # int64 [B], replay slots (for priority updates)

    @property
    def batch_size(self) -> int:
        return int(self.actions.shape[0])

    @property
    def seq_len(self) -> int:
        return int(self.actions.shape[1])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        return Batch(*(x.to(device, non_blocking=non_blocking) for x in self))


def stack_sequences(
    seqs: Iterable[Sequence], weights: np.ndarray | None = None, indices: np.ndarray | None = None
) -> Batch:
    """Collate sequences into a Batch without replay (tests, the serial mode's warm start)."""
    seqs = list(seqs)
    if not seqs:
        raise ValueError("stack_sequences: no sequences")
    b = len(seqs)
    w = np.ones(b, np.float32) if weights is None else np.asarray(weights, np.float32)
    idx = np.arange(b, dtype=np.int64) if indices is None else np.asarray(indices, np.int64)

    def stack(name: str) -> np.ndarray:
        return np.stack([getattr(s, name) for s in seqs])

    return Batch(
        obs=torch.from_numpy(stack("obs")),
        actions=torch.from_numpy(stack("actions").astype(np.int64)),
        rewards=torch.from_numpy(stack("rewards")),
        terminated=torch.from_numpy(stack("terminated")),
        truncated=torch.from_numpy(stack("truncated")),
        mask=torch.from_numpy(stack("mask")),
        state=torch.from_numpy(stack("state")),
        first=torch.from_numpy(np.array([bool(s.first) for s in seqs])),
        weights=torch.from_numpy(w),
        indices=torch.from_numpy(idx),
    )
