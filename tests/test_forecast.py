"""The forecast as arrays (inference.prediction.forecast): the Dataset against the Prediction it comes from, the
zarr store and the long table written from the same batches, ArviZ, atomic outputs and Ctrl-C."""
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from inference import PredictConfig, forecast, predict, to_inference_data
from inference.prediction.forecast import (
    COLUMNS,
    SAMPLES_CHUNK,
    TableWriter,
    ZarrStore,
    forecast_batches,
    long_table,
    samples_chunk,
    samples_filters,
    store_encoding,
)
from inference.util.atomic import atomic_path
from osp_pyro import embedded_scene, make_windows

pytestmark = pytest.mark.usefixtures("one_thread")
CLI = Path(sys.executable).with_name("osp-pyro")


@pytest.fixture(scope="module")
def scene():
    s = embedded_scene()
    w = make_windows(s.table)
    return s, w.select(torch.arange(0, len(w), 37))             # 30 windows


def test_dataset_is_the_prediction(scene):
    s, w = scene
    config = PredictConfig(n_samples=20, options={"forward": "sample"})
    ds = forecast(w, s.params, "osp", config, chunk_size=7)       # several batches, concatenated
    pred = predict("osp", w, s.params, config)
    assert {k: ds.sizes[k] for k in ("window", "sample", "step", "xy")} == {"window": len(w), "sample": 20, "step": 50, "xy": 2}
    np.testing.assert_array_equal(ds["samples"].values, pred.samples.numpy().astype(ds["samples"].dtype))
    w_ = ds["weight"].values
    np.testing.assert_allclose(w_.sum(-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(ds["ess"].values, 1.0 / (w_ * w_).sum(-1), rtol=1e-12)
    np.testing.assert_allclose(np.exp(ds["log_weight"].values), w_, rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(ds["proposal_ess"].values, pred.ess.numpy())
    assert list(ds["clip"].values) == list(w.index["clip"]) and list(ds["agent_id"].values) == list(w.index["agent_id"])
    # decision posteriors: probabilities over the 29 observed steps, attention + none = 1
    p_att, p_yield = ds["p_attention"].values, ds["p_yield"].values
    assert p_att.shape[:2] == p_yield.shape == (len(w), 29)
    assert ((p_yield >= 0) & (p_yield <= 1 + 1e-12)).all() and (p_att.sum(-1) <= 1 + 1e-9).all()


def test_forked_workers_give_the_same_forecast(scene):
    """``workers`` > 1 predicts whole batches in forked processes: the same samples, bit for bit, as one process
    with other batches (keyed noise); the weights and the decision posteriors to rounding (the batched sums of the
    step-gain mixture and of the decisions add in another order with other batch shapes)."""
    s, w = scene
    one = forecast(w, s.params, "osp", PredictConfig(n_samples=20), chunk_size=30)
    two = forecast(w, s.params, "osp", PredictConfig(n_samples=20, options={"workers": 2}), chunk_size=7)
    rounded = ["p_attention", "p_none", "p_yield", "p_scale", "weight", "log_weight", "ess", "proposal_ess"]
    assert one.drop_vars(rounded).identical(two.drop_vars(rounded))
    for name in rounded:
        np.testing.assert_allclose(one[name].values, two[name].values, rtol=1e-12, atol=1e-12)


def test_forked_map_keeps_order_and_raises_worker_errors():
    from inference.util.forked import forked_map
    assert list(forked_map(lambda i: i * i, range(9), 3)) == [i * i for i in range(9)]

    def fails_at_5(i):
        if i == 5:
            raise ValueError("item 5 is bad")
        return i
    with pytest.raises(ValueError, match="item 5 is bad"):
        list(forked_map(fails_at_5, range(9), 2))

    def dies_at_2(i):
        if i == 2:
            os._exit(3)
        return i
    with pytest.raises(RuntimeError, match="died"):
        list(forked_map(dies_at_2, range(6), 2))


def test_zarr_and_long_table_from_the_same_batches(scene, tmp_path):
    import xarray as xr
    s, w = scene
    batches = list(forecast_batches(w, s.params, "osp", PredictConfig(n_samples=10), chunk_size=11))
    # each batch into its region, the last one first (any order: one zarr chunk per batch)
    store = ZarrStore(tmp_path / "f.zarr", len(w))
    table = TableWriter(tmp_path / "f.parquet", ".parquet")
    store.write(batches[0], 0)
    for i in reversed(range(1, len(batches))):
        store.write(batches[i], 11 * i)
    for ds in batches:
        table.write(ds)
    store.close()
    table.close()
    whole = xr.concat(batches, dim="window")
    back = xr.open_zarr(tmp_path / "f.zarr").load()
    assert xr.open_zarr(tmp_path / "f.zarr")["samples"].encoding["chunks"] == (11, 10, 50, 2)
    for name in ("samples", "weight", "log_weight", "ess", "p_yield"):
        np.testing.assert_array_equal(back[name].values, whole[name].values)
    import pandas as pd
    rows = pd.read_parquet(tmp_path / "f.parquet")
    assert list(rows.columns) == COLUMNS and len(rows) == len(w) * 10 * 50
    pd.testing.assert_frame_equal(rows, long_table(whole), check_dtype=False)
    one = rows[(rows["agent_id"] == w.index["agent_id"][3]) & (rows["start_frame"] == w.index["start_frame"][3])
               & (rows["clip"] == w.index["clip"][3]) & (rows["sample"] == 2) & (rows["step"] == 7)]
    assert tuple(one[["x", "y"]].iloc[0]) == pytest.approx(tuple(whole["samples"].values[3, 2, 6]))


def test_large_batches_store_their_samples_in_whole_smaller_chunks(scene, tmp_path):
    import xarray as xr
    assert [samples_chunk(c) for c in (11, SAMPLES_CHUNK, 549, 2048, 1942)] == [11, SAMPLES_CHUNK, 183, 256, 1942]
    s, w = scene
    ds = next(forecast_batches(w.select(torch.arange(3)), s.params, "osp", PredictConfig(n_samples=4), chunk_size=3))
    big = xr.concat([ds] * 171, dim="window")                              # 513 windows: batches of 342 and 171
    store = ZarrStore(tmp_path / "f.zarr", len(big.window), 342)
    store.write(big.isel(window=slice(0, 342)), 0)
    store.write(big.isel(window=slice(342, None)), 342)
    store.close()
    back = xr.open_zarr(tmp_path / "f.zarr")
    assert back["samples"].encoding["chunks"][0] == 171 and back["weight"].encoding["chunks"][0] == 342
    np.testing.assert_array_equal(back["samples"].values, big["samples"].values)
    np.testing.assert_array_equal(back["weight"].values, big["weight"].values)


def test_a_store_written_batch_by_batch_reusing_memory_is_the_forecast(scene, tmp_path):
    """``write_forecast`` to zarr writes each batch before computing the next and reuses its large arrays
    (``util.scratch``): every batch's samples still land intact, as ``forecast`` returns them."""
    import xarray as xr

    from inference.prediction.forecast import write_forecast
    s, w = scene
    config = PredictConfig(n_samples=10)
    write_forecast(w, s.params, "osp", config, tmp_path / "f.zarr", chunk_size=8)          # 4 batches
    back = xr.open_zarr(tmp_path / "f.zarr").load()
    whole = forecast(w, s.params, "osp", config, chunk_size=8)
    for name in ("samples", "weight", "log_weight", "p_yield"):
        np.testing.assert_array_equal(back[name].values, whole[name].values)


def test_a_store_from_a_template_written_by_forked_workers_is_the_one_process_store(scene, tmp_path):
    """With workers the store is created from the first window's Dataset (``ZarrStore.write(template, None)``)
    before the fork and every batch, the first included, is written by a worker: the same arrays, chunks and
    metadata as the store one process writes."""
    import json

    import zarr

    from inference.prediction.forecast import write_forecast
    s, w = scene
    w = w.select(torch.arange(17))                                  # batches of 8, 8, 1
    one, two = tmp_path / "one.zarr", tmp_path / "two.zarr"
    write_forecast(w, s.params, "osp", PredictConfig(n_samples=10), one, chunk_size=8)
    write_forecast(w, s.params, "osp", PredictConfig(n_samples=10, options={"workers": 2}), two, chunk_size=8)
    meta = lambda root: {p.relative_to(root): json.loads(p.read_text()) for p in sorted(root.rglob(".z*"))}
    assert meta(one) == meta(two)
    a, b = zarr.open_group(str(one), mode="r"), zarr.open_group(str(two), mode="r")
    assert a["samples"].chunks == (8, 10, 50, 2) and a["clip"].chunks == (8,)
    for name, arr in a.arrays():
        np.testing.assert_array_equal(arr[...], b[name][...])
    # the template alone, then every batch in any order (the first last)
    batches = list(forecast_batches(w, s.params, "osp", PredictConfig(n_samples=10), chunk_size=8))
    store = ZarrStore(tmp_path / "three.zarr", len(w), 8)
    assert store.write(batches[0].isel(window=slice(0, 1)), None) is None
    for i in reversed(range(len(batches))):
        store.write(batches[i], 8 * i)
    store.close()
    assert meta(one) == meta(tmp_path / "three.zarr")
    for name, arr in zarr.open_group(str(tmp_path / "three.zarr"), mode="r").arrays():
        np.testing.assert_array_equal(arr[...], a[name][...])
    with pytest.raises(ValueError, match="created by a template or the batch at window 0"):
        ZarrStore(tmp_path / "four.zarr", len(w), 8).write(batches[1], 8)
    # forked workers wait for the store their parent creates meanwhile (here late: after they have finished)
    from inference.util.forked import forked_map
    late = ZarrStore(tmp_path / "late.zarr", len(w), 8)

    def create_late():
        time.sleep(0.3)
        late.write(batches[0].isel(window=slice(0, 1)), None)
    counts = list(forked_map(lambda i: late.write(batches[i], 8 * i), range(len(batches)), 2, create_late))
    late.close()
    assert [c["windows"] for c in counts] == [8, 8, 1] and meta(one) == meta(tmp_path / "late.zarr")
    for name, arr in zarr.open_group(str(tmp_path / "late.zarr"), mode="r").arrays():
        np.testing.assert_array_equal(arr[...], a[name][...])

    def fails():
        raise OSError("no space left")
    with pytest.raises(OSError, match="no space left"):             # raised here, the workers stopped
        list(forked_map(lambda i: time.sleep(30), range(2), 2, fails))


def test_a_store_written_chunk_by_chunk_is_zarrs_own_bytes(scene, tmp_path):
    """``ZarrStore`` writes each batch's chunks straight to their files (``util.zarr_region``): every file of the
    store, edge chunks, strings and the fill value's empty chunks included, is the bytes zarr writes for the
    same Dataset and chunks, with one process and with forked workers."""
    import xarray as xr
    import zarr

    from inference.prediction.forecast import write_forecast
    from inference.util.zarr_region import write_region
    s, w = scene
    w = w.select(torch.arange(17))                                  # batches of 8, 8, 1: an edge chunk
    config = PredictConfig(n_samples=10)
    whole = forecast(w, s.params, "osp", config, chunk_size=8)
    ref = tmp_path / "ref.zarr"
    whole.to_zarr(ref, mode="w", zarr_format=2, consolidated=True, encoding=store_encoding(whole, 8))
    files = lambda root: {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}.zarr"
        write_forecast(w, s.params, "osp", PredictConfig(n_samples=10, options={"workers": workers}), out,
                       chunk_size=8)
        assert files(out) == files(ref)
    # chunks of many blosc blocks: blosc's own threads would order them as they finish (``blosc_one_thread``)
    big = xr.Dataset({"a": (("window", "x"), np.random.default_rng(0).normal(size=(256, 2 ** 15)).astype(np.float32))})
    enc = {"a": {"chunks": (32, 2 ** 15)}}
    big.to_zarr(tmp_path / "big_ref.zarr", mode="w", zarr_format=2, encoding=enc)
    big.isel(window=slice(0, 32)).to_zarr(tmp_path / "big.zarr", mode="w", zarr_format=2, encoding=enc)
    zarr.open_array(str(tmp_path / "big.zarr" / "a"), mode="r+", zarr_format=2).resize((256, 2 ** 15))
    write_region(tmp_path / "big.zarr" / "a", big["a"].values[32:], 32)
    assert files(tmp_path / "big.zarr" / "a") == files(tmp_path / "big_ref.zarr" / "a")
    # nested chunk keys (dimension separator "/"), an edge chunk among them
    a = np.random.default_rng(1).normal(size=(10, 3, 4)).astype(np.float32)
    for name in ("nested_ref", "nested"):
        zarr.create_array(str(tmp_path / name), shape=a.shape, chunks=(4, 3, 4), dtype="f4", zarr_format=2,
                          chunk_key_encoding={"name": "v2", "separator": "/"})
    zarr.open_array(str(tmp_path / "nested_ref"), mode="r+")[...] = a
    write_region(tmp_path / "nested", a, 0)
    assert files(tmp_path / "nested") == files(tmp_path / "nested_ref")
    # a chunk equal to the fill value is left out (zarr's write_empty_chunks=False), removed where it was written
    empty = tmp_path / "empty.zarr"
    xr.Dataset({"a": (("window", "x"), np.arange(12.0).reshape(6, 2))}).to_zarr(
        empty, mode="w", zarr_format=2, encoding={"a": {"chunks": (2, 2)}})
    write_region(empty / "a", np.full((4, 2), np.nan), 2)
    assert sorted(p.name for p in (empty / "a").glob("[0-9]*")) == ["0.0"]
    np.testing.assert_array_equal(xr.open_zarr(empty)["a"].values[2:], np.nan)
    with pytest.raises(ValueError, match="not whole chunks"):
        write_region(empty / "a", np.zeros((2, 2)), 1)


def test_float32_samples_are_stored_as_deltas_and_read_back_bit_for_bit(scene, tmp_path):
    """A float32 store's ``samples`` carry numcodecs' ``Delta`` over (x, y) pairs as int64 (``samples_filters``):
    zarr and xarray read back every bit written, the forecast's samples and extreme values alike (NaN, inf,
    -0.0, the largest and the smallest floats, differences that wrap), and the float64 samples have no filter."""
    import json

    import xarray as xr
    import zarr

    from inference.prediction.forecast import write_forecast
    s, w = scene
    out = tmp_path / "f.zarr"
    write_forecast(w, s.params, "osp", PredictConfig(n_samples=10), out, chunk_size=8)
    meta = json.loads((out / "samples" / ".zarray").read_text())
    assert meta["dtype"] == "<f4" and meta["filters"] == [{"id": "delta", "dtype": "<i8", "astype": "<i8"}]
    whole = forecast(w, s.params, "osp", PredictConfig(n_samples=10), chunk_size=8)
    bits = lambda a: np.asarray(a).view(np.uint32)
    np.testing.assert_array_equal(bits(xr.open_zarr(out)["samples"].values), bits(whole["samples"].values))
    extreme = whole["samples"].values.copy()
    f32 = np.finfo(np.float32)
    extreme[0, 0, :6, 0] = [np.nan, np.inf, -np.inf, -0.0, f32.max, f32.smallest_subnormal]
    extreme[0, 0, 6:12, 1] = [-f32.max, f32.max, -f32.max, 0.0, -f32.smallest_subnormal, np.nan]
    extreme[5] = np.random.default_rng(0).integers(0, 2 ** 32, extreme[5].shape, dtype=np.uint32).view(np.float32)
    ds = whole.assign(samples=(whole["samples"].dims, extreme))
    ds.to_zarr(tmp_path / "x.zarr", mode="w", zarr_format=2, encoding=store_encoding(ds, 8))
    np.testing.assert_array_equal(bits(xr.open_zarr(tmp_path / "x.zarr")["samples"].values), bits(extreme))
    np.testing.assert_array_equal(bits(zarr.open_group(str(tmp_path / "x.zarr"), mode="r")["samples"][...]),
                                  bits(extreme))
    assert samples_filters(np.float64) == []


def test_written_chunks_are_released_from_the_page_cache(tmp_path, monkeypatch):
    """``write_region`` tells the kernel every chunk file it wrote is not needed in memory (``posix_fadvise``
    DONTNEED): once as it is written (writeback starts), once more after the region (the pages dropped)."""
    import xarray as xr

    from inference.util.zarr_region import write_region
    if not hasattr(os, "posix_fadvise"):
        pytest.skip("no posix_fadvise on this system: write_region leaves the page cache alone")
    advised = []
    real = os.posix_fadvise

    def record(fd, offset, length, advice):
        advised.append((Path(os.readlink(f"/proc/self/fd/{fd}")).name, advice))
        return real(fd, offset, length, advice)
    a = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    xr.Dataset({"a": (("window", "x"), a[:4])}).to_zarr(tmp_path / "s.zarr", mode="w", zarr_format=2,
                                                        encoding={"a": {"chunks": (4, 3)}})
    import zarr
    zarr.open_array(str(tmp_path / "s.zarr" / "a"), mode="r+").resize((10, 3))
    monkeypatch.setattr(os, "posix_fadvise", record)
    write_region(tmp_path / "s.zarr" / "a", a[4:], 4)                     # chunks 1.0 and the edge chunk 2.0
    assert {advice for _, advice in advised} == {os.POSIX_FADV_DONTNEED}
    names = [n if not n.endswith(".partial") else n.split(".")[1] + "." + n.split(".")[2] for n, _ in advised]
    assert names == ["1.0", "2.0", "1.0", "2.0"]
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "s.zarr" / "a"), mode="r")[...], a)


def test_without_posix_semaphores_a_store_is_written_by_one_process_and_workers_say_why_not(scene, tmp_path,
                                                                                            monkeypatch):
    """Forked workers wait for the store through a semaphore (``ZarrStore.created``); where there is none (some
    sandboxes) one process still writes the store, and workers fail with a RuntimeError saying what to do."""
    import multiprocessing as mp

    import xarray as xr

    from inference.prediction.forecast import write_forecast

    def no_semaphores(self):
        raise OSError(38, "Function not implemented")
    monkeypatch.setattr(type(mp.get_context("fork")), "Event", no_semaphores)
    s, w = scene
    w = w.select(torch.arange(10))
    write_forecast(w, s.params, "osp", PredictConfig(n_samples=10), tmp_path / "one.zarr", chunk_size=5)
    whole = forecast(w, s.params, "osp", PredictConfig(n_samples=10), chunk_size=5)
    np.testing.assert_array_equal(xr.open_zarr(tmp_path / "one.zarr")["samples"].values, whole["samples"].values)
    with pytest.raises(RuntimeError, match="--workers 1"):
        write_forecast(w, s.params, "osp", PredictConfig(n_samples=10, options={"workers": 2}), tmp_path / "two.zarr",
                       chunk_size=5)
    assert not (tmp_path / "two.zarr").exists()


def test_scratch_buffers_are_reused_only_inside_reusing():
    from inference.util import scratch
    a, b = scratch.empty("t", (3, 4), torch.float64), scratch.empty("t", (3, 4), torch.float64)
    assert a.data_ptr() != b.data_ptr()                            # outside: fresh tensors
    with scratch.reusing():
        c = scratch.empty("t", (3, 4), torch.float64)
        d = scratch.empty("t", (2, 5), torch.float64)
        assert c.data_ptr() == d.data_ptr() and d.shape == (2, 5)
        e = scratch.empty("t", (50,), torch.float64)                # larger: a new buffer
        assert e.numel() == 50 and scratch.empty("t", (4,), torch.float64).data_ptr() == e.data_ptr()
        assert scratch.empty("u", (4,), torch.float64).data_ptr() != e.data_ptr()     # one buffer per name


def test_positions_keep_their_precision_far_from_the_origin(scene):
    """Map-projected coordinates: the store switches to float64 positions."""
    from dataclasses import replace
    s, w = scene
    far = replace(w, observed=w.observed + 5e6, future=w.future + 5e6, vehicles=w.vehicles + 5e6)
    near, shifted = (forecast(x, s.params, "osp", PredictConfig(n_samples=5)) for x in (w, far))
    assert near["samples"].dtype == np.float32 and shifted["samples"].dtype == np.float64
    np.testing.assert_allclose(shifted["samples"].values - 5e6, near["samples"].values, atol=1e-3)


def test_to_inference_data_resamples_by_weight(scene):
    """ArviZ reads draws as equally weighted: the export resamples each window by its weights, so a draw's
    frequency follows its weight, and keeps the importance diagnostics (ESS, Pareto k where defined)."""
    s, w = scene
    ds = forecast(w, s.params, "osp", PredictConfig(n_samples=100, options={"forward": "sample"}))
    idata = to_inference_data(ds)
    pp, stats = idata.posterior_predictive, idata.sample_stats
    assert pp["position"].shape == (1, 100, len(w), 50, 2)
    np.testing.assert_allclose(stats["ess"].values, ds["ess"].values)
    k = stats["pareto_k"].values
    unequal = ds["ess"].values < 100 - 1e-6             # k is undefined (NaN) only where all weights are equal
    assert k.shape == (len(w),) and unequal.any() and np.isfinite(k[unequal]).all() and np.isnan(k[~unequal]).all()
    # the resampled draws' mean is the weighted mean, to within the systematic resampling's error (1/K per draw)
    weighted = (ds["weight"].values[:, :, None, None] * ds["samples"].values).sum(1)
    drawn = pp["position"].values[0].mean(0)
    spread = ds["samples"].values.std(1).max()
    assert np.abs(drawn - weighted).max() <= 2 * spread / np.sqrt(100) + 1e-9
    # every drawn path is one of the window's samples, and a sample of weight w is drawn floor/ceil(K w) times
    from inference.prediction.forecast import resample_by_weight
    idx = resample_by_weight(ds["weight"].values)
    counts = np.stack([np.bincount(r, minlength=100) for r in idx])
    assert (np.abs(counts - 100 * ds["weight"].values) < 1 + 1e-9).all()


def test_to_inference_data_has_no_all_nan_pareto_k(scene):
    """With K < 50 draws (no tail of 10 to fit) no window has a Pareto k: the export leaves it out rather than
    hand ArviZ an all-NaN variable; equally weighted draws go to ArviZ as they are."""
    s, w = scene
    ds = forecast(w, s.params, "osp", PredictConfig(n_samples=20))
    assert "pareto_k" not in to_inference_data(ds).sample_stats
    equal = ds.assign(weight=ds["weight"] * 0 + 1 / 20, log_weight=ds["log_weight"] * 0 - np.log(20))
    idata = to_inference_data(equal)
    assert "pareto_k" not in idata.sample_stats
    np.testing.assert_array_equal(idata.posterior_predictive["position"].values[0].transpose(1, 0, 2, 3),
                                  ds["samples"].values)


def test_atomic_path_keeps_the_old_output_on_failure(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.csv"]
    with atomic_path(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["out.csv"]


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(path.rglob("*")):
        if f.is_file():
            h.update(str(f.relative_to(path)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def test_ctrl_c_leaves_an_earlier_store_intact(tmp_path, data_root):
    env = {**os.environ, "OSP_DATA_DIR": str(data_root)}
    store = tmp_path / "X.zarr"
    subprocess.run([str(CLI), "predict", "--out", str(store), "--no-progress"], check=True, env=env, cwd=tmp_path,
                   capture_output=True, timeout=600)
    before = _digest(store)
    # A shell's background job (``cmd &``, nohup) inherits SIGINT ignored, and Python then installs no Ctrl-C
    # handler at all; a terminal's Ctrl-C reaches a process with the default disposition, so give it that.
    proc = subprocess.Popen([str(CLI), "predict", "--out", str(store), "--no-progress"], env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, (out, err)
    assert "Traceback" not in out + err and "interrupted" in err
    assert _digest(store) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["X.zarr"]           # no partial store left beside it


@pytest.mark.parametrize("case", ["sample", "posterior-mean", "classes", "transient", "drift"])
def test_float32_samples_are_the_float64_samples_rounded_once(scene, case):
    """Inside ``scratch.reusing(positions=torch.float32)`` (the store's sink) the sampler writes its samples in
    float32: bit for bit the float64 samples rounded once, yield corrections, the transient's decay and the
    preferred-speed drift included."""
    from inference.sampling import predict_osp
    from inference.util import scratch
    from osp_pyro.params import OSPParams, get_params
    s, w = scene
    params = {"classes": get_params("osp-pyro-dut"),
              "transient": OSPParams(sigma_v=0.01, sigma_x=0.02, transient_scale=0.08, transient_rho=0.9),
              "drift": OSPParams(sigma_v=0.01, sigma_x=0.02, preferred_speed=1.3, preferred_rho=0.95)
              }.get(case, s.params)
    config = PredictConfig(n_samples=20, options={"forward": "posterior-mean" if case == "posterior-mean" else "sample",
                                                  "chunk_size": 8})
    wide = predict_osp(w, params, config)
    with scratch.reusing(positions=torch.float32):
        narrow = predict_osp(w, params, config)
        samples = narrow.samples.clone()
    assert wide.samples.dtype == torch.float64 and samples.dtype == torch.float32
    assert wide.info["fwd_yields"] > 0                                 # the yield corrections are exercised
    assert torch.equal(samples, wide.samples.to(torch.float32))
    assert torch.equal(narrow.weights, wide.weights) and torch.equal(narrow.p_yield, wide.p_yield)
