"""Scale-out on Dask (``inference.evaluation.distributed``): shards predicted and scored by the workers of a
2-worker LocalCluster on 127.0.0.1 give exactly the single-process samples, weights and metrics; a worker
killed mid-run costs nothing; a shard on bad data fails the run with its clip named."""
from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

pytest.importorskip("dask.distributed")

from inference.evaluation.distributed import ShardedRunner, ShardError, Source, connect, plan, predict, shard_windows
from inference.prediction.forecast import forecast_batches, long_table
from inference.types import PredictConfig
from osp_pyro.data import load, make_windows
from osp_pyro.params import get_params
from osp_pyro.simulate import embedded_scene

pytestmark = pytest.mark.usefixtures("one_thread")

CLIPS = ["intersection_01", "intersection_12", "roundabout_02"]      # 90 + 40 + 124 windows; 0, 1, 0 vehicle slots
CONFIG = PredictConfig(n_samples=50)


@pytest.fixture(scope="module")
def client():
    with connect("local:2") as c:
        yield c


@pytest.fixture(scope="module")
def scene():
    s = embedded_scene()
    return s, make_windows(s.table)


@pytest.fixture(scope="module")
def dut_subset(tt_dut, tmp_path_factory) -> Path:
    """A DUT folder of three clip files (symlinks to the shared copy)."""
    d = tmp_path_factory.mktemp("dut3")
    for clip in CLIPS:
        (d / f"{clip}.txt").symlink_to(tt_dut / f"{clip}.txt")
    return d


def single_process(windows, params, method="osp", chunk_size=512, config=CONFIG):
    import xarray as xr
    return xr.concat(list(forecast_batches(windows, params, method, config, chunk_size)), dim="window")


def assert_same_forecast(got, ref):
    for name in ref.data_vars:
        np.testing.assert_array_equal(got[name].values, ref[name].values, err_msg=name)
    for name in ("clip", "start_frame", "agent_id"):
        assert (got[name].values == ref[name].values).all(), name


def test_shards_are_the_windows_in_order(dut_subset):
    """Shards of a strided selection: the workers' windows (read here the way a worker reads them) are the
    selected ones in order, every one once, with the run's vehicle slots."""
    windows = make_windows(load(dut_subset, "tt"))
    assert windows.vehicle_mask.shape[1] == 1
    chosen = windows.select(torch.arange(1, len(windows), 3))
    shards = plan(windows, chosen, 16)
    assert [s.start for s in shards] == list(range(0, len(chosen), 16))
    assert any(len(s.clips) > 1 for s in shards) and any(s.clips == ("intersection_01",) for s in shards)
    parts = [shard_windows(Source(str(dut_subset)), s, 1) for s in shards]
    got = pd.concat([p.index for p in parts], ignore_index=True)
    pd.testing.assert_frame_equal(got[["clip", "start_frame", "agent_id"]],
                                  chosen.index[["clip", "start_frame", "agent_id"]])
    assert torch.equal(torch.cat([p.observed for p in parts]), chosen.observed)
    assert torch.equal(torch.cat([p.vehicle_tracks()[0] for p in parts]), chosen.vehicle_tracks()[0])
    assert all(p.vehicle_mask.shape[1] == 1 for p in parts)


def test_predict_embedded_scene_equals_single_process(client, scene, tmp_path):
    import xarray as xr
    s, windows = scene
    config = PredictConfig(n_samples=20)                   # the scene's 1097 windows: kept short
    ref = single_process(windows, s.params, config=config)
    n, _, K = predict(client, Source(), windows, s.params, "osp", config, tmp_path / "f.zarr", progress=False)
    assert (n, K) == (len(windows), 20) and n == 1097
    assert_same_forecast(xr.open_zarr(tmp_path / "f.zarr").load(), ref)
    assert [p.name for p in tmp_path.iterdir()] == ["f.zarr"]                # no temporary left beside it


def test_predict_dut_subset_equals_single_process(client, dut_subset, tmp_path):
    """Small batches (shards of 2 x 32 windows), so shards start inside clips and span two; the run's one
    vehicle slot padded onto the clips without vehicles. zarr, and the partitioned Parquet dataset."""
    import xarray as xr
    windows = make_windows(load(dut_subset, "tt"))
    params = get_params("anderson2020-ind")
    ref = single_process(windows, params, chunk_size=32)
    predict(client, Source(str(dut_subset)), windows, params, "osp", CONFIG, tmp_path / "d.zarr", chunk_size=32,
            shard_batches=2, progress=False)
    got = xr.open_zarr(tmp_path / "d.zarr")
    assert got["samples"].chunks[0][0] == 32               # one zarr chunk per batch
    assert_same_forecast(got.load(), ref)
    # the local store of the same run (one process): the same arrays, bit for bit, in the same format
    import zarr

    from inference.prediction.forecast import write_forecast
    write_forecast(windows, params, "osp", CONFIG, tmp_path / "local.zarr", chunk_size=32)
    dask_store, local = (zarr.open_group(str(tmp_path / n), mode="r") for n in ("d.zarr", "local.zarr"))
    assert sorted(n for n, _ in dask_store.arrays()) == sorted(n for n, _ in local.arrays())
    for name, arr in local.arrays():
        assert dask_store[name].dtype == arr.dtype and dask_store[name].filters == arr.filters, name
        values = dask_store[name][...]
        if arr.dtype.kind == "f":
            assert np.array_equal(values.view(f"u{arr.dtype.itemsize}"), arr[...].view(f"u{arr.dtype.itemsize}")), name
        else:
            assert (values == arr[...]).all(), name
    predict(client, Source(str(dut_subset)), windows, params, "osp", CONFIG, tmp_path / "d.parquet", chunk_size=32,
            shard_batches=2, progress=False)
    assert len(list((tmp_path / "d.parquet").glob("part-*.parquet"))) == 4
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "d.parquet"), long_table(ref))


def test_evaluate_scheduler_local_gives_the_same_csv(dut_subset, tmp_path):
    """The CLI, with and without --scheduler local:2 (its own cluster): the same CSV but the seconds, the
    clip-bootstrap comparison included."""
    from inference.cli.main import main
    common = ["evaluate", "--data", str(dut_subset), "--method", "cv,osp", "--params", "anderson2020-ind",
              "--samples", "50", "--every", "2", "--chunk-size", "32", "--compare", "osp,cv", "--no-progress"]
    assert main(common + ["--out", str(tmp_path / "one.csv")]) == 0
    assert main(common + ["--out", str(tmp_path / "dask.csv"), "--scheduler", "local:2"]) == 0
    a, b = pd.read_csv(tmp_path / "one.csv"), pd.read_csv(tmp_path / "dask.csv")
    pd.testing.assert_frame_equal(a.drop(columns="seconds"), b.drop(columns="seconds"), check_exact=True)
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "one.compare.csv"), pd.read_csv(tmp_path / "dask.compare.csv"),
                                  check_exact=True)


def test_crossval_folds_get_their_parameters(client, dut_subset):
    """cv:K on a cluster: the folds' parameters (here two given presets; fitted on the driver in the CLI) and
    the per-fold tuned cv-recent go with each fold's shards; the pooled figures are the single-process ones."""
    from inference.evaluation.crossval import evaluate_crossval
    table = load(dut_subset, "tt")
    windows = make_windows(table)
    fold_list = [["intersection_01", "roundabout_02"], ["intersection_12"]]
    by_clip = {"intersection_01": get_params("anderson2020-ind"), "roundabout_02": get_params("anderson2020-ind"),
               "intersection_12": get_params("anderson2020-dut")}
    runs = {}
    for name, runner in (("one", None), ("dask", ShardedRunner(client, Source(str(dut_subset)), windows))):
        per_window = {}
        df = evaluate_crossval(table, windows, ["cv-recent", "osp"], 2, CONFIG, params_by_clip=by_clip,
                               fold_list=fold_list, chunk_size=64, per_window=per_window, runner=runner)
        runs[name] = (df.drop(columns="seconds"), per_window)
    pd.testing.assert_frame_equal(runs["one"][0], runs["dask"][0], check_exact=True)
    for method, m in runs["one"][1].items():
        assert torch.equal(m.ed, runs["dask"][1][method].ed) and torch.equal(m.se, runs["dask"][1][method].se)


def test_bad_data_fails_the_run_naming_the_clip(client, dut_subset, tmp_path):
    """The workers read a copy whose intersection_12 lost its last frames: that clip's shards fail with the
    clip named, the run stops, and no store is left."""
    windows = make_windows(load(dut_subset, "tt"))
    bad = tmp_path / "bad"
    bad.mkdir()
    for clip in CLIPS:
        lines = (dut_subset / f"{clip}.txt").read_text().splitlines()
        (bad / f"{clip}.txt").write_text("\n".join(lines[:len(lines) // 2] if clip == "intersection_12" else lines) + "\n")
    t0 = time.perf_counter()
    with pytest.raises(ShardError, match="intersection_12"):
        predict(client, Source(str(bad)), windows, get_params("anderson2020-ind"), "cv", CONFIG,
                tmp_path / "x.zarr", chunk_size=32, progress=False)
    assert time.perf_counter() - t0 < 30
    assert not (tmp_path / "x.zarr").exists()


def test_a_worker_killed_mid_run(client, dut_subset, tmp_path):
    """SIGKILL one worker process once the first shard is in the store: its shards run again (the nanny
    restarts it), the run finishes, and the store holds every window once, equal to one process's."""
    import xarray as xr
    windows = make_windows(load(dut_subset, "tt"))
    params = get_params("anderson2020-ind")
    ref = single_process(windows, params, chunk_size=16)
    pids = list(client.run(os.getpid).values())
    out = tmp_path / "k.zarr"
    killed = []

    def kill_when_a_shard_is_in():
        deadline = time.time() + 40
        while time.time() < deadline and not killed:
            if any(tmp_path.glob(".k.zarr.*.partial/samples/[0-9]*")):      # a shard is in
                os.kill(pids[0], signal.SIGKILL)
                killed.append(time.time())
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_when_a_shard_is_in, daemon=True)
    watcher.start()
    n, _, _ = predict(client, Source(str(dut_subset)), windows, params, "osp", CONFIG, out, chunk_size=16,
                      shard_batches=1, progress=False)
    done = time.time()
    watcher.join()
    assert killed and killed[0] < done, "the worker was not killed during the run"
    assert n == len(windows)
    got = xr.open_zarr(out).load()
    assert got.sizes["window"] == len(windows)
    keys = pd.MultiIndex.from_arrays([got["clip"].values, got["start_frame"].values, got["agent_id"].values])
    assert keys.is_unique and len(keys) == len(windows)
    assert_same_forecast(got, ref)
    client.wait_for_workers(2, timeout=30)                 # the nanny brought the killed worker back
    assert pids[0] not in client.run(os.getpid).values()
