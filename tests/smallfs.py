"""A real, small filesystem for disk-full tests: a tmpfs of a few MiB, mounted in a private namespace.

:func:`command` wraps a command in ``unshare --mount`` as root, else in ``unshare --user
--map-root-user --mount`` (where unprivileged user namespaces are allowed), so the tmpfs is mounted over
``mountpoint`` for that process only: nothing is mounted on the host, the
shared disk is never filled, and the mount goes away with the process. From outside, the process's
view is ``/proc/PID/root`` (:func:`seen_from_outside`), which is how a test fills its disk while it runs.
:func:`unavailable` says why none of this works here (then the tests skip with that one line).
"""

from __future__ import annotations

import errno
import functools
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

_MOUNT = 'mount -t tmpfs -o "size=$1" ncpdoom-smallfs "$2" && shift 2 && exec "$@"'
_AS_ROOT = ["unshare", "--mount"]
_AS_USER = ["unshare", "--user", "--map-root-user", "--mount"]


@functools.cache
def _prefix() -> list[str] | str:
    """The unshare command line that can mount a tmpfs here, or why there is none."""
    if shutil.which("unshare") is None:
        return "no `unshare` command (util-linux)"
    errors = []
    with tempfile.TemporaryDirectory() as d:
        for prefix in [_AS_ROOT, _AS_USER] if os.geteuid() == 0 else [_AS_USER]:
            argv = [*prefix, "sh", "-c", _MOUNT, "sh", "64k", d, "true"]
            try:
                done = subprocess.run(argv, capture_output=True, text=True, timeout=20)
            except (OSError, subprocess.TimeoutExpired) as exc:
                errors.append(str(exc))
                continue
            if done.returncode == 0:
                return prefix
            errors.append((done.stderr.strip() or f"exit {done.returncode}").splitlines()[-1])
    return "cannot mount a tmpfs in a private mount namespace here: " + "; ".join(errors)


def unavailable() -> str | None:
    """None if :func:`command` works on this machine, else the reason in one line."""
    found = _prefix()
    return found if isinstance(found, str) else None


def in_user_namespace() -> bool:
    """Whether :func:`command` needs a user namespace here (not root). Zenoh's shared-memory transport
    (on by default for messages over 3 KiB between processes of one host) then loses large messages
    between that process and the others (a 100 KB put never arrives); a test that needs them
    skips."""
    return _prefix() == _AS_USER


def command(mountpoint: Path, size_kib: int, argv: list[str]) -> list[str]:
    """``argv`` run with a fresh ``size_kib`` KiB tmpfs over ``mountpoint`` (which must exist)."""
    prefix = _prefix()
    if isinstance(prefix, str):
        raise RuntimeError(prefix)
    return [*prefix, "sh", "-c", _MOUNT, "sh", f"{size_kib}k", str(mountpoint), *argv]


def seen_from_outside(pid: int, path: Path) -> Path:
    """``path`` as process ``pid`` sees it (inside its mount namespace)."""
    return Path(f"/proc/{pid}/root") / Path(path).resolve().relative_to("/")


def fill(path: Path, leave_kib: int = 0) -> int:
    """Write ``path`` until the filesystem says ENOSPC (asserted: a real full disk), then give back
    ``leave_kib`` KiB of it; return the bytes the file holds."""
    chunk = b"\0" * 65536
    written = 0
    with open(path, "wb", buffering=0) as f:
        while True:
            try:
                written += f.write(chunk)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, f"filling {path}: {exc!r}, not ENOSPC"
                break
        os.fsync(f.fileno())
        if leave_kib:
            written = max(0, written - leave_kib * 1024)
            f.truncate(written)
    return written
