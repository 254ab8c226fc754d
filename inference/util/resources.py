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
