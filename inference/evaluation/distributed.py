"""Prediction and evaluation on a Dask cluster (``--scheduler``): the same windows and the same keyed noise as
one process, so the same numbers, with the work spread over worker processes on one or several machines.

Dask is an optional extra (``pip install 'osp-pyro[distributed]'``): it is imported inside the functions
here, and nothing that runs without ``--scheduler`` imports this module.

Sharding (``plan``)
    A run is a list of windows in a fixed order: every window of the data (predict), or the windows of one
    method or one cross-validation fold (evaluate). A shard is a run of consecutive whole batches of that
    order, each batch exactly the one the single-process run predicts, so every window gets the samples of
    the single-process run whatever the method (keyed noise, ``inference.util.noise``, already makes the
    OSP samplers independent of batching; baselines that tune on their batch are covered too), and nothing
    depends on the number or layout of the workers. A shard carries names and positions only: the clips its
    windows come from and their positions among those clips' windows. The worker loads those clips from the
    data path itself (the driver reads the table once, to plan), checks it sees the same windows per clip,
    and pads the vehicle slots to the run's count, so its batches have the single-process shapes.

Store layout (``predict``)
    zarr: the driver writes the store's metadata and window coordinates with their final shapes (an xarray
    template of dask arrays, ``to_zarr(compute=False)``), one zarr chunk per batch along ``window``; each
    shard then writes its own region, ``region={"window": slice(a, b)}``, in whole chunks, so no two shards
    ever write one chunk file. Parquet: a dataset folder with one file per shard, ``part-<first
    window>.parquet`` (pandas / pyarrow read the folder back in window order). Either is written under
    ``atomic_path``'s temporary path beside ``--out`` and renamed into place once every shard is in.

Faults
    A worker lost mid-run: the scheduler runs its shards again on another worker (up to
    ``distributed.scheduler.allowed-failures`` times); an exception inside a shard is retried ``RETRIES``
    times (a transient read error of a shared file system). A shard writes only its own region or file, the
    same bytes each time, so a re-run is harmless and every window is in the output once. A shard that still
    fails raises ``ShardError`` naming its clips; the run stops there (pending shards cancelled) and leaves
    no store that looks complete.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from inference.evaluation.evaluate import MethodResult, run_method
from inference.evaluation.metrics import concat_metrics
from inference.prediction.forecast import TableWriter, forecast_batches, position_dtype, samples_filters
from inference.types import PredictConfig
from inference.util.atomic import atomic_path
from inference.util.resources import reuse_freed_memory
from osp_pyro.data import DataError, Windows, load, make_windows, select_clips
from osp_pyro.params import OSPParams

log = logging.getLogger(__name__)        # the CLI shows these lines on stderr
RETRIES = 1            # re-runs of a shard that raised (a lost worker's shards are re-run by the scheduler)
SHARD_BATCHES = 4      # predict: at most this many batches per shard (4 x 2048 windows, some seconds of work)
OUTPUTS = (".zarr", ".parquet")
KEY = ["clip", "start_frame", "agent_id"]     # a pedestrian-window's identity
# Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536, which also turns off glibc's adaptive mmap
# threshold: every large temporary of the sampler is then fresh pages from the kernel, which costs more than
# the arithmetic (``osp-pyro bench predict`` shows it). Local clusters start without it; a `dask worker`
# needs the same setting in its Dask config (distributed.nanny.pre-spawn-environ).
NANNY_ENV = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


class ShardError(ValueError):
    """A shard failed for good; the message names its clips (a ValueError: the CLI prints it as one line)."""


# -- the cluster -------------------------------------------------------------------------------------------------

@contextlib.contextmanager
def connect(spec: str, wait_seconds: float = 60.0):
    """A ``dask.distributed.Client`` for ``spec``: ``local:N`` starts a ``LocalCluster`` of N worker processes
    with one thread each on 127.0.0.1 (closed on exit); otherwise the address of a running scheduler
    (``tcp://host:8786``). Prints the dashboard address when there is one."""
    try:
        import dask
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ValueError("--scheduler needs Dask: pip install 'osp-pyro[distributed]'") from None
    import importlib.util
    cluster = None
    if spec.startswith("local:"):
        # a free port, on this machine only (the scheduler's HTTP server runs even without a dashboard)
        with dask.config.set(NANNY_ENV):
            cluster = LocalCluster(n_workers=int(spec.removeprefix("local:")), threads_per_worker=1,
                                   processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0")
        client = Client(cluster)
    else:
        try:
            client = Client(spec, timeout=f"{wait_seconds}s")
        except OSError as e:
            raise ValueError(f"--scheduler {spec}: cannot reach the scheduler ({e})") from None
    try:
        try:
            client.wait_for_workers(1, timeout=wait_seconds)       # shards sent to no worker would wait forever
        except TimeoutError:
            raise ValueError(f"--scheduler {spec}: no worker joined in {wait_seconds:.0f} s "
                             f"(start some with `dask worker {client.scheduler.address}`)") from None
        client.run(reuse_freed_memory)      # as the CLI does in its own process (forked workers inherit it)
        link = dashboard_link(client)
        if link and (cluster is None or importlib.util.find_spec("bokeh")):   # a local one needs bokeh here
            log.info(f"Dask dashboard: {link}")
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def dashboard_link(client) -> str | None:
    """The scheduler's dashboard address, or None when it runs none (no bokeh)."""
    try:
        return client.dashboard_link or None
    except (KeyError, AttributeError):
        return None


def run_shards(client, fn, shards: list, *args, desc: str, progress: bool = True) -> list:
    """``fn(shard, *args)`` for every shard on the cluster, the results in shard order. One progress bar of
    shards done, advanced as their futures complete; the first shard that fails for good stops the run."""
    from dask.distributed import KilledWorker, as_completed
    futures = [client.submit(fn, shard, *args, retries=RETRIES, pure=False) for shard in shards]
    order = {f.key: i for i, f in enumerate(futures)}
    results = [None] * len(futures)
    bar = tqdm(total=len(futures), desc=desc, unit="shard", file=sys.stderr, disable=not progress)
    try:
        for future in as_completed(futures):
            i = order[future.key]
            try:
                results[i] = future.result()             # re-raises the shard's exception here
            except KilledWorker as e:                    # it took down every worker it was given
                raise ShardError(f"shard of {shards[i].describe()}: its worker died each time ({e})") from e
            bar.update()
    except BaseException:
        client.cancel(futures)
        raise
    finally:
        bar.close()
    return results


# -- where the workers read the windows ------------------------------------------------------------------------

@dataclass(frozen=True)
class Source:
    """The data every worker reads: a path visible to all of them (``format`` and ``fps`` as for ``load``), or
    None for the embedded simulated scene (``osp_pyro.simulate.embedded_scene()``, rebuilt by each worker)."""
    path: str | None = None
    format: str = "tt"
    fps: float | None = None

    def table(self) -> pd.DataFrame:
        if self.path is None:
            from osp_pyro.simulate import embedded_scene
            return embedded_scene().table
        return load(self.path, self.format, self.fps)

    def version(self):
        """Changes when the file (or the folder's list of files) changes: a worker then reads it again."""
        return None if self.path is None else os.stat(self.path).st_mtime_ns


@dataclass(frozen=True)
class Shard:
    start: int                   # position of its first window in the run
    clips: tuple[str, ...]       # the clips its windows come from, sorted (make_windows' order)
    counts: tuple[int, ...]      # windows of each of those clips in the driver's table
    rows: np.ndarray             # its windows' positions among those clips' windows

    def describe(self) -> str:
        names = ", ".join(self.clips[:5]) + (f" and {len(self.clips) - 5} more" if len(self.clips) > 5 else "")
        return f"clip{'s' if len(self.clips) > 1 else ''} {names} (windows {self.start}..{self.start + len(self.rows) - 1})"


def plan(all_windows: Windows, windows: Windows, shard_size: int) -> list[Shard]:
    """``windows`` (any selection of ``all_windows``, the windows of the whole table) cut into shards of
    ``shard_size`` consecutive windows, the last one shorter."""
    pos = pd.MultiIndex.from_frame(all_windows.index[KEY]).get_indexer(pd.MultiIndex.from_frame(windows.index[KEY]))
    if (pos < 0).any():
        raise ValueError("plan: windows that are not among the table's windows")
    clip_of = all_windows.index["clip"].astype(str).to_numpy()
    counts = all_windows.index.groupby(clip_of, sort=True).size()
    # make_windows lays clips out one after the other in sorted order: a clip's windows start at the cumsum
    first = counts.cumsum() - counts
    if not (first[clip_of].to_numpy() <= np.arange(len(clip_of))).all():
        raise ValueError("plan: the windows are not grouped by clip in sorted order (not from make_windows?)")
    shards = []
    for a in range(0, len(windows), shard_size):
        g = pos[a:a + shard_size]
        c = clip_of[g]
        clips = sorted(set(c))
        n = counts[clips]
        local_first = n.cumsum() - n                         # the clips' first windows among the shard's clips
        rows = g - first[c].to_numpy() + local_first[c].to_numpy()
        shards.append(Shard(a, tuple(clips), tuple(int(x) for x in n), rows.astype(np.int64)))
    return shards


# A worker keeps the table it read last and the windows of its last few clip sets: the shards of one large
# clip, and a method's shards after another's, do not read and window the data again. A lock: a worker with
# several threads runs shards side by side.
_CACHE_LOCK = threading.Lock()
_TABLE: dict = {}
_WINDOWS: OrderedDict = OrderedDict()
WINDOW_SETS = 4


def clip_windows(source: Source, clips: tuple[str, ...]) -> Windows:
    """make_windows of ``clips`` of ``source``, read on this worker (cached)."""
    key = (source, source.version(), clips)
    with _CACHE_LOCK:
        if key not in _WINDOWS:
            if _TABLE.get("key") != key[:2]:
                _TABLE.clear()
                _TABLE.update(key=key[:2], table=source.table())
            _WINDOWS[key] = make_windows(select_clips(_TABLE["table"], list(clips)))
            while len(_WINDOWS) > WINDOW_SETS:
                _WINDOWS.popitem(last=False)
        _WINDOWS.move_to_end(key)
        return _WINDOWS[key]


def shard_windows(source: Source, shard: Shard, n_vehicles: int) -> Windows:
    """The shard's windows as the single-process run has them (vehicle slots padded to ``n_vehicles``)."""
    w = clip_windows(source, shard.clips)
    got = w.index.groupby("clip").size()
    for clip, n in zip(shard.clips, shard.counts, strict=True):
        if int(got.get(clip, 0)) != n:
            raise DataError(f"clip {clip}: {int(got.get(clip, 0))} pedestrian-windows on this worker, {n} on the "
                            f"driver: do they read the same data ({source.path or 'embedded scene'})?")
    extra = n_vehicles - w.vehicle_mask.shape[1]
    if extra:
        W, _, L, _ = w.vehicles.shape
        w = replace(w, vehicles=torch.cat([w.vehicles, w.vehicles.new_zeros(W, extra, L, 2)], 1),
                    vehicle_mask=torch.cat([w.vehicle_mask, w.vehicle_mask.new_zeros(W, extra)], 1))
    return w.select(torch.from_numpy(shard.rows))


@contextlib.contextmanager
def naming(shard: Shard):
    """Any error inside a shard as a ShardError naming its clips."""
    try:
        yield
    except ShardError:
        raise
    except Exception as e:
        raise ShardError(f"shard of {shard.describe()}: {type(e).__name__}: {e}") from e


# -- predict ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PredictJob:
    """What every predict shard needs besides its own windows."""
    source: Source
    n_vehicles: int              # vehicle slots of the whole run's windows
    method: str
    params: OSPParams | None
    config: PredictConfig
    chunk_size: int              # windows per batch = per zarr chunk
    dtype: str                   # the whole run's position dtype
    store: str                   # the temporary output every shard writes into
    suffix: str                  # ".zarr" | ".parquet"


def check_output(out: Path) -> None:
    if Path(out).suffix not in OUTPUTS:
        raise ValueError(f"--out {out}: with --scheduler the workers write their parts in place: "
                         f"a .zarr store or a .parquet dataset (a folder), not {Path(out).suffix or 'no suffix'}")


def region(ds):
    """A batch's variables along ``window`` only: the template wrote the coordinates and the other axes."""
    return ds[[v for v in ds.data_vars if "window" in ds[v].dims]].drop_vars(list(ds.coords))


def predict_shard(shard: Shard, job: PredictJob) -> dict:
    """Predict one shard and write it into the store (its zarr region, or its Parquet part): the same bytes
    each time it runs."""
    torch.set_num_threads(1)                     # one thread per worker process (Dask's own setting)
    with naming(shard):
        windows = shard_windows(job.source, shard, job.n_vehicles)
        # each batch written before the next: memory reused, samples in the store's dtype (as the local store's)
        batches = forecast_batches(windows, job.params, job.method, job.config, job.chunk_size,
                                   dtype=np.dtype(job.dtype), reuse=True)
        n, collapsed, K = 0, 0, None
        if job.suffix == ".zarr":
            for ds in batches:
                if not Path(job.store).exists():         # the run failed and removed it: write no stray chunks
                    raise ShardError(f"shard of {shard.describe()}: the run stopped (its store is gone)")
                a = shard.start + n
                region(ds).to_zarr(job.store, region={"window": slice(a, a + ds.sizes["window"])}, mode="r+",
                                   zarr_format=2, consolidated=False)
                n, K = n + ds.sizes["window"], ds.sizes["sample"]
                collapsed += int((ds["proposal_ess"] < 0.05 * K).sum())
        else:
            part = Path(job.store) / f"part-{shard.start:09d}.parquet"
            tmp = part.with_name(f".{part.name}.{os.getpid()}.partial")    # a re-run never appends to a half file
            writer = TableWriter(tmp, ".parquet")
            try:
                for ds in batches:
                    writer.write(ds)
                    n, K = n + ds.sizes["window"], ds.sizes["sample"]
                    collapsed += int((ds["proposal_ess"] < 0.05 * K).sum())
            finally:
                writer.close()
            os.replace(tmp, part)
    return {"windows": n, "collapsed": collapsed, "samples": K}


def probe(shard: Shard, job: PredictJob):
    """The forecast of the run's first window: the store's variables, dtypes and non-window axes."""
    with naming(shard):
        one = replace(shard, rows=shard.rows[:1])
        return next(forecast_batches(shard_windows(job.source, one, job.n_vehicles), job.params, job.method,
                                     job.config, 1, dtype=np.dtype(job.dtype)))


def create_zarr(path: Path, first, windows: Windows, chunk_size: int) -> None:
    """The empty store: every variable of ``first`` (a one-window forecast) at the full window count, chunked
    by batch, and the window coordinates of ``windows``; data variables are filled by the shards."""
    import dask.array as da
    import xarray as xr
    N = len(windows)
    data = {name: (v.dims, da.zeros((N, *v.shape[1:]), dtype=v.dtype, chunks=(chunk_size, *v.shape[1:])))
            for name, v in first.data_vars.items()}
    coords = {name: c for name, c in first.coords.items() if "window" not in c.dims}
    coords.update(clip=("window", windows.index["clip"].to_numpy(dtype=object)),
                  start_frame=("window", windows.index["start_frame"].to_numpy(np.int64)),
                  agent_id=("window", windows.index["agent_id"].to_numpy(np.int64)))
    # the local store's samples filters (``forecast.samples_filters``): the same values in the same format
    encoding = {"samples": {"filters": samples_filters(first["samples"].dtype)}} if "samples" in first else {}
    xr.Dataset(data, coords=coords, attrs=first.attrs).to_zarr(path, mode="w", compute=False, zarr_format=2,
                                                              consolidated=True, encoding=encoding)


def predict(client, source: Source, windows: Windows, params: OSPParams | None, method: str, config: PredictConfig,
            out: Path, *, chunk_size: int = 512, shard_batches: int | None = None,
            progress: bool = True) -> tuple[int, int, int]:
    """``osp-pyro predict --scheduler``: the forecast of ``windows`` (all windows of ``source``) written to
    ``out`` by the workers; returns (windows predicted, weight collapses, samples per window).

    ``shard_batches``: batches of ``chunk_size`` per shard; default up to ``SHARD_BATCHES``, fewer when that
    would leave fewer than 4 shards per worker (the numbers do not depend on it: shards are whole batches)."""
    out = Path(out).resolve()                    # the workers' current folders may differ from ours
    check_output(out)
    if shard_batches is None:
        batches = -(-len(windows) // chunk_size)
        workers = max(1, len(client.scheduler_info()["workers"]))
        shard_batches = max(1, min(SHARD_BATCHES, batches // (4 * workers)))
    shards = plan(windows, windows, chunk_size * shard_batches)
    job = PredictJob(source, int(windows.vehicle_mask.shape[1]), method, params, config, chunk_size,
                     position_dtype(windows).str, "", out.suffix)
    with atomic_path(out) as tmp:
        job = replace(job, store=str(tmp))
        if out.suffix == ".zarr":
            first = client.submit(probe, shards[0], job, pure=False).result()
            create_zarr(tmp, first, windows, chunk_size)
        else:
            tmp.mkdir()
        parts = run_shards(client, predict_shard, shards, job, desc="predict", progress=progress)
        n = sum(p["windows"] for p in parts)
        if n != len(windows):                    # cannot happen unless a shard lost windows: never rename that
            raise RuntimeError(f"the shards predicted {n} of {len(windows)} pedestrian-windows")
    return n, sum(p["collapsed"] for p in parts), parts[0]["samples"]


# -- evaluate --------------------------------------------------------------------------------------------------

def score_shard(shard: Shard, source: Source, n_vehicles: int, name: str, params, config: PredictConfig,
                chunk_size: int) -> tuple[MethodResult, str]:
    """``run_method`` on one shard's windows (one of its chunks), on the worker; with what it printed (its
    collapse and ESS notes), for the driver to show."""
    import io
    torch.set_num_threads(1)
    with naming(shard), contextlib.redirect_stderr(io.StringIO()) as notes:
        res = run_method(name, shard_windows(source, shard, n_vehicles), params, config, chunk_size, progress=False)
    return res, notes.getvalue()


class ShardedRunner:
    """``run_method`` on a Dask cluster, for ``run_experiment(..., runner=...)``: called the same way, returns
    the same ``MethodResult``. Each shard is one of ``run_method``'s chunks of the windows it is given (every
    method's windows, or one fold's with that fold's parameters and tuned options), scored on a worker; the
    per-window metrics come back in window order, and ``evaluate`` / ``evaluate_crossval`` reduce them on the
    driver exactly as they do their own. ``seconds``: the wall time of the whole sharded call."""

    def __init__(self, client, source: Source, all_windows: Windows):
        self.client, self.source, self.all_windows = client, source, all_windows

    def __call__(self, name: str, windows: Windows, params: OSPParams | None, config: PredictConfig,
                 chunk_size: int = 2048, progress: bool = True) -> MethodResult:
        t0 = time.perf_counter()
        shards = plan(self.all_windows, windows, chunk_size)
        parts = run_shards(self.client, score_shard, shards, self.source, int(self.all_windows.vehicle_mask.shape[1]),
                           name, params, config, chunk_size, desc=name, progress=progress)
        info: dict = {}
        for shard, (res, notes) in zip(shards, parts, strict=True):
            for k, v in res.info.items():
                info[k] = info.get(k, 0) + v
            for line in notes.splitlines():              # run_method's notes, per shard (of its windows only)
                log.info(f"[windows {shard.start}..{shard.start + len(shard.rows) - 1}] {line}")
        results = [res for res, _ in parts]
        return MethodResult(name, concat_metrics([r.metrics for r in results]), all(r.deterministic for r in results),
                            time.perf_counter() - t0, info)


@contextlib.contextmanager
def sharded_runner(spec: str, source: Source, all_windows: Windows):
    """A ``ShardedRunner`` on the cluster ``spec`` (as for ``connect``), for the duration of the block."""
    with connect(spec) as client:
        yield ShardedRunner(client, source, all_windows)


# -- warm workers (bench) --------------------------------------------------------------------------------------

_STATE: dict = {}


def warm_state(setup, args: tuple):
    """``setup(*args)`` built once per worker process and kept (``bench``: data, windows, sampler context)."""
    key = (setup.__module__, setup.__qualname__, args)
    with _CACHE_LOCK:
        if key not in _STATE:
            _STATE.clear()
            _STATE[key] = setup(*args)
        return _STATE[key]


def warm(setup, args: tuple) -> None:
    """Build this worker's state now (the state stays here: nothing is sent back)."""
    torch.set_num_threads(1)
    warm_state(setup, args)


def warm_work(setup, args: tuple, work, a: int, b: int):
    torch.set_num_threads(1)
    return work(warm_state(setup, args), a, b)


def run_warm(client, setup, args: tuple, work, ranges: list[tuple[int, int]]) -> tuple[list, float, float]:
    """``work(state, a, b)`` for each range on the cluster, ``state = setup(*args)`` built on every worker
    *before* the clock starts (as a forked benchmark builds its state before forking); returns the results in
    order, the seconds from the first submission to the last result, and the seconds the warm-up took."""
    from dask.distributed import wait
    t0 = time.perf_counter()
    workers = list(client.scheduler_info()["workers"])
    wait([client.submit(warm, setup, args, workers=[w], allow_other_workers=False, pure=False) for w in workers])
    t1 = time.perf_counter()
    futures = [client.submit(warm_work, setup, args, work, a, b, retries=RETRIES, pure=False) for a, b in ranges]
    results = client.gather(futures)
    return results, time.perf_counter() - t1, t1 - t0
