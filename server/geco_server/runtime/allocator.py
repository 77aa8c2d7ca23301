"""Keep large buffers in the C heap instead of mapping and unmapping them per request.

glibc serves allocations above ``M_MMAP_THRESHOLD`` (128 KiB at start, raised as mapped blocks
are freed) with a fresh ``mmap`` and returns them with ``munmap``; every page of such a block
is then a page fault and a zeroing on first touch. A camera view (150 KB), its float copy and
the encoder's feature maps are all above that, so each three-camera request took ~3,000 minor
faults (measured: 21.7 → 18.1 ms per in-process call once they are gone). ``keep_large_buffers``
raises the mmap threshold and the trim threshold with ``mallopt``, so freed blocks are reused.
The price is that the heap does not shrink below its peak (the trim threshold) until exit.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 * 2**20  # glibc's own upper bound for its dynamic threshold
TRIM_THRESHOLD_BYTES = 64 * 2**20


def keep_large_buffers() -> bool:
    """Apply the thresholds where the C library is glibc; whether they were applied."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    )
    log.debug("malloc thresholds %s", "raised" if applied else "left as they were")
    return applied
