"""Snapshots for learning curves (``learn.snapshot_every``): a real LearnerCore trained on real replay
writes the weights after exactly each multiple of N updates, in the checkpoint format evaluation loads;
a resumed core goes on with the next multiple; a disk that refuses a snapshot stops nothing."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from helpers import random_sequences

from common.config import load_config
from common.learning.checkpoint import list_snapshots, load_checkpoint, snapshot_dir
from common.learning.learner import LearnerCore
from common.wire import codec
from services.experiments import sources


def tiny(**learn: Any) -> Any:
    over = {
        "model.name": "gru",
        "replay.seq_len": 4,
        "replay.burn_in": 1,
        "replay.capacity": 200,
        "replay.min_size": 1,
        "learn.batch_size": 2,
        "learn.device": "cpu",
        "learn.seed": 3,
        **{f"learn.{k}": v for k, v in learn.items()},
    }
    return load_config(overrides=over, environ={})


def filled(cfg: Any, run_dir: Path, seed: int = 1) -> LearnerCore:
    core = LearnerCore(cfg, run_dir)
    assert (
        core.ingest([codec.encode_experience("a0", random_sequences(12, cfg, core.state_size, seed))]) == 12
    )
    return core


def train_to(core: LearnerCore, updates: int) -> dict[int, dict[str, torch.Tensor]]:
    """Train until ``updates``; the online weights after each update, by update count."""
    seen = {}
    while core.learner.updates < updates:
        core.train_once()
        seen[core.learner.updates] = {k: v.clone() for k, v in core.learner.online.state_dict().items()}
    return seen


def names(run_dir: Path) -> list[str]:
    return [p.name for p in list_snapshots(run_dir)]


def test_snapshots_hold_the_weights_after_each_multiple_and_a_resumed_run_goes_on(tmp_path: Path) -> None:
    cfg = tiny(snapshot_every=3)
    core = filled(cfg, tmp_path)
    weights = train_to(core, 10)
    assert names(tmp_path) == ["ckpt-3.pt", "ckpt-6.pt", "ckpt-9.pt"] and core.snapshots == 3
    assert not any(p.name.startswith(".") for p in snapshot_dir(tmp_path).iterdir())  # no temporary file
    for n in (3, 6, 9):
        path = snapshot_dir(tmp_path) / f"ckpt-{n}.pt"
        data = load_checkpoint(path)
        assert data["counters"]["updates"] == n and data["counters"]["env_steps"] == 36
        loaded = sources.from_checkpoint(path)  # what `ncpdoom eval --checkpoint` loads
        assert loaded.cfg.model.name == "gru" and loaded.meta["updates"] == n
        for key, value in loaded.model.state_dict().items():
            assert torch.equal(value, weights[n][key]), (n, key)  # exactly the weights after n updates
        later = weights[n + 1]  # the next update changed them: the test can tell which update it holds
        assert not all(torch.equal(v, later[k]) for k, v in loaded.model.state_dict().items())
    assert core.checkpoint() is not None  # at 10 updates
    written = {p.name: p.stat().st_mtime_ns for p in list_snapshots(tmp_path)}

    resumed = LearnerCore(cfg, tmp_path)
    assert resumed.learner.updates == 10
    resumed.ingest([codec.encode_experience("a0", random_sequences(6, cfg, resumed.state_size, 2))])
    weights = train_to(resumed, 16)
    assert names(tmp_path) == ["ckpt-3.pt", "ckpt-6.pt", "ckpt-9.pt", "ckpt-12.pt", "ckpt-15.pt"]
    assert written == {p.name: p.stat().st_mtime_ns for p in list_snapshots(tmp_path)[:3]}  # untouched
    loaded = sources.from_checkpoint(snapshot_dir(tmp_path) / "ckpt-12.pt")
    assert all(torch.equal(v, weights[12][k]) for k, v in loaded.model.state_dict().items())
    assert not (snapshot_dir(tmp_path) / "replay.bin").exists()


def test_a_refused_snapshot_is_counted_and_training_goes_on(tmp_path: Path) -> None:
    cfg = tiny(snapshot_every=2)
    core = filled(cfg, tmp_path)
    snapshot_dir(tmp_path).write_text("not a folder")  # every write below it fails with an OSError
    train_to(core, 5)
    assert core.learner.updates == 5 and core.snapshot_failures == 2 and core.snapshots == 0
    snapshot_dir(tmp_path).unlink()  # the disk takes them again
    train_to(core, 6)
    assert names(tmp_path) == ["ckpt-6.pt"] and core.snapshots == 1 and core.snapshot_failures == 2
    assert core.checkpoint() is not None  # checkpoints were never affected


def test_no_snapshots_by_default(tmp_path: Path) -> None:
    core = filled(tiny(), tmp_path)
    train_to(core, 4)
    assert not snapshot_dir(tmp_path).exists() and core.snapshots == 0
