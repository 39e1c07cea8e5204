"""common/atomic.py on real files: the target is the old file or the new one, never half, and a failed
write leaves neither a changed target nor a temporary file behind."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import BinaryIO

import pytest

from common import atomic

REPO = Path(__file__).resolve().parents[1]


def names(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


@pytest.mark.parametrize("durable", [True, False])
def test_write_replaces_the_file_and_leaves_no_temporary(tmp_path: Path, durable: bool) -> None:
    target = tmp_path / "summary.json"
    atomic.write_text_atomic(target, "first\n", durable=durable)
    atomic.write_text_atomic(target, "second ü\n", durable=durable)
    assert target.read_text(encoding="utf-8") == "second ü\n"
    atomic.write_bytes_atomic(target, b"\x00\x01", durable=durable)
    assert target.read_bytes() == b"\x00\x01" and names(tmp_path) == ["summary.json"]


def test_a_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "config.json"
    target.write_text("old")

    def half_then_fail(f: BinaryIO) -> None:
        f.write(b"ne")
        raise RuntimeError("the writer broke")

    with pytest.raises(RuntimeError, match="the writer broke"):
        atomic.atomic_write(target, half_then_fail)
    assert target.read_text() == "old" and names(tmp_path) == ["config.json"]


def test_mode_is_set_from_the_start_whatever_the_umask(tmp_path: Path) -> None:
    target = tmp_path / "password"
    old = os.umask(0o700)  # a umask that would take even the owner's bits away
    try:
        atomic.write_text_atomic(target, "s3cret", mode=0o600)
    finally:
        os.umask(old)
    assert stat.S_IMODE(target.stat().st_mode) == 0o600 and target.read_text() == "s3cret"


def test_temporary_names_carry_the_pid_and_differ(tmp_path: Path) -> None:
    a, b = atomic.temp_path(tmp_path / "x.pt"), atomic.temp_path(tmp_path / "x.pt")
    assert a != b and a.parent == tmp_path
    m = atomic.TEMP_RE.match(a.name)
    assert m is not None and int(m.group(1)) == os.getpid()


KILLED_WRITER = textwrap.dedent(
    """
    import os, signal, sys
    from common import atomic

    def die(f):
        f.write(b"half")
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    atomic.atomic_write(sys.argv[1], die)
    """
)


def test_a_killed_writers_temporary_is_removed_later_and_a_live_ones_is_kept(tmp_path: Path) -> None:
    target = tmp_path / "ckpt.pt"
    target.write_bytes(b"complete")
    proc = subprocess.run(
        [sys.executable, "-c", KILLED_WRITER, str(target)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        timeout=60,
    )
    assert proc.returncode == -9, proc.stderr.decode()
    (dead,) = [p for p in tmp_path.iterdir() if atomic.TEMP_RE.match(p.name)]
    assert target.read_bytes() == b"complete"  # the killed writer changed nothing a reader sees
    mine = atomic.temp_path(target)  # this process is alive: its temporary stays
    mine.write_bytes(b"in progress")
    assert atomic.remove_stale_temps(tmp_path) == [dead]
    assert names(tmp_path) == sorted(["ckpt.pt", mine.name])


def test_fsync_dir_tolerates_what_cannot_be_fsynced(tmp_path: Path) -> None:
    atomic.fsync_dir(tmp_path)
    atomic.fsync_dir(tmp_path / "missing")  # no error: best effort
