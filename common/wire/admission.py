"""What a receiver lets in: well-formed messages whose values a game can produce, each once.

:class:`ReplayFilter` refuses a payload seen before (a duplicate or a replay); :class:`RejectCounter`
counts refused messages by reason and logs them at a bounded rate, so a flood of bad messages costs a
log line per reason per period. Both are thread-safe (Zenoh callbacks run on its own threads).
:class:`ValueBounds` refuses a well-formed message whose values no game of the run can produce.

**Value bounds**, on what reaches the model, the replay or a figure, from the scenario and the config.

A message can be well formed (right shapes, dtypes, finite numbers) and still carry values no game can
produce: a reward of 3e38, whose n-step return overflows to infinity, a ``policy_version`` of 2**62 that
makes the policy lag negative, an evaluation score of 10**6 that ends ``up --until-score``. Each such
value gets a bound here; a message outside one is refused and counted by reason (``"experience reward"``,
``"episode score"``, ...) like a malformed message.

The bounds, in the game's own units (the score) before ``env.reward_scale``:

- **per-step reward**: one step is ``env.frame_skip`` tics, each worth at most ``|living_reward|`` (the
  scenario's .cfg) plus the largest score one tic's map events can bring (:data:`EVENTS`: basic's kill
  +106, a missed shot -5; a kill on the defend maps, several in one tic allowed; deadly_corridor's
  distance change, at most 100 map units a tic against the player's top speed of about 30), plus the
  .cfg's ``death_penalty`` once. Times ``reward_scale``, plus the shaping terms at their largest (a
  change of :data:`HEALTH_SPAN` health points, :data:`AMMO_SPAN` rounds, one new square), then times
  :data:`MARGIN` (10). ``env.reward = "success"`` pays at most 1 a step: its bound is ``MARGIN``.
  basic's defaults (scale 0.01): ``0.01 * (4 * (1 + 106) + 0) * 10 = 42.8`` against a largest real
  reward of about 1.0.
- **n-step return** and **priority**: they follow from the reward bound (``R``): a return is at most
  ``R * sum_{j<n} gamma^j``, a Q-value at most ``R / (1 - gamma)``, so a TD error (a priority) at most
  twice that; a priority above it (a diverged network, not the data) is stored clipped to it.
- **recurrent state**: every head keeps its state within a few units (the GRU's and CfC's through tanh,
  the LTC's a weighted mean of its reversal potentials): :data:`STATE_BOUND` (10**4) leaves a margin of
  three orders and keeps the first matrix products finite in float32.
- **policy version**: a sequence played by a version above the learner's own is refused ("from the
  future"); below by more than ``learn.max_policy_lag`` it is stale (counted apart, in ``stale_sequences``).
- **episode**: ``tics <= env.timeout_tics``, ``steps <= ceil(timeout_tics / frame_skip) + 1`` (the
  one extra: the step an engine restart aborts), and the score within :meth:`ValueBounds.score_range`:
  the living reward over the limit, the events' rates and caps (:data:`EVENTS`), the death penalty.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from common import scenarios
from common.config import Config
from common.wire.codec import WireError

log = logging.getLogger("common.wire.codec")  # refusals are logged beside the codec's own errors


class ReplayFilter:
    """Remembers the digests of the last ``size`` payloads offered: an exact repeat is a replay.

    Every experience and episode message carries its send time, so two honest messages are never
    byte-equal; a repeat is a duplicate or a replay, and taking it again would inflate the replay
    buffer, the learner's step count or the monitor's figures. Memory is bounded (16-byte digests);
    a repeat older than ``size`` messages passes (for experience, the learner's policy-lag limit then
    bounds what it can do). Thread-safe.
    """

    def __init__(self, size: int = 4096) -> None:
        self._size = size
        self._seen: dict[bytes, None] = {}  # insertion-ordered: the oldest goes first
        self._lock = threading.Lock()

    def seen(self, payload: bytes | bytearray | memoryview) -> bool:
        """True if ``payload`` was offered before (within the window); else remember it and say False."""
        digest = hashlib.blake2b(payload, digest_size=16).digest()
        with self._lock:
            if digest in self._seen:
                return True
            self._seen[digest] = None
            if len(self._seen) > self._size:
                del self._seen[next(iter(self._seen))]
            return False


class RejectCounter:
    """Counts refused messages by reason (thread-safe) and logs them, one line per reason per period."""

    def __init__(
        self,
        logger: logging.Logger | None = None,
        log_every_s: float = 10.0,
        what: str = "rejected {} message",
    ) -> None:
        self._log = logger or log
        self._every = log_every_s
        self._what = what
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}

    def reject(self, reason: str, exc: BaseException | str | None = None) -> None:
        now = time.monotonic()
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
            self._unlogged[reason] = self._unlogged.get(reason, 0) + 1
            if now - self._last_log.get(reason, -math.inf) < self._every:
                return
            n, self._unlogged[reason] = self._unlogged[reason], 0
            self._last_log[reason] = now
        more = f" ({n} since the last report)" if n > 1 else ""
        self._log.warning("%s%s: %s", self._what.format(reason), more, exc if exc is not None else "")

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


MARGIN = 10.0  # over the largest per-step reward the game and the shaping can give
STATE_BOUND = 1e4  # |recurrent state| an actor may send
HEALTH_SPAN = 300.0  # health points one step can change by at most (0..200 with megasphere, gibbing -100)
AMMO_SPAN = 600.0  # rounds one step can change by at most (Doom's largest maximum: cells with a backpack)


class OutOfBounds(WireError):
    """A well-formed message with a value out of the run's bounds; ``reason`` names the field."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


@dataclass(frozen=True)
class Events:
    """What a scenario's map (not its .cfg) adds to the score, in game units.

    ``tic``: the largest |score change| of one tic's events (the per-step reward bound). ``rate``:
    (the most lost, the most won) a tic over a whole episode. ``cap``: the most an episode's events can
    win in all (None: the rate over the limit)."""

    tic: float
    rate: tuple[float, float]
    cap: float | None


# The sources are common/scenarios.py's scoring texts and the ViZDoom scenario docs.
EVENTS: dict[str, Events] = {
    # +106 for the kill (net +101 with the shot), which ends the map; -5 per missed shot, at most a shot a tic
    "basic": Events(tic=106.0, rate=(5.0, 106.0), cap=106.0),
    # +1 per kill (a few in one tic at most); 26 rounds, a kill takes at least one
    "defend_the_center": Events(tic=10.0, rate=(0.0, 1.0), cap=26.0),
    # +1 per kill, monsters respawn: at most a kill a tic
    "defend_the_line": Events(tic=10.0, rate=(0.0, 1.0), cap=None),
    # the living reward and the death penalty only (both in the .cfg)
    "health_gathering": Events(tic=0.0, rate=(0.0, 0.0), cap=0.0),
    "health_gathering_supreme": Events(tic=0.0, rate=(0.0, 0.0), cap=0.0),
    "take_cover": Events(tic=0.0, rate=(0.0, 0.0), cap=0.0),
    # +1 for the vest, which ends the map
    "my_way_home": Events(tic=1.0, rate=(0.0, 1.0), cap=1.0),
    # +dX toward the vest, -dX away: at most 100 map units a tic (top speed about 30)
    "deadly_corridor": Events(tic=100.0, rate=(100.0, 100.0), cap=None),
    # +1 for the kill, which ends the map
    "predict_position": Events(tic=1.0, rate=(0.0, 1.0), cap=1.0),
}


@dataclass(frozen=True)
class ValueBounds:
    """The bounds of one run (:meth:`from_config`); see the module docstring for each."""

    reward: float  # |per-step training reward|
    ret: float  # |n-step return|
    priority: float  # the largest priority stored
    state: float  # |recurrent state|
    max_steps: int  # agent steps of one episode
    max_tics: int  # game tics of one episode
    score: tuple[float, float]  # an episode's score (game units)

    @classmethod
    def from_config(cls, cfg: Config) -> ValueBounds:
        env, learn = cfg.env, cfg.learn
        spec = scenarios.spec(env.scenario)
        events = EVENTS[env.scenario]
        tics = env.timeout_tics
        living = abs(spec.living_reward)
        if env.reward == "success":
            raw = 1.0
        else:
            raw = (env.frame_skip * (living + events.tic) + abs(spec.death_penalty)) * env.reward_scale
        raw += env.health_reward * HEALTH_SPAN + env.ammo_reward * AMMO_SPAN + env.novelty_reward
        reward = MARGIN * raw
        gamma = learn.gamma
        ret = reward * sum(gamma**j for j in range(learn.n_step))
        q = reward / (1.0 - gamma) if gamma < 1.0 else reward * tics
        won = tics * events.rate[1] if events.cap is None else min(events.cap, tics * events.rate[1])
        lo = -tics * (max(0.0, -spec.living_reward) + events.rate[0]) - abs(spec.death_penalty)
        hi = tics * max(0.0, spec.living_reward) + won
        return cls(
            reward=reward,
            ret=ret,
            priority=2.0 * q,
            state=STATE_BOUND,
            max_steps=math.ceil(tics / env.frame_skip) + 1,
            max_tics=tics,
            score=(lo, hi),
        )

    def experience_problem(self, rewards: np.ndarray, state: np.ndarray) -> tuple[str, str] | None:
        """(reason, detail) for a sequence's rewards or state out of bounds, else None (cheap: T + S
        numbers)."""
        if rewards.size and float(np.abs(rewards).max()) > self.reward:
            worst = float(rewards[np.argmax(np.abs(rewards))])
            return "reward", f"a reward of {worst:.4g}, beyond the scenario's bound ±{self.reward:.4g}"
        if state.size and float(np.abs(state).max()) > self.state:
            worst = float(state[np.argmax(np.abs(state))])
            return "state", f"a recurrent state value of {worst:.4g}, beyond ±{self.state:g}"
        return None

    def episode_problem(self, steps: int, tics: int, score: float) -> tuple[str, str] | None:
        """(reason, detail) for an episode whose steps, tics or score no game of this run can give."""
        if steps > self.max_steps:
            return "steps", f"{steps} steps, beyond the episode limit of {self.max_steps}"
        if tics > self.max_tics:
            return "tics", f"{tics} tics, beyond the episode limit of {self.max_tics}"
        lo, hi = self.score
        slack = 1e-3 * max(1.0, abs(lo), abs(hi))  # the score is a sum of floats: rounding, not a game
        if not lo - slack <= score <= hi + slack:
            return "score", f"a score of {score:.6g}, outside the scenario's range [{lo:g}, {hi:g}]"
        return None
