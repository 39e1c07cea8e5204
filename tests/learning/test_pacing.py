"""The replay-ratio limiter (common/learning/pacing.py): the learner's decision, the actor's gate, the
pace message on the wire, the learner service's use of it, and a real actor process obeying it over a
real router (it stops stepping while told to hold, keeps beating, and runs free when pace stops)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import random_sequences, tiny_learner_config
from hypothesis import given, settings
from hypothesis import strategies as st
from processes import Collector, Procs, routed, wait_for

from common.config import NetConfig
from common.learning.pacing import PaceGate, RatioLimiter, RatioWindow
from common.wire import codec, keys, schema
from services import bus

# ------------------------------------------------------------------------------------ RatioLimiter


def test_inserts_are_free_until_learning_starts() -> None:
    lim = RatioLimiter(target=8.0, error_buffer=100.0)
    assert not lim.update(10_000, 0, learning=False, now=0.0)  # far ahead, but nothing to learn from yet
    assert not lim.should_sample(10_000, 0, learning=False)
    assert lim.holds == 0


def test_holds_above_the_buffer_and_releases_below_half_of_it() -> None:
    lim = RatioLimiter(target=4.0, error_buffer=100.0)
    assert not lim.update(50, 0, learning=True, now=0.0)  # excess 50: within the buffer
    assert not lim.update(100, 0, learning=True, now=1.0)  # exactly at the buffer: still runs
    assert lim.update(101, 0, learning=True, now=2.0)  # beyond: hold
    assert lim.holds == 1
    # The learner trains: excess = 101 - sampled / 4. It stays held down to half the buffer.
    assert lim.update(101, 4 * 40, learning=True, now=3.0)  # excess 61
    assert lim.update(101, 4 * 50, learning=True, now=4.0)  # excess 51: still held
    assert not lim.update(101, 4 * 51, learning=True, now=5.0)  # excess 50: released at <= 50
    assert not lim.update(150, 4 * 51, learning=True, now=6.0)  # 99: runs up to the buffer again
    assert lim.holds == 1
    assert lim.held_s == pytest.approx(3.0)  # held from t=2 to t=5 (the update at t=5 releases)


def test_no_chatter_around_the_threshold() -> None:
    lim = RatioLimiter(target=2.0, error_buffer=200.0)
    sampled = 0.0
    changes, last = 0, False
    for i in range(1000):  # excess wanders in [190, 210]: a bare threshold would flip ~every step
        inserted = sampled / 2.0 + 200.0 + (10.0 if i % 2 else -10.0)
        held = lim.update(inserted, sampled, learning=True, now=float(i))
        changes += held != last
        last = held
        sampled += 1.0
    assert lim.holds == 1 and changes == 1  # held once, never released (excess never fell to 100)


def test_the_learner_trains_only_while_it_owes_samples() -> None:
    lim = RatioLimiter(target=8.0, error_buffer=500.0)
    lim.update(300, 0, learning=True, now=0.0)
    assert lim.should_sample(300, 0, learning=True)  # warm-up inserts of a fresh run stay owed
    assert lim.should_sample(300, 8 * 300 - 1, learning=True)
    assert not lim.should_sample(300, 8 * 300, learning=True)  # at the target: waits for data
    assert not lim.should_sample(300, 0, learning=False)


def test_a_resumed_runs_old_debt_beyond_the_buffer_is_forgiven() -> None:
    # An old checkpoint trained at ratio 2 against a target of 8: 75,000 env steps are owed.
    lim = RatioLimiter(target=8.0, error_buffer=500.0)
    inserted, sampled = 100_000.0, 200_000.0
    assert not lim.update(inserted, sampled, learning=False, now=0.0)
    assert not lim.update(inserted, sampled, learning=True, now=1.0)  # excess now exactly the buffer
    assert lim.excess(inserted, sampled) == pytest.approx(500.0)
    assert lim.update(inserted + 1, sampled, learning=True, now=2.0)  # one more step: hold
    trained = 0
    while lim.should_sample(inserted + 1, sampled + trained, learning=True):
        trained += 160
    assert trained == pytest.approx(8 * 501, abs=160)  # trains off the buffer, not 75,000 steps' worth


def test_the_limiter_refuses_nonsense() -> None:
    for kwargs in ({"target": 0.0, "error_buffer": 1.0}, {"target": 8.0, "error_buffer": -1.0}):
        with pytest.raises(ValueError):
            RatioLimiter(**kwargs)
    with pytest.raises(ValueError):
        RatioLimiter(8.0, 10.0, release_fraction=1.5)


def simulate(actor_rate: float, learner_rate: float, limit: bool, ticks: int = 20_000) -> tuple[float, float]:
    """Actors insert ``actor_rate`` env steps a tick unless held; the learner trains ``learner_rate``
    sequence-steps a tick while it owes some. Returns (achieved ratio, share of ticks held)."""
    lim = RatioLimiter(target=8.0, error_buffer=500.0)
    inserted = sampled = 0.0
    held_ticks = 0
    hold = False
    for t in range(ticks):
        if not (limit and hold):
            inserted += actor_rate
        else:
            held_ticks += 1
        learning = inserted >= 600  # stands in for replay.min_size
        if lim.should_sample(inserted, sampled, learning):
            sampled += learner_rate
        hold = lim.update(inserted, sampled, learning, now=float(t))
    return sampled / inserted, held_ticks / ticks


def test_the_ratio_holds_at_the_target_however_fast_the_actors_are() -> None:
    for actor_rate in (30.0, 60.0, 120.0):  # 1, 2 and 4 actors; the learner pays for 20 env steps a tick
        ratio, held = simulate(actor_rate, learner_rate=160.0, limit=True)
        assert ratio == pytest.approx(8.0, rel=0.01), actor_rate
        assert held == pytest.approx(1 - 20.0 / actor_rate, abs=0.02)  # held for what they would overrun
    unlimited, _ = simulate(120.0, learner_rate=160.0, limit=False)
    assert unlimited < 1.5  # what `up` saw without it: the learner falls far behind its target


def test_slow_actors_are_never_held() -> None:
    ratio, held = simulate(actor_rate=10.0, learner_rate=160.0, limit=True)
    assert held == 0.0
    assert ratio == pytest.approx(8.0, rel=0.02)  # the learner waits for data instead


def test_ratio_window_measures_the_recent_ratio() -> None:
    w = RatioWindow(window_s=10.0)
    assert w.ratio() is None
    w.add(0.0, 0, 0)
    w.add(5.0, 100, 200)  # ratio 2 so far
    assert w.ratio() == pytest.approx(2.0)
    for t in range(6, 40):
        w.add(float(t), 100 + 10 * (t - 5), 200 + 80 * (t - 5))  # then ratio 8
    assert w.ratio() == pytest.approx(8.0)  # the early part has left the window
    w2 = RatioWindow(10.0)
    w2.add(0.0, 50, 0)
    w2.add(1.0, 50, 160)
    assert w2.ratio() is None  # nothing inserted within the window


# ------------------------------------------------------------------------------------ PaceGate


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_the_gate_obeys_the_newest_message_and_runs_free_after_the_timeout() -> None:
    clock = Clock()
    gate = PaceGate(timeout_s=3.0, clock=clock)
    assert not gate.holding()  # no word yet: run
    gate.offer(True)
    assert gate.holding()
    clock.t = 2.9
    assert gate.holding() and not gate.expired
    gate.offer(True)  # renewed
    clock.t = 5.8
    assert gate.holding()
    clock.t = 6.0
    assert not gate.holding() and gate.expired  # the learner went quiet: run free
    gate.offer(True)
    assert gate.holding()
    gate.offer(False)
    assert not gate.holding() and not gate.expired
    assert gate.messages == 4
    with pytest.raises(ValueError):
        PaceGate(timeout_s=0)


def test_wait_returns_as_soon_as_the_learner_says_run() -> None:
    gate = PaceGate(timeout_s=60.0)
    gate.offer(True)
    release = threading.Timer(0.1, gate.offer, args=(False,))
    release.start()
    t0 = time.monotonic()
    held = gate.wait(30.0)
    release.join()
    assert held is False
    assert time.monotonic() - t0 < 20.0  # woken by the message, not by the 30 s timeout
    assert gate.wait(30.0) is False  # not holding: returns at once


def test_the_follower_refuses_a_bad_pace_message_and_counts_its_holds(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from common.learning.pacing import PaceFollower
    from common.wire.admission import RejectCounter

    rejects = RejectCounter()
    pace = PaceFollower(timeout_s=2.0, rejects=rejects, who="a0")
    assert pace.hold() is False and pace.holds == 0  # no word yet: run
    pace.offer(codec.encode_pace(schema.Pace(hold=True, target=8.0)))
    assert pace.hold() and pace.hold() and pace.holds == 1  # one hold, however many turns it lasts
    pace.offer(b'{"v":1,"kind":"pace","hold":"yes"}')  # refused: the gate keeps its last word
    assert rejects.counts() == {"pace": 1} and pace.hold()
    with caplog.at_level("WARNING", logger="ncpdoom.actor"):
        wait_for(lambda: not pace.hold(), "the hold to lapse")  # no pace message within the timeout
    assert "a0: told to hold, then no pace message for 2.0 s: running free" in caplog.text
    pace.offer(codec.encode_pace(schema.Pace(hold=True, target=8.0)))
    assert pace.hold() and pace.holds == 2
    pace.offer(codec.encode_pace(schema.Pace(hold=False, target=8.0)))
    assert not pace.hold() and pace.holds == 2


# ------------------------------------------------------------------------------------ the wire


def test_pace_round_trips_and_bad_ones_are_refused() -> None:
    p = schema.Pace(hold=True, learning=True, excess_steps=612.5, replay_ratio=7.9, target=8.0)
    assert codec.decode_pace(codec.encode_pace(p)) == p
    body = json.loads(codec.encode_pace(p))
    bad: list[dict[str, Any]] = [
        {**body, "hold": "yes"},
        {**body, "hold": 1},
        {**body, "target": 0},
        {**body, "target": -8},
        {**body, "excess_steps": None},
        {**body, "kind": "stats"},
        {**body, "v": 2},
        {k: v for k, v in body.items() if k != "hold"},
    ]
    for obj in bad:
        with pytest.raises(codec.WireError):
            codec.decode_pace(json.dumps(obj).encode())
    for payload in (b"", b"\xff", b"[]", b'{"v":1,"kind":"pace","hold":true,"excess_steps":NaN}', "x"):
        with pytest.raises(codec.WireError):
            codec.decode_pace(payload)  # type: ignore[arg-type]


@settings(max_examples=60, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["hold", "learning", "excess_steps", "replay_ratio", "target", "time", "x"]),
        st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5)),
    )
)
def test_any_pace_body_decodes_or_raises_wire_error_only(body: dict[str, Any]) -> None:
    payload = json.dumps({"v": 1, "kind": "pace", **body}).encode()
    try:
        p = codec.decode_pace(payload)
    except codec.WireError:
        return
    assert isinstance(p.hold, bool) and p.target > 0 and np.isfinite(p.excess_steps)


def test_stats_and_heartbeats_without_the_new_fields_still_decode() -> None:
    # An older learner or actor (same schema version) omits the limiter's fields: defaults, not a reject.
    stats = json.loads(codec.encode_stats(schema.LearnerStats(updates=3)))
    for name in ("replay_ratio", "replay_ratio_target", "actors_held", "held_share", "holds"):
        del stats[name]
    got = codec.decode_stats(json.dumps(stats).encode())
    assert got.updates == 3 and got.replay_ratio is None and got.actors_held is False
    beat = json.loads(codec.encode_heartbeat(schema.Heartbeat(role="actor", id="a0", held=True)))
    assert codec.decode_heartbeat(json.dumps(beat).encode()).held is True
    del beat["held"]
    assert codec.decode_heartbeat(json.dumps(beat).encode()).held is False
    with pytest.raises(codec.WireError):  # an older field still may not be missing
        del stats["updates"]
        codec.decode_stats(json.dumps(stats).encode())
    with pytest.raises(codec.WireError):
        codec.decode_stats(json.dumps({**stats, "updates": 1, "held_share": 1.5}).encode())


def test_the_pace_key_is_in_the_learners_plane() -> None:
    assert keys.pace("r1") == "ncpdoom/r1/ai/pace"
    from services.security import _WRITES

    # Only the learner may write ai/** (the actors and infer only read it): checked against the rules.
    assert _WRITES["learner"][1] == ["ncpdoom/*/ai/**"]
    assert all("ncpdoom/*/ai/**" not in keys_ for role, (_, keys_) in _WRITES.items() if role != "learner")


# ------------------------------------------------------------------------------------ the learner


def tiny(tmp_path: Path, **learn: Any) -> Any:
    small = {"batch_size": 2, "replay_ratio": 2.0, "pace_error_buffer": 20.0}
    return tiny_learner_config(200, **{**small, **learn})


def test_the_learner_service_holds_the_actors_while_behind_and_trains_them_free(tmp_path: Path) -> None:
    from common.learning.learner import LearnerCore

    cfg = tiny(tmp_path)
    svc = LearnerCore(cfg, tmp_path)
    s = svc.learner.online.state_size
    assert not svc.pace(0.0).hold and not svc.pace(0.0).learning  # empty replay
    svc.ingest(
        [codec.encode_experience("a0", random_sequences(4, cfg, s, seed=4))]
    )  # 12 env steps: within the buffer
    p = svc.pace(1.0)
    assert p.learning and not p.hold and p.excess_steps == pytest.approx(12.0)
    svc.ingest([codec.encode_experience("a0", random_sequences(10, cfg, s, seed=10))])  # 42: beyond 20
    assert svc.pace(2.0).hold
    # Each update trains 2 x 4 = 8 sequence-steps = 4 env steps at ratio 2: released at excess <= 10.
    held_after: list[bool] = []
    while svc.should_train():
        svc.train_once()
        held_after.append(svc.pace(3.0 + len(held_after)).hold)
    assert held_after == [True] * 7 + [False] * 4  # 42 -> 14 still held, 10 released, then down to -2
    assert svc.trained_steps == 11 * 8 and svc.limiter.holds == 1
    stats = codec.decode_stats(codec.encode_stats(svc.stats(1.0, 8.0, held_share=0.25)))
    assert stats.replay_ratio_target == 2.0 and stats.actors_held is False and stats.holds == 1
    assert stats.replay_ratio == pytest.approx(88 / 42)  # the achieved ratio over the window
    assert stats.held_share == 0.25


def test_without_rate_limit_the_learner_never_holds_but_keeps_its_ratio(tmp_path: Path) -> None:
    from common.learning.learner import LearnerCore

    cfg = tiny(tmp_path, rate_limit=False)
    svc = LearnerCore(cfg, tmp_path)
    svc.ingest(
        [codec.encode_experience("a0", random_sequences(30, cfg, svc.learner.online.state_size, seed=30))]
    )
    p = svc.pace(0.0)  # 90 env steps before learning started: all but the buffer's 20 are free
    assert p.learning and p.excess_steps == pytest.approx(20.0) and not p.hold
    svc.ingest(
        [codec.encode_experience("a0", random_sequences(30, cfg, svc.learner.online.state_size, seed=30))]
    )
    p = svc.pace(1.0)
    assert p.excess_steps == pytest.approx(110.0) and not p.hold  # far beyond the buffer: still runs
    assert svc.should_train()
    assert not codec.decode_stats(codec.encode_stats(svc.stats(0.0, 0.0))).actors_held


# ------------------------------------------------------------------------------------ a real actor

RUN = "pacetest"
ACTOR_SETTINGS = [
    "--set",
    "env.timeout_tics=120",
    "--set",
    "actor.envs=1",
    "--set",
    "actor.pace_timeout_s=2.0",
    "--set",
    "actor.weights_timeout_s=0.2",
    "--set",
    f"net.run={RUN}",
    "--set",
    "net.heartbeat_period_s=0.2",
]


@pytest.fixture
def router(tmp_path: Path) -> Iterator[tuple[Procs, str]]:
    with routed(tmp_path) as r:
        yield r


@pytest.mark.timeout(240)
@pytest.mark.parametrize("inference", ["local", "remote"])
def test_an_actor_stops_stepping_while_held_keeps_beating_and_runs_free_when_pace_stops(
    router: tuple[Procs, str], inference: str
) -> None:
    procs, endpoint = router
    beats = Collector(lambda b: (time.monotonic(), codec.decode_heartbeat(b)))
    with bus.open_session(NetConfig(run=RUN, connect=[endpoint])) as session:
        sub = session.declare_subscriber(keys.heartbeat(RUN, "actor", "a0"), beats)
        pub = bus.json_publisher(session, keys.pace(RUN))
        if inference == "remote":
            procs.start("infer", "-m", "services.infer", "--connect", endpoint, *ACTOR_SETTINGS)
        procs.start(
            "actor",
            "-m",
            "services.actor",
            "--connect",
            endpoint,
            "--id",
            "a0",
            "--inference",
            inference,
            *ACTOR_SETTINGS,
        )

        def latest() -> tuple[float, schema.Heartbeat] | None:
            return beats.latest()

        def wait(probe: Any, what: str, timeout: float = 90.0) -> Any:
            return wait_for(probe, what, timeout, procs.logs)

        first = wait(lambda: (b := latest()) and b[1].env_steps > 20 and b, "the actor stepping")
        assert not first[1].held

        def beat() -> schema.Heartbeat:
            """The latest heartbeat (one has come by now)."""
            b = latest()
            assert b is not None
            return b[1]

        def hold(flag: bool) -> schema.Heartbeat | None:
            pub.put(codec.encode_pace(schema.Pace(hold=flag, learning=True, target=8.0)))
            b = latest()
            return b[1] if b and b[1].held == flag else None

        held = wait(lambda: hold(True), "a heartbeat saying held")
        n = len(beats.values())
        # Held: more heartbeats come (it is alive), and its step count stays put.
        wait(lambda: hold(True) and len(beats.values()) >= n + 6, "six more heartbeats while held")
        frozen = [b.env_steps for _, b in beats.values()[n:]]
        assert set(frozen) <= {held.env_steps, held.env_steps + 1}, frozen  # at most the step in flight
        # A malformed pace message is counted, and changes nothing.
        rejected = beat().rejected_messages
        pub.put(b'{"v":1,"kind":"pace","hold":"no"}')
        wait(lambda: hold(True) and beat().rejected_messages > rejected, "the bad pace counted")
        assert beat().env_steps <= held.env_steps + 1
        # Run again.
        wait(lambda: hold(False) and beat().env_steps > held.env_steps + 10, "stepping again")
        # Held, then the learner goes quiet: it runs free after actor.pace_timeout_s (2 s), not before.
        held = wait(lambda: hold(True), "held again")
        last_pace = time.monotonic()
        free = wait(lambda: (b := latest()) and not b[1].held and b, "running free without pace")
        assert free[0] - last_pace >= 2.0 - 0.3  # a heartbeat's period of slack
        wait(lambda: beat().env_steps > held.env_steps + 10, "stepping after the timeout")
        stopped_early = [b for t, b in beats.values() if last_pace < t < last_pace + 1.5 and not b.held]
        assert not stopped_early, "ran free before the timeout"
        sub.undeclare()
