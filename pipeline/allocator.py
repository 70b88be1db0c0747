"""Keep freed memory in the process heap (glibc), so large tensor temporaries are reused.

The fitter and renderer create many temporaries of a few MB per torch op. glibc serves
blocks that large with mmap and returns them to the kernel on free (or trims the heap),
so every op page-faults fresh, zeroed pages: ~1M minor faults and ~1.5 s of system time
per 1,000 kang2018-gt fits, 10-13 % of the fit (measured with /usr/bin/time, see
docs/fitting.md). Raising the mmap and trim thresholds keeps those blocks in the heap;
the process then holds on to its peak heap size, which reconstruction bounds anyway.
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_THRESHOLD = 1 << 30  # 1 GiB: more than any single temporary
_applied = False


def keep_freed_memory() -> bool:
    """Apply the thresholds (Linux glibc); True when they were set, False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        # the process's own symbols include libc's: no library search (find_library would
        # run ldconfig in a subprocess at every start)
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    global _applied
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, _THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, _THRESHOLD))
    return _applied


def freed_memory_kept() -> bool:
    """Whether this process has the thresholds (``keep_freed_memory`` succeeded in it)."""
    return _applied
