"""Hostile but valid experience at a real learner process behind a real router.

A router, the learner and one actor (real ViZDoom) run as their own processes over real Zenoh on
loopback, training. This process watches the actor's experience, and once the learner trains it sends,
on another actor's key and with congestion control BLOCK (nothing lost on the way), copies of the
actor's real messages with one value changed: rewards of 3e38 (finite float32: a 3-step return of them
overflows), policy versions far in the future, recurrent states of 1e30; mixed with unchanged copies.
Every one is well formed. The learner must keep its pid, keep training (``updates`` rising in its
stats), take the ordinary copies and count each refusal by its reason. The monitor, beside them, gets
forged evaluation episodes (a score of 10**6, steps beyond the limit) among in-bounds ones: it refuses
those by reason and keeps them out of every figure.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from helpers import cheap, set_args
from processes import Collector, Procs, routed_client, wait_for

from common.agent.models import build_model
from common.config import load_config
from common.sequences import Sequence
from common.wire import codec, keys, schema

RUN = "hostile"
SETTINGS = cheap(RUN, learn={"max_policy_lag": 0})  # no stale refusals: every ordinary copy is taken
ROUNDS = 6  # each: one message of each hostile kind and one ordinary copy


class Real:
    """The actor's experience messages as they pass, decoded with the learner's geometry."""

    def __init__(self) -> None:
        cfg = load_config(overrides=set_args_overrides(), environ={})
        self.geometry = dict(
            seq_len=cfg.replay.seq_len,
            frame_size=cfg.env.frame_size,
            state_size=build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions).state_size,
        )
        self.lock = threading.Lock()
        self.messages: list[list[Sequence]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        if str(sample.key_expr) != keys.experience(RUN, "actor-0"):
            return
        try:
            msg = codec.decode_experience(sample.payload.to_bytes(), **self.geometry)
        except codec.WireError:
            return
        with self.lock:
            self.messages.append(msg.sequences)


def set_args_overrides() -> list[str]:
    """SETTINGS as ``section.field=value`` overrides (load_config's form of ``--set``)."""
    args = set_args(SETTINGS)
    return [a for a in args if a != "--set"]


@pytest.fixture
def run(tmp_path: Path) -> Iterator[tuple[Procs, zenoh.Session, str]]:
    with routed_client(tmp_path, RUN) as (procs, endpoint, session):
        yield procs, session, endpoint


@pytest.mark.timeout(300)
def test_a_learner_takes_hostile_valid_experience_without_dying_and_counts_it(
    run: tuple[Procs, zenoh.Session, str], tmp_path: Path
) -> None:
    procs, session, endpoint = run
    common = ["--connect", endpoint, *set_args(SETTINGS)]
    stats = Collector(codec.decode_stats)
    summaries = Collector(codec.decode_summary)
    subs = [
        session.declare_subscriber(keys.stats(RUN), stats),
        session.declare_subscriber(keys.summary(RUN), summaries),
    ]
    monitor = procs.start("monitor", "-m", "services.monitor", "--run-dir", str(tmp_path / "run"), *common)
    wait_for(summaries.latest, "the monitor's first summary", 60, procs.logs)
    learner = procs.start("learner", "-m", "services.learner", "--run-dir", str(tmp_path / "run"), *common)
    wait_for(stats.latest, "the learner's first stats", 60, procs.logs)
    replay = SETTINGS["replay"]
    real = Real()
    subs.append(session.declare_subscriber(keys.experience_all(RUN), real))
    procs.start("actor-0", "-m", "services.actor", "--id", "actor-0", *common)

    def training() -> int | None:
        s = stats.latest()
        return s.updates if s is not None and s.updates > 0 and len(real.messages) >= ROUNDS else None

    wait_for(training, "the learner training on the actor's experience", 180, procs.logs)
    pid = learner.pid
    before = stats.require_latest()
    publisher = session.declare_publisher(
        keys.experience(RUN, "mallory"), congestion_control=zenoh.CongestionControl.BLOCK
    )
    with real.lock:
        batches = real.messages[:ROUNDS]
    sent = {"experience reward": 0, "experience future version": 0, "experience state": 0}
    ordinary = 0
    for i, seqs in enumerate(batches):
        huge = [dataclasses.replace(s, rewards=np.full_like(s.rewards, 3e38)) for s in seqs]
        future = [dataclasses.replace(s, policy_version=2**62 + i) for s in seqs]
        hot = [dataclasses.replace(s, state=np.full_like(s.state, 1e30)) for s in seqs]
        for kind, hostile in (
            ("experience reward", huge),
            ("experience future version", future),
            ("experience state", hot),
        ):
            publisher.put(codec.encode_experience("mallory", hostile, "basic"))
            sent[kind] += 1
        publisher.put(codec.encode_experience("mallory", seqs, "basic"))  # ordinary: a copy, not a repeat
        ordinary += len(seqs)

    def counted() -> schema.LearnerStats | None:
        s = stats.latest()
        reasons = s.reject_reasons if s is not None else {}
        done = all(reasons.get(k, 0) >= n for k, n in sent.items())
        return s if s is not None and done and s.updates > before.updates else None

    after = wait_for(counted, "the refusals counted and training going on", 60, procs.logs)
    assert {k: after.reject_reasons.get(k, 0) for k in sent} == sent, after.reject_reasons
    assert after.rejected_messages == sum(after.reject_reasons.values())
    assert after.nonfinite_sequences == 0 and after.skipped_updates == 0  # none reached a learning step
    assert after.replay_size >= before.replay_size + ordinary or after.replay_size == replay["capacity"]

    def trained_on() -> schema.LearnerStats | None:
        s = stats.latest()
        return s if s is not None and s.updates > after.updates + 5 else None

    later = wait_for(trained_on, "more updates after the hostile messages", 60, procs.logs)
    assert learner.poll() is None and learner.pid == pid, procs.log("learner")
    assert later.reject_reasons == after.reject_reasons  # the actor's own traffic is all taken
    assert "Traceback" not in procs.log("learner")

    # Forged episodes at the monitor: a score no game of basic gives (one such evaluation episode could
    # end `up --until-score`), steps beyond the limit; mixed with in-bounds ones, which it takes.
    episodes = session.declare_publisher(
        keys.episode(RUN, "mallory"), congestion_control=zenoh.CongestionControl.BLOCK
    )
    forged = {"episode score": 0, "episode steps": 0}
    for i in range(12):
        score, steps = [(1e6, 10), (90.0, 10**6), (90.0, 10)][i % 3]
        rec = schema.EpisodeRecord("mallory", i, True, steps, 40, score, 0, "eval", scenario="basic")
        episodes.put(codec.encode_episode(rec))
        if score > 106:
            forged["episode score"] += 1
        elif steps > 76:
            forged["episode steps"] += 1

    def refused() -> dict | None:
        s = summaries.latest()
        mallory = s["actors"].get("mallory") if s is not None else None
        got = s is not None and all(s["monitor"]["reject_reasons"].get(k, 0) >= n for k, n in forged.items())
        return s if got and mallory is not None and mallory["episodes"] == 4 else None

    summary = wait_for(refused, "the forged episodes refused by reason", 60, procs.logs)
    assert summary["monitor"]["reject_reasons"] == forged
    assert summary["eval"]["mean_score"] is not None and summary["eval"]["mean_score"] <= 106
    learner_reasons = summary["learner"]["reject_reasons"]  # the learner's counts, through its stats
    assert {k: learner_reasons.get(k, 0) for k in sent} == sent, learner_reasons
    assert monitor.poll() is None and "Traceback" not in procs.log("monitor")
    episodes.undeclare()
    for sub in subs:
        sub.undeclare()
    publisher.undeclare()
