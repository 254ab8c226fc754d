"""The 10 Hz ``frame_id,agent_id,x,y,type_id`` format shipped with the original OSP code.

Read as is, quirks included (it is what the paper's numbers were computed on):
in 8 DUT clips its vehicles are early by 0.79-3.29 s (see ``dut.py`` for the
correctly timed DUT). ``type_id`` 0 = pedestrian, 1 = vehicle, 2 = bicycle.
Image-aligned y-down positions are flipped to y-up.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .table import DT, DataError, check_finite, check_tracks, finish, read_csv, where

TYPE_IDS = {0: "pedestrian", 1: "vehicle", 2: "bicycle"}


def read_tt_file(path: Path, clip: str | None = None, flip_y: bool = True) -> pd.DataFrame:
    """One clip file to canonical rows (not yet validated as a whole)."""
    df = read_csv(path, ["frame_id", "agent_id", "x", "y", "type_id"], numeric=["x", "y"],
                  integer=["frame_id", "agent_id", "type_id"])
    check_finite(df, ["frame_id", "agent_id", "x", "y", "type_id"], path, "agent_id", "frame_id")
    unknown = ~df["type_id"].isin(list(TYPE_IDS))
    if unknown.any():
        r = df[unknown].iloc[0]
        raise DataError(f"{where(path, r.agent_id, r.frame_id)}: unknown type_id {r.type_id}")
    check_tracks(df, path, "agent_id", "frame_id")
    return pd.DataFrame({
        "clip": clip or path.stem,
        "frame": df["frame_id"].astype(np.int64),
        "t": df["frame_id"] * DT,
        "agent_id": df["agent_id"].astype(np.int64),
        "agent_type": df["type_id"].map(TYPE_IDS),
        "x": df["x"].astype(float),
        "y": -df["y"].astype(float) if flip_y else df["y"].astype(float),
        "source_id": df["agent_id"].astype(np.int64),
    })


def load_tt(path: str | Path, flip_y: bool = True) -> pd.DataFrame:
    """A file or a folder (searched recursively for ``*.txt``/``*.csv``) of tt-format clips."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.suffix in (".txt", ".csv")
                                                 and p.is_file())
    if not files:
        raise DataError(f"{where(path)}: no tt-format files (*.txt, *.csv) found")
    return finish([read_tt_file(f, flip_y=flip_y) for f in files], str(path))
