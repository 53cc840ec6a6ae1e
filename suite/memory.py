"""Process-wide memory policy of training processes."""

from __future__ import annotations

import ctypes
import ctypes.util

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3


def keep_freed_memory(threshold_bytes: int = 16 * 2**20) -> bool:
    """Ask glibc's malloc to keep freed blocks below ``threshold_bytes`` for reuse.

    Why: a batched step allocates and frees activations of about 0.3-1.3 MB
    (K * B * width floats) dozens of times. glibc serves blocks that large
    with fresh ``mmap`` pages (or trims them off the heap top when freed), so
    every step page-faults them in again: measured about 1000 minor faults
    and 1.3 ms of system time in a 10 ms K = 5 SAC step on CPU. With the mmap
    and trim thresholds raised, freed blocks are reused and the faults vanish.

    Process-wide and idempotent; costs resident memory up to what the step
    peaks at (a few MB here). Not higher: blocks below the threshold come off
    the heap and are zeroed at once, so replay arrays below it are resident
    from the start instead of as they fill (at 64 MB a K = 5 DS-AHP-SAC batch
    held 930 MB at construction; at 16 MB, 160 MB; the largest activation of
    a batched step, CVPO's K x B x samples x 64 floats at K = 5, is 10.5 MB). Same effect as the environment variables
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
