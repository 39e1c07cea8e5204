"""A full disk under a training learner, for real: its run directory is a 16 MiB tmpfs of its own.

The learner process runs in a private mount namespace (tests/smallfs.py) with the tmpfs over its run
directory; an actor feeds it through a real router. The test fills that filesystem from outside (through
``/proc/PID/root``) until the kernel says ENOSPC, checks what the learner does while it is full, then
frees it. docs/reliability.md, "A full disk".
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import pytest
import smallfs
from helpers import spawn
from processes import Collector, Procs, child_env, wait_for

from common.config import NetConfig
from common.learning.checkpoint import LATEST, checkpoint_dir, load_checkpoint, load_version_mark
from common.wire import codec, keys
from services import bus

RUN = "diskfull"
SIZE_KIB = 16 * 1024
CHEAP = [
    "env.timeout_tics=120",
    "replay.seq_len=6",
    "replay.min_size=8",
    "replay.capacity=400",
    "learn.batch_size=4",
    "learn.replay_ratio=2.0",
    "learn.publish_every=2",
    "learn.checkpoint_every_s=1.5",
    "actor.envs=1",
    "actor.send_sequences=2",
    f"net.run={RUN}",
]


def other_tracebacks(log: str) -> list[str]:
    """Tracebacks in a log other than TensorBoard's event-writer thread dying on ENOSPC.

    That one is known and not the learner's: tensorboard's EventFileWriter thread ends on its first
    failed write and prints its traceback; common/metrics/tensorboard.py then logs each later write as
    refused, and the
    learner's TensorBoard scalars stop for the rest of the process (docs/reliability.md, "A full disk").
    """
    blocks = log.split("Traceback (most recent call last):")[1:]
    known = ("tensorboard/summary/writer/event_file_writer.py", "OSError: [Errno 28] No space left on device")
    return [b[:400] for b in blocks if not all(k in b for k in known)]


def test_a_full_run_volume_keeps_the_last_good_checkpoint_and_training_goes_on(
    tmp_path: Path, procs: Procs
) -> None:
    if (why := smallfs.unavailable()) is not None:
        pytest.skip(f"no small real filesystem to fill: {why}")
    if smallfs.in_user_namespace():
        pytest.skip("needs root: in a user namespace zenoh's shared memory loses the learner's experience")
    endpoint = bus.free_tcp_endpoint()
    sets = [a for s in CHEAP for a in ("--set", s)]
    procs.start("router", "-m", "services.router", "--listen", endpoint)
    wait_for(lambda: "router listening on" in procs.log("router"), "the router", 30, procs.logs)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    argv = [sys.executable, "-m", "services.learner", "--connect", endpoint, "--run-dir", str(run_dir), *sets]
    learner = spawn(smallfs.command(run_dir, SIZE_KIB, argv), procs.log_path("learner"), child_env(procs.tag))
    procs.procs["learner"] = learner  # stopped with the rest
    procs.start("actor", "-m", "services.actor", "--connect", endpoint, "--id", "actor-0", *sets)
    inside = smallfs.seen_from_outside(learner.pid, run_dir)  # the learner's tmpfs, as the test sees it
    latest = checkpoint_dir(inside) / LATEST
    stats = Collector(codec.decode_stats)

    def alive() -> None:
        assert learner.poll() is None and procs.procs["actor"].poll() is None, procs.logs()

    def latest_updates() -> int | None:
        alive()
        try:
            return int(load_checkpoint(latest)["counters"]["updates"])
        except Exception:  # not there yet, or replaced while being read
            return None

    def updates() -> int:
        last = stats.latest()
        return last.updates if last is not None else 0

    with bus.open_session(NetConfig(run=RUN, connect=[endpoint])) as session:
        sub = session.declare_subscriber(keys.stats(RUN), stats)
        wait_for(lambda: (latest_updates() or 0) > 0, "a checkpoint with updates", 180, procs.logs)

        # Fill the learner's disk until the kernel refuses a byte (asserted ENOSPC inside fill()).
        filler = inside / "filler"
        filled = smallfs.fill(filler)
        t_full, updates_full, mark_full = time.monotonic(), updates(), load_version_mark(inside)
        failing = "not written to"
        line = wait_for(
            lambda: next((ln for ln in procs.log("learner").splitlines() if failing in ln), None),
            "the learner saying the disk is full",
            30,
            procs.logs,
        )
        good = latest_updates()
        assert good is not None and good > 0
        assert "the disk is full (No space left on device)" in line, line
        assert f"{run_dir}/checkpoints/latest.pt = ckpt-{good}.pt ({good} updates" in line, line
        assert "training goes on, next try in 1.5 s" in line, line

        # Full: it keeps training and publishing, retries each interval, and latest.pt stays the good one.
        wait_for(lambda: procs.log("learner").count(failing) >= 3, "three failed tries", 60, procs.logs)
        wait_for(lambda: updates() > updates_full + 20, "training while the disk is full", 120, procs.logs)
        assert latest_updates() == good
        names = sorted(p.name for p in checkpoint_dir(inside).iterdir())
        assert LATEST in names and f"ckpt-{good}.pt" in names and not any(".tmp-" in n for n in names), names
        assert json.loads((inside / "config.json").read_text())["net"]["run"] == RUN
        mark_during = load_version_mark(inside)
        assert mark_during > mark_full, (mark_full, mark_during)  # the mark, rewritten in place, follows
        newest = stats.latest()
        assert newest is not None
        assert newest.policy_version <= load_version_mark(inside)  # marked before published
        full_s = time.monotonic() - t_full
        tries = procs.log("learner").count(failing)

        # Room again: the next interval's checkpoint is written and becomes latest.
        filler.unlink()
        wait_for(
            lambda: "written: the disk took it again" in procs.log("learner"),
            "a checkpoint again",
            30,
            procs.logs,
        )
        wait_for(lambda: (latest_updates() or 0) > good, "latest.pt newer than the good one", 30, procs.logs)
        sub.undeclare()

    # Stopped while the disk is full again: the last checkpoint cannot be written, it says so and exits 0;
    # latest.pt is still the one written once there was room (the disk is full: nothing can replace it).
    before = procs.log("learner").count(failing)
    smallfs.fill(filler)
    wait_for(lambda: procs.log("learner").count(failing) > before, "full again", 30, procs.logs)
    last_good = wait_for(latest_updates, "latest.pt readable", 10, procs.logs)
    assert procs.stop("learner", sig=signal.SIGTERM, timeout=60) == 0, procs.log("learner")
    final = [ln for ln in procs.log("learner").splitlines() if failing in ln][-1]
    assert final.endswith("; stopping without it") and f"= ckpt-{last_good}.pt" in final, final
    assert not other_tracebacks(procs.log("learner")), procs.log("learner")
    print(
        f"disk-figure: {filled / 2**20:.1f} MiB filled; {full_s:.1f} s full: {tries} checkpoint tries "
        f"refused, updates {updates_full} -> {updates()} meanwhile, latest.pt stayed ckpt-{good}.pt, "
        f"version mark {mark_full} -> {mark_during}"
    )
