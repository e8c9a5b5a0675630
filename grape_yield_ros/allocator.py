"""The C allocator's settings for a process that handles a stream of frames.

Each depth frame allocates and frees some tens of arrays of one to several MB. glibc's malloc
adapts its thresholds as it goes: where it hands such a block back to the kernel (an mmap
freed, or the free top of a heap trimmed), the next frame's array of that size is new memory
again, every one of its pages a fault and a zeroing. Which frames do depends on the
allocation history (the worker thread's arena, the IR dome stage's small arrays), so the cost
comes and goes between sensors and runs.

:func:`keep_frame_buffers` fixes both thresholds: blocks up to ``MMAP_THRESHOLD`` come from
the heap, and up to ``TRIM_THRESHOLD`` of free memory at a heap's top stays with the process.
The memory a frame needs is then reused by the next without faults; the resident size stays
at the peak of the work (what a long run reaches anyway). The commands and the nodes call
it at start; a program that embeds the stages may call it too. Only glibc has ``mallopt``;
elsewhere (musl, macOS, Windows) nothing changes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging

#: allocations at most this large come from the heap, not a fresh mapping (bytes): a 16-level
#: curvature stack of a 640x576 map (23.6 MB) is one; a 12 MP colour image (36.6 MB) is not
MMAP_THRESHOLD = 32 * 1024 * 1024
#: free memory at a heap's top that is kept rather than handed back (bytes)
TRIM_THRESHOLD = 256 * 1024 * 1024

# glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_log = logging.getLogger(__name__)


@functools.cache
def keep_frame_buffers() -> bool:
    """Set glibc's mmap and trim thresholds (module docstring), once per process.

    Returns whether they are set (False where the C library has no ``mallopt``)."""
    ok = False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        mallopt = None
    if mallopt is not None:
        mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
        mallopt.restype = ctypes.c_int
        ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    _log.debug("malloc thresholds %s", "set" if ok else "left as they are (no glibc mallopt)")
    return ok
