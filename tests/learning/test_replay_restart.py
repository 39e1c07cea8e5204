"""The replay over a graceful restart: :meth:`SequenceReplay.save` / :meth:`SequenceReplay.load` on real
files (damaged, truncated, of another shape or checkpoint: refused, the replay left empty, never a
crash), the learner core tying the file to the checkpoint written at the same stop, and a real learner
behind a real router fed by a real actor: SIGTERM and restart keep its replay, SIGKILL and restart
resume from the checkpoint alone."""

from __future__ import annotations

import logging
import shutil
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from helpers import Feeds, cheap, random_sequences, set_args, tiny_learner_config
from processes import routed_client, wait_for

from common.learning.checkpoint import load_checkpoint, load_version_mark
from common.learning.learner import LearnerCore
from common.learning.replay import STORED, ReplayFileError, SequenceReplay
from common.wire import codec, schema

RUN = "replaytest"
T, F, S = 4, 16, 5  # seq_len, frame size, state size of the replays built here


def filled(capacity: int = 12, n: int = 17, prioritized: bool = True, seed: int = 1) -> SequenceReplay:
    """A replay of ``capacity`` slots after ``n`` adds (it wraps when n > capacity), priorities updated."""
    cfg = tiny_learner_config(capacity, **{"batch_size": 2})
    cfg = cfg.model_copy(update={"env": cfg.env.model_copy(update={"frame_size": F})})
    cfg = cfg.model_copy(
        update={"replay": cfg.replay.model_copy(update={"seq_len": T, "prioritized": prioritized})}
    )
    replay = SequenceReplay.from_config(cfg.replay, F, S, seed=seed, num_actions=cfg.env.num_actions)
    for seq in random_sequences(n, cfg, S, seed=seed):
        replay.add(seq)
    if prioritized:
        replay.update_priorities(np.arange(min(n, capacity)), np.linspace(0.1, 3.0, min(n, capacity)))
    return replay


def same_content(a: SequenceReplay, b: SequenceReplay) -> None:
    assert (len(a), a.pos, a.added) == (len(b), b.pos, b.added)
    n = len(a)
    for name in STORED:  # every array the file holds
        assert np.array_equal(getattr(a, name)[:n], getattr(b, name)[:n]), name
    if a.tree is not None:
        assert b.tree is not None and np.allclose(a.tree.tree, b.tree.tree)


@pytest.mark.parametrize("prioritized", [True, False])
@pytest.mark.parametrize("n", [0, 5, 17])  # empty, partly filled, wrapped
def test_a_saved_replay_loads_back_the_same_and_samples_the_same(
    tmp_path: Path, prioritized: bool, n: int
) -> None:
    replay = filled(n=n, prioritized=prioritized)
    written = replay.save(tmp_path / "replay.bin", tag="ck-1")
    assert written == (tmp_path / "replay.bin").stat().st_size
    assert replay.file_bytes() < written < replay.file_bytes() + 4096
    again = filled(n=0, prioritized=prioritized, seed=1)  # the same seed: the same draws from here on
    assert again.load(tmp_path / "replay.bin", tag="ck-1") == min(n, 12)
    same_content(replay, again)
    if n:
        replay.rng, again.rng = np.random.default_rng(5), np.random.default_rng(5)
        one, two = replay.sample(6), again.sample(6)
        assert torch.equal(one.indices, two.indices) and torch.equal(one.obs, two.obs)
        assert torch.equal(one.weights, two.weights)
    assert not list(tmp_path.glob(".*tmp-*"))  # written through a temporary file, renamed


def corrupt(path: Path, where: float) -> None:
    data = bytearray(path.read_bytes())
    i = int(len(data) * where)
    data[i] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("spoil", "message"),
    [
        (lambda p: corrupt(p, 0.6), "digest mismatch"),  # a flipped bit in the frames
        (lambda p: corrupt(p, 0.999), "digest mismatch"),  # in the priorities or the digest
        (lambda p: p.write_bytes(p.read_bytes()[:-100]), "truncated or damaged"),
        (lambda p: p.write_bytes(b"PK\x03\x04" + p.read_bytes()), "not a replay file"),
        (lambda p: p.write_bytes(p.read_bytes()[:20]), "bad header length|unreadable header"),
        (lambda p: p.write_bytes(b""), "not a replay file"),
    ],
)
def test_a_damaged_replay_file_is_refused_and_leaves_an_empty_working_replay(
    tmp_path: Path, spoil: Any, message: str
) -> None:
    path = tmp_path / "replay.bin"
    filled().save(path, tag="ck")
    spoil(path)
    other = filled(n=3)  # not empty before: a failed load leaves it empty, not half-filled
    with pytest.raises(ReplayFileError, match=message):
        other.load(path, tag="ck")
    assert len(other) == 0 and other.pos == 0
    cfg = tiny_learner_config(12)
    cfg = cfg.model_copy(update={"env": cfg.env.model_copy(update={"frame_size": F})})
    other.add(random_sequences(1, cfg, S)[0])  # and it works on
    assert len(other) == 1 and len(other.sample(3).indices) == 3


def test_a_replay_file_of_another_shape_or_checkpoint_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "replay.bin"
    filled().save(path, tag="ck-a")
    with pytest.raises(ReplayFileError, match="saved with the checkpoint 'ck-a', not 'ck-b'"):
        filled(n=0).load(path, tag="ck-b")
    with pytest.raises(ReplayFileError, match="capacity 12, this replay's is 13"):
        filled(capacity=13, n=0).load(path, tag="ck-a")
    assert filled(n=0).load(path) == 12  # no tag asked for: any


def core_of(run_dir: Path, **replay: Any) -> LearnerCore:
    cfg = tiny_learner_config(64, batch_size=2)
    cfg = cfg.model_copy(update={"replay": cfg.replay.model_copy(update=replay)})
    return LearnerCore(cfg, run_dir)


def test_the_core_restores_the_replay_of_the_checkpoint_it_resumes_and_only_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, "ncpdoom.learner")
    core = core_of(tmp_path)
    core.ingest([codec.encode_experience("a0", random_sequences(30, core.cfg, core.state_size, seed=2))])
    core.train_once()
    assert core.save_replay(None) is None  # no checkpoint written at this stop: nothing to tie it to
    saved = core.save_replay(core.checkpoint(final=True))
    assert saved is not None and saved.is_file()
    assert (
        load_checkpoint(tmp_path / "checkpoints" / "latest.pt")["counters"]["checkpoint_id"]
        == core.checkpoint_id
    )
    kept = tmp_path / "kept.bin"
    shutil.copy(saved, kept)

    second = core_of(tmp_path)  # a graceful restart
    assert second.restore_replay() == 30 and len(second.replay) == 30 and not saved.exists()
    same_content(core.replay, second.replay)
    assert core_of(tmp_path).restore_replay() == 0  # a crash after that: the checkpoint alone

    second.checkpoint()  # a later checkpoint (a new id), then a crash: the old file back in place is stale
    shutil.copy(kept, saved)
    third = core_of(tmp_path)
    caplog.clear()
    assert third.restore_replay() == 0 and len(third.replay) == 0 and not saved.exists()
    assert "replay file ignored and removed" in caplog.text and "saved with the checkpoint" in caplog.text

    off = core_of(tmp_path, save_on_stop=False)
    off.ingest([codec.encode_experience("a0", random_sequences(3, off.cfg, off.state_size, seed=9))])
    assert off.save_replay(off.checkpoint(final=True)) is None and not saved.exists()


# ------------------------------------------------------------------------------------ a real learner

SETTINGS = cheap(RUN, learn={"device": "cpu"}, replay={"capacity": 4000})


@pytest.mark.timeout(600)
def test_a_learner_keeps_its_replay_over_sigterm_and_not_over_sigkill(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    with routed_client(tmp_path, RUN) as (procs, endpoint, session):
        common = ["--connect", endpoint, *set_args(SETTINGS)]
        learner = ["-m", "services.learner", *common, "--run-dir", str(run_dir)]
        feeds = Feeds()
        feeds.subscribe(session, RUN)  # undeclared when the session closes
        procs.start("learner", *learner)
        procs.start("actor", "-m", "services.actor", *common, "--id", "actor-0")

        def replay_size(at_least: int = 1) -> int | None:
            latest = feeds.stats.latest()
            return latest.replay_size if latest is not None and latest.replay_size >= at_least else None

        mark = 0  # the version mark when the learner last stopped

        def new_learners_stats() -> schema.LearnerStats | None:
            """The first stats of the learner started last: versions above any its predecessor published
            (its stats still in flight, too), whose mark is on the disk."""
            fresh = [s for s in feeds.stats.values() if s.policy_version > mark]
            return fresh[0] if fresh else None

        wait_for(lambda: replay_size(40), "40 sequences of real experience in replay", 300, procs.logs)
        assert procs.stop("actor") == 0, procs.log("actor")  # no more experience: the size stays put
        seen = len(feeds.stats.values())
        wait_for(
            lambda: len(feeds.stats.values()) >= seen + 3, "stats after the actor stopped", 60, procs.logs
        )
        before = feeds.stats.require_latest().replay_size

        assert procs.stop("learner", signal.SIGTERM) == 0, procs.log("learner")
        assert f"replay saved: {before} sequences" in procs.log("learner"), procs.log("learner")
        mark = load_version_mark(run_dir)
        procs.start("learner", *learner)
        after = wait_for(new_learners_stats, "the restarted learner's stats", 120, procs.logs)
        assert after.replay_size == before, procs.log("learner")
        assert f"replay restored: {before} sequences" in procs.log("learner")

        assert procs.stop("learner", signal.SIGKILL) == -signal.SIGKILL
        mark = load_version_mark(run_dir)
        procs.start("learner", *learner)
        again = wait_for(new_learners_stats, "the restarted learner's stats", 120, procs.logs)
        assert again.replay_size == 0, procs.log("learner")  # the checkpoint alone
        log = procs.log("learner").split("replay restored")[-1]  # what the last start logged
        assert "resumed from" in log and "replay restored" not in log and "Traceback" not in log


def test_the_documented_file_size_is_the_replays_own() -> None:
    """docs/performance.md quotes docs/perf/replay-save.json: its file size is what this code writes at
    the default config, by the formula the docs and replay.save_on_stop's description state."""
    import json

    from common.agent.models import build_model
    from common.config import Config

    cfg = Config()
    state_size = build_model(cfg.model, cfg.env.frame_size, cfg.env.num_actions).state_size
    replay = SequenceReplay.from_config(
        cfg.replay, cfg.env.frame_size, state_size, num_actions=cfg.env.num_actions
    )
    t, f = cfg.replay.seq_len, cfg.env.frame_size
    per_sequence = (t + 1) * f * f + 8 * t + 4 * state_size + 18
    assert replay.file_bytes(replay.capacity) == replay.capacity * per_sequence
    assert replay.file_bytes(replay.capacity) == replay.nbytes - (
        replay.tree.tree.nbytes if replay.tree else 0
    )
    repo = Path(__file__).resolve().parents[2]
    measured = json.loads((repo / "docs" / "perf" / "replay-save.json").read_text())
    assert measured["config"] == {
        "model": cfg.model.name,
        "capacity": cfg.replay.capacity,
        "seq_len": t,
        "frame_size": f,
        "state_size": state_size,
    }
    assert 0 < measured["file_bytes"] - replay.file_bytes(replay.capacity) < 4096  # the header and digest
