"""Values bounded where they enter (common/wire/admission.py), and a learner that never dies of data.

Ordinary experience and episodes come from real ViZDoom games (``VectorActor`` on basic, the default
config); the hostile ones are copies of them with one value changed: right shapes, right dtypes, finite.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
import torch

from common.agent.acting import VectorActor
from common.config import load_config
from common.learning.learner import LearnerCore
from common.learning.replay import SequenceReplay
from common.scenarios import SCENARIOS
from common.sequences import Sequence
from common.wire import codec, keys, schema
from common.wire.admission import EVENTS, ValueBounds
from services.monitor.service import Inbound, MonitorCore

HUGE = 3e38  # finite in float32: a 3-step return of it overflows to infinity


@pytest.fixture(scope="module")
def played() -> tuple[list[Sequence], list[schema.EpisodeRecord]]:
    """At least 48 sequences and a few finished episodes of real basic games, default config."""
    cfg = load_config(overrides={"actor.envs": 4, "actor.parallel_envs": False}, environ={})
    torch.manual_seed(0)
    actor = VectorActor(cfg, seed=11)
    seqs: list[Sequence] = []
    records: list[schema.EpisodeRecord] = []
    try:
        while len(seqs) < 48 or not records:
            new, finished = actor.step()
            seqs += new
            records += finished
    finally:
        actor.close()
    return seqs, records


def core(tmp_path: Path, **overrides: Any) -> LearnerCore:
    return LearnerCore(load_config(overrides=overrides, environ={}), tmp_path)


def message(seqs: list[Sequence], actor: str = "actor-0") -> bytes:
    return codec.encode_experience(actor, seqs, "basic")


def with_rewards(seq: Sequence, value: float) -> Sequence:
    return dataclasses.replace(seq, rewards=np.full_like(seq.rewards, value))


def params(c: LearnerCore) -> list[torch.Tensor]:
    return [p.detach().clone() for p in c.learner.online.parameters()]


def unchanged(before: list[torch.Tensor], c: LearnerCore) -> bool:
    return all(torch.equal(a, b) for a, b in zip(before, c.learner.online.parameters(), strict=True))


def test_every_scenario_has_bounds_and_basic_holds_its_real_games(played: Any) -> None:
    assert set(EVENTS) == set(SCENARIOS)
    for name in SCENARIOS:
        b = ValueBounds.from_config(load_config(overrides={"env.scenario": name}, environ={}))
        assert 0 < b.reward < b.ret < b.priority and b.score[0] < b.score[1] and b.max_steps > 1
    b = ValueBounds.from_config(load_config(environ={}))
    assert b.reward == pytest.approx(42.8)  # 0.01 * (4 tics * (1 + 106) + 0) * 10, the docstring's figure
    assert b.score == (-1800.0, 106.0) and b.max_tics == 300 and b.max_steps == 76
    seqs, records = played
    assert all(b.experience_problem(s.rewards, s.state) is None for s in seqs)
    assert max(float(np.abs(s.rewards).max()) for s in seqs) < b.reward / 10  # the margin is real
    assert all(b.episode_problem(r.steps, r.tics, r.score) is None for r in records)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_random_play_of_every_scenario_stays_well_inside_its_bounds(name: str) -> None:
    """Two episodes of random play (each scenario's own settings and shaping, 400 tics at most):
    every reward within a tenth of the bound (the margin), every episode within the limits."""
    from common.env.doom import DoomEnv

    cfg = load_config(overrides={"env.scenario": name, "env.timeout_tics": 400}, environ={})
    b = ValueBounds.from_config(cfg)
    env = DoomEnv(cfg.env, seed=3)
    rng = np.random.default_rng(3)
    largest = 0.0
    try:
        for _ in range(2):
            env.reset()
            done = False
            info: dict[str, Any] = {}
            while not done:
                _, reward, terminated, truncated, info = env.step(int(rng.integers(cfg.env.num_actions)))
                largest = max(largest, abs(float(reward)))
                done = terminated or truncated
            assert b.episode_problem(info["steps"], info["tics"], info["score"]) is None, info
    finally:
        env.close()
    assert largest <= b.reward / 10


def test_huge_rewards_are_refused_at_ingest_and_training_goes_on(tmp_path: Path, played: Any) -> None:
    """40 ordinary sequences plus 4 whose rewards are 3e38 (finite, right shapes, dtypes), default config."""
    seqs, _ = played
    c = core(tmp_path)
    ordinary = [message(seqs[i : i + 4]) for i in range(0, 40, 4)]
    hostile = [message([with_rewards(s, HUGE)]) for s in seqs[40:44]]
    assert c.ingest(ordinary[:5] + hostile + ordinary[5:]) == 40
    assert len(c.replay) == 40 and float(np.abs(c.replay.rewards[:40]).max()) <= c.bounds.reward
    assert c.rejects.counts() == {"experience reward": 4}
    for _ in range(3):
        c.train_once()  # the 3e38 rewards never reach a learning step: no overflow, no ValueError
    assert c.learner.updates == 3 and c.learner.skipped == 0 and c.nonfinite == 0
    stats = c.stats(0.0, 0.0)
    assert stats.reject_reasons == {"experience reward": 4} and stats.rejected_messages == 4
    assert codec.decode_stats(codec.encode_stats(stats)).reject_reasons == {"experience reward": 4}


def test_non_finite_sequences_in_replay_are_skipped_dropped_and_counted(tmp_path: Path, played: Any) -> None:
    """Past the ingest bounds (added to replay directly, as any path around ingest would): the
    learning step refuses them. Each batch that holds one changes no weight; they leave the replay."""
    seqs, _ = played
    c = core(tmp_path)
    for s in seqs[:40]:
        c.replay.add(s)
    poison = [c.replay.add(with_rewards(s, HUGE)) for s in seqs[40:44]]  # drawn first: the largest priority
    skipped_batches = 0
    for _ in range(40):
        before, skipped = params(c), c.learner.skipped
        c.train_once()  # never raises
        if c.learner.skipped > skipped:
            skipped_batches += 1
            assert unchanged(before, c)  # no optimiser step on that batch
        if c.nonfinite == 4:
            break
    assert c.nonfinite == 4 and skipped_batches >= 1 and len(c.replay) == 40
    assert c.replay.dropped[poison].all() and not c.replay.dropped[:40].any()
    s = c.stats(0.0, 0.0)
    assert s.nonfinite_sequences == 4 and s.skipped_updates == skipped_batches
    updates = c.learner.updates
    for _ in range(5):
        c.train_once()
    assert c.learner.updates == updates + 5 and c.learner.skipped == skipped_batches  # training goes on
    assert np.isfinite(c.replay.priorities()).all() and (c.replay.priorities() <= c.bounds.priority).all()


def test_weights_giving_infinity_skip_the_batch_and_leave_the_parameters(tmp_path: Path, played: Any) -> None:
    """A Q-value of infinity from the online network's own weights (its output bias set to inf): the
    batch is skipped, its sequences dropped and counted, the parameters untouched."""
    seqs, _ = played
    c = core(tmp_path)
    c.ingest([message(seqs[i : i + 4]) for i in range(0, 40, 4)])
    with torch.no_grad():
        c.learner.online.get_parameter("rnn.rnn_cell.output_b").fill_(float("inf"))
    before = params(c)
    c.train_once()
    assert unchanged(before, c) and c.learner.updates == 0 and c.learner.skipped == 1
    drawn = len(np.unique(c.replay.dropped.nonzero()[0]))
    assert c.nonfinite == drawn > 0 and len(c.replay) == 40 - drawn


def test_future_versions_and_huge_states_are_refused_by_reason(tmp_path: Path, played: Any) -> None:
    seqs, _ = played
    c = core(tmp_path)
    assert c.policy_version == 0
    future = dataclasses.replace(seqs[0], policy_version=2**62)
    assert c.ingest([message([future])]) == 0
    one_ahead = dataclasses.replace(seqs[1], policy_version=1)
    assert c.ingest([message([one_ahead])]) == 0
    state = dataclasses.replace(seqs[2], state=np.full_like(seqs[2].state, 1e30))
    assert c.ingest([message([seqs[3], state])]) == 0  # the whole message: one value is enough
    assert c.rejects.counts() == {"experience future version": 2, "experience state": 1}
    assert list(c.lags) == [] and c.env_steps == 0  # nothing of them counted
    c.encode_weights()  # version 1 published: a sequence it played is the present
    assert c.ingest([message([one_ahead])]) == 1
    assert c.stats(0.0, 0.0).reject_reasons == {"experience future version": 2, "experience state": 1}


def test_the_monitor_refuses_episodes_no_game_can_end_with(tmp_path: Path, played: Any) -> None:
    _, records = played
    run = "bounds"
    mon = MonitorCore(load_config(overrides=[f"net.run={run}"], environ={}), tmp_path, now=0.0)
    real = records[0]
    key = keys.episode(run, real.actor)
    forged = [
        msgspec.structs.replace(real, episode=900, mode="eval", score=1e6, success=True),  # --until-score
        msgspec.structs.replace(real, episode=901, mode="eval", score=-1e5),
        msgspec.structs.replace(real, episode=902, steps=10**6),
        msgspec.structs.replace(real, episode=903, tics=301),
    ]
    for rec in [real, *forged]:
        mon.handle(Inbound("episode", key, codec.encode_episode(rec)), now=1.0)
    s = mon.summary(now=2.0)
    assert s["train"]["episodes"] + s["eval"]["episodes"] == 1
    assert s["monitor"]["reject_reasons"] == {"episode score": 2, "episode steps": 1, "episode tics": 1}
    assert s["eval"]["mean_score"] in (None, real.score)
    mon.close()
    with (tmp_path / "episodes.csv").open("a") as f:  # a row no game gives, written by another hand
        row = (tmp_path / "episodes.csv").read_text().splitlines()[-1]
        assert f",{real.score}," in row
        f.write(row.replace(f",{real.score},", ",1e6,") + "\n")
    again = MonitorCore(load_config(overrides=[f"net.run={run}"], environ={}), tmp_path, now=0.0)
    assert again.metrics.restored_episodes == 1  # the real one; the forged row is skipped
    again.close()


def tiny(value: float) -> Sequence:
    """A 2-step sequence of 8x8 frames whose rewards are ``value``."""
    z = np.zeros(2, bool)
    return Sequence(
        np.zeros((3, 8, 8), np.uint8), np.zeros(2, np.uint8), np.full(2, value, np.float32), z, z,
        np.ones(2, bool), np.zeros(3, np.float32), False, 0,
    )  # fmt: skip


@pytest.mark.parametrize("prioritized", [False, True])
def test_replay_drop_empties_slots_until_they_are_overwritten(prioritized: bool) -> None:
    r = SequenceReplay(6, 2, 8, 3, prioritized=prioritized, seed=0)
    for v in range(6):
        r.add(tiny(v))
    assert r.drop([1, 4, 4]) == 2 and r.drop([1]) == 0 and len(r) == 4
    drawn = set(r.sample(256).indices.tolist())
    assert drawn == {0, 2, 3, 5}
    r.drop([0, 2, 3, 5])
    with pytest.raises(ValueError, match="empty"):
        r.sample(1)
    r.add(tiny(9.0))
    assert len(r) == 1 and set(r.sample(16).indices.tolist()) == {0}  # slot 0, overwritten: back
