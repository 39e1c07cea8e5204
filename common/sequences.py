"""One experience sequence and the actor-side builder that cuts a stream of steps into them.

A :class:`Sequence` is what an actor's :class:`SequenceBuilder` emits, what the wire codec carries and
what :class:`~common.learning.replay.SequenceReplay` stores.

Indexing convention (T = ``replay.seq_len``): step ``t`` in ``[0, T)`` saw ``obs[t]``, took
``actions[t]``, got ``rewards[t]`` and led to ``obs[t + 1]``; ``state`` is the acting network's
recurrent state *before* ``obs[0]``.

Windows of ``T = seq_len`` steps start every ``T - burn_in`` steps, so consecutive windows of one episode
overlap by ``burn_in`` steps: the overlap warms up the recurrent state of the next window and every step
outside the first window's burn-in is trained exactly once. Each window stores the acting network's state
before its first observation (R2D2's "stored state"). At the episode end the open window is emitted padded
(mask False) unless every step in it was already emitted by the previous window.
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


class SequenceBuilder:
    """Actor-side builder for one environment.

    Usage: ``reset(obs0, state0)`` at the episode start, then for each step
    ``step(action, reward, terminated, truncated, next_obs, next_state, policy_version)`` where
    ``next_state`` is the network's state after it read the current observation, i.e. the state
    before ``next_obs``. ``policy_version`` is the version of the policy that chose ``action``; a
    sequence records the lowest version among its steps (the oldest policy that acted in it, so
    policy lag is never under-reported).

    Holds only the open window (at most ``T + 1`` frames), never a whole episode.
    """

    def __init__(self, seq_len: int, burn_in: int) -> None:
        if seq_len < 1:
            raise ValueError(f"seq_len must be >= 1, got {seq_len}")
        if not 0 <= burn_in < seq_len:
            raise ValueError(f"burn_in must be in [0, seq_len={seq_len}), got {burn_in}")
        self.seq_len = seq_len
        self.burn_in = burn_in
        self.stride = seq_len - burn_in
        self._obs: list[np.ndarray] = []  # frames of the open window: obs[start .. start + len(actions)]
        self._states: list[np.ndarray] = []  # the state before each of those frames
        self._actions: list[int] = []
        self._rewards: list[float] = []
        self._terminated: list[bool] = []
        self._truncated: list[bool] = []
        self._versions: list[int] = []
        self._first = True  # the open window starts at the episode start
        self._emitted = 0  # leading steps of the open window already emitted by the previous window
        self._active = False

    @property
    def active(self) -> bool:
        """An episode is in progress (reset was called and it has not ended)."""
        return self._active

    def reset(self, obs0: np.ndarray, state0: np.ndarray, first: bool = True) -> None:
        """Start an episode; any unfinished one is dropped (e.g. after an engine crash).

        ``first=False`` starts recording mid-episode (e.g. an inference service that restarted and
        lost the state): the zero state is then not exact, so the burn-in steps are not trained.
        """
        self._clear()
        self._obs.append(np.array(obs0, dtype=np.uint8, copy=True))
        self._states.append(np.array(state0, dtype=np.float32, copy=True).reshape(-1))
        self._first = first
        self._emitted = 0
        self._active = True

    def step(
        self,
        action: int,
        reward: float,
        terminated: bool,
        truncated: bool,
        next_obs: np.ndarray,
        next_state: np.ndarray,
        policy_version: int = 0,
    ) -> list[Sequence]:
        """Record one step; return the sequences it completes (zero, one, or one at the episode end).

        When both ``terminated`` and ``truncated`` are set (gymnasium's ViZDoom wrapper does so on a
        timeout, with an all-zero final frame) the step counts as terminated: nothing is bootstrapped
        from a frame that may not be a real observation.
        """
        if not self._active:
            raise RuntimeError("SequenceBuilder.step called before reset (or after the episode ended)")
        terminated = bool(terminated)
        truncated = bool(truncated) and not terminated
        self._actions.append(int(action))
        self._rewards.append(float(reward))
        self._terminated.append(terminated)
        self._truncated.append(truncated)
        self._versions.append(int(policy_version))
        self._obs.append(np.array(next_obs, dtype=np.uint8, copy=True))
        self._states.append(np.array(next_state, dtype=np.float32, copy=True).reshape(-1))

        out: list[Sequence] = []
        if terminated or truncated:
            if len(self._actions) > self._emitted:
                out.append(self._emit())
            self._clear()
            self._active = False
        elif len(self._actions) == self.seq_len:
            out.append(self._emit())
            self._advance()
        return out

    def _emit(self) -> Sequence:
        t, n = self.seq_len, len(self._actions)
        pad = t - n
        obs = np.stack(self._obs + [self._obs[-1]] * pad)
        mask = np.zeros(t, dtype=bool)
        mask[:n] = True
        return Sequence(
            obs=obs,
            actions=np.array(self._actions + [0] * pad, dtype=np.uint8),
            rewards=np.array(self._rewards + [0.0] * pad, dtype=np.float32),
            terminated=np.array(self._terminated + [False] * pad, dtype=bool),
            truncated=np.array(self._truncated + [False] * pad, dtype=bool),
            mask=mask,
            state=self._states[0].copy(),
            first=self._first,
            policy_version=min(self._versions),
        )

    def _advance(self) -> None:
        """Slide the window by the stride, keeping the last ``burn_in`` steps as the next overlap."""
        s = self.stride
        del self._obs[:s], self._states[:s], self._actions[:s], self._rewards[:s]
        del self._terminated[:s], self._truncated[:s], self._versions[:s]
        self._first = False
        self._emitted = self.burn_in

    def _clear(self) -> None:
        for buf in (
            self._obs,
            self._states,
            self._actions,
            self._rewards,
            self._terminated,
            self._truncated,
            self._versions,
        ):
            buf.clear()
