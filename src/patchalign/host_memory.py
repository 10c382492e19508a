"""Keep freed host memory in the process (glibc), so that large CPU tensors reuse warm pages.

A CPU training step allocates and frees many tensors of several MiB (the region PointNet's
activations are tens of MiB). By default glibc serves a block above its (dynamic) mmap threshold
with a fresh ``mmap`` and gives it back at ``free``, and it returns the top of its heap to the
kernel once more than its trim threshold is free there: either way the next step writes to
fresh pages, one page fault and one zeroed 4 KiB page at a time. Raising the mmap threshold to
glibc's largest (32 MiB on 64-bit) and the trim threshold to 2 GiB keeps those pages in the
process. Nothing computed changes; the process keeps its peak heap instead of shrinking after it
(docs/experiments/speed-metaworld-train-throughput.md, the
allocator measurement at a747f2d).

Only glibc has ``mallopt`` with these meanings; elsewhere (macOS, musl, Windows) this does nothing.
"""

from __future__ import annotations

import ctypes
import logging
import platform
import sys

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD = -1  # glibc <malloc.h>
M_MMAP_THRESHOLD = -3
LARGEST_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's HEAP_MAX_SIZE / 2 on 64-bit: mallopt refuses more
TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int


def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return None
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def retain_freed_memory(mmap_threshold: int = LARGEST_MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Serve blocks up to ``mmap_threshold`` bytes from the heap and keep up to ``trim_threshold``
    freed bytes at its top; returns whether glibc took both settings (False off glibc).

    Process-wide and lasting: call it once at start-up (the trainer does, on CPU). Forked worker
    processes inherit it.
    """
    if not 0 < mmap_threshold <= LARGEST_MMAP_THRESHOLD:
        raise ValueError(f"mmap_threshold must be in (0, {LARGEST_MMAP_THRESHOLD}] bytes, got {mmap_threshold}")
    if not 0 < trim_threshold <= TRIM_THRESHOLD:
        raise ValueError(f"trim_threshold must be in (0, {TRIM_THRESHOLD}] bytes, got {trim_threshold}")
    libc = _glibc()
    if libc is None:
        log.debug("not glibc: host memory allocator left at its defaults")
        return False
    ok = libc.mallopt(M_MMAP_THRESHOLD, mmap_threshold) == 1 and libc.mallopt(M_TRIM_THRESHOLD, trim_threshold) == 1
    if not ok:
        log.warning("glibc refused mallopt(mmap_threshold=%d, trim_threshold=%d): freed host memory may "
                    "still go back to the kernel", mmap_threshold, trim_threshold)
    return ok
