"""Cut an actor's stream of steps into the fixed-length, overlapping sequences that replay stores.

One :class:`SequenceBuilder` per environment. Windows of ``T = seq_len`` steps start every
``T - burn_in`` steps, so consecutive windows of one episode overlap by ``burn_in`` steps: the
overlap warms up the recurrent state of the next window and every step outside the first window's
burn-in is trained exactly once. Each window stores the acting network's state before its first
observation (R2D2's "stored state"). At the episode end the open window is emitted padded (mask
False) unless every step in it was already emitted by the previous window.
"""

from __future__ import annotations

import numpy as np

from common.types import Sequence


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
