"""Keep freed activation memory in the process (glibc malloc), which makes CPU training faster.

PyTorch's CPU allocator is plain malloc. glibc serves large blocks (an activation of a batch-512 EIT
is ~2 MB) by mmap and gives them back to the kernel on free, so every new tensor of every layer starts
with page faults that zero its pages (benchmarks/bench_attention.py measures the difference on an
EIT forward + backward). Raising the mmap and trim thresholds makes malloc reuse freed blocks instead. The
price: the process keeps its peak memory instead of returning it. ``hecrl-train``, ``hecrl-eval`` and
the benchmarks call ``tune_malloc()``; set HECRL_NO_MALLOC_TUNING=1 to opt out. Other platforms and
allocators are left alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
MMAP_THRESHOLD = 32 * 2**20  # glibc's maximum: blocks up to 32 MB come from the reusable heap
TRIM_THRESHOLD = 2**31 - 1  # never shrink the heap on free
TOP_PAD = 256 * 2**20  # grow the heap in large steps


def tune_malloc() -> bool:
    """Apply the thresholds above (Linux with glibc only); returns whether they were applied."""
    if os.environ.get("HECRL_NO_MALLOC_TUNING") or not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl or another libc without mallopt
        return False
    ok = all(
        mallopt(option, value) == 1
        for option, value in (
            (M_MMAP_THRESHOLD, MMAP_THRESHOLD),
            (M_TRIM_THRESHOLD, TRIM_THRESHOLD),
            (M_TOP_PAD, TOP_PAD),
        )
    )
    return ok
