"""Freed heap memory handed back to the system (glibc's `malloc_trim`; nothing elsewhere).

A long run frees per-frame buffers of every size; glibc keeps the freed blocks for reuse, so the
resident size climbs with the largest working set seen even where nothing is leaked
(docs/PERFORMANCE.md, "Memory over a long run"). The pipeline trims after each checkpoint.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _libc():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return libc if libc is not None and hasattr(libc, "malloc_trim") else None


def release_free_memory() -> bool:
    """Return the heap's free pages to the system; False where the C library cannot."""
    libc = _libc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True
