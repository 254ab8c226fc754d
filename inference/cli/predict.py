"""``osp-pyro predict``: the forecast of every pedestrian-window, written as a zarr store (default) or a long
table (``--out X.parquet | X.csv``), from the same batches (``inference.prediction.forecast``).

The zarr store is an ``xarray.Dataset`` (``xr.open_zarr``) with dims window, sample, step, xy and the
variables samples, weight, log_weight, ess, proposal_ess (and p_attention, p_yield where the method has
decisions); the long table has one row per window x sample x step (``forecast.COLUMNS``). Either is written to
a temporary path beside ``--out`` and renamed into place at the end: an interrupted run leaves no partial
output and keeps an earlier one.

``--scheduler ADDRESS | local:N`` predicts the same windows with the same noise on a Dask cluster, each worker
writing its shards straight into the store (``inference.evaluation.distributed``): .zarr or .parquet (a
dataset folder) only.

With no ``--data`` it runs on the embedded simulated scene (``osp_pyro.simulate.embedded_scene()``) with the
parameters that scene was simulated with (unless ``--params`` is given). With ``--data`` and no ``--params``
it uses the ``anderson2020-ind`` preset and says so. ``--at last | FRAME`` predicts live: every pedestrian with
the 30 observed frames ending there, no future needed (vehicles extrapolated at constant velocity, or given by
``--vehicle-future`` for the AV scenario). ``--stream`` replays ``--data`` frame by frame through live filters
(``inference.stream``, osp-smc): every frame's forecast, one group ``{clip}/{frame:06d}`` of the zarr store.
"""
from __future__ import annotations

import sys
from pathlib import Path

from tqdm.auto import tqdm

from inference.cli.args import check_output, check_scheduler, load_table, method_options, predict_config, windows_of

SUFFIX_KIND = {".zarr": "zarr", ".parquet": "parquet", ".csv": "csv:clip"}   # what an earlier forecast looks like
VEHICLE_FUTURE_METHODS = ("osp", "osp-av", "osp-av-compat")          # the methods that read a given vehicle future


def live_frame(text: str) -> int | str:
    """``--at``: ``last`` or a whole 10 Hz frame number."""
    if text == "last":
        return text
    if not text.lstrip("-").isdigit() or int(text) < 0:
        raise ValueError(f"--at {text!r}: expected 'last' or a frame number >= 0")
    return int(text)


CHUNK = 2048             # most windows per batch: bounds memory (a batch's samples, 2048 x 100 x 50 steps, are
                         # 82 MB as float32, a few times that while predicted) and is one zarr chunk


def batch_size(n_windows: int, workers: int) -> int:
    """``CHUNK`` windows per batch, or fewer: at least one batch per worker, so that a small run (the main job)
    is one batch per worker and waits for no second one (the batches are the store's chunks; the samples do not
    depend on them, the weights only to rounding)."""
    return max(1, min(CHUNK, -(-n_windows // max(workers, 1))))


def check_arguments(args) -> None:
    """The flag combinations that cannot work, or would be ignored, refused before any work."""
    if args.vehicle_future and not args.at:
        raise ValueError("--vehicle-future needs --at (live prediction): recorded windows carry their vehicles' future")
    if args.vehicle_future and args.method not in VEHICLE_FUTURE_METHODS:
        raise ValueError(f"--vehicle-future with --method {args.method}: that method does not use the vehicles' "
                         f"future; use one of {', '.join(VEHICLE_FUTURE_METHODS)}")
    if args.at and not args.data:
        raise ValueError("--at needs --data: the embedded scene is predicted over its recorded windows")
    if args.at and args.scheduler:
        raise ValueError("--at with --scheduler: a live scene is one small table; predict it in one process")
    if args.stream and (not args.data or args.at or args.scheduler or args.vehicle_future):
        raise ValueError("--stream replays a recorded table (--data) frame by frame in one process: it takes no "
                         "--at, --scheduler or --vehicle-future")
    if args.stream and (args.method not in ("osp", "osp-smc") or Path(args.out).suffix != ".zarr"):
        raise ValueError(f"--stream predicts with osp-smc's live filters into a .zarr store, not --method "
                         f"{args.method} into {Path(args.out).suffix or args.out}")


def without_dask() -> None:
    """Keep xarray from importing dask in this process (unless it is imported already): xarray imports dask, when
    it is installed, to recognise dask arrays, most of a second of a job of a few seconds, and these forecasts are
    numpy arrays (``--scheduler`` needs dask and does not call this)."""
    if "dask" not in sys.modules:
        sys.modules["dask"] = None


def cmd_predict(args) -> None:
    from inference.prediction.forecast import check_suffix
    from osp_pyro.params import get_params
    check_suffix(Path(args.out))               # refuses an unknown suffix before any work
    out = check_output(Path(args.out), SUFFIX_KIND[Path(args.out).suffix],
                       inputs=[args.data, args.vehicle_future, args.params if args.params and Path(args.params).exists()
                               else None])
    check_arguments(args)
    if args.stream:
        return cmd_stream(args, out)
    if not args.scheduler:
        without_dask()
    if args.scheduler:
        from inference.evaluation.distributed import check_output as check_cluster_output
        check_cluster_output(out)
        check_scheduler(args.scheduler)
    method = args.method
    options = method_options(args, [method])
    workers = 1
    if not args.scheduler:
        options, workers = with_workers(method, options, args.workers, args.paper_compat)
    config = predict_config(args, options)
    params = get_params(args.params) if args.params else None
    if args.data:
        windows, method = data_windows(args, method)
        if params is None:
            params = get_params("anderson2020-ind")
            print("no --params: using the anderson2020-ind preset", file=sys.stderr)
        source = str(args.data)
    else:
        from inference.util.threads import torch_threads
        from osp_pyro.data import make_windows
        from osp_pyro.simulate import embedded_scene
        with torch_threads(1):                 # a simulation of small tensors: one thread (util.threads)
            scene = embedded_scene()
        windows = make_windows(scene.table)
        params = params or scene.params
        source = "the embedded simulated scene (osp_pyro.simulate.embedded_scene())"
    params.check_dt(windows.dt, "the data")
    from osp_pyro.place import for_sites
    params = for_sites(params, windows.sites)  # a file with a population: a place it never saw is a new place of it
    if args.scheduler:                         # the same forecast, its shards predicted and written by Dask workers
        from inference.evaluation.distributed import Source, connect, predict
        data = Source(str(Path(args.data).resolve()), args.format or "tt", args.fps) if args.data else Source()
        with connect(args.scheduler) as client:
            n, collapsed, K = predict(client, data, windows, params, method, config, out, chunk_size=CHUNK,
                                      progress=not args.no_progress)
        return report(n, collapsed, K, source, windows, out)
    from inference.prediction.forecast import write_forecast
    bar = tqdm(total=len(windows), desc="predict", unit="window", file=sys.stderr, disable=args.no_progress)
    counts = write_forecast(windows, params, method, config, out, chunk_size=batch_size(len(windows), workers),
                            progress=bar.update)
    bar.close()
    report(counts["windows"], counts["collapsed"], counts["samples"], source, windows, out)


def cmd_stream(args, out: Path) -> None:
    """``--stream``: the table of ``--data`` replayed frame by frame (``inference.stream.write_stream``)."""
    from inference.stream import write_stream
    from osp_pyro.params import get_params
    _, _, table = load_table(args)
    params = get_params(args.params or "anderson2020-ind")
    if not args.params:
        print("no --params: using the anderson2020-ind preset", file=sys.stderr)
    params.check_dt(0.1, "the data")
    n_frames = int(table.groupby("clip")["frame"].nunique().sum())
    bar = tqdm(total=n_frames, desc="stream", unit="frame", file=sys.stderr, disable=args.no_progress)
    counts = write_stream(table, params, predict_config(args, method_options(args, ["osp-smc"])), out,
                          progress=lambda: bar.update(1))
    bar.close()
    print(f"streamed {counts['frames']} frames of {args.data}: {counts['windows']} live pedestrian-windows "
          f"({counts['samples']} samples x 50 steps each, osp-smc)")
    print(f"weights collapsed (ESS below 5 % of K) in {counts['collapsed']} pedestrian-windows")
    print(f"wrote {out.resolve()}")


def data_windows(args, method: str):
    """(windows of ``--data``: evaluation windows, or live ones with ``--at``; the method, osp-av where a vehicle
    future is given to osp, said on stderr)."""
    path, fmt, table = load_table(args)
    if not args.at:
        return windows_of(table), method
    from osp_pyro.data import load, make_live_windows
    future = load(args.vehicle_future, "table", args.fps) if args.vehicle_future else None
    if future is not None and method == "osp":
        method = "osp-av"                       # the given vehicle future is the AV scenario
        print("--vehicle-future: predicting with osp-av (osp with the vehicles' given future); the store's "
              "method attribute says so", file=sys.stderr)
    return windows_of(make_live_windows(table, at=live_frame(args.at), vehicle_future=future),
                      from_windows=True), method


def with_workers(method: str, options: dict, workers: int | None, paper_compat: bool) -> tuple[dict, int]:
    """(``options`` with the forked workers of ``--workers``, default one per core, for a method that reads the
    ``workers`` option (the samplers) unless ``--options`` sets it; that worker count, 1 for other methods)."""
    import os
    from dataclasses import fields

    from inference.evaluation.methods import resolve
    if "workers" not in {f.name for f in fields(resolve(method, paper_compat).options)}:
        if workers not in (None, 1):
            raise ValueError(f"--workers {workers}: method {method!r} runs in one process")
        return options, 1
    if "workers" in options:
        return options, options["workers"]
    from inference.options import MAX_WORKERS
    workers = workers or min(os.cpu_count() or 1, MAX_WORKERS)
    return {**options, "workers": workers}, workers


def report(n: int, collapsed: int, K: int, source: str, windows, out: Path) -> None:
    print(f"predicted {n} pedestrian-windows of {source} ({K} samples x {windows.n_pred} steps each)")
    print(f"weights collapsed (ESS below 5 % of K) in {collapsed} pedestrian-windows")
    print(f"wrote {out.resolve()}")
