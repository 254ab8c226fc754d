"""Torch's intra-op thread count for a block of work.

The samplers and fits here run many operations on small tensors (tens of thousands of elements), where
intra-op threads only add synchronisation, and on a loaded machine they wait for each other; so these blocks
run on one thread, and parallelism comes from forked workers over chunks instead (``inference.util.forked``).
``osp-pyro bench predict --workers 1 --threads 2`` measures the difference on a given machine.
"""
from __future__ import annotations

from contextlib import contextmanager

import torch


@contextmanager
def torch_threads(n: int | None):
    """Run the block with ``n`` torch threads (None: leave torch's setting), then restore it."""
    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
