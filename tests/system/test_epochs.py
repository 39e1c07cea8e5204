"""Weights no message can lock actors out of (common/agent/weights_gate.py), with real processes: a router, a
learner and an actor, each its own process on loopback, and a forger in this process publishing on the
weights key (the router runs without access rules, as it does without ``--secure``).

* A far-future version in the learner's own epoch (digest-valid: the digest covers the tensors, not the
  version) is refused and counted, and the actor goes on taking the learner's next versions.
* A forged version within what a learner could have published is taken, but the learner's versions go
  on below it, and after a few of them the actor follows the learner again.
* A restarted learner (a new epoch; versions from 1 again, a fresh run directory) is followed with its
  first weights, without waiting for its versions to pass the old learner's.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import msgpack
import pytest
import zenoh
from helpers import cheap, set_args
from processes import Collector, Procs, routed_client, wait_for

from common.agent.weights_gate import RESUME_AFTER
from common.config import load_config
from common.wire import codec, keys, schema
from services import bus

RUN = "epochtest"
# A version every 40 updates (CHEAP's 2 makes many a second on a fast machine): an actor then holds a
# forged version for more than a heartbeat, and the learner's versions stay below it until the actor
# leaves it (its experience refused meanwhile, the learner republishes every learn.republish_s).
SETTINGS = cheap(RUN, net={"heartbeat_period_s": 0.25}, learn={"publish_every": 40})
MODEL = load_config(environ={}).model.name
FAR = 10**12
T = TypeVar("T")


def weights_of(payload: bytes) -> tuple[str, int, bytes]:
    msg = codec.decode_weights(payload, model_name=MODEL)
    return msg.epoch, msg.version, payload


@dataclass
class Run:
    procs: Procs
    endpoint: str
    base: Path
    session: zenoh.Session
    weights: Collector[tuple[str, int, bytes]]
    beats: Collector[schema.Heartbeat]
    forger: zenoh.Publisher

    def start_learner(self, run_dir: str) -> None:
        args = ["-m", "services.learner", "--connect", self.endpoint, "--run-dir", str(self.base / run_dir)]
        self.procs.start("learner", *args, *set_args(SETTINGS))

    def wait(self, probe: Callable[[], T | None], what: str, timeout: float = 90.0) -> T:
        return wait_for(probe, what, timeout, self.procs.logs)

    def actor_beat(self) -> schema.Heartbeat | None:
        got = [b for b in self.beats.values() if b.role == "actor"]
        return got[-1] if got else None

    def actor_versions_since(self, t: float) -> list[int]:
        return [b.policy_version for b in self.beats.values() if b.role == "actor" and b.time > t]

    def real(self) -> tuple[str, int, bytes]:
        return self.weights.require_latest("the learner's weights")

    def forge(self, version: int) -> bytes:
        """The learner's latest weights message with another version (its digest still fits)."""
        obj = msgpack.unpackb(self.real()[2], raw=False)
        obj["version"] = version
        return msgpack.packb(obj, use_bin_type=True)


@pytest.fixture
def run(tmp_path: Path) -> Iterator[Run]:
    with routed_client(tmp_path, RUN) as (procs, endpoint, session):
        weights, beats = Collector(weights_of), Collector(codec.decode_heartbeat)
        subs = [  # kept: an entity is undeclared when its object goes away
            session.declare_subscriber(keys.weights(RUN), weights),
            session.declare_subscriber(keys.heartbeat_all(RUN), beats),
        ]
        forger = bus.bulk_publisher(session, keys.weights(RUN))
        r = Run(procs, endpoint, tmp_path, session, weights, beats, forger)
        r.start_learner("run-a")
        actor = ["-m", "services.actor", "--connect", endpoint, "--id", "actor-0", *set_args(SETTINGS)]
        procs.start("actor", *actor)
        yield r
        del subs


@pytest.mark.timeout(600)
def test_forged_versions_never_freeze_an_actor_and_a_restarted_learner_is_followed_at_once(run: Run) -> None:
    r = run
    r.wait(lambda: (b := r.actor_beat()) is not None and b.policy_version >= 3, "the actor on version 3+")
    epoch_a = r.real()[0]
    assert len(epoch_a) == 32

    # 1. A far-future version of the learner's own epoch: refused (counted), the real ones still taken.
    rejected = r.actor_beat().rejected_messages  # type: ignore[union-attr]
    far = r.forge(FAR)
    deadline = time.monotonic() + 60
    while r.actor_beat().rejected_messages == rejected:  # type: ignore[union-attr]
        assert time.monotonic() < deadline, r.procs.logs()
        r.forger.put(far)  # the actor keeps only the newest message: send it until it was seen
        time.sleep(0.5)
    forged_at, real_then = time.time(), r.real()[1]
    r.wait(
        lambda: any(real_then < v < FAR for v in r.actor_versions_since(forged_at)),
        "the actor to take the learner's next weights after the forged far-future version",
    )
    assert FAR not in r.actor_versions_since(0)
    assert "is more than" in r.procs.log("actor") and "versions ahead" in r.procs.log("actor")

    # 2. A version within reach of a real learner: taken, then left once the learner's go on below it.
    near = r.real()[1] + 200
    near_payload = r.forge(near)
    deadline = time.monotonic() + 60
    while near not in r.actor_versions_since(0):
        assert time.monotonic() < deadline, r.procs.logs()
        r.forger.put(near_payload)
        time.sleep(0.5)
    taken_at = time.time()
    back = r.wait(
        lambda: next((v for v in r.actor_versions_since(taken_at) if v < near), None),
        f"the actor to follow the learner again after {RESUME_AFTER} of its versions",
    )
    assert back > real_then and "versions went on below" in r.procs.log("actor")

    # 3. A restarted learner: new epoch, versions from 1 again (a fresh run directory): followed at once.
    last_a = r.real()[1]
    assert last_a > 3
    assert r.procs.stop("learner") == 0
    stopped = len(r.weights.values())
    r.start_learner("run-b")
    epoch_b, first_b, _ = r.wait(
        lambda: next((w for w in r.weights.values()[stopped:] if w[0] != epoch_a), None),
        "the new learner's first weights",
        timeout=120,
    )
    assert first_b <= 2 < last_a and epoch_b != epoch_a
    arrived = time.time()
    r.wait(
        lambda: any(v < last_a for v in r.actor_versions_since(arrived)),
        "the actor to follow the new learner's low versions",
        timeout=15,
    )
    r.wait(
        lambda: (b := r.actor_beat()) is not None and b.policy_version > first_b,
        "the actor to go on with the new learner's next versions",
    )
    assert "a new learner" in r.procs.log("actor")
