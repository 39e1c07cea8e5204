"""One experience sequence: what an actor's :class:`~common.agent.acting.SequenceBuilder` cuts, what the
wire codec carries and what :class:`~common.learning.replay.SequenceReplay` stores. Torch-free.

Indexing convention (T = ``replay.seq_len``): step ``t`` in ``[0, T)`` saw ``obs[t]``, took
``actions[t]``, got ``rewards[t]`` and led to ``obs[t + 1]``; ``state`` is the acting network's
recurrent state *before* ``obs[0]``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from common.wire.schema import SEQUENCE

NUM_ACTIONS = 3


@dataclass(slots=True)
class Sequence:
    """One fixed-length experience sequence of ``T`` steps from one environment.

    ``mask`` is a prefix of True (real steps) followed by False (padding after the episode end); a
    padded step has action 0, reward 0, no end flag, and its observations repeat the last real frame.
    At most one step ends the episode and it is the last real one: ``terminated`` (no bootstrap past
    it) or ``truncated`` (the time limit: bootstrap from ``obs[t + 1]``), never both.
    """

    # The arrays' dtypes and shapes are declared in common.wire.schema.SEQUENCE (T = seq_len).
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
        """Raise ValueError naming the first bad field; cheap (no pass over the frames' pixels). The
        arrays are checked against their declaration, :data:`common.wire.schema.SEQUENCE`."""
        t = seq_len
        for name, dtype, shape in _array_specs(seq_len, frame_size, state_size):
            _check_array(name, getattr(self, name), dtype, shape)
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


@functools.lru_cache(maxsize=16)
def _array_specs(
    seq_len: int, frame_size: int, state_size: int
) -> tuple[tuple[str, np.dtype, tuple[int, ...]], ...]:
    """(name, dtype, shape) of every array of :data:`~common.wire.schema.SEQUENCE` for this geometry."""
    sizes = {"T": seq_len, "H": frame_size, "W": frame_size, "S": state_size}
    return tuple((a.name, np.dtype(a.dtype), a.shape_for(sizes)) for a in SEQUENCE.arrays)


def _check_array(name: str, value: object, dtype: np.dtype, shape: tuple[int, ...]) -> None:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array, got {type(value).__name__}")
    if value.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {value.dtype}")
    if value.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {value.shape}")


def __getattr__(name: str) -> object:
    if name == "SequenceBuilder":  # its home is the actor core, beside the loop that feeds it
        raise ImportError("common.sequences.SequenceBuilder is now common.agent.acting.SequenceBuilder")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
