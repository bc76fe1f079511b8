"""glibc allocator settings for processes that move megabyte-sized messages.

A 1 MB reply (an MPPI rollout query: 15 000 configurations × 9 links of distances and arg-mins)
is built, serialized and parsed through fresh buffers of ~0.5–1 MB. glibc serves those with mmap
(above its 128 KiB threshold) and unmaps them on free, so every message pays first-touch page
faults: serializing one took 1.1 ms on the 2-core CI VM against 0.25 ms with the buffers kept in
the heap (the same bytes). :func:`tune_allocator` raises the mmap threshold and keeps freed memory
for reuse (at most ``trim_mb`` MB idle before it is returned to the OS).

Services call it at start-up (``IDF_MALLOC_TUNE=0`` turns it off); a client process may call it
too. Elsewhere than Linux/glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3


@functools.cache  # once per process and settings: the services and the protocol helpers all call it
def tune_allocator(mmap_threshold_mb: int = 32, trim_mb: int = 256, top_pad_mb: int = 16) -> bool:
    """Apply the settings; True if glibc took them (False: not glibc, or turned off by env)."""
    if os.environ.get("IDF_MALLOC_TUNE", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        mallopt = libc.mallopt if libc is not None else None
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, mmap_threshold_mb << 20) == 1
    ok &= mallopt(_M_TRIM_THRESHOLD, trim_mb << 20) == 1
    ok &= mallopt(_M_TOP_PAD, top_pad_mb << 20) == 1
    return bool(ok)


__all__ = ["tune_allocator"]
