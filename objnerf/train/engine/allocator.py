"""Keep freed memory in the process instead of handing it back to the OS at every step.

glibc serves allocations over 32 MB (the 67 MB gradient of the hash tables, each step) with a
fresh ``mmap``, so every step paid for page faults and the kernel zeroing the pages: allocating
and zeroing that gradient took 18 to 21 ms here, against 3.5 to 4.6 ms in reused memory (about
10 % of a training step). :func:`reuse_freed_memory` makes glibc serve them from its heap and
not trim it; the process's peak memory is unchanged. A no-op where glibc is not the allocator.
"""

from __future__ import annotations

import ctypes
import functools
import sys

M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc's mallopt parameters (malloc.h)


@functools.cache
def reuse_freed_memory() -> bool:
    """True if glibc took the settings."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
