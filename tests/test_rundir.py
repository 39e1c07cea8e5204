"""One writer per run directory (common/rundir.py) and what a learner does with a run it cannot or
should not resume: another learner holds it, its checkpoint is of another model, its latest.pt is
damaged. Real learner processes (``python -m services.learner``) behind a real router, on real files."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from helpers import Feeds, UpProcess, cheap, ending, set_args
from processes import REPO, Procs, child_env, client, routed, wait_for

from common.config import load_config
from common.learning.checkpoint import (
    LATEST,
    CheckpointMisfit,
    checkpoint_dir,
    list_checkpoints,
    load_checkpoint,
    load_latest_checkpoint,
    load_version_mark,
    save_version_mark,
)
from common.learning.learner import LearnerCore
from common.rundir import EXIT_CANNOT_RESUME, EXIT_LOCKED, EXIT_MISFIT, LOCK_FILE, RunDirLock, RunDirLocked
from common.wire import codec
from services import bus

RUN = "rundirtest"
SETTINGS = cheap(RUN, learn={"device": "cpu"})


def tiny(**over: Any) -> Any:
    """The learner of :data:`SETTINGS` (the same sizes as the processes below), model ``gru`` unless told."""
    flat = {f"{s}.{k}": v for s, fields in SETTINGS.items() if s != "net" for k, v in fields.items()}
    return load_config(overrides={**flat, "model.name": "gru", **over}, environ={})


def learner_argv(run_dir: Path, endpoint: str, *extra: str) -> list[str]:
    return [
        "-m",
        "services.learner",
        "--connect",
        endpoint,
        "--run-dir",
        str(run_dir),
        *set_args(SETTINGS),
        *extra,
    ]


def run_learner(
    run_dir: Path, endpoint: str, *extra: str, timeout: float = 120
) -> subprocess.CompletedProcess[str]:
    """A learner that is expected to end by itself (it cannot start): its exit status and output."""
    argv = [sys.executable, *learner_argv(run_dir, endpoint, *extra)]
    return subprocess.run(
        argv, cwd=REPO, env=child_env("rundir"), capture_output=True, text=True, timeout=timeout
    )


def problem_lines(text: str) -> list[str]:
    return [
        ln for ln in text.splitlines() if " ERROR " in ln or "Traceback" in ln or ln.startswith("learner:")
    ]


HOLDER = textwrap.dedent(
    """
    import sys, time
    from common.rundir import RunDirLock
    RunDirLock(sys.argv[1], "holder").acquire()
    print("locked", flush=True)
    time.sleep(600)
    """
)


def test_a_second_writer_is_refused_and_a_killed_holder_leaves_no_stale_lock(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(tmp_path)], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "locked\n"
        with pytest.raises(RunDirLocked) as refused:
            RunDirLock(tmp_path, "second").acquire()
        assert refused.value.holder["pid"] == holder.pid
        assert f"pid {holder.pid} on host {socket.gethostname()}" in str(refused.value)
        holder.send_signal(signal.SIGKILL)  # no chance to clean up: the kernel drops the lock
        holder.wait(30)
        with RunDirLock(tmp_path, "third") as lock:
            assert lock.held and f'"pid": {os.getpid()}' in (tmp_path / LOCK_FILE).read_text()
            with pytest.raises(
                RunDirLocked
            ):  # one lock per open file: a second in this process is refused too
                RunDirLock(tmp_path, "fourth").acquire()
        RunDirLock(tmp_path, "after release").acquire().release()
    finally:
        holder.kill()
        holder.wait(30)
        holder.stdout.close()  # type: ignore[union-attr]


@pytest.fixture
def router(tmp_path: Path) -> Iterator[tuple[Procs, str, Path]]:
    """A router, and the run directory for the learners behind it."""
    with routed(tmp_path) as (procs, endpoint):
        yield procs, endpoint, tmp_path / "run"


@contextlib.contextmanager
def feeds_of(endpoint: str) -> Iterator[Feeds]:
    """The run's feeds, watched by the test's own session to the router at ``endpoint``."""
    with client(endpoint, RUN) as session:
        feeds = Feeds()
        feeds.subscribe(session, RUN)
        try:
            yield feeds
        finally:
            feeds.unsubscribe()


@pytest.mark.timeout(300)
def test_a_second_learner_on_a_run_exits_at_once_with_one_line_naming_the_holder(
    router: tuple[Procs, str, Path],
) -> None:
    procs, endpoint, run_dir = router
    first = procs.start("learner", *learner_argv(run_dir, endpoint))
    with feeds_of(endpoint) as feeds:
        wait_for(feeds.stats.latest, "the first learner's stats", 120, procs.logs)
        second = run_learner(run_dir, endpoint)
        out = second.stdout + second.stderr
        assert second.returncode == EXIT_LOCKED, out
        lines = problem_lines(out)
        assert len(lines) == 1 and "Traceback" not in out, out
        assert f"pid {first.pid} on host {socket.gethostname()}" in lines[0], out
        assert first.poll() is None, procs.log("learner")  # the holder trains on, untouched
        assert procs.stop("learner") == 0, procs.log("learner")
        again = procs.start("learner", *learner_argv(run_dir, endpoint))  # free again once it stopped
        wait_for(lambda: "learner up" in procs.log("learner"), "the next learner up", 120, procs.logs)
        assert again.poll() is None


def gru_run(run_dir: Path, checkpoints: int = 1) -> LearnerCore:
    """A run of a GRU learner with ``checkpoints`` checkpoints, 10 updates apart."""
    from helpers import random_sequences

    core = LearnerCore(tiny(), run_dir)
    cfg = core.cfg
    core.ingest([codec.encode_experience("a0", random_sequences(20, cfg, core.state_size, seed=3))])
    for _ in range(checkpoints):
        for _ in range(10):
            core.train_once()
        core.encode_weights()
        assert core.checkpoint() is not None
    return core


@pytest.mark.timeout(300)
def test_a_checkpoint_of_another_head_is_one_line_naming_both_never_a_traceback(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    gru_run(run_dir)
    with pytest.raises(CheckpointMisfit, match="model gru, configured: model ncp"):
        LearnerCore(tiny(**{"model.name": "ncp"}), run_dir)
    # the learner's own default head (ncp) on it: no router needed, it ends before connecting
    done = run_learner(run_dir, bus.free_tcp_endpoint())
    out = done.stdout + done.stderr
    assert done.returncode == EXIT_MISFIT and "Traceback" not in out, out
    (line,) = problem_lines(out)
    assert "model gru" in line and "model ncp" in line and '--set model.name="gru"' in line, line
    assert len(list_checkpoints(run_dir)) == 1 and not list(checkpoint_dir(run_dir).glob("*.corrupt-*"))
    with pytest.raises(
        CheckpointMisfit, match=r"trained on scenario basic .* refusing to resume it on take_cover"
    ):
        LearnerCore(tiny(**{"env.scenario": "take_cover"}), run_dir)
    # another size of the same head
    with pytest.raises(
        CheckpointMisfit,
        match=r"model gru \(model.hidden_size null\), configured: model gru \(model.hidden_size 7\)",
    ):
        LearnerCore(tiny(**{"model.hidden_size": 7}), run_dir)
    # the evaluation of it, told to build another head, says the same in one line
    latest = str(checkpoint_dir(run_dir) / LATEST)
    ev = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "eval",
            "--checkpoint",
            latest,
            "--tests",
            "0",
            "--set",
            "model.name=ncp",
        ],
        cwd=REPO,
        env=child_env("rundir"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert ev.returncode == 2 and "Traceback" not in ev.stderr, ev.stderr
    assert [ln for ln in ev.stderr.splitlines() if ln.startswith("eval:")] == ev.stderr.strip().splitlines()[
        -1:
    ]
    assert "model gru, configured: model ncp" in ev.stderr, ev.stderr


def damage(path: Path) -> None:
    """Flip bytes in the middle of a file, in place (a hard link to it sees the same damage)."""
    with open(path, "r+b") as f:
        f.seek(path.stat().st_size // 2)
        chunk = f.read(64)
        f.seek(-len(chunk), os.SEEK_CUR)
        f.write(bytes(b ^ 0xFF for b in chunk))


def test_none_loads_exits_4_and_moves_nothing(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    gru_run(run_dir, checkpoints=2)
    for p in [*list_checkpoints(run_dir)]:
        damage(p)
    before = sorted(p.name for p in checkpoint_dir(run_dir).iterdir())
    done = run_learner(run_dir, bus.free_tcp_endpoint(), "--set", 'model.name="gru"')
    assert done.returncode == EXIT_CANNOT_RESUME and "Traceback" not in done.stderr, done.stderr
    assert sorted(p.name for p in checkpoint_dir(run_dir).iterdir()) == before  # a second start says the same


@pytest.mark.timeout(300)
def test_a_damaged_latest_is_set_aside_and_the_learner_resumes_from_the_newest_older_one(
    router: tuple[Procs, str, Path],
) -> None:
    procs, endpoint, run_dir = router
    core = gru_run(run_dir, checkpoints=3)  # ckpt-10, ckpt-20, ckpt-30 = latest.pt (a hard link)
    save_version_mark(run_dir, core.policy_version + 5)  # published after the last checkpoint
    mark = load_version_mark(run_dir)
    del core
    damage(checkpoint_dir(run_dir) / LATEST)  # and so ckpt-30.pt, the same file
    procs.start("learner", *learner_argv(run_dir, endpoint, "--set", 'model.name="gru"'))
    with feeds_of(endpoint) as feeds:
        stats = wait_for(feeds.stats.latest, "the learner's stats", 120, procs.logs)
        assert stats.updates == 20 and stats.policy_version > mark, procs.log("learner")  # never back
        assert procs.procs["learner"].poll() is None
        log = procs.log("learner")
        moved = [ln for ln in log.splitlines() if "damaged checkpoint moved to" in ln]
        assert len(moved) == 2 and "Traceback" not in log, log  # latest.pt and ckpt-30.pt, a line each
        names = sorted(p.name for p in checkpoint_dir(run_dir).iterdir())
        assert [n.split(".corrupt-")[0] for n in names if ".corrupt-" in n] == ["ckpt-30.pt", LATEST], names
        assert [p.name for p in list_checkpoints(run_dir)] == ["ckpt-10.pt", "ckpt-20.pt"]
        assert os.path.samefile(checkpoint_dir(run_dir) / LATEST, checkpoint_dir(run_dir) / "ckpt-20.pt")
        assert procs.stop("learner") == 0, procs.log("learner")
        found = load_latest_checkpoint(run_dir)
        assert found is not None and found[0].name == LATEST
        assert load_checkpoint(found[0])["counters"]["policy_version"] > mark


@pytest.fixture
def up(tmp_path: Path) -> Any:
    yield from ending(UpProcess(tmp_path), UpProcess.close)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_up_does_not_restart_a_learner_that_cannot_fit_its_checkpoint(up: UpProcess) -> None:
    gru_run(up.run_dir)
    up.launch("--actors", "1", "--model", "ncp", "--max-minutes", "3", "--restarts", "3", *set_args(SETTINGS))
    assert up.finish(180) == 1, up.logs()
    out = up.output()
    assert "learner exited with 8, not restarted:" in out and "model gru" in out, up.logs()
    assert "restart 1 of 3" not in out and up.log("learner").count("cannot resume") == 1, up.logs()
    up.assert_clean()


def test_serial_refuses_a_run_a_learner_holds(tmp_path: Path) -> None:
    with RunDirLock(tmp_path, "ncpdoom learner"):
        done = subprocess.run(
            [sys.executable, "-m", "services.cli", "serial", "--run-dir", str(tmp_path), "--max-env-steps=1"],
            cwd=REPO,
            env=child_env("rundir"),
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert done.returncode == EXIT_LOCKED and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.strip().splitlines() == [
        f"ncpdoom serial: {tmp_path} is in use by ncpdoom learner pid {os.getpid()} on host "
        f"{socket.gethostname()}, since "
        + done.stderr.split(", since ")[1].split(";")[0]
        + "; give it another --run-dir"
    ]
    assert not (tmp_path / "checkpoints").exists()
