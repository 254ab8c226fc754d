"""The canonical scene table every loader returns, and its validator.

One row per agent and 10 Hz frame:

======== ======= ==============================================================
column   dtype   meaning
======== ======= ==============================================================
clip     str     clip (recording) name; positions of different clips never mix
frame    int64   10 Hz step, 0-based from the clip's time base
t        float64 time in s, ``frame * dt``
agent_id int64   unique within a clip (pedestrians and vehicles share the space)
agent_type str   ``pedestrian`` | ``vehicle`` | ``bicycle``
x, y     float64 position in meters, right-handed frame with y up
heading  float64 vehicle heading in rad (from +x toward +y), NaN when unknown
speed    float64 vehicle speed in m/s, NaN when unknown
source_id int64  the agent's id in the source file (for error messages)
======== ======= ==============================================================
"""
from __future__ import annotations

import numpy as np
import pandas as pd

COLUMNS = ["clip", "frame", "t", "agent_id", "agent_type", "x", "y", "heading", "speed", "source_id"]
AGENT_TYPES = ("pedestrian", "vehicle", "bicycle")
DT = 0.1


class DataError(ValueError):
    """Bad input: the message names the file, agent and frame concerned."""


def where(file=None, agent=None, frame=None) -> str:
    """A 'file ..., agent ..., frame ...' prefix for error messages."""
    # Ids and frames read from an all-numeric row come back as floats (3.0): print them as in the file (3).
    agent, frame = (int(v) if isinstance(v, (float, np.floating)) and float(v).is_integer() else v
                    for v in (agent, frame))
    parts = [f"file {file}" if file is not None else None,
             f"agent {agent}" if agent is not None else None,
             f"frame {frame}" if frame is not None else None]
    return ", ".join(p for p in parts if p) or "input"


def require_columns(df: pd.DataFrame, columns, file) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DataError(f"{where(file)}: missing column(s) {missing}; found {list(df.columns)}")
    if len(df) == 0:
        raise DataError(f"{where(file)}: no rows")


def check_finite(df: pd.DataFrame, columns, file, id_col: str, frame_col: str) -> None:
    """Raise on the first NaN/inf, naming the agent and frame."""
    values = df[list(columns)].to_numpy(dtype=float)
    bad = ~np.isfinite(values)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        r = df.iloc[row]
        raise DataError(f"{where(file, r[id_col], r[frame_col])}: non-finite {columns[col]} ({values[row, col]})")


def check_tracks(df: pd.DataFrame, file, id_col: str, frame_col: str) -> None:
    """Each agent: no duplicate frames and no gaps (consecutive frames)."""
    dup = df.duplicated([id_col, frame_col])
    if dup.any():
        r = df[dup].iloc[0]
        raise DataError(f"{where(file, r[id_col], r[frame_col])}: duplicate (agent, frame) row")
    s = df.sort_values([id_col, frame_col])
    ids = s[id_col].to_numpy()
    frames = s[frame_col].to_numpy()
    same = ids[1:] == ids[:-1]
    step = np.diff(frames)
    gap = same & (step != 1)
    if gap.any():
        i = np.flatnonzero(gap)[0]
        raise DataError(f"{where(file, ids[i], frames[i])}: track has a gap (next frame {frames[i + 1]}); "
                        "split the track or interpolate it before loading")


def validate(table: pd.DataFrame, name: str = "table") -> pd.DataFrame:
    """Check a canonical table; return it unchanged or raise DataError."""
    require_columns(table, COLUMNS, name)
    bad_type = ~table["agent_type"].isin(AGENT_TYPES)
    if bad_type.any():
        r = table[bad_type].iloc[0]
        raise DataError(f"{where(name + ' clip ' + str(r.clip), r.agent_id, r.frame)}: unknown agent_type {r.agent_type!r}")
    check_finite(table, ["x", "y", "t"], name, "agent_id", "frame")
    for clip, g in table.groupby("clip", sort=False):
        check_tracks(g, f"{name} clip {clip}", "agent_id", "frame")
        if g.groupby("agent_id")["agent_type"].nunique().max() > 1:
            raise DataError(f"{where(name + ' clip ' + str(clip))}: an agent_id has several agent types")
    if (table["frame"] < 0).any():
        raise DataError(f"{where(name)}: negative frame")
    return table


def finish(parts: list[pd.DataFrame], name: str) -> pd.DataFrame:
    """Concatenate per-clip tables into one validated canonical table, sorted by clip, frame, agent."""
    table = pd.concat(parts, ignore_index=True)
    for col in ("heading", "speed"):
        if col not in table:
            table[col] = np.nan
    if "source_id" not in table:
        table["source_id"] = table["agent_id"]
    table = table[COLUMNS].astype({"frame": "int64", "agent_id": "int64", "source_id": "int64",
                                   "x": "float64", "y": "float64", "t": "float64",
                                   "heading": "float64", "speed": "float64"})
    table["clip"] = table["clip"].astype(str)
    table["agent_type"] = table["agent_type"].astype(str)
    table = table.sort_values(["clip", "frame", "agent_id"], kind="stable").reset_index(drop=True)
    return validate(table, name)


def select_clips(table: pd.DataFrame, clips) -> pd.DataFrame:
    """The rows of ``clips`` (a name or a list; None: all); an unknown clip is an error naming it."""
    if clips is None:
        return table
    clips = [clips] if isinstance(clips, str) else list(clips)
    missing = sorted(set(clips) - set(table["clip"].unique()))
    if missing:
        raise DataError(f"clip(s) {missing} not in the data; available: {sorted(table['clip'].unique())}")
    return table[table["clip"].isin(clips)]
