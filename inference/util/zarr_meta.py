"""A zarr (format 2) store's metadata written as JSON, byte for byte what xarray's ``to_zarr`` and zarr's
``consolidate_metadata`` write for the same Dataset, encoding and shape, without importing zarr.

Why: a forecast store is created in the process that forks the samplers, while they compute. Importing zarr
and running ``to_zarr`` (zarr's async machinery, then a resize of every array) costs that process over a second
of CPU, taken from the samplers on a small machine; the JSON itself is a few milliseconds. Only the Datasets
``store_metadata`` recognises are written here (``None`` otherwise: the caller falls back to ``to_zarr``), and
the tests compare every file with zarr's own (``tests/test_zarr_meta.py``, ``tests/test_forecast.py``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# zarr's default compressor of a format 2 array (``zarr.codecs`` default for v2: Blosc lz4, level 5, byte shuffle)
DEFAULT_COMPRESSOR = {"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 1, "blocksize": 0}
JSON_SCALARS = (str, int, float, bool)


def dumps(obj) -> str:
    """JSON as zarr writes a metadata file (``json_indent`` 2; NaN allowed, as ``allow_nan=True``)."""
    return json.dumps(obj, indent=2, allow_nan=True)


def array_json(shape, chunks, dtype: np.dtype, filters: list | None) -> dict:
    """The ``.zarray`` of an array of ``dtype`` (floats filled with NaN, as xarray encodes them; others null)."""
    return {"shape": [int(k) for k in shape], "chunks": [int(k) for k in chunks], "dtype": dtype.str,
            "fill_value": "NaN" if dtype.kind == "f" else None, "order": "C",
            "filters": [f.get_config() for f in filters] if filters else None, "dimension_separator": ".",
            "compressor": dict(DEFAULT_COMPRESSOR), "zarr_format": 2}


def dataset_variables(ds) -> dict | None:
    """{name: (dims, values)} of an xarray Dataset's variables, for ``store_metadata``; ``None`` where a variable
    has attributes or an encoding of its own (xarray would write them: not reproduced here)."""
    if any(v.attrs or v.encoding for v in ds.variables.values()):
        return None
    return {name: (tuple(v.dims), v.values) for name, v in ds.variables.items()}


def store_metadata(variables: dict, data_vars, attrs: dict, encoding: dict, sizes: dict) -> dict | None:
    """{relative path: JSON object} of the store xarray writes for the Dataset of ``variables`` ({name: (dims,
    values)}, the coordinates too; ``data_vars`` names the data variables among them, the rest are coordinates)
    and ``attrs``, with ``encoding`` (per variable: ``chunks``, optionally ``filters``) and every dimension sized
    ``sizes`` (else the values'), e.g. the window dimension resized for the whole run after ``to_zarr`` of its
    first window. ``None`` for a Dataset outside what this module reproduces: a non-dimension coordinate no data
    variable uses, dtypes other than numbers and strings, attributes that are not JSON scalars, encodings beyond
    the two keys."""
    import numcodecs
    if variables is None or not all(isinstance(v, JSON_SCALARS) for v in attrs.values()):
        return None
    meta = {".zgroup": {"zarr_format": 2}, ".zattrs": dict(attrs)}
    data_vars = set(data_vars)
    # non-dimension coordinates: a coordinate is a dimension's own (an index) when it is 1-d along its name
    extra = {c: set(dims) for c, (dims, _) in variables.items() if c not in data_vars and tuple(dims) != (c,)}
    used = set()
    for name, (dims, values) in variables.items():
        values, enc = np.asarray(values), encoding.get(name, {})
        if set(enc) - {"chunks", "filters"} or values.dtype.kind not in "fiuOU":
            return None
        filters = list(enc.get("filters") or [])
        if values.dtype.kind == "O":
            if not all(isinstance(x, str) for x in values.reshape(-1)):
                return None
            filters = [numcodecs.VLenUTF8(), *filters]
        shape = [sizes.get(d, n) for d, n in zip(dims, values.shape, strict=True)]
        meta[f"{name}/.zarray"] = array_json(shape, enc.get("chunks", values.shape), values.dtype, filters)
        zattrs = {}
        if name in data_vars:
            # xarray's CF encoding: the non-dimension coordinates along this variable's dimensions, sorted
            names = sorted(c for c, cdims in extra.items() if cdims <= set(dims))
            used.update(names)
            if names:
                zattrs["coordinates"] = " ".join(names)
        zattrs["_ARRAY_DIMENSIONS"] = list(dims)
        meta[f"{name}/.zattrs"] = zattrs
    if set(extra) - used:                     # xarray would list them in the group's attributes
        return None
    return meta


def write_metadata(root: Path, meta: dict) -> None:
    """Write ``store_metadata``'s files under ``root`` (the arrays' folders created)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for key, value in meta.items():
        path = root / key
        path.parent.mkdir(exist_ok=True)
        path.write_text(dumps(value))


def consolidate(root: Path) -> None:
    """``.zmetadata`` of the flat group at ``root`` (arrays only, no subgroups), as zarr's
    ``consolidate_metadata`` writes it: the group's then each array's ``.zattrs`` and ``.zarray``, by name."""
    root = Path(root)
    read = lambda p: json.loads(p.read_text())
    d = {".zgroup": read(root / ".zgroup"), ".zattrs": read(root / ".zattrs") if (root / ".zattrs").exists() else {}}
    for sub in sorted(p.name for p in root.iterdir() if p.is_dir()):
        if (root / sub / ".zgroup").exists() or not (root / sub / ".zarray").exists():
            raise ValueError(f"{root}: {sub} is not an array; consolidate covers flat groups of arrays only")
        attrs = root / sub / ".zattrs"
        d[f"{sub}/.zattrs"] = read(attrs) if attrs.exists() else {}
        d[f"{sub}/.zarray"] = read(root / sub / ".zarray")
    (root / ".zmetadata").write_text(json.dumps({"metadata": d, "zarr_consolidated_format": 1}, allow_nan=True))
