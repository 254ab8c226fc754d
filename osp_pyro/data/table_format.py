"""The ``table`` format: your own tracks, written as the canonical table (CSV or Parquet; a file or a folder).

Columns (named in the header, in any order; other columns are ignored):

========== ======== ==========================================================================
column     required meaning
========== ======== ==========================================================================
clip       no       scene name; positions of different clips never mix (default: the file name
                    without its extension)
frame      yes      whole frame number at the file's rate ``fps``; frame 0 is time 0
agent_id   yes      whole number, unique within a clip over all agent types
agent_type yes      ``pedestrian`` | ``vehicle`` | ``bicycle`` (any case)
x, y       yes      position in m, right-handed with y up (negate y of an image's y-down axis)
heading    no       vehicle heading in rad, from +x toward +y
speed      no       vehicle speed in m/s
site       no       the place the clip was recorded at, one name per clip (default: the DUT scene
                    type of the clip name, else the clip); empty or NaN cells are an error
========== ======== ==========================================================================

``t`` and ``source_id`` (written by ``load``, so a saved table reads back) are ignored: ``t`` follows from
the frame, and ``source_id`` is the file's ``agent_id`` (what error messages name).

The frame rate is not in the file: the caller gives it (``load(path, "table", fps)``, ``--fps``). Every
clip goes onto the 10 Hz grid through the one resampler (``resample.py``) with time 0 at frame 0, so a
10 Hz file keeps its frame numbers exactly (a frame ``at`` given to ``make_live_windows`` is the file's),
and at another rate the 10 Hz frame k is time ``0.1 k`` s = file frame ``k * fps / 10``.

Bicycles are kept as ``bicycle`` rows, as the tt and inD loaders keep them; OSP models only pedestrians and
vehicles, so the windows ignore them and count them in ``Windows.exclusions``.
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from .resample import check_fps, resample_clip
from .table import (
    AGENT_TYPES,
    DataError,
    check_finite,
    check_numbers,
    file_line,
    finish,
    read_csv,
    require_columns,
    where,
)

REQUIRED = ["frame", "agent_id", "agent_type", "x", "y"]
NUMERIC = ["frame", "agent_id", "x", "y", "heading", "speed"]       # heading, speed: when present
INTEGER = ["frame", "agent_id"]
SUFFIXES = (".csv", ".parquet")


def read_parquet(path: Path) -> pd.DataFrame:
    """A Parquet file as a DataFrame, checked like ``read_csv`` checks a CSV file (rows instead of lines)."""
    try:
        df = pd.read_parquet(path)
    except ImportError:
        raise DataError(f"{where(path)}: reading Parquet needs pyarrow (pip install pyarrow); "
                        "or save the table as CSV") from None
    except Exception as e:                                  # pyarrow raises its own types for a bad file
        raise DataError(f"{where(path)}: not a readable Parquet file ({e})") from None
    if not isinstance(df.index, pd.RangeIndex):             # a table saved with set_index: its index is data
        df = df.reset_index()
    require_columns(df, REQUIRED, path)
    present = [c for c in NUMERIC if c in df.columns]
    check_numbers(df, present, [c for c in present if c in INTEGER], path, place=lambda row: f"row {row + 1}")
    return df


def read_table_file(path: Path) -> tuple[pd.DataFrame, Callable[[int], str]]:
    """(rows of one file, ``place(row)`` -> "line L" | "row R" for error messages)."""
    if path.suffix.lower() == ".parquet":
        return read_parquet(path), lambda row: f"row {row + 1}"
    return read_csv(path, REQUIRED, numeric=NUMERIC, integer=INTEGER), lambda row: f"line {file_line(path, row)}"


def native_rows(path: Path) -> pd.DataFrame:
    """One file's rows as native-rate canonical rows (clip, frame, agent_id, agent_type, x, y, heading, ...)."""
    df, place = read_table_file(path)
    # Type names first: they decide what an agent is, and a typo must not turn a pedestrian into nothing.
    kind = df["agent_type"].astype(str).str.strip().str.lower()
    bad = ~kind.isin(AGENT_TYPES).to_numpy()
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise DataError(f"{where(path)}, {place(row)}, column 'agent_type': {df['agent_type'].iloc[row]!r} is not "
                        f"one of {', '.join(AGENT_TYPES)}")
    if "clip" in df.columns:
        blank = df["clip"].isna().to_numpy()
        if blank.any():
            raise DataError(f"{where(path)}, {place(int(np.flatnonzero(blank)[0]))}, column 'clip': blank clip name")
    if "site" in df.columns:
        blank = (df["site"].isna() | df["site"].astype(str).str.strip().isin(["", "nan", "NaN"])).to_numpy()
        if blank.any():
            raise DataError(f"{where(path)}, {place(int(np.flatnonzero(blank)[0]))}, column 'site': empty or NaN "
                            "(give every row its site's name, or drop the column)")
    check_finite(df, ["frame", "agent_id", "x", "y"], path, "agent_id", "frame")
    negative = (df["frame"] < 0).to_numpy()
    if negative.any():
        row = int(np.flatnonzero(negative)[0])
        raise DataError(f"{where(path)}, {place(row)}, column 'frame': {df['frame'].iloc[row]:g} is negative "
                        "(frame 0 is time 0: shift the frames)")
    n = len(df)
    return pd.DataFrame({
        "clip": df["clip"].astype(str) if "clip" in df.columns else path.stem,
        "frame": df["frame"].astype(np.int64),
        "agent_id": df["agent_id"].astype(np.int64),
        "agent_type": kind,
        "x": df["x"].astype(float),
        "y": df["y"].astype(float),
        "heading": df["heading"].astype(float) if "heading" in df.columns else np.full(n, np.nan),
        "speed": df["speed"].astype(float) if "speed" in df.columns else np.full(n, np.nan),
        "source_id": df["agent_id"].astype(np.int64),
        **({"site": df["site"].astype(str).str.strip()} if "site" in df.columns else {}),
    })


def load_table(path: str | Path, fps: float) -> pd.DataFrame:
    """Every ``*.csv`` / ``*.parquet`` file of ``path`` (a file, or a folder searched recursively) at 10 Hz."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.suffix.lower() in SUFFIXES
                                                 and p.is_file())
    if not files:
        raise DataError(f"{where(path)}: no table files (*.csv, *.parquet) found")
    check_fps(fps, path)
    parts, file_of = [], {}                                 # file_of: clip -> the file it came from
    for f in files:
        native = native_rows(f)
        for clip, rows in native.groupby("clip", sort=True):
            if clip in file_of:
                raise DataError(f"{where(f)}: clip {clip!r} is also in {file_of[clip]}; a clip lives in one file")
            file_of[clip] = f
            name = f"{f} clip {clip}"
            # One type per agent, checked here: the resampler keeps each agent's first row's type.
            types = rows.groupby("agent_id")["agent_type"].unique()
            mixed = types[types.map(len) > 1]
            if len(mixed):
                raise DataError(f"{where(name, mixed.index[0])}: has several agent types {sorted(mixed.iloc[0])}; "
                                "give each agent one type (and other agents their own ids)")
            part = resample_clip(rows, fps, name, f0=0)
            if "site" in rows.columns:          # the resampler keeps the canonical columns only
                sites = sorted(rows["site"].unique())
                if len(sites) > 1:
                    raise DataError(f"{where(name)}: column 'site' has several values {sites}; a clip is at one site")
                part["site"] = sites[0]
            parts.append(part)
    return finish(parts, str(path))
