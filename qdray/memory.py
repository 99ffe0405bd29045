"""How the learner's process hands memory back to the operating system (glibc's malloc).

A population gradient step allocates and frees the same activations and gradients every step:
on ANT-MAZE's shapes each is several MB (four critics of 2,560 rows of width 256 are 10 MB). With
glibc's default settings a block that large is mapped fresh from the operating system
(``mmap``), handed back when freed (``munmap``) and faulted in again, page by page, on the next
step; the heap is also trimmed back when its free top grows past a limit. Measured on the
2-core AMD machine of docs/benchmarks.md, one process each way: ANT-MAZE's learner with a
shared batch made 1.65 M page faults over the same calls against 86,000 with the settings below
(124.8 against 95.6 ms a step); with per-actor batches 194,000-324,000 against 104,000-111,000,
and 0.95 of the time, within the spread between processes.

:func:`keep_freed_memory` sets two of malloc's parameters (``mallopt``) so that freed blocks
stay in the process and the next step reuses them: blocks up to 32 MiB come from the heap
(``M_MMAP_THRESHOLD``, glibc's largest allowed value; larger ones, such as a phase's batch
arrays, are still mapped and unmapped), and up to 1 GiB of free heap is kept before trimming
(``M_TRIM_THRESHOLD``). The process's resident memory then stays at its peak instead of falling
between steps. ``runtime.keep_freed_memory = false`` leaves glibc's defaults.
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # glibc's maximum on 64-bit (HEAP_MAX_SIZE / 2)
TRIM_THRESHOLD = 1 << 30

_applied = False


def keep_freed_memory() -> bool:
    """Sets malloc's mmap and trim thresholds for this process (once; later calls do nothing).

    Returns:
        True if the settings are in force (glibc on Linux), False where there is no glibc
        ``mallopt`` (macOS, musl) and nothing was changed.
    """
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mallopt returns 1 on success. The mmap threshold first: setting it also turns off glibc's
    # dynamic adjustment of both thresholds.
    _applied = (
        mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
        and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    )
    return _applied
