"""This machine's own limits, measured: sgemm GFLOP/s and memory bandwidth (``make bench``'s
``machine.*`` figures), so that every speed figure is also a ratio to what the machine can do.

* :func:`sgemm_gflops`: a float32 2048 x 2048 matrix product through torch (MKL / OpenBLAS), at
  ``threads`` threads: 2 n^3 floating-point operations per product;
* :func:`memory_gbps`: a copy of a 256 MiB float32 array into another (numpy ``copyto``, one
  thread): bytes read + bytes written per second.

Both are medians over ``repeats`` after a warm-up.  A shared machine's figures move with its load;
ratios are best taken against a reference measured in the same round (see the depth bench).

:func:`keep_freed_memory` is the one process setting exaug makes for speed (every CLI command and
every worker calls it): it changes where memory comes from, never a value.
"""

from __future__ import annotations

import ctypes
import os
import sys
import time

import numpy as np

SGEMM_N = 2048


def _median_s(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_HEAP_KEPT = False


def keep_freed_memory(mmap_threshold: int = 256 << 20, trim_threshold: int = 1 << 30) -> bool:
    """Let glibc's malloc serve blocks up to ``mmap_threshold`` bytes from its heap and keep up to
    ``trim_threshold`` freed bytes there, rather than map each large block on allocation and unmap
    it on free.  Returns whether the setting took (False off glibc).  Idempotent.

    Why: torch allocates every operator's output afresh, and with glibc's default (blocks above
    128 KiB - 32 MiB mapped one by one) each batch's activations are new pages that fault in again:
    the depth network (``small``, batch 16, 416x128, one thread) ran 32 ms/frame mapped and 26 kept,
    the same bytes.  The cost is a process holding on to its peak heap until it exits.
    """
    global _HEAP_KEPT
    if _HEAP_KEPT:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) and \
            bool(libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
    except (OSError, AttributeError):  # musl or no libc.so.6: nothing to set
        return False
    _HEAP_KEPT = ok
    return ok


def sgemm_gflops(threads: int | None = None, n: int = SGEMM_N, repeats: int = 3) -> float:
    """GFLOP/s of an n x n float32 matrix product at ``threads`` threads (default: torch's setting)."""
    import torch  # lazy: loads torch (machine facts are read without it)

    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        g = torch.Generator().manual_seed(0)
        a = torch.randn(n, n, generator=g)
        b = torch.randn(n, n, generator=g)
        c = torch.empty(n, n)
        return 2 * n ** 3 / _median_s(lambda: torch.mm(a, b, out=c), repeats) / 1e9
    finally:
        torch.set_num_threads(before)


def memory_gbps(mib: int = 256, repeats: int = 3) -> float:
    """GB/s (1e9 bytes) read + written by one thread copying ``mib`` MiB between two arrays."""
    n = mib * 2 ** 20 // 4
    src = np.ones(n, np.float32)
    dst = np.zeros(n, np.float32)
    return 2 * src.nbytes / _median_s(lambda: np.copyto(dst, src), repeats) / 1e9


def bench() -> dict:
    """``make bench``'s ``machine.*``: sgemm at torch's threads and at one, memory bandwidth, load."""
    import torch  # lazy: loads torch (machine facts are read without it)

    threads = torch.get_num_threads()
    return {"sgemm_gflops": round(sgemm_gflops(threads), 1), "sgemm_threads": threads,
            "sgemm_gflops_1_thread": round(sgemm_gflops(1), 1), "memory_gbps": round(memory_gbps(), 2),
            "load_avg": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


__all__ = ["bench", "keep_freed_memory", "memory_gbps", "sgemm_gflops"]
