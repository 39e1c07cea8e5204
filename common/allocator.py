"""Keep the learner's large tensor buffers in the process instead of returning them to the OS.

glibc serves allocations above its mmap threshold with a fresh ``mmap`` and unmaps them on free, and
trims the top of its heap when more than the trim threshold is free there. A learner update allocates
and frees the same few tensors of 1-12 MB every time, and in the learner process (a replay of a few
hundred MB beside them) glibc's own adjustment of those thresholds did not keep them: each update
touched fresh pages, about 1,700 page faults, 20-30% of an update's time on the CPU (counted with
``getrusage``; a short script running the same update alone had none). With both thresholds at 1 GiB,
freed buffers stay on malloc's free lists and the next update reuses them. The cost: the heap keeps
its peak size (about one update's working set, ~100 MB) instead of shrinking between updates.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging

log = logging.getLogger("ncpdoom.allocator")

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
KEEP_BYTES = 1 << 30  # buffers below this size are reused, never unmapped


@functools.cache
def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once); False where the C library is not
    glibc (musl, macOS) or refuses: nothing changes there."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    ok = bool(mallopt(_M_MMAP_THRESHOLD, KEEP_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, KEEP_BYTES))
    if not ok:
        log.debug("mallopt refused the thresholds: freed buffers may still be unmapped")
    return ok
