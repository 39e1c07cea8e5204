"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Every writer here writes a temporary file in the target's own directory (a rename is only atomic within
one filesystem), named ``.NAME.tmp-PID-HEX`` so that :func:`remove_stale_temps` can tell a dead
writer's leftovers from a live one's, then ``os.replace``s it over the target. ``durable=True`` (the
default) also flushes and fsyncs the file before the rename and fsyncs the directory after it, so the
new file survives a power loss, not only a killed process; ``durable=False`` is for files rewritten
every second or so (a summary), where the page cache is enough and an fsync each time is not free.
On any failure the temporary file is removed and the target is left as it was.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

TEMP_RE = re.compile(r"^\..+\.tmp-(\d+)-[0-9a-f]+$")


def temp_path(path: Path) -> Path:
    """A fresh temporary name next to ``path``, carrying this process's pid (see :data:`TEMP_RE`)."""
    return path.parent / f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"


def fsync_dir(directory: Path) -> None:
    """fsync a directory (a rename in it is then durable); a no-op where the filesystem refuses."""
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def temporary(path: Path) -> Iterator[Path]:
    """A fresh temporary name next to ``path`` for the block, removed if the block raises."""
    tmp = temp_path(path)
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def atomic_write(
    path: str | Path,
    write: Callable[[BinaryIO], object],
    *,
    durable: bool = True,
    mode: int | None = None,
) -> None:
    """Call ``write`` on a temporary binary file and move it over ``path``.

    ``mode``: create the file with these permission bits from the start (it is never briefly more
    open than that, whatever the umask), e.g. 0o600 for a password.
    """
    path = Path(path)
    with temporary(path) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 if mode is None else mode)
        with os.fdopen(fd, "wb") as f:
            if mode is not None:
                os.fchmod(f.fileno(), mode)  # what the umask took away
            write(f)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    if durable:
        fsync_dir(path.parent)


def write_bytes_atomic(
    path: str | Path, data: bytes, *, durable: bool = True, mode: int | None = None
) -> None:
    """:func:`atomic_write` of ``data``."""
    atomic_write(path, lambda f: f.write(data), durable=durable, mode=mode)


def write_text_atomic(path: str | Path, text: str, *, durable: bool = True, mode: int | None = None) -> None:
    """:func:`atomic_write` of ``text``, UTF-8."""
    write_bytes_atomic(path, text.encode(), durable=durable, mode=mode)


def remove_stale_temps(directory: Path) -> list[Path]:
    """Delete the temporary files in ``directory`` left by writers that died mid-write (their pid is no
    longer alive; another user's live process is left alone); returns what was removed."""
    removed = []
    for p in directory.iterdir():
        m = TEMP_RE.match(p.name)
        if not m or int(m.group(1)) == os.getpid():
            continue
        try:
            os.kill(int(m.group(1)), 0)
        except ProcessLookupError:
            with contextlib.suppress(OSError):
                p.unlink()
                removed.append(p)
        except PermissionError:
            pass  # alive, someone else's
    return removed
