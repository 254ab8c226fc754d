"""Large per-batch arrays reused from one batch to the next where the caller consumes each batch before the next.

Why. A batch of 2,048 windows carries 164 MB of float64 samples and their 82 MB float32 copy for the store.
Memory that large comes fresh from the kernel on every allocation (glibc maps it, and unmaps it when freed), and
touching fresh pages costs more than the arithmetic that fills them (measured: a float32 copy of one batch's
samples 0.19 s into a new array, 0.013 s into one already touched). ``bench predict`` reuses one buffer for the
same reason (``sampling.sampler.stream_buffer``). Inside ``reusing()`` (the forecast's zarr sink:
``prediction.forecast.forecast_batches``, which writes each batch and drops it before computing the next),
``empty`` hands out views of one buffer per name and dtype, kept by this process; elsewhere it is
``torch.empty``, so results that outlive the call never share memory. ``reusing(positions=torch.float32)`` also
says the caller stores positions in float32 (``positions_dtype``): the sampler then rounds its float64 samples
once into a float32 buffer (``sampling.forward``), the values the store would hold, without the float64 array
and its copy.
"""
from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor

_REUSING = [False]
_POSITIONS: list[torch.dtype | None] = [None]
_BUFFERS: dict[tuple[str, torch.dtype], Tensor] = {}


@contextmanager
def reusing(positions: torch.dtype | None = None) -> Iterator[None]:
    """Within this block ``empty`` reuses this process's buffers: the caller consumes each batch's arrays
    before asking for the next batch's; ``positions``: the dtype it stores positions in (``positions_dtype``)."""
    before = _REUSING[0], _POSITIONS[0]
    _REUSING[0], _POSITIONS[0] = True, positions
    try:
        yield
    finally:
        _REUSING[0], _POSITIONS[0] = before


def positions_dtype(default: torch.dtype) -> torch.dtype:
    """The dtype the caller of ``reusing(positions=...)`` stores positions in, else ``default``."""
    return _POSITIONS[0] if _REUSING[0] and _POSITIONS[0] is not None else default


def empty(name: str, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    """An uninitialised tensor of ``shape``: inside ``reusing()`` a view of this process's buffer ``name``
    (grown when too small), else a new one."""
    if not _REUSING[0]:
        return torch.empty(shape, dtype=dtype)
    n = math.prod(shape)
    buf = _BUFFERS.get((name, dtype))
    if buf is None or buf.numel() < n:
        _BUFFERS.pop((name, dtype), None)             # freed before the larger one is taken
        buf = _BUFFERS[(name, dtype)] = torch.empty(n, dtype=dtype)
    return buf[:n].view(shape)
