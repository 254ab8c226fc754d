"""Data layer: loaders for every supported format into one canonical table, the evaluation windows and the
live windows (forecasts from the last frame, no future recorded)."""
from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from .dut import DUT_FPS, load_dut
from .ind import load_ind
from .live import make_live_windows
from .table import COLUMNS, DataError, select_clips, validate
from .table_format import load_table
from .tt import load_tt
from .vci import load_vci
from .windows import NoWindows, Windows, index_tensor, make_windows

FORMATS = ("tt", "dut", "vci", "ind", "table")


def data_root() -> Path:
    """``$OSP_DATA_DIR``, else ``../shared/data`` beside a source checkout; a DataError naming ``OSP_DATA_DIR``
    when neither exists (an installed package has no checkout to look beside)."""
    if os.environ.get("OSP_DATA_DIR"):
        return Path(os.environ["OSP_DATA_DIR"]).resolve()
    default = (Path(__file__).resolve().parents[2] / ".." / "shared" / "data").resolve()
    if not default.is_dir():
        raise DataError(f"no data root: set OSP_DATA_DIR to the shared data folder (not found at {default})")
    return default


def dut_10hz_path() -> Path:
    """The 10 Hz DUT copy shipped with the original code (vehicle timing quirk included)."""
    return data_root() / "osp_sample_data" / "tt_format" / "10hz" / "dut"


def load(path: str | Path, format: str = "tt", fps: float | None = None) -> pd.DataFrame:
    """Any supported dataset as the canonical 10 Hz table (``table.py``)."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"file {path}: does not exist")
    if format == "tt":
        return load_tt(path)
    if format == "dut":
        return load_dut(path, fps=DUT_FPS if fps is None else fps)
    if format == "vci":
        if fps is None:
            raise DataError(f"file {path}: the vci format needs --fps (DUT is {DUT_FPS}, CITR 29.97)")
        return load_vci(path, fps)
    if format == "ind":
        return load_ind(path)
    if format == "table":
        if fps is None:
            raise DataError(f"file {path}: the table format needs --fps, the rate of its frame column "
                            "(10 if the frames are already 10 Hz steps)")
        return load_table(path, fps)
    raise DataError(f"file {path}: unknown format {format!r}; expected one of {FORMATS}")


__all__ = ["COLUMNS", "DataError", "FORMATS", "NoWindows", "Windows", "data_root", "dut_10hz_path", "index_tensor", "load", "make_live_windows", "make_windows",
           "select_clips", "validate", "load_tt", "load_dut", "load_vci", "load_ind", "load_table"]
