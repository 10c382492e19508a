"""The host-memory setting: a freed large block stays in the process (glibc only)."""

import json
import subprocess
import sys

import pytest

from patchalign import host_memory

glibc = pytest.mark.skipif(host_memory._glibc() is None, reason="needs glibc (mallopt, mallinfo2)")

# A 24 MiB tensor allocated, freed, allocated again. mallinfo2 says how much is mmapped while
# it lives (hblkhd) and how much free memory the heap holds after it is freed (fordblks), against
# before it. The heap is trimmed first (malloc_trim(0): at most a page stays free at its top):
# otherwise the block is carved partly out of the free top chunk the imports left, which
# `before` already counts as free, and the growth measured falls short of the block by that
# chunk's size (tens of KiB, varying from run to run with the imports' allocations), so the
# check failed intermittently while the block was in fact kept.
PROBE = r"""
import ctypes, json, sys
import torch
from patchalign import host_memory
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6"); libc.mallinfo2.restype = Info
applied = host_memory.retain_freed_memory() if sys.argv[1] == "on" else None
size = 24 << 20
libc.malloc_trim(0)
before = libc.mallinfo2()
x = torch.ones(size // 4); live = libc.mallinfo2(); del x
after = libc.mallinfo2()
print(json.dumps({"applied": applied, "mmapped_live": live.hblkhd - before.hblkhd,
                  "kept_free": after.fordblks - before.fordblks}))
"""


def probe(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc
def test_a_freed_24_mib_block_stays_in_the_heap_only_with_the_setting():
    size = 24 << 20
    default, kept = probe("off"), probe("on")
    # glibc's default: a first block this large is its own mmap, unmapped at free
    assert default["mmapped_live"] >= size and default["kept_free"] < size
    assert kept["applied"] is True
    assert kept["mmapped_live"] < size and kept["kept_free"] >= size


def test_thresholds_out_of_range_are_refused():
    with pytest.raises(ValueError, match="mmap_threshold"):
        host_memory.retain_freed_memory(mmap_threshold=64 << 20)
    with pytest.raises(ValueError, match="trim_threshold"):
        host_memory.retain_freed_memory(trim_threshold=0)
