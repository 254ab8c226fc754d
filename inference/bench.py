"""Speed benchmarks (``osp-pyro bench ...``): each returns a dict of figures; the CLI prints it and a JSON line."""
from __future__ import annotations

import resource
import time

import torch


def peak_rss_mib(children: bool = False) -> float:
    """Peak resident memory so far, MiB (Linux reports KiB): of this process, or of its largest finished child."""
    return resource.getrusage(resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF).ru_maxrss / 1024


def children_cpu_seconds() -> float:
    """User + system CPU time of the finished child processes (forked workers)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def set_threads(args) -> int:
    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)
    return torch.get_num_threads()


def bench_data(args) -> dict:
    """Load all 28 native DUT clips (correct vehicle timing) and the 10 Hz copy, and build every window."""
    from osp_pyro.data import data_root, dut_10hz_path, load, make_windows
    set_threads(args)
    t0 = time.perf_counter()
    native = make_windows(load(data_root() / "dut", "dut"))
    t1 = time.perf_counter()
    copy = make_windows(load(dut_10hz_path(), "tt"))
    t2 = time.perf_counter()
    return {"seconds": round(t1 - t0, 3), "dut_native_seconds": round(t1 - t0, 3),
            "tt_copy_seconds": round(t2 - t1, 3),
            "dut_native_pedestrian_windows": len(native), "tt_pedestrian_windows": len(copy),
            "tt_windows": int(len(copy.scenes)), "threads": torch.get_num_threads(),
            "peak_rss_mib": round(peak_rss_mib(), 1)}


def bench_model(args) -> dict:
    from .model_bench import run
    return run(args)


def bench_fit(args) -> dict:
    from .fit_cmd import bench
    return bench(args)


def bench_predict(args) -> dict:
    from .importance import bench
    return bench(args)


def bench_svi(args) -> dict:
    from .guides import bench
    return bench(args)
