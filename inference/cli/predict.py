"""``osp-pyro predict``: the forecast of every pedestrian-window, written as a zarr store (default) or a long
table (``--out X.parquet | X.csv``), from the same batches (``inference.evaluation.forecast``).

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
``--vehicle-future`` for the AV scenario).
"""
from __future__ import annotations

import sys
from pathlib import Path

from tqdm.auto import tqdm

from inference.cli.args import check_writable, load_table, method_options, windows_of

DEFAULT_OUT = Path("outputs") / "predictions.zarr"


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
    """``CHUNK`` windows per batch, or fewer so that every worker has one besides the first batch, which
    ``forecast_batches`` predicts before it forks (what every process builds on first use is then built once)."""
    parts = workers + 1 if workers > 1 else 1
    return max(1, min(CHUNK, -(-n_windows // parts)))


def cmd_predict(args) -> None:
    from osp_pyro.params import get_params
    from inference.evaluation.forecast import check_suffix, write_forecast
    from inference.types import PredictConfig
    out = check_writable(Path(args.out) if args.out else DEFAULT_OUT)
    check_suffix(out)                          # refuses an unknown suffix before any work
    if not getattr(args, "scheduler", None) and "dask" not in sys.modules:
        # xarray imports dask, when it is installed, to recognise dask arrays: most of a second of a job of a few
        # seconds. These forecasts are numpy arrays, so this process does without it (--scheduler needs it).
        sys.modules["dask"] = None
    if getattr(args, "scheduler", None):
        from inference.evaluation.distributed import check_output
        check_output(out)
    method = args.method
    options = method_options(args, [method])
    workers = 1
    if not getattr(args, "scheduler", None):
        options, workers = with_workers(method, options, getattr(args, "workers", None), args.paper_compat)
    params = get_params(args.params) if args.params else None
    if args.vehicle_future and not args.at:
        raise ValueError("--vehicle-future needs --at (live prediction): recorded windows carry their vehicles' future")
    if args.at and not args.data:
        raise ValueError("--at needs --data: the embedded scene is predicted over its recorded windows")
    if args.data:
        path, fmt, table = load_table(args)
        if args.at:
            if getattr(args, "scheduler", None):
                raise ValueError("--at with --scheduler: a live scene is one small table; predict it in one process")
            from osp_pyro.data import load, make_live_windows
            future = load(args.vehicle_future, "table", args.fps) if args.vehicle_future else None
            if future is not None and method == "osp":
                method = "osp-av"                       # the given vehicle future is the AV scenario
            windows = windows_of(make_live_windows(table, at=live_frame(args.at), vehicle_future=future),
                                 from_windows=True)
        else:
            windows = windows_of(table)
        if params is None:
            params = get_params("anderson2020-ind")
            print("no --params: using the anderson2020-ind preset", file=sys.stderr)
        source = str(args.data)
    else:
        from osp_pyro.data import make_windows
        from osp_pyro.simulate import embedded_scene
        from inference.util.threads import torch_threads
        with torch_threads(1):                 # a simulation of small tensors: one thread (util.threads)
            scene = embedded_scene()
        windows = make_windows(scene.table)
        params = params or scene.params
        source = "the embedded simulated scene (osp_pyro.simulate.embedded_scene())"
    params.check_dt(windows.dt, "the data")
    config = PredictConfig(n_samples=args.samples, seed=args.seed, paper_compat=args.paper_compat, options=options)
    if getattr(args, "scheduler", None):       # the same forecast, its shards predicted and written by Dask workers
        from inference.evaluation.distributed import Source, connect, predict
        data = Source(str(path.resolve()), fmt, args.fps) if args.data else Source()
        with connect(args.scheduler) as client:
            n, collapsed, K = predict(client, data, windows, params, method, config, out, chunk_size=CHUNK,
                                      progress=not args.no_progress)
        return report(n, collapsed, K, source, windows, out)
    bar = tqdm(total=len(windows), desc="predict", unit="window", file=sys.stderr, disable=args.no_progress)
    counts = write_forecast(windows, params, method, config, out, chunk_size=batch_size(len(windows), workers),
                            progress=bar.update)
    bar.close()
    report(counts["windows"], counts["collapsed"], counts["samples"], source, windows, out)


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
