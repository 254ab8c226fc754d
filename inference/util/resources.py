"""What a run cost: peak memory and the CPU time of forked workers (for the benchmarks and run reports)."""
from __future__ import annotations

import resource


def peak_rss_mib(children: bool = False) -> float:
    """Peak resident memory so far, MiB (Linux reports KiB): of this process, or of its largest finished child."""
    return resource.getrusage(resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF).ru_maxrss / 1024


def children_cpu_seconds() -> float:
    """User + system CPU time of the finished child processes (forked workers)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def reuse_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Serve large arrays from the reused heap instead of fresh pages (glibc ``mallopt``); False elsewhere.

    glibc maps every allocation above its mmap threshold (at most 32 MiB by default) to fresh pages and unmaps
    it when freed, so a batch's sample tensors (a 2048-window batch's float64 samples are ~160 MB) are faulted in and zeroed page
    by page every time (the speed results page). Raising the threshold, and the trim threshold with it, keeps freed
    blocks in the heap for the next batch. The CLI calls this once at start-up.
    """
    import ctypes
    import ctypes.util
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, threshold_bytes)) and bool(mallopt(M_TRIM_THRESHOLD, 2 * threshold_bytes))
