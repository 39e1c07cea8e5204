"""The monitor's wall clock, which a fault injector can step, and the rule that liveness never reads it.

:func:`wall` is ``time.time()`` plus an offset in seconds read from the file named by the environment
variable :data:`OFFSET_FILE_ENV` (unset, missing or unreadable: no offset). The file is re-read when its
modification time or size changes, so a running process sees a step at once, as it would see an NTP
step or an operator's ``date -s``. Only display figures take this clock (a summary's ``time``,
``last_seen``); every age that judges liveness (heartbeat staleness, ``hung``, rates) is measured on
``time.monotonic()``, which no clock step moves.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

OFFSET_FILE_ENV = "NCPDOOM_CLOCK_OFFSET_FILE"


class SteppableClock:
    """``time.time()`` plus the offset held by a file (see the module's docstring)."""

    def __init__(self, path: str | os.PathLike[str] | None) -> None:
        self.path = Path(path) if path else None
        self._stamp: tuple[int, int] | None = None
        self.offset = 0.0

    def _refresh(self) -> None:
        if self.path is None:
            return
        try:
            st = self.path.stat()
        except OSError:
            self._stamp, self.offset = None, 0.0
            return
        stamp = (st.st_mtime_ns, st.st_size)
        if stamp == self._stamp:
            return
        self._stamp = stamp
        try:
            value = float(self.path.read_text().strip() or 0.0)
        except (OSError, ValueError):
            value = 0.0
        self.offset = value if math.isfinite(value) else 0.0

    def __call__(self) -> float:
        self._refresh()
        return time.time() + self.offset


_CLOCK = SteppableClock(os.environ.get(OFFSET_FILE_ENV))


def wall() -> float:
    """Unix seconds as this process's wall clock reads them (stepped by the offset file, if one is set)."""
    return _CLOCK()
