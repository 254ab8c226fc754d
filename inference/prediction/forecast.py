"""A forecast as arrays: every pedestrian-window's prediction as an ``xarray.Dataset``, streamed to zarr.

Dimensions ``window``, ``sample``, ``step`` (predicted steps 1..n_pred), ``xy``; with decision posteriors also
``obs_step`` (the observed transitions t = 1..n_obs-1), ``vehicle`` (the scene's vehicle slots) and ``scale_class``. Variables:

==============  ==========================  =====================================================================
samples         [window, sample, step, xy]  predicted positions X_k, m, in the data's frame
weight          [window, sample]            w_k, summing to 1 per window
log_weight      [window, sample]            log w_k up to a constant per window (the importance log-ratios)
ess             [window]                    1 / sum_k w_k^2 of ``weight``
proposal_ess    [window]                    ESS of the importance weights behind the prediction (the same as
                                            ``ess`` when the samples carry them; with ``forward =
                                            "posterior-mean"`` the samples are equally weighted decision draws)
p_attention     [window, obs_step, vehicle] P(r_t = vehicle | observed track), where the method has decisions
p_none          [window, obs_step]          P(r_t = none | observed track): no candidate vehicle
p_yield         [window, obs_step]          P(q_t = 0 | observed track)
p_scale         [window, scale_class]       P(c | observed track), the scale class of the velocity random walk
==============  ==========================  =====================================================================

The decisions are the sampler's own: the exact discrete posterior given each of the prediction's draws of v,
averaged with the draws' importance weights (``inference.sampling.decisions``; their ESS is ``proposal_ess``).

Coordinates: ``clip``, ``start_frame``, ``agent_id`` (window), ``t`` (step, seconds after the last observed
frame). Positions are float32 where every coordinate of the data is within ``FLOAT32_SAFE_M`` of the origin
(float32 resolves better than 1 mm there) and float64 otherwise (map-projected coordinates). In a zarr store,
float32 ``samples`` pass numcodecs' ``Delta`` filter before blosc (``samples_filters``: exact, fewer bytes).
"""
from __future__ import annotations

import os
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from inference.evaluation.methods import check_options, get_predictor
from inference.importance import ess_of
from inference.types import PredictConfig, Prediction, check_prediction
from inference.util import scratch
from inference.util.forked import forked_map
from inference.util.threads import torch_threads
from inference.util.zarr_region import write_region
from osp_pyro.data import Windows
from osp_pyro.params import OSPParams

FLOAT32_SAFE_M = 1.0e4


def position_dtype(windows: Windows) -> np.dtype:
    """float32 when it resolves every position of these windows to better than 1 mm, else float64."""
    big = float(windows.observed.abs().max()) if len(windows) else 0.0
    return np.dtype(np.float32 if big < FLOAT32_SAFE_M else np.float64)


def positions(samples: Tensor, dtype: np.dtype) -> np.ndarray:
    """``samples`` as a numpy array of ``dtype`` (the samples' own memory where they have it, e.g. float32 from a
    sampler inside ``util.scratch.reusing(positions=torch.float32)``; else a copy, into a reused buffer inside
    ``reusing()``)."""
    if samples.numpy().dtype == dtype:
        return samples.numpy()
    out = scratch.empty("positions", tuple(samples.shape), torch.from_numpy(np.empty(0, dtype)).dtype).numpy()
    np.copyto(out, samples.numpy(), casting="same_kind")
    return out


class Variable(NamedTuple):
    """One array of a batch: its dimensions and values (``BatchArrays[name]``, as a Dataset's ``ds[name]``)."""
    dims: tuple
    values: np.ndarray


class BatchArrays:
    """One batch's variables and coordinates as ``to_dataset`` lays them out, before (without) the Dataset: what
    the store's sink writes (``ZarrStore.write``) in the workers, which need no Dataset (``to_dataset``: one per
    batch, xarray's checks and indexes) and so no xarray. The read API is the Dataset's that ``ZarrStore`` uses:
    ``sizes``, ``variables``, ``ds[name].dims`` / ``.values``."""

    def __init__(self, data: dict, coords: dict, attrs: dict):
        self.data, self.coords, self.attrs = data, coords, attrs      # name: (dims, values), as xr.Dataset takes
        self.sizes = {d: n for dims, values in data.values() for d, n in zip(dims, np.shape(values), strict=True)}

    @property
    def variables(self) -> list:
        """The data variables, then the coordinates along ``window`` (the others are written with the store)."""
        return [*self.data, *(c for c, v in self.coords.items() if isinstance(v, tuple) and "window" in v[0])]

    def __getitem__(self, name: str) -> Variable:
        dims, values = self.data[name] if name in self.data else self.coords[name]
        return Variable(tuple(dims) if isinstance(dims, tuple) else (dims,), values)

    def to_dataset(self):
        import xarray as xr
        return xr.Dataset(self.data, coords=self.coords, attrs=self.attrs)

    def all_variables(self) -> dict:
        """{name: (dims, values)} of every variable and coordinate, as the Dataset holds them (a dimension's
        coordinate given by its values alone: along itself; a list: its numpy array)."""
        out = {}
        for name, v in {**self.data, **self.coords}.items():
            dims, values = v if isinstance(v, tuple) else ((name,), v)
            out[name] = ((dims,) if isinstance(dims, str) else tuple(dims), np.asarray(values))
        return out


def to_dataset(windows: Windows, pred: Prediction, *, method: str, dtype: np.dtype | None = None):
    """The Dataset of one batch of windows (module docstring), with the prediction's decisions where it has them."""
    return batch_arrays(windows, pred, method=method, dtype=dtype).to_dataset()


def batch_arrays(windows: Windows, pred: Prediction, *, method: str, dtype: np.dtype | None = None) -> BatchArrays:
    """``to_dataset``'s variables, coordinates and attributes, without the Dataset."""
    dtype = dtype or position_dtype(windows)
    B, K, S, _ = pred.samples.shape
    w = pred.weights.double()
    log_w = pred.log_weights.double() if pred.log_weights is not None else torch.log(w)
    log_w = log_w - torch.logsumexp(log_w, -1, keepdim=True)          # normalised: log w_k exactly
    data = {
        "samples": (("window", "sample", "step", "xy"), positions(pred.samples, dtype)),
        "weight": (("window", "sample"), w.numpy()),
        "log_weight": (("window", "sample"), log_w.numpy()),
        "ess": (("window",), ess_of(w).numpy()),
        "proposal_ess": (("window",), (pred.ess if pred.ess is not None else ess_of(w)).double().numpy()),
    }
    decisions = pred.p_attention is not None
    if decisions:
        data["p_attention"] = (("window", "obs_step", "vehicle"), pred.p_attention.numpy())
        data["p_none"] = (("window", "obs_step"), pred.p_none.numpy())
        data["p_yield"] = (("window", "obs_step"), pred.p_yield.numpy())
        data["p_scale"] = (("window", "scale_class"), pred.p_scale.numpy())
    index = windows.index
    coords = {
        "clip": ("window", index["clip"].to_numpy(dtype=object)),
        "start_frame": ("window", index["start_frame"].to_numpy(np.int64)),
        "agent_id": ("window", index["agent_id"].to_numpy(np.int64)),
        "step": np.arange(1, S + 1),
        "t": ("step", np.arange(1, S + 1) * windows.dt),
        "xy": ["x", "y"],
    }
    if decisions:
        coords["obs_step"] = np.arange(1, pred.p_yield.shape[1] + 1)
    return BatchArrays(data, coords, {"method": method, "n_obs": windows.n_obs, "dt": windows.dt})


def forecast_batches(windows: Windows, params: OSPParams | None, method: str = "osp",
                     config: PredictConfig = PredictConfig(), chunk_size: int = 512,
                     dtype: np.dtype | None = None, sink=None, reuse: bool = False):
    """The Dataset of each batch of ``chunk_size`` windows, in window order (one position dtype for all:
    ``dtype``, default ``position_dtype(windows)``; a shard of a larger run passes the whole run's), with the
    decision posteriors where the method gives them.

    ``sink(arrays, start)``: called on each batch where it is computed (here, or in the forked workers when
    there are any) with its ``BatchArrays`` (the Dataset's arrays, without building it), its result yielded
    instead of the Dataset (``ZarrStore.write``: every batch written by the process that computed it); with
    workers, ``sink(template, None)`` here once they have started, ``template`` the first window's
    ``BatchArrays`` (``ZarrStore``: the store, created while the workers compute; they wait for it).

    ``reuse`` (implied by a ``sink``): the caller is done with each batch's Dataset before it asks for the next,
    whose large arrays then reuse the same memory (``util.scratch.reusing``), and the sampler writes the samples
    in the store's dtype (``dtype``) directly (the values of the cast, without the float64 array)."""
    options = check_options([method], config.options, config.paper_compat)[method]
    predictor, cfg, params = get_predictor(method, config, params)
    dtype = dtype or position_dtype(windows)
    # ``workers`` > 1 (the samplers' option): whole batches in forked workers -- sampling and arrays alike --
    # each running the sampler in-process; keyed noise makes the batches independent.
    workers, threads = getattr(options, "workers", 1), getattr(options, "threads", None)

    def dataset(batch: Windows):
        """The batch's Dataset, or for the sink its ``BatchArrays`` (the sink needs no Dataset)."""
        with torch_threads(threads):
            pred = check_prediction(batch, predictor(batch, params, cfg))
        arrays = batch_arrays(batch, pred, method=method, dtype=dtype)
        return arrays if sink is not None else arrays.to_dataset()

    def batch(start: int):
        part = windows.select(torch.arange(start, min(start + chunk_size, len(windows))))
        if sink is None and not reuse:
            return dataset(part)
        # each batch consumed before the next: its large arrays reuse memory, and the sampler writes the store's dtype
        with scratch.reusing(positions=torch.from_numpy(np.empty(0, dtype)).dtype):
            return dataset(part) if sink is None else sink(dataset(part), start)

    starts, meanwhile = range(0, len(windows), chunk_size), None
    if workers > 1 and len(starts) > 1:
        cfg = replace(cfg, options={**cfg.options, "workers": 1})
        # The first window here, every batch in the workers: what every process builds on first use (the
        # sampler's noise bank and proposals, a Dataset's imports) is then built once, before the fork, and
        # inherited by the workers, and no batch waits for a serial one (the machine's other cores idle). The
        # sink's store is created from the template here while the workers compute (``ZarrStore``: they wait).
        template = dataset(windows.select(torch.arange(1)))
        if sink is not None:
            meanwhile = partial(sink, template, None)
    yield from forked_map(batch, starts, workers, meanwhile)


def forecast(data, params: OSPParams | str | None, method: str = "osp", config: PredictConfig = PredictConfig(),
             *, at: int | str | None = None, chunk_size: int = 512):
    """The forecast of every pedestrian in ``data`` (a canonical table or ``Windows``) as one Dataset.

    ``at``: predict live from the 3 s ending at that frame (``"last"``: each clip's last frame), needing no
    future; None: every evaluation window of the table. A table is checked as ``load`` checks one
    (``osp_pyro.data.validate``), every other argument too, before any work (TypeError / ValueError naming it)."""
    import xarray as xr

    from inference.prediction.checks import check_config, check_count, check_method, check_params
    from osp_pyro.data import make_windows
    method = check_method("forecast", method)
    params = check_params("forecast", params)
    config = check_config("forecast", config)
    chunk_size = check_count("forecast", "chunk_size", chunk_size)
    if not isinstance(data, (Windows, pd.DataFrame)):
        raise TypeError(f"forecast: data must be a canonical table (a pandas DataFrame) or Windows, got "
                        f"{type(data).__name__}")
    if isinstance(data, Windows):
        windows = data
    elif at is None:
        windows = make_windows(data)
    else:
        from osp_pyro.data import make_live_windows
        windows = make_live_windows(data, at=at)
    if params is not None:
        params.check_dt(windows.dt, "the data")
    return xr.concat(list(forecast_batches(windows, params, method, config, chunk_size)), dim="window")


COLUMNS = ["clip", "start_frame", "agent_id", "sample", "weight", "log_weight", "ess", "proposal_ess", "step",
           "frame", "t", "x", "y"]


def long_table(ds):
    """The Dataset as one row per window x sample x step (``COLUMNS``), for CSV / Parquet."""
    import pandas as pd
    B, K, S = ds.sizes["window"], ds.sizes["sample"], ds.sizes["step"]
    per_window = lambda name: np.repeat(ds[name].values, K * S)
    per_sample = lambda name: np.repeat(ds[name].values.reshape(-1), S)
    step = np.tile(ds["step"].values, B * K)
    xy = ds["samples"].values.reshape(B * K * S, 2)
    return pd.DataFrame({
        "clip": per_window("clip"), "start_frame": per_window("start_frame"), "agent_id": per_window("agent_id"),
        "sample": np.tile(np.repeat(np.arange(K), S), B), "weight": per_sample("weight"),
        "log_weight": per_sample("log_weight"), "ess": per_window("ess"), "proposal_ess": per_window("proposal_ess"),
        "step": step, "frame": per_window("start_frame") + int(ds.attrs["n_obs"]) - 1 + step,
        "t": np.tile(np.round(ds["t"].values, 6), B * K), "x": xy[:, 0], "y": xy[:, 1],
    }, columns=COLUMNS)


class TableWriter:
    """Append batches to a CSV or a Parquet file as long tables (pyarrow's writers: pandas' CSV writer is ~30x
    slower on these tables)."""

    def __init__(self, path: Path, suffix: str):
        import pyarrow  # noqa: F401  (a core dependency; imported here so the module loads without it)
        self.path, self.suffix, self.writer, self.n = Path(path), suffix, None, 0

    def write(self, ds) -> None:
        import pyarrow as pa
        table = pa.Table.from_pandas(long_table(ds), preserve_index=False)
        if self.writer is None:
            if self.suffix == ".csv":
                import pyarrow.csv as pacsv
                self.writer = pacsv.CSVWriter(str(self.path), table.schema)
            else:
                import pyarrow.parquet as pq
                self.writer = pq.ParquetWriter(str(self.path), table.schema)
        self.writer.write_table(table)
        self.n += ds.sizes["window"]

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


SAMPLES_CHUNK = 256       # most windows per zarr chunk of ``samples`` (10 MB as float32, K = 100)


def samples_chunk(chunk: int) -> int:
    """The windows per zarr chunk of ``samples`` in a store of ``chunk``-window chunks: ``chunk`` itself up to
    ``SAMPLES_CHUNK``, else its largest divisor of at most ``SAMPLES_CHUNK`` windows (a batch's region is still whole
    chunks), unless that is below ``SAMPLES_CHUNK / 4`` (then ``chunk``). Why: a 2,048-window chunk of samples is 82 MB,
    whose encoding buffers the allocator maps and zeroes afresh for every batch (measured: 256-window chunks cut the
    writer's CPU per batch by about a fifth, the same bytes on disk)."""
    if chunk <= SAMPLES_CHUNK:
        return chunk
    best = max(d for d in range(1, SAMPLES_CHUNK + 1) if chunk % d == 0)
    return best if 4 * best >= SAMPLES_CHUNK else chunk


def samples_filters(dtype: np.dtype) -> list:
    """The zarr filters of ``samples`` in ``dtype``: for float32, numcodecs' ``Delta`` over each (x, y) pair read as
    one int64, before the store's blosc compressor; none for float64.

    Why: the steps of one path differ in their low bits only, so the differences leave blosc fewer bytes to write,
    compressed in less CPU. Exact: integer differences wrap and their cumulative sums give back every bit (NaN,
    inf and -0.0 included); zarr and xarray read the store with the standard codec."""
    import numcodecs
    return [numcodecs.Delta("<i8")] if np.dtype(dtype) == np.float32 else []


def store_encoding(ds, chunk: int) -> dict:
    """The zarr encoding of a forecast store of ``ds``'s variables in ``chunk``-window chunks: every variable along
    ``window`` (the window coordinates too) one chunk of ``chunk`` windows, whole along the other dimensions,
    ``samples`` in whole sub-chunks of it (``samples_chunk``) with ``samples_filters``."""
    data_vars = set(ds.data if isinstance(ds, BatchArrays) else ds.data_vars)      # ``ds``: or ``BatchArrays``
    encoding = {v: {"chunks": tuple((samples_chunk(chunk) if v == "samples" else chunk) if d == "window" else k
                                    for d, k in zip(ds[v].dims, np.shape(ds[v].values), strict=True))}
                for v in ds.variables if v in data_vars or "window" in ds[v].dims}
    if "samples" in encoding:
        encoding["samples"]["filters"] = samples_filters(ds["samples"].values.dtype)
    return encoding


class ZarrStore:
    """One zarr store written batch by batch, each batch into its final place: a template (``write(ds, None)``,
    the first window's Dataset), else the first batch (start 0), creates the store with every window variable
    sized for all ``n_windows``, then every batch writes its own region ``window = [start, start + n)``,
    whichever process computed it (no two batches share a chunk: one zarr chunk of ``chunk`` windows, default
    the first batch's, per batch and variable, whole along the other dimensions: ``store_encoding``). Memory does
    not grow with the number of windows; the store is complete only once ``close`` has consolidated its metadata
    (the caller then renames it into place).

    The process that makes the ``ZarrStore`` creates the store; a forked worker's batch waits until it exists
    (``created``, shared with the workers), so that the store can be created while the workers compute."""

    def __init__(self, path: Path, n_windows: int, chunk: int | None = None):
        import multiprocessing as mp

        # the workers write chunks with numcodecs, imported here before any fork; zarr (a few tenths of a
        # second) only where the store is created, while the workers compute
        import numcodecs  # noqa: F401
        self.path, self.n_windows, self.chunk, self.exists = Path(path), n_windows, chunk, False
        self.owner = os.getpid()
        try:
            self.created = mp.get_context("fork").Event()       # set once the store exists, seen by the workers
        except (OSError, ValueError):        # no POSIX semaphores (some sandboxes) or no fork: one process only
            self.created = None

    def write(self, ds, start: int | None) -> dict | None:
        """Write one batch (a Dataset or ``BatchArrays``) at window ``start`` (None: a template, only creating)."""
        if os.getpid() != self.owner:
            self.wait_created()
        elif not self.exists:
            if start not in (0, None):
                raise ValueError(f"ZarrStore {self.path}: the store is created by a template or the batch at "
                                 f"window 0, not by the batch at {start}")
            self.create(ds)
            if start is None:
                return None
        # straight to the chunks' files (``util.zarr_region``: zarr's bytes without its codec pipeline); step, t,
        # xy, obs_step are written with the store
        for name in ds.variables:
            if "window" in ds[name].dims:
                if ds[name].dims[0] != "window":
                    raise ValueError(f"ZarrStore {self.path}: {name} has window as a dimension other than its first")
                write_region(self.path / str(name), ds[name].values, start)
        return batch_counts(ds)

    def create(self, ds) -> None:
        """The store of ``ds``'s variables (a Dataset or ``BatchArrays``), every window variable sized for
        ``n_windows``, with ``ds``'s windows where ``ds`` is a batch (``write``: a template's are left to the batch
        at 0). Its metadata as JSON (``util.zarr_meta``: zarr's files, without importing zarr or xarray in the
        process that forks the samplers), the arrays along other dimensions than ``window`` written with it;
        xarray's ``to_zarr`` for a Dataset that module does not reproduce."""
        from inference.util.zarr_meta import dataset_variables, store_metadata, write_metadata
        n = ds.sizes["window"]
        chunk = n if self.chunk is None else min(self.chunk, self.n_windows)
        if isinstance(ds, BatchArrays):
            variables, data_vars = ds.all_variables(), list(ds.data)
        else:
            variables, data_vars = dataset_variables(ds), list(ds.data_vars)
        encoding = store_encoding(ds, chunk)
        meta = store_metadata(variables, data_vars, ds.attrs, encoding, {"window": max(self.n_windows, n)})
        if meta is None:
            self.create_with_zarr(ds.to_dataset() if isinstance(ds, BatchArrays) else ds, encoding)
        else:
            write_metadata(self.path, meta)
            for name, (dims, values) in variables.items():
                if "window" not in dims:                    # step, t, xy, obs_step: one chunk each
                    write_region(self.path / name, values, 0)
        self.exists = True
        if self.created is not None:
            self.created.set()

    def create_with_zarr(self, ds, encoding: dict) -> None:
        """``create`` by xarray's ``to_zarr`` of ``ds``, then every window variable resized for ``n_windows``."""
        import zarr
        ds.to_zarr(self.path, mode="w", zarr_format=2, consolidated=False, encoding=encoding)
        if self.n_windows > ds.sizes["window"]:
            for _, arr in zarr.open_group(str(self.path), mode="r+", zarr_format=2).arrays():
                dims = list(arr.attrs["_ARRAY_DIMENSIONS"])
                if "window" in dims:
                    arr.resize(tuple(self.n_windows if d == "window" else k for d, k in zip(dims, arr.shape)))

    def wait_created(self) -> None:
        """In a forked worker: until the owner has created the store (a RuntimeError if the owner has ended)."""
        if self.created is None:
            raise RuntimeError(f"ZarrStore {self.path}: forked workers cannot wait for the store on this system (no "
                               "POSIX semaphores); predict in one process (--workers 1)")
        while not self.created.wait(1.0):
            if os.getppid() != self.owner:
                raise RuntimeError(f"ZarrStore {self.path}: the process creating the store ended before creating it")

    def close(self) -> None:
        """The store's consolidated metadata (``util.zarr_meta.consolidate``: zarr's ``.zmetadata``)."""
        from inference.util.zarr_meta import consolidate
        consolidate(self.path)


def batch_counts(ds) -> dict:
    """What the run's report counts of one batch: windows, samples per window, collapsed weights (ESS < 5 %)."""
    K = ds.sizes["sample"]
    return {"windows": ds.sizes["window"], "samples": K,
            "collapsed": int((ds["proposal_ess"].values < 0.05 * K).sum())}


def write_forecast(windows: Windows, params: OSPParams | None, method: str, config: PredictConfig, out: Path, *,
                   chunk_size: int = 512, progress=None) -> dict:
    """Stream the forecast of ``windows`` to ``out`` (.zarr, .parquet or .csv), atomically (a temporary path
    beside it, renamed at the end); ``progress(n)`` is called after each batch. Returns counts for the report.
    A zarr store is written by the processes that compute the batches (``ZarrStore``), a table by this one."""
    from inference.util.atomic import atomic_path
    check_suffix(out)
    total = {"windows": 0, "samples": config.n_samples, "collapsed": 0}
    with atomic_path(out) as tmp:
        if Path(out).suffix == ".zarr":
            writer = ZarrStore(tmp, len(windows), chunk_size)
            sink = writer.write
        else:
            writer = TableWriter(tmp, Path(out).suffix)
            sink = None
        batches = forecast_batches(windows, params, method, config, chunk_size, sink=sink)
        try:
            for r in batches:
                if sink is None:
                    writer.write(r)
                    r = batch_counts(r)
                total = {"windows": total["windows"] + r["windows"], "samples": r["samples"],
                         "collapsed": total["collapsed"] + r["collapsed"]}
                if progress:
                    progress(r["windows"])
        finally:
            batches.close()             # the forked workers stopped before atomic_path removes what they wrote
            if sink is None:
                writer.close()          # the table's file, complete or not (atomic_path removes it on failure)
        if sink is not None and len(windows):
            writer.close()              # the store's consolidated metadata: complete
    return total


def check_suffix(target: Path) -> None:
    """``--out``'s format from its suffix: .zarr, .parquet or .csv, else a ValueError (before any work)."""
    if Path(target).suffix not in (".zarr", ".parquet", ".csv"):
        raise ValueError(f"--out {target}: expected a .zarr, .parquet or .csv path")


def resample_by_weight(weights: np.ndarray, seed: int = 0) -> np.ndarray:
    """[B, K] indices of K equally weighted draws from each row's weighted samples: systematic resampling
    (one uniform per row, numpy seed ``seed``; each sample kept about K w_k times)."""
    B, K = weights.shape
    u = (np.random.default_rng(seed).random(B)[:, None] + np.arange(K)) / K          # [B, K] ascending
    cw = np.cumsum(weights / weights.sum(-1, keepdims=True), -1)
    cw[:, -1] = 1.0                                                                  # rounding: end exactly at 1
    return np.stack([np.searchsorted(c, row, side="right") for c, row in zip(cw, u, strict=True)]).clip(0, K - 1)


def to_inference_data(ds, seed: int = 0):
    """The forecast as an ArviZ ``InferenceData`` (``pip install osp-pyro[arviz]``), **resampled by weight**:
    ArviZ treats draws as equally weighted, so each window's ``posterior_predictive`` draws (chain 1, draw =
    sample) are K draws from its weighted samples (``resample_by_weight``, systematic, numpy seed ``seed``;
    equally weighted samples are kept as they are). ArviZ's summaries (means, HDIs) then describe the forecast
    distribution. ``sample_stats`` holds the importance diagnostics of each window: ``ess`` (1 / sum_k w_k^2)
    and ``pareto_k`` (the PSIS tail index of its weights; k > 0.7: not to be trusted), the latter only where
    the forecast's weights are unequal and K >= 50 (a tail of 10 draws): NaN for a window with equal weights,
    and left out when no window has a k (e.g. the default posterior-mean forward, whose draws are unweighted)."""
    import arviz as az
    import xarray as xr

    from inference.posterior.guide_proposal import pareto_k
    w = ds["weight"].values                                                          # [window, sample]
    equal = np.allclose(w, w[:, :1], rtol=1e-9, atol=0)
    samples = ds["samples"].values                                                   # [window, sample, step, xy]
    if not equal:
        idx = resample_by_weight(w, seed)
        samples = np.take_along_axis(samples, idx[:, :, None, None], axis=1)
    draws = {"chain": [0], "draw": np.arange(ds.sizes["sample"])}
    window = {c: ds[c] for c in ("clip", "start_frame", "agent_id")}
    pp = xr.Dataset({"position": (("chain", "draw", "window", "step", "xy"), samples.transpose(1, 0, 2, 3)[None])},
                    coords={**draws, **window, "step": ds["step"], "t": ds["t"], "xy": ds["xy"]})
    stats = {"ess": ("window", ds["ess"].values)}
    k_hat = pareto_k(torch.as_tensor(ds["log_weight"].values)).numpy()              # [window], NaN: undefined
    if np.isfinite(k_hat).any():
        stats["pareto_k"] = ("window", k_hat)
    return az.InferenceData(posterior_predictive=pp, sample_stats=xr.Dataset(stats, coords=window))
