"""Shared fixtures. Tests that need the shared data FAIL (never skip) when it is missing."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch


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


@pytest.fixture(scope="session")
def tt_dut(data_root) -> Path:
    """The 10 Hz DUT copy shipped with the original code."""
    path = data_root / "osp_sample_data" / "tt_format" / "10hz" / "dut"
    assert path.is_dir(), f"{path} is missing"
    return path


@pytest.fixture(scope="session")
def paper_tables() -> dict:
    """tests/data/paper_tables.json: the paper's Tables I and II (arXiv:2006.00962), as published."""
    import json
    path = Path(__file__).resolve().parent / "data" / "paper_tables.json"
    assert path.exists(), f"{path} is missing: the tests compare against the paper's tables"
    return json.loads(path.read_text())


@pytest.fixture
def float64():
    """float64 throughout a test, without leaking the default dtype into other test modules.
    Use per module: ``pytestmark = pytest.mark.usefixtures("float64")``."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module of small-tensor tests: intra-op threads only add synchronisation
    (badly so on a shared 2-core machine). Use: ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
