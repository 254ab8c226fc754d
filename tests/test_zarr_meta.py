"""A store's metadata without zarr (inference.util.zarr_meta): every file the same bytes as xarray's ``to_zarr``
followed by zarr's resize and ``consolidate_metadata``, the store read back by xarray and zarr, and the Datasets
it does not reproduce refused (``ZarrStore`` then falls back to ``to_zarr``)."""
import numpy as np
import pytest
import torch

from inference import PredictConfig
from inference.prediction.forecast import ZarrStore, forecast_batches, store_encoding
from inference.util.zarr_meta import consolidate, dataset_variables, store_metadata, write_metadata
from osp_pyro import embedded_scene, make_windows

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene():
    s = embedded_scene()
    w = make_windows(s.table)
    return s, w.select(torch.arange(0, len(w), 37)[:5])


def files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def zarrs_store(ds, path, chunk, n_windows):
    """The reference: xarray's to_zarr of ``ds``, every window array resized, zarr's consolidated metadata."""
    import zarr
    ds.to_zarr(path, mode="w", zarr_format=2, consolidated=False, encoding=store_encoding(ds, chunk))
    for _, arr in zarr.open_group(str(path), mode="r+", zarr_format=2).arrays():
        dims = list(arr.attrs["_ARRAY_DIMENSIONS"])
        arr.resize(tuple(n_windows if d == "window" else k for d, k in zip(dims, arr.shape)))
    zarr.consolidate_metadata(str(path), zarr_format=2)


@pytest.mark.parametrize("method,dtype", [("osp", np.float32), ("osp", np.float64), ("cv", np.float32)])
def test_metadata_is_zarrs_file_for_file(scene, tmp_path, method, dtype):
    """The metadata of a template (one window) sized for a run: decisions or none, float32 samples (a Delta
    filter) or float64, the string coordinates; the non-window arrays written beside it are zarr's chunks."""
    import xarray as xr
    import zarr
    s, w = scene
    batch = next(forecast_batches(w, s.params, method, PredictConfig(n_samples=6), chunk_size=5, dtype=dtype))
    template = batch.isel(window=slice(0, 1))
    ref, ours = tmp_path / "ref.zarr", tmp_path / "ours.zarr"
    zarrs_store(template, ref, 4, len(w))
    store = ZarrStore(ours, len(w), 4)
    assert store.write(template, None) is None
    store.close()
    got, want = files(ours), files(ref)
    window_chunks = {k for k in want if not k.name.startswith(".") and "window" in template[k.parent.name].dims}
    assert set(got) == set(want) - window_chunks     # the template's windows are left to the batch at 0
    for k, v in got.items():
        assert v == want[k], k
    # the sink's template: its BatchArrays (the workers' batches, no Dataset built), the same files
    one = w.select(torch.arange(1))
    arrays = next(forecast_batches(one, s.params, method, PredictConfig(n_samples=6), chunk_size=5, dtype=dtype,
                                   sink=lambda arrays, start: arrays))
    from_arrays = ZarrStore(tmp_path / "arrays.zarr", len(w), 4)
    from_arrays.write(arrays, None)
    from_arrays.close()
    assert files(tmp_path / "arrays.zarr") == got
    # the batches then make it the whole store, readable by xarray and zarr
    store.write(batch.isel(window=slice(0, 4)), 0)
    store.write(batch.isel(window=slice(4, 5)), 4)
    back = xr.open_zarr(ours).load()
    xr.testing.assert_identical(back.drop_encoding(), batch.drop_encoding())
    for name, arr in zarr.open_group(str(ours), mode="r").arrays():
        np.testing.assert_array_equal(arr[...], batch[name].values)


def test_datasets_outside_the_reproduced_ones_are_refused_and_still_stored(scene, tmp_path):
    import xarray as xr
    s, w = scene
    batch = next(forecast_batches(w, s.params, "osp", PredictConfig(n_samples=6), chunk_size=5))
    with_attrs = batch.copy()
    with_attrs["weight"].attrs["units"] = "1"
    unused = batch.assign_coords(label=("extra", np.arange(2)))               # a coordinate no data variable has
    boolean = batch.assign(flag=("window", np.ones(5, bool)))
    numbers = batch.assign_coords(clip=("window", np.arange(5).astype(object)))
    meta = lambda ds: store_metadata(dataset_variables(ds), ds.data_vars, ds.attrs, store_encoding(ds, 5), {})
    for ds in (with_attrs, unused, boolean, numbers):
        assert meta(ds) is None
    assert meta(batch) is not None
    # ZarrStore falls back to to_zarr for them: the same store as before
    for i, ds in enumerate((with_attrs, boolean)):
        store = ZarrStore(tmp_path / f"f{i}.zarr", 5)
        store.write(ds, 0)
        store.close()
        xr.testing.assert_identical(xr.open_zarr(tmp_path / f"f{i}.zarr").load().drop_encoding(), ds.drop_encoding())
    # a further coordinate along a data variable's dimension: in its "coordinates", as xarray writes them
    labelled = batch.assign_coords(label=("sample", np.arange(6)))
    zarrs_store(labelled, tmp_path / "ref.zarr", 5, 5)
    store = ZarrStore(tmp_path / "ours.zarr", 5)
    store.write(labelled, 0)
    store.close()
    assert files(tmp_path / "ours.zarr") == files(tmp_path / "ref.zarr")


def test_consolidate_is_zarrs_and_refuses_subgroups(tmp_path):
    import xarray as xr
    import zarr
    ds = xr.Dataset({"b": (("x",), np.arange(3.0)), "a": (("x", "y"), np.zeros((3, 2), np.int64))},
                    attrs={"name": "n", "k": 2})
    ds.to_zarr(tmp_path / "ref.zarr", mode="w", zarr_format=2, consolidated=True)
    ds.to_zarr(tmp_path / "ours.zarr", mode="w", zarr_format=2, consolidated=False)
    consolidate(tmp_path / "ours.zarr")
    assert files(tmp_path / "ours.zarr") == files(tmp_path / "ref.zarr")
    meta = store_metadata(dataset_variables(ds), ds.data_vars, ds.attrs, {}, {})
    write_metadata(tmp_path / "meta", meta)
    for key in meta:
        assert (tmp_path / "meta" / key).read_bytes() == (tmp_path / "ref.zarr" / key).read_bytes()
    zarr.open_group(str(tmp_path / "ours.zarr"), mode="r+", zarr_format=2).create_group("g")
    with pytest.raises(ValueError, match="not an array"):
        consolidate(tmp_path / "ours.zarr")
