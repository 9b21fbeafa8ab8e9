"""Keeping freed memory in the process during training (glibc's malloc).

A sparse network's training step allocates and frees the same large
feature matrices every iteration (tens of MB each at ScanNet sizes: 110k
voxels x 96 channels x 4 bytes is 42 MB). glibc serves blocks that large
with ``mmap`` and unmaps them on ``free``, so every step faults its pages
in, zeroed by the kernel, again (``bench/segment_step.py`` reports a
Res16UNet34C training step's time and page faults both ways). PyTorch's
CPU allocator keeps no cache of its own (its performance guide suggests
jemalloc or tcmalloc for this); setting glibc's own options needs no
preloaded library.

:func:`keep_freed_memory` is process-wide and lasts until the process ends:
the training loops call it (``keep_freed_memory`` in their configs, on by
default), library code that only evaluates or converts does not.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
# Free memory at the top of the heap is given back beyond this (bytes).
_TRIM_BYTES = 1 << 30

_kept = False


def keep_freed_memory() -> bool:
    """Make glibc's ``malloc`` serve every block from its heap (no ``mmap``)
    and keep up to 1 GiB of freed memory instead of returning it, so a
    loop's allocations reuse pages it has already touched.

    Returns True where it applied (Linux with glibc; idempotent), False
    elsewhere (macOS, Windows, musl), where nothing changes.
    """
    global _kept
    if _kept:
        return True
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(_M_MMAP_MAX, 0) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_BYTES) == 1
    except (OSError, AttributeError):
        return False
    _kept = ok
    return ok
