"""Shared fixtures. Tests that need the shared data FAIL (never skip) when it is missing."""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The shared data folder (``$OSP_DATA_DIR``, default ``../shared/data``); fails if it is missing."""
    from osp_pyro.data import data_root as resolve

    root = resolve()
    assert root.is_dir(), (
        f"shared data folder {root} does not exist: set OSP_DATA_DIR to the folder that holds "
        "dut/ and osp_sample_data/ (default ../shared/data relative to the project root)")
    for sub in ("dut", "osp_sample_data"):
        assert (root / sub).is_dir(), f"{root / sub} is missing: OSP_DATA_DIR={root} is not the shared data folder"
    return root
