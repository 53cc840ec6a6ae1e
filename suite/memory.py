"""Process-wide memory policy of training processes.

The framework's, not an algorithm's: the lockstep loop (:mod:`suite.batched`) sets it
for the process it trains in, and `suite bench` as that loop does.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3


def keep_freed_memory(threshold_bytes: int = 16 * 2**20) -> bool:
    """Ask glibc's malloc to keep freed blocks below ``threshold_bytes`` for reuse.

    Why: a batched step allocates and frees activations of up to a few MB dozens
    of times; glibc serves blocks that large with fresh ``mmap`` pages (or trims
    them off the heap top when freed), so every step would page-fault them in
    again. With the mmap and trim thresholds raised, freed blocks are reused. The
    threshold stays just above a step's largest activation, no higher: blocks below
    it come off the heap and are zeroed at once, so replay arrays below it would be
    resident from the start instead of as they fill. The measurements behind both
    are in docs/benchmarks.md.

    Process-wide and idempotent; it costs resident memory up to what a step peaks
    at. The same effect as the environment variables
    ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` / ``MALLOC_TOP_PAD_``.
    Returns False (and does nothing) where the C library is not glibc.
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    threshold = int(threshold_bytes)
    return bool(
        mallopt(_M_MMAP_THRESHOLD, threshold)
        and mallopt(_M_TRIM_THRESHOLD, 2 * threshold)
        and mallopt(_M_TOP_PAD, threshold)
    )
