"""glibc malloc thresholds sized for the planner's arrays (Linux; a no-op elsewhere).

A plan allocates and frees a few hundred numpy arrays of 0.1-1 MB ((S, 31, 2) float64 is 200 KB
at 400 samples). With glibc's defaults such arrays are either mmap'ed (above the 128 KB
threshold) or carved from the heap top, which ``free`` trims back to the kernel once more than
the trim threshold is free; either way every plan faults the same pages in again. glibc raises
both thresholds by itself after it frees a larger mmap'ed block, so whether a process pays
depends on its history: measured with ``bench/planner.py``'s scenes without agents (nothing big
allocated yet), 500-2100 page faults per plan and 2-6 ms of a 7-13 ms plan at 400-900 samples,
none once a plan with agents had run. :func:`tune_malloc` fixes the thresholds instead
(``MMAP_THRESHOLD``, ``TRIM_THRESHOLD``): arrays below 4 MB come from the heap and up to 32 MB
of freed heap stays mapped for the next plan (the resident size may stay up to that much higher).
``RISKMAP_MALLOC_TUNE=0`` leaves glibc's defaults alone.
"""

from __future__ import annotations

import ctypes
import os
import sys

ENV_VAR = "RISKMAP_MALLOC_TUNE"
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD = 4 << 20  # bytes: larger blocks are mmap'ed
TRIM_THRESHOLD = 32 << 20  # bytes of free heap top kept before it is returned to the kernel


def tune_malloc(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> str:
    """Set glibc's mmap and trim thresholds (bytes) for this process; returns what was done
    (``"tuned (...)"``, or why not: not Linux / glibc, or ``RISKMAP_MALLOC_TUNE=0``)."""
    if os.environ.get(ENV_VAR, "1").strip() == "0":
        return f"glibc defaults ({ENV_VAR}=0)"
    if not sys.platform.startswith("linux"):
        return "glibc defaults (not Linux)"
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return "glibc defaults (no mallopt in this C library)"
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    if mallopt(M_MMAP_THRESHOLD, mmap_threshold) != 1:
        return "glibc defaults (mallopt refused the mmap threshold)"
    if mallopt(M_TRIM_THRESHOLD, trim_threshold) != 1:
        return "mmap threshold set, trim threshold refused"
    mb = (mmap_threshold >> 20, trim_threshold >> 20)
    return f"tuned (mmap threshold {mb[0]} MB, trim threshold {mb[1]} MB)"


__all__ = ["ENV_VAR", "MMAP_THRESHOLD", "TRIM_THRESHOLD", "tune_malloc"]
