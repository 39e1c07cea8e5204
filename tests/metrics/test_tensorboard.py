"""TensorBoard event files from a short real run, read back with the tensorboard package's reader.

A real router and monitor (processes, free port, a run directory) are fed episodes and heartbeats over
Zenoh by this test; a LearnerBoard is fed learner stats. ``tensorboard --logdir RUN_DIR`` must then
find both runs (``tb/monitor``, ``tb/learner``) with every tag of common/metrics/tensorboard.py.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import random_sequences, tiny_learner_config
from processes import wait_port
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.backend.event_processing.plugin_event_multiplexer import EventMultiplexer

from common.config import NetConfig
from common.learning.learner import LearnerCore
from common.metrics import tensorboard
from common.wire import codec, keys, schema
from services import bus

REPO = Path(__file__).resolve().parents[2]
RUN = "tbtest"


def scalars(log_dir: Path) -> EventAccumulator:
    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return acc


def test_learner_board_writes_every_tag(tmp_path: Path) -> None:
    board = tensorboard.LearnerBoard(tmp_path)
    for n in range(1, 6):
        stats = schema.LearnerStats(
            updates=10 * n,
            updates_per_s=5.0,
            samples_per_s=800.0,
            env_steps=100 * n,
            loss=1.0 / n,
            mean_q=0.1 * n,
            replay_size=64 * n,
            policy_version=n,
            policy_lag=0.5,
            replay_ratio=3.5 + 0.1 * n,
            held_share=0.1 * n,
            holds=2 * n,
            time=1000.0 + n,
        )
        assert board.log(stats) == len(tensorboard.LEARNER_TAGS)
        assert board.log(stats) == 0  # the same update count again: not stacked on one step
    assert (
        board.log(schema.LearnerStats(updates=60, loss=None, mean_q=None))
        == len(tensorboard.LEARNER_TAGS) - 4  # loss, mean_q, policy_lag and replay_ratio: none yet
    )
    with pytest.raises(ValueError, match="not in the table"):
        board.add({"learner/typo": 1.0}, 1)
    board.close()
    board.close()  # twice is harmless
    acc = scalars(tmp_path / tensorboard.LEARNER_DIR)
    assert set(acc.Tags()["scalars"]) == set(tensorboard.LEARNER_TAGS)
    loss = acc.Scalars("learner/loss")
    assert [e.step for e in loss] == [10, 20, 30, 40, 50]
    assert [round(e.value, 4) for e in loss] == [1.0, 0.5, 0.3333, 0.25, 0.2]
    assert loss[0].wall_time == 1001.0
    assert [e.step for e in acc.Scalars("learner/replay_size")][-1] == 60
    assert [round(e.value, 4) for e in acc.Scalars("learner/replay_ratio")] == [3.6, 3.7, 3.8, 3.9, 4.0]
    assert [e.value for e in acc.Scalars("learner/holds")] == [2, 4, 6, 8, 10, 0]


def test_the_learner_board_holds_the_replay_ratio_limiters_figures(tmp_path: Path) -> None:
    """A real learner core held by its replay-ratio limiter: its stats' ratio, held share and holds are
    what the event file holds."""
    cfg = tiny_learner_config(200, batch_size=2, replay_ratio=2.0, pace_error_buffer=20.0)
    svc = LearnerCore(cfg, tmp_path)
    s = svc.learner.online.state_size
    svc.stats_due(0.0)  # starts the stats clock
    svc.ingest([codec.encode_experience("a0", random_sequences(4, cfg, s, seed=1))])  # 12 env steps
    assert not svc.pace(0.0).hold  # learning starts, within the buffer
    svc.ingest([codec.encode_experience("a0", random_sequences(10, cfg, s, seed=2))])  # 42: beyond it
    assert svc.pace(1.0).hold  # held from t = 1
    t = 1.0
    while svc.should_train():
        svc.train_once()
        t += 1.0
        svc.pace(t)  # released once the debt falls to half the buffer
    assert not svc.pace(t).hold and svc.limiter.holds == 1
    stats = svc.stats_due(20.0)
    assert stats is not None and stats.holds == 1 and stats.replay_ratio is not None
    assert 0.0 < stats.held_share < 1.0  # held for the first updates of these 20 s only
    board = tensorboard.LearnerBoard(tmp_path / "run")
    assert board.log(stats) == len(tensorboard.LEARNER_TAGS)
    board.close()
    acc = scalars(tmp_path / "run" / tensorboard.LEARNER_DIR)
    for tag, expected in (
        ("learner/replay_ratio", stats.replay_ratio),
        ("learner/held_share", stats.held_share),
        ("learner/holds", 1.0),
    ):
        (event,) = acc.Scalars(tag)
        assert event.step == svc.learner.updates and event.value == pytest.approx(expected, rel=1e-6), tag


def test_the_monitor_writes_its_board_without_torch(tmp_path: Path) -> None:
    code = f"""
import sys
from services.monitor import service
from services.monitor.board import MonitorBoard
board = MonitorBoard({str(tmp_path)!r}, min_period_s=0)
figures = dict(success_rate=0.5, mean_steps=20.0, mean_score=10.0, mean_kills=1.5, mean_health=40.0)
for n in (1, 2, 2, 3):  # the repeated step is skipped
    s = dict(train=figures, eval={{**figures, "success_rate": None}}, env_steps=100 * n, env_steps_per_s=50.0,
             actors_alive=2, time=1000.0 + n)
    board.log(s)
board.close()
assert "torch" not in sys.modules, "the monitor imported torch"
"""
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=60)
    acc = scalars(tmp_path / tensorboard.MONITOR_DIR)
    assert "eval/success_rate" not in acc.Tags()["scalars"]  # never known: never written
    assert set(acc.Tags()["scalars"]) == set(tensorboard.MONITOR_TAGS) - {"eval/success_rate"}
    assert [(e.step, e.value, e.wall_time) for e in acc.Scalars("env/actors_alive")] == [
        (100, 2.0, 1001.0),
        (200, 2.0, 1002.0),
        (300, 2.0, 1003.0),
    ]
    assert [e.value for e in acc.Scalars("eval/mean_health")] == [40.0, 40.0, 40.0]
    assert [e.value for e in acc.Scalars("train/mean_kills")] == [1.5, 1.5, 1.5]


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


@pytest.mark.timeout(120)
def test_monitor_and_learner_event_files_hold_the_tags(tmp_path: Path) -> None:
    endpoint = bus.free_tcp_endpoint()
    run_dir = tmp_path / "run"
    log = (tmp_path / "procs.log").open("w")

    def start(*args: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)

    procs = [start("-m", "services.router", "--listen", endpoint)]
    try:
        wait_port(endpoint)
        monitor = start(
            "-m", "services.monitor", "--connect", endpoint, "--run", RUN, "--run-dir", str(run_dir),
            "--http-port", "0", "--set", "monitor.period_s=0.2", "--set", "monitor.print_period_s=0",
        )  # fmt: skip
        procs.append(monitor)
        with bus.open_session(NetConfig(run=RUN, connect=[endpoint], connect_timeout_s=10)) as session:
            token = session.liveliness().declare_token(keys.alive(RUN, "actor", "a0"))
            beats = bus.json_publisher(session, keys.heartbeat(RUN, "actor", "a0"))
            episodes = bus.json_publisher(session, keys.episode(RUN, "a0"), block=True)
            deadline, first_summary = time.monotonic() + 60, None
            n = 0
            # Feed it until it has written summaries for 2.5 s (TensorBoard: at most a point a second).
            while time.monotonic() < deadline:
                n += 1
                beat = schema.Heartbeat("actor", "a0", env_steps=50 * n, steps_per_s=100.0)
                beats.put(codec.encode_heartbeat(beat))
                for mode in ("train", "eval"):
                    rec = schema.EpisodeRecord("a0", n, n % 2 == 0, 20, 80, 21.0, n, mode)
                    episodes.put(codec.encode_episode(rec))
                time.sleep(0.2)  # a feeding rate: summaries are written over 2.5 s of a live run
                if first_summary is None and (run_dir / "summary.json").is_file():
                    first_summary = time.monotonic()
                if first_summary is not None and time.monotonic() - first_summary > 2.5:
                    break
            token.undeclare()
        assert _stop(monitor) == 0  # SIGTERM: the writer is flushed and closed
    finally:
        for p in reversed(procs):
            _stop(p)
        log.close()

    board = tensorboard.LearnerBoard(run_dir)
    board.log(
        schema.LearnerStats(
            updates=5, updates_per_s=2.0, loss=0.3, mean_q=0.4, policy_lag=1.0, replay_ratio=4.0, holds=1
        )
    )
    board.close()

    acc = scalars(run_dir / tensorboard.MONITOR_DIR)
    logs = (tmp_path / "procs.log").read_text()[-3000:]
    assert set(acc.Tags()["scalars"]) == set(tensorboard.MONITOR_TAGS), logs
    eval_rate = acc.Scalars("eval/success_rate")
    assert len(eval_rate) >= 2 and all(0.0 <= e.value <= 1.0 for e in eval_rate)
    steps = [e.step for e in acc.Scalars("env/steps_per_s")]
    assert steps == sorted(set(steps)) and steps[-1] > 0  # stepped by env steps, one point per step
    assert acc.Scalars("train/mean_steps")[-1].value == 20.0

    mux = EventMultiplexer().AddRunsFromDirectory(str(run_dir))  # what `tensorboard --logdir RUN_DIR` does
    mux.Reload()
    seen = {run: set(tags) for run, tags in mux.PluginRunToTagToContent("scalars").items()}
    assert seen == {"tb/learner": set(tensorboard.LEARNER_TAGS), "tb/monitor": set(tensorboard.MONITOR_TAGS)}
    assert set(tensorboard.LEARNER_TAGS) == {
        "learner/loss", "learner/mean_q", "learner/updates_per_s", "learner/samples_per_s",
        "learner/replay_size", "learner/env_steps", "learner/policy_version", "learner/policy_lag",
        "learner/replay_ratio", "learner/held_share", "learner/holds",
    }  # fmt: skip  # the documented names (docs/dashboard.md): changing one breaks people's dashboards
    assert set(tensorboard.MONITOR_TAGS) == {
        "train/success_rate", "train/mean_steps", "train/mean_score", "eval/success_rate",
        "eval/mean_steps", "eval/mean_score", "env/steps_per_s", "env/actors_alive",
        "train/mean_kills", "train/mean_health", "eval/mean_kills", "eval/mean_health",
    }  # fmt: skip
