"""Whole chunks of a zarr (format 2) array written straight to its files, byte for byte as zarr writes them.

Why: a forecast batch's region of a store is whole chunks along its first axis, and zarr's own write of it (the
codec pipeline: a fresh chunk buffer filled and copied into, a compare with the fill value, thread hand-offs)
costs more CPU than the compression itself, on the processes that also sample. Here each chunk is the array's own
filters and compressor (numcodecs, from ``.zarray``) applied to a contiguous view, written to a temporary file
and renamed into place (as zarr's local store does). The edge chunk is padded with the fill value, and a chunk
equal to the fill value is left out (zarr's ``write_empty_chunks=False``), as zarr does: the files are the same
bytes (``tests/test_forecast.py`` compares them with zarr's), blosc in one thread (``blosc_one_thread``).

The chunks are written once and read later, if at all, so they are not kept in the page cache
(``release_pages``): each file's writeback starts as soon as it is written, and its pages are dropped once
written back (by the end of the region's call, where the disk keeps up). Why: kept, a forecast's gigabytes of
chunks take as many fresh pages, and a fresh page costs far more system time than one just freed where memory is
virtualised; dropped, the next chunks reuse the pages just freed.
"""
from __future__ import annotations

import json
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def array_meta(path: Path) -> dict:
    """The ``.zarray`` of the zarr format 2 array at ``path``, checked to be one this module writes: chunked
    along the first axis only, C order."""
    meta = json.loads((Path(path) / ".zarray").read_text())
    if meta.get("zarr_format") != 2 or meta.get("order") != "C" or list(meta["chunks"][1:]) != list(meta["shape"][1:]):
        raise ValueError(f"{path}: expected a zarr format 2 array in C order, chunked along its first axis only")
    return meta


def fill_value(meta: dict, dtype: np.dtype):
    """The value of an unwritten element (zarr's ``fill_value_or_default``: null is the dtype's zero or '')."""
    fill = meta["fill_value"]
    if fill is None:
        return "" if dtype.kind in "OUS" else dtype.type(0)
    if isinstance(fill, str) and fill in ("NaN", "Infinity", "-Infinity"):
        return float(fill.replace("Infinity", "inf"))
    return fill


def is_fill(block: np.ndarray, fill) -> bool:
    """Every element equal to the fill value, as zarr compares (NaN equal to NaN for numbers; a float fill of 0
    by its bits, so -0.0 is not it). The first element decides most chunks without reading the rest."""
    if block.dtype.kind == "f" and fill == 0.0:
        return bool((block.view(np.dtype(f"u{block.dtype.itemsize}")) == 0).all())
    nan = block.dtype.kind in "fc"
    first = block.flat[0] if block.size else fill
    if not (first == fill or (nan and np.isnan(first) and np.isnan(fill))):
        return False
    return bool(np.array_equal(block, np.broadcast_to(np.asarray(fill, dtype=block.dtype), block.shape), equal_nan=nan))


@contextmanager
def blosc_one_thread() -> Iterator[None]:
    """Blosc compressing in the calling thread only, as zarr runs it (in its pool's threads): with its own
    threads (numcodecs' default in a main thread) blosc lays out the compressed blocks in the order they finish,
    other bytes for the same data."""
    import numcodecs.blosc
    before, numcodecs.blosc.use_threads = numcodecs.blosc.use_threads, False
    try:
        yield
    finally:
        numcodecs.blosc.use_threads = before


def is_integer_delta(codec) -> bool:
    """A numcodecs ``Delta`` whose differences are integers of its own dtype (they wrap: exact for any bits)."""
    import numcodecs
    return type(codec) is numcodecs.Delta and codec.dtype.kind in "iu" and codec.astype == codec.dtype


def delta(codec, block: np.ndarray) -> np.ndarray:
    """``codec.encode(block)`` of an integer ``Delta`` (``is_integer_delta``), the same values, computed into a
    buffer reused from chunk to chunk inside ``util.scratch.reusing()`` (``Delta.encode`` allocates two chunk-sized
    arrays per chunk: fresh pages, which cost more than the subtraction)."""
    import torch

    from inference.util import scratch
    a = np.ascontiguousarray(block).reshape(-1).view(codec.dtype)
    out = scratch.empty("zarr_delta", (len(a),), torch.from_numpy(np.empty(0, codec.dtype)).dtype).numpy()
    out[:1] = a[:1]
    np.subtract(a[1:], a[:-1], out=out[1:])
    return out


def release_pages(fd: int) -> None:
    """Tell the kernel the file open as ``fd`` is not needed in memory (``posix_fadvise`` ``DONTNEED``): its dirty
    pages are queued for writeback, its clean ones dropped. Where unsupported, nothing."""
    if hasattr(os, "posix_fadvise"):
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        except OSError:                         # a file system without it: the pages stay cached, as before
            pass


def write_region(path: Path, values: np.ndarray, start: int) -> None:
    """Write ``values`` as elements ``[start, start + len(values))`` along the first axis of the array at
    ``path``: ``start`` on a chunk boundary, the region ending on one or at the array's end (that edge chunk is
    written afresh, padded with the fill value: zarr would keep what an earlier write left past the end)."""
    import numcodecs
    meta = array_meta(path)
    dtype, c, n_total = np.dtype(meta["dtype"]), int(meta["chunks"][0]), int(meta["shape"][0])
    n = len(values)
    if values.shape[1:] != tuple(meta["shape"][1:]) or (values.dtype != dtype and dtype.kind != "O"):
        raise ValueError(f"{path}: values {values.dtype}{list(values.shape)} do not fit the array "
                         f"{dtype}{meta['shape']}")
    if start % c or start + n > n_total or ((start + n) % c and start + n != n_total):
        raise ValueError(f"{path}: elements [{start}, {start + n}) are not whole chunks of {c} of {n_total}")
    codecs = [numcodecs.get_codec(f) for f in meta["filters"] or []]
    if meta["compressor"]:
        codecs.append(numcodecs.get_codec(meta["compressor"]))
    fill = fill_value(meta, dtype)
    sep = meta.get("dimension_separator") or "."
    rest = "".join(sep + "0" for _ in meta["shape"][1:])
    written = []
    for a in range(0, n, c):
        block = np.ascontiguousarray(values[a:a + c], dtype=dtype)
        if len(block) < c:                                  # the array's edge chunk: stored whole, padded
            block = np.concatenate([block, np.full((c - len(block),) + block.shape[1:], fill, dtype=dtype)])
        key = Path(path) / f"{(start + a) // c}{rest}"
        if is_fill(block, fill):
            key.unlink(missing_ok=True)
            continue
        data = block
        with blosc_one_thread():
            for codec in codecs:
                data = delta(codec, data) if is_integer_delta(codec) else codec.encode(data)
        if sep == "/":                                      # nested keys: i/0/0 is a file two folders down
            key.parent.mkdir(parents=True, exist_ok=True)
        tmp = key.with_name(f".{key.name}.{uuid.uuid4().hex[:8]}.partial")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            release_pages(f.fileno())                       # writeback starts now
        os.replace(tmp, key)
        written.append(key)
    for key in written:                                     # written back by now: dropped (module docstring)
        fd = os.open(key, os.O_RDONLY)
        try:
            release_pages(fd)
        finally:
            os.close(fd)
