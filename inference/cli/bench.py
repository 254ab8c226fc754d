"""Speed benchmarks (``osp-pyro bench ...``): each returns a dict of figures; the CLI prints it and a JSON line."""
from __future__ import annotations

import os
import time

import numpy as np
import torch

from inference.cli.validate import bench_inference  # noqa: F401  (the lab's table, issue 28: cmd_bench finds it by name)
from inference.util import kernels
from inference.util.resources import children_cpu_seconds, peak_rss_mib


def set_threads(args) -> int:
    """``--threads`` (None: torch's choice) applied to this process; the count in force."""
    if args.threads:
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
    from inference.cli.model_bench import run
    return run(args)


def bench_fit(args) -> dict:
    """``osp-pyro bench fit``: the default fit as ``osp-pyro fit`` runs it (``fit_route`` with the CLI's defaults:
    ``DEFAULT_FIT_METHOD``, ``DEFAULT_CLASSES`` scale classes, seed 0) on all of DUT 10 Hz (``dut_10hz_path()``,
    format tt), the table's loading included; ``--quick``: the first 4 clips only. ``OSP_BENCH_FIT_METHOD``:
    another route (``block-descent``: the paper's, with the CLI's restarts)."""
    from inference.cli.fit import DEFAULT_RESTARTS
    from inference.fit import DEFAULT_CLASSES, DEFAULT_FIT_METHOD
    from inference.fit.routes import fit_route
    from osp_pyro.data import dut_10hz_path, load

    threads = set_threads(args) if args.threads else None
    method = os.environ.get("OSP_BENCH_FIT_METHOD", DEFAULT_FIT_METHOD)
    t0 = time.perf_counter()
    table = load(dut_10hz_path(), "tt")
    t_load = time.perf_counter() - t0
    clips = sorted(table["clip"].unique())[:4] if args.quick else None
    kwargs = {"restarts": DEFAULT_RESTARTS} if method == "block-descent" else {}
    if threads:
        kwargs["threads"] = threads
    t1 = time.perf_counter()
    rf = fit_route(table, method, clips=clips, seed=0, scale_classes=DEFAULT_CLASSES, progress=False, **kwargs)
    t_fit = time.perf_counter() - t1
    p, scales = rf.params, rf.params.extra.get("scale_classes", {})
    record = getattr(rf.result, "record", {})
    return {
        "seconds": round(t_load + t_fit, 3), "fit_seconds": round(t_fit, 3), "load_seconds": round(t_load, 3),
        "method": method, "scale_classes": p.n_scales, "quick": args.quick,
        "route_seconds": round(float(record.get("seconds", getattr(rf.result, "timings", {}).get("total", 0.0))), 3),
        "prepare_seconds": record.get("prepare_seconds"), "scale_windows": scales.get("windows"),
        "refitted_at_sigma_x": scales.get("route_refitted_at_sigma_x"),
        "n_pedestrians": rf.pedestrians_total, "n_pedestrians_used": rf.pedestrians_used,
        "sigma_v": round(p.sigma_v, 6), "sigma_x": round(p.sigma_x, 6), "u": [round(x, 4) for x in p.u],
        "threads": threads or 1, "torch_threads_default": torch.get_num_threads(),
        "peak_rss_mib": round(peak_rss_mib(), 1),
    }


DEFAULT_BENCH_PARAMS = "osp-pyro-dut"     # the default fit's preset: the model users run


def bench_stream(args) -> dict:
    """``osp-pyro bench stream``: ``inference.stream`` replaying DUT 10 Hz clips frame by frame (the first 4
    clips; ``--quick``: 1), one torch thread: ``ms_per_pedestrian_frame`` of the filters' update."""
    from inference.stream import bench
    from osp_pyro.data import dut_10hz_path, load
    from osp_pyro.params import get_params
    table = load(dut_10hz_path(), "tt")
    clips = sorted(table["clip"].unique())[:1 if args.quick else 4]
    params = get_params(args.params or DEFAULT_BENCH_PARAMS)
    return {**bench(table[table["clip"].isin(clips)], params), "clips": len(clips),
            "params": args.params or DEFAULT_BENCH_PARAMS}


def bench_params(args) -> str:
    """``--params``, else ``OSP_BENCH_PARAMS``, else ``DEFAULT_BENCH_PARAMS`` (a preset name or a JSON file)."""
    return args.params or os.environ.get("OSP_BENCH_PARAMS") or DEFAULT_BENCH_PARAMS


def predict_state(quick: bool = False, params_name: str = DEFAULT_BENCH_PARAMS) -> tuple:
    """What bench predict builds before its clock starts: every DUT pedestrian-window (``quick``: every 20th),
    the parameters ``params_name`` (a preset or a JSON file; default the default fit's preset, with its scale
    classes), the config, the sampler context (bank, Kalman pieces, gain-h proposals and their class tables)
    and the chunk size. The forked workers inherit it; each Dask worker builds its own (``--scheduler``)."""
    from inference.options import SamplerOptions
    from inference.sampling import make_context
    from inference.sampling.weights import prepare
    from inference.types import PredictConfig
    from osp_pyro.data import dut_10hz_path, load, make_windows
    from osp_pyro.params import get_params
    windows = make_windows(load(dut_10hz_path(), "tt"))
    if quick:
        windows = windows.select(torch.arange(0, len(windows), 20))
    params = get_params(params_name)
    dtype = os.environ.get("OSP_BENCH_DTYPE", "float32")
    forward = os.environ.get("OSP_BENCH_FORWARD", SamplerOptions.forward)     # the osp default unless told
    config = PredictConfig(n_samples=100, options={"dtype": dtype, "forward": forward})
    ctx = make_context(params, config, windows.n_obs, windows.n_pred)
    prepare(ctx)
    return windows, params, config, ctx, int(os.environ.get("OSP_BENCH_CHUNK", 4096))


def predict_chunks(state: tuple, a: int = 0, b: int | None = None, workers: int = 1) -> dict:
    """The one call into the sampler that bench predict times: windows [a, b) of ``state`` chunk by chunk,
    streamed (no samples kept) in the positions' dtype of the forecast's store (``samples_dtype``), in ``workers``
    forked processes; its diagnostics."""
    from inference.sampling import run_chunks
    windows, params, config, ctx, chunk = state
    if (a, b) != (0, None):
        windows = windows.select(torch.arange(a, min(b, len(windows))))
    return run_chunks(windows, params, config, ctx, chunk, workers, keep=False, out_dtype=samples_dtype(windows))[1]


def samples_dtype(windows) -> torch.dtype:
    """The dtype ``osp-pyro predict``'s sampler writes these windows' samples in: the zarr store's positions'
    (``forecast.position_dtype``: float32 within ``FLOAT32_SAFE_M`` of the origin, as all of DUT is)."""
    from inference.prediction.forecast import position_dtype
    return torch.float32 if position_dtype(windows) == np.float32 else torch.float64


def bench_predict(args) -> dict:
    """``osp-pyro bench predict``: every DUT pedestrian-window x 100 samples, weights + 50 forward steps.

    Times ``run_chunks`` over all windows (the bank, the Kalman pieces and the gain-h proposals are built
    once before the clock starts, as a long-running predictor would), every worker writing its chunks' samples into one
    reused buffer (fresh memory pages cost more than the arithmetic here), in the dtype ``osp-pyro predict``'s
    store has (``samples_dtype``: float32 for DUT). ``--workers`` processes
    (default: one per core), one torch thread each unless ``--threads`` is given; ``OSP_BENCH_DTYPE``
    (float32 | float64) selects the hot-loop dtype, ``OSP_BENCH_FORWARD`` the forward mode
    (``sample``, osp's default, or ``posterior-mean``), ``--params`` (or ``OSP_BENCH_PARAMS``) the parameters
    (default ``osp-pyro-dut``; ``anderson2020-ind`` the paper's one walk). The clock includes forking the workers.
    ``ms_per_window_per_core``: the CPU time of this process and its workers per pedestrian-window (the core time
    one window costs; on a machine shared with other work the wall clock overstates it, ``us_per_pedestrian_window``).

    ``--scheduler``: then the same chunks as Dask tasks (``bench_predict_dask``); ``seconds`` is that run's,
    ``forked_seconds`` the forked run's, measured first in the same command. ``--original CHECKOUT``: the original
    code timed first, in the same sitting (``time_original``), and ``ratio_to_original`` per core.
    """
    if args.threads is None:
        torch.set_num_threads(1)              # measured faster than 2 on the shared 2-core machine
    threads = set_threads(args)
    if args.kernel == "torch":                # the reference the kernels replace; the forked workers inherit it
        os.environ["OSP_KERNEL"] = "torch"
        kernels.load_module.cache_clear()
    quick = args.quick
    name = bench_params(args)
    original = time_original(args.original, args.original_every) if args.original else None    # first: it checks
    state = predict_state(quick, name)
    windows, params, config, ctx, chunk = state
    dtype, forward = config.options["dtype"], config.options["forward"]
    workers = int(args.workers or os.cpu_count() or 1)
    t0 = time.perf_counter()
    c0 = time.process_time() + children_cpu_seconds()
    info = predict_chunks(state, workers=workers)
    seconds = time.perf_counter() - t0
    cpu = time.process_time() + children_cpu_seconds() - c0
    n = len(windows)
    rss, rss_child = peak_rss_mib(), peak_rss_mib(children=True)
    return {"seconds": round(seconds, 3), "cpu_seconds": round(cpu, 3), "params": name,
            "scale_classes": params.n_scales,
            "us_per_pedestrian_window": round(1e6 * seconds / n, 1),
            "ms_per_window_per_core": round(1e3 * cpu / n, 4),
            # the largest process; the sum bounds the machine's total (forked pages are shared, counted twice)
            "peak_rss_mib": round(max(rss, rss_child), 1),
            "peak_rss_sum_mib": round(rss + (workers * rss_child if workers > 1 else 0.0), 1),
            "n_windows": int(windows.scene.unique().numel()),
            "n_pedestrian_windows": n, "n_samples": config.n_samples, "workers": workers,
            "threads_per_worker": threads, "dtype": dtype, "forward": forward,
            # "fused": inference.util.kernels' C++ ran (at the bench's thread count, which the workers inherit);
            # "torch": the fallback
            "kernel": kernels.in_use(),
            "samples_dtype": str(samples_dtype(windows)).removeprefix("torch."),
            "chunk_size": chunk, "mean_ess": round(info["ess_sum"] / n, 2),
            **{k: int(v) for k, v in info.items() if k not in ("n_windows", "ess_sum")},
            **(bench_predict_dask(args.scheduler, quick, name, len(windows), chunk, seconds, info)
               if args.scheduler else {}),
            **(beside_original(original, 1e3 * cpu / n) if original else {})}


def time_original(checkout: str, every: int) -> dict:
    """The original code's CPU and wall per pedestrian-window on every ``every``-th DUT scene window, measured now
    by ``benchmarks/original.py``, which sets up a checkout of umautobots/osp (outside the package)."""
    import importlib.util
    from pathlib import Path
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "original.py"
    if not script.is_file():
        raise ValueError(f"--original: {script} is missing (it is in the project's source tree, not the package)")
    spec = importlib.util.spec_from_file_location("osp_original_bench", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.measure(Path(checkout), every)


def beside_original(original: dict, ms_per_window: float) -> dict:
    """The bench's JSON fields of the original's time (``time_original``) and the speed-up over it per core."""
    ms = original["ms_per_pedestrian_window_cpu"]
    return {"original_ms_per_window": ms, "original_wall_ms_per_window": original["ms_per_pedestrian_window_wall"],
            "original_pedestrian_windows": original["pedestrian_windows"], "original_every": original["every"],
            "ratio_to_original": round(ms / ms_per_window, 2)}


def check_same_counts(infos: list[dict], forked_info: dict) -> None:
    """The Dask tasks' diagnostics ``infos``, summed as ``run_chunks`` sums its chunks' (a count only some chunks
    have, such as ``step_gain``, the windows refined, counts 0 elsewhere), equal the forked run's: the same windows
    and noise give the same counts (``ess_sum``, a float sum in another order, to 1e-9); else a RuntimeError."""
    from inference.sampling.sampler import add_info
    total = {}
    for info in infos:
        add_info(total, info)
    if any(total.get(k, 0) != v for k, v in forked_info.items() if k != "ess_sum") or \
            not np.isclose(total["ess_sum"], forked_info["ess_sum"], rtol=1e-9):
        raise RuntimeError(f"bench predict: the Dask run's diagnostics {total} differ from the forked run's")


def bench_predict_dask(spec: str, quick: bool, name: str, n: int, chunk: int, forked_seconds: float,
                       forked_info: dict) -> dict:
    """Bench predict's chunks as Dask tasks on ``spec``, one chunk a task, on warm workers: the cluster is
    started and every worker has built its own ``predict_state`` (read the data, made the windows and the
    sampler context) before the clock, as the forked run builds its state before forking. The clock: from
    submitting the first chunk to the last diagnostics back (the same diagnostics as the forked run's)."""
    from inference.evaluation.distributed import connect, run_warm
    t0 = time.perf_counter()
    with connect(spec) as client:
        ranges = [(a, a + chunk) for a in range(0, n, chunk)]
        infos, seconds, warm_seconds = run_warm(client, predict_state, (quick, name), predict_chunks, ranges)
        n_workers = len(client.scheduler_info()["workers"])
    check_same_counts(infos, forked_info)
    return {"seconds": round(seconds, 3), "forked_seconds": round(forked_seconds, 3), "cpu_seconds": None,
            "us_per_pedestrian_window": round(1e6 * seconds / n, 1), "scheduler": spec,
            "dask_workers": n_workers, "dask_tasks": len(ranges), "dask_warm_seconds": round(warm_seconds, 3),
            "dask_setup_seconds": round(time.perf_counter() - t0 - seconds, 3)}


def bench_svi(args) -> dict:
    """``osp-pyro bench svi``: SVI-MAP (v fixed) on every DUT track of the 10 Hz copy (``--quick``: 4 clips)."""
    from inference.fit.svi import DEFAULTS, fit_svi
    from osp_pyro.data import dut_10hz_path, load

    threads = args.threads or 1
    quick = args.quick
    t0 = time.perf_counter()
    table = load(dut_10hz_path(), "tt")
    t_load = time.perf_counter() - t0
    if quick:
        table = table[table["clip"].isin(sorted(table["clip"].unique())[:4])]
    epochs = int(os.environ.get("OSP_BENCH_SVI_EPOCHS", 10 if quick else DEFAULTS["epochs"]))
    max_seconds = float(os.environ.get("OSP_BENCH_SVI_SECONDS", 120 if quick else 600))
    res = fit_svi(table, method="svi-map", epochs=epochs, progress=False, threads=threads, max_seconds=max_seconds)
    rec, c = res.record, res.record["counts"]
    spe = rec["seconds_per_epoch"]
    return {
        "seconds": round(t_load + rec["seconds"], 3), "fit_seconds": rec["seconds"],
        "load_seconds": round(t_load, 3), "prepare_seconds": rec["prepare_seconds"],
        "setup_seconds": rec["setup_seconds"], "epoch_seconds_total": round(float(np.sum(spe)), 3),
        "epochs": rec["epochs"], "seconds_per_epoch": round(float(np.median(spe)), 4),
        "seconds_per_epoch_mean": round(float(np.mean(spe)), 4), "batches_per_epoch": rec["n_batches_per_epoch"],
        "batch_size_segments": rec["batch_size"], "segment_length": c["segment_length"],
        "n_pedestrians": c["pedestrians_total"], "n_pedestrians_used": c["pedestrians_used"],
        "n_frames": c["frames_total"], "n_frames_in_segments": c["frames_in_segments"],
        "n_segments": c["segments"], "max_vehicles_per_step": c["max_vehicles_per_step"],
        "elbo_first": round(rec["elbo"][0], 3), "elbo_last": round(rec["elbo"][-1], 3),
        "final_elbo": round(rec["final_elbo"], 3) if rec["final_elbo"] is not None else None,
        "sigma_v": round(res.params.sigma_v, 6), "u": [round(x, 4) for x in res.params.u],
        "threads": threads, "quick": quick, "peak_rss_mib": round(peak_rss_mib(), 1),
    }


def bench_adapt(args) -> dict:
    """``osp-pyro bench adapt`` (the places helper's: ``inference.cli.adapt.bench_adapt``)."""
    from inference.cli.adapt import bench_adapt as run
    return run(args)


def cmd_bench(args) -> None:
    """Run ``bench_<what>``, print its figures, then one JSON line (the last line printed)."""
    import json
    if args.original and args.what != "predict":
        raise ValueError(f"--original: only bench predict times the original code, not bench {args.what}")
    if args.scheduler and args.what != "predict":
        raise ValueError(f"--scheduler: only bench predict runs on a cluster, not bench {args.what}")
    result = globals()[f"bench_{args.what.replace('-', '_')}"](args)
    for k, v in result.items():
        print(f"{k:36s} {v}")
    print(json.dumps(result))


def bench_predict_e2e(args) -> dict:
    """``osp-pyro bench predict-e2e``: ``osp-pyro predict`` on every DUT window to a zarr store (load, windows,
    sampling, decision posteriors, writing; the store deleted afterwards), beside ``bench predict``'s time of
    the same run (the sampler alone, forked workers); ``cpu_ratio``: the same for the CPU time of all processes."""
    import shutil
    import tempfile
    from pathlib import Path

    from inference.cli.predict import batch_size, without_dask
    from inference.prediction.forecast import write_forecast
    from inference.types import PredictConfig
    from osp_pyro.data import dut_10hz_path, load, make_windows
    from osp_pyro.params import get_params
    bench = bench_predict(args)
    set_threads(args)
    without_dask()                           # as osp-pyro predict runs without --scheduler
    t0 = time.perf_counter()
    c0 = time.process_time() + children_cpu_seconds()
    windows = make_windows(load(dut_10hz_path(), "tt"))
    if args.quick:
        windows = windows.select(torch.arange(0, len(windows), 20))
    workers = int(args.workers or os.cpu_count() or 1)
    config = PredictConfig(n_samples=100, options={"workers": workers})
    with tempfile.TemporaryDirectory(dir=".") as d:
        out = Path(d) / "dut.zarr"
        chunk = batch_size(len(windows), workers)
        counts = write_forecast(windows, get_params(bench_params(args)), "osp", config, out, chunk_size=chunk)
        seconds = time.perf_counter() - t0
        cpu = time.process_time() + children_cpu_seconds() - c0
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        shutil.rmtree(out)
    return {"seconds": round(seconds, 3), "bench_seconds": bench["seconds"], "params": bench["params"],
            "ratio": round(seconds / bench["seconds"], 2),
            # CPU of this process and its workers, beside the bench's: a ratio the machine's other work moves less
            "cpu_seconds": round(cpu, 3), "bench_cpu_seconds": bench["cpu_seconds"],
            "cpu_ratio": round(cpu / bench["cpu_seconds"], 2), "bytes": size, "n_pedestrian_windows": counts["windows"],
            "collapsed": counts["collapsed"], "workers": workers, "chunk_size": chunk,
            # this process (it writes the store) and the largest worker (each predicts whole batches)
            "peak_rss_mib": round(peak_rss_mib(), 1), "peak_rss_worker_mib": round(peak_rss_mib(children=True), 1)}
