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

An optional ``site`` column (str, one value per clip) names the place a clip was recorded at; without it a
clip's site is ``default_site(clip)`` (the DUT scene type, else the clip itself).
"""
from __future__ import annotations

import codecs
import re
from pathlib import Path

import numpy as np
import pandas as pd

COLUMNS = ["clip", "frame", "t", "agent_id", "agent_type", "x", "y", "heading", "speed", "source_id"]
AGENT_TYPES = ("pedestrian", "vehicle", "bicycle")
DT = 0.1


class DataError(ValueError):
    """Bad input: the message names the file and, where there is one, the line and column or the agent and frame."""


def where(file=None, agent=None, frame=None) -> str:
    """A 'file ..., agent ..., frame ...' prefix for error messages."""
    # Ids and frames read from an all-numeric row come back as floats (3.0): print them as in the file (3).
    agent, frame = (int(v) if isinstance(v, (float, np.floating)) and float(v).is_integer() else v
                    for v in (agent, frame))
    parts = [f"file {file}" if file is not None else None,
             f"agent {agent}" if agent is not None else None,
             f"frame {frame}" if frame is not None else None]
    return ", ".join(p for p in parts if p) or "input"


# Integers beyond 2^53 are not exact once read as floats (pandas reads a column with a blank cell as float),
# and frames that large are no recording: refuse them rather than round them.
MAX_INTEGER = 2**53


def read_csv(path: Path, required, numeric=(), integer=()) -> pd.DataFrame:
    """The one reader of every loader: a comma-separated text file as a DataFrame, or a DataError naming the file.

    ``required``: columns that must be present (and at least one row); ``numeric``: columns (required or
    optional) whose cells must all be numbers; ``integer``: columns whose cells must be whole numbers.
    Errors name the file and, where there is one, the line and column. Missing values (blank, NaN) pass
    here: the loaders' ``check_finite`` reports them with the agent and frame.
    """
    check_text(path)
    try:
        df = pd.read_csv(path)
    except pd.errors.EmptyDataError:
        raise DataError(f"{where(path)}: empty file") from None
    except pd.errors.ParserError as e:
        # pandas says e.g. "Error tokenizing data. C error: Expected 5 fields in line 3, saw 6": move the line
        # to the front, where every error has it.
        detail = str(e).strip().removeprefix("Error tokenizing data. C error: ")
        line = re.search(r" in line (\d+)", detail)
        at = ""
        if line:
            at, detail = f", line {line.group(1)}", detail.replace(line.group(0), "")
        raise DataError(f"{where(path)}{at}: not a valid CSV table ({detail})") from None
    except OSError as e:
        raise DataError(f"{where(path)}: cannot read ({e.strerror or e})") from None
    if not isinstance(df.index, pd.RangeIndex):
        # pandas takes the extra leading fields of rows wider than the header as an index, shifting every
        # column: refuse (a trailing comma on every line does this too).
        raise DataError(f"{where(path)}, line {file_line(path, 0)}: more fields than the {len(df.columns)} "
                        "of the header (a trailing comma?)")
    require_columns(df, required, path)
    present = [c for c in df.columns if c in set(numeric) | set(integer)]
    check_numbers(df, present, [c for c in present if c in integer], path)
    return df


def check_text(path: Path, chunk_size: int = 1 << 20) -> None:
    """Refuse a binary (NUL bytes) or non-UTF-8 file by name and line, before pandas misreads it.

    pandas reads NUL bytes as part of a cell, and reports bad UTF-8 with an offset into its own buffer;
    one pass over the bytes here gives the line instead.
    """
    decoder = codecs.getincrementaldecoder("utf-8")()
    lines_before = 0                                         # newlines in the chunks already checked
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(chunk_size), b""):
                nul = chunk.find(b"\0")
                if nul >= 0:
                    line = lines_before + chunk.count(b"\n", 0, nul) + 1
                    raise DataError(f"{where(path)}, line {line}: binary data (a NUL byte), not a CSV text file")
                try:
                    decoder.decode(chunk)
                except UnicodeDecodeError as e:
                    # e.start counts at most 3 bytes held over from the last chunk: never a newline.
                    line = lines_before + chunk.count(b"\n", 0, max(e.start, 0)) + 1
                    raise DataError(f"{where(path)}, line {line}: not UTF-8 text (byte 0x{e.object[e.start]:02x}); "
                                    "save the file as UTF-8") from None
                lines_before += chunk.count(b"\n")
            decoder.decode(b"", final=True)
    except UnicodeDecodeError:
        raise DataError(f"{where(path)}: not UTF-8 text (the file ends inside a character); save it as UTF-8") from None
    except OSError as e:
        raise DataError(f"{where(path)}: cannot read ({e.strerror or e})") from None


def check_numbers(df: pd.DataFrame, numeric, integer, file, place=None) -> None:
    """Every cell of ``numeric`` a number (bools are not), of ``integer`` (a subset) a whole one.

    Else a DataError naming the line and column of the first bad cell. A column that pandas left as text
    but whose cells all convert is converted in place. ``place(row)`` says where data row ``row`` is
    (default ``"line L"`` of a CSV file; a Parquet file has rows, not lines).
    """
    place = place or (lambda row: f"line {file_line(file, row)}")
    first_bad = []                                           # (row, column, message) of each bad column
    for col in numeric:
        s = df[col]
        if pd.api.types.is_bool_dtype(s):
            bad = s.notna().to_numpy()
        elif pd.api.types.is_numeric_dtype(s):
            bad = None
        else:
            values = pd.to_numeric(s, errors="coerce")
            bad = (values.isna() & s.notna()).to_numpy()
            if not bad.any():
                df[col] = values
        if bad is not None and bad.any():
            row = int(np.flatnonzero(bad)[0])
            cell = s.iloc[row]
            first_bad.append((row, col, f"{cell!r} is not a number" if isinstance(cell, str) else
                              f"{cell} is not a number"))
    for col in integer:
        if col in {c for _, c, _ in first_bad}:
            continue
        v = df[col].to_numpy(dtype=float)
        with np.errstate(invalid="ignore"):
            bad = np.isfinite(v) & ((v != np.round(v)) | (np.abs(v) > MAX_INTEGER))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            first_bad.append((row, col, f"{v[row]:g} is not a whole number in [-2^53, 2^53]"))
    if first_bad:
        row, col, message = min(first_bad, key=lambda b: (b[0], list(df.columns).index(b[1])))
        raise DataError(f"{where(file)}, {place(row)}, column {col!r}: {message}")


def file_line(path: Path, row: int) -> int:
    """The 1-based line of data row ``row`` (0-based, below the header) in a CSV file read by pandas.

    pandas skips blank lines, so count only non-blank ones (the error path only: it re-reads the file).
    """
    seen = 0
    with open(path, "rb") as f:
        for number, line in enumerate(f, 1):
            if line.strip():
                if seen == row + 1:                          # non-blank line 0 is the header
                    return number
                seen += 1
    return row + 2


# columns that say which format a file is in, for the hint of a missing-column error
FORMAT_HINTS = {"table": {"frame", "agent_type"}, "tt": {"frame_id", "type_id"}}


def require_columns(df: pd.DataFrame, columns, file) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        hint = next((f" (its columns are those of the {fmt} format: --format {fmt}"
                     f"{' --fps N' if fmt == 'table' else ''})" for fmt, cols in FORMAT_HINTS.items()
                     if cols <= set(df.columns) and not cols <= set(columns)), "")
        raise DataError(f"{where(file)}: missing column(s) {missing}; found {list(df.columns)}{hint}")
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


def check_tracks(df: pd.DataFrame, file, id_col: str, frame_col: str, clip_col: str | None = None,
                 gaps: bool = False) -> None:
    """Each agent (of each clip, with ``clip_col``): no duplicate frames and (unless ``gaps``) no gaps."""
    keys = [clip_col, id_col] if clip_col else [id_col]
    dup = df.duplicated([*keys, frame_col])
    if dup.any():
        r = df[dup].iloc[0]
        raise DataError(f"{where(in_clip(file, r, clip_col), r[id_col], r[frame_col])}: duplicate (agent, frame) "
                        "row (each agent has one position per frame)")
    if gaps:
        return
    s = df.sort_values([*keys, frame_col], kind="stable")
    same = np.ones(len(s) - 1, dtype=bool) if len(s) else np.zeros(0, dtype=bool)
    for k in keys:
        v = s[k].to_numpy()
        same &= v[1:] == v[:-1]
    frames = s[frame_col].to_numpy()
    gap = same & (np.diff(frames) != 1)
    if gap.any():
        i = int(np.flatnonzero(gap)[0])
        r = s.iloc[i]
        a, b = (int(v) if float(v).is_integer() else float(v) for v in (frames[i], frames[i + 1]))
        raise DataError(f"{where(in_clip(file, r, clip_col), r[id_col], a)}: track has a gap of {b - a - 1} "
                        f"frame(s) after frame {a} (next frame {b}); split the track into two agents or "
                        "interpolate it before loading")


def in_clip(file, row, clip_col: str | None) -> str:
    return f"{file} clip {row[clip_col]}" if clip_col else str(file)


# What an API entry taking a table needs (make_windows, make_live_windows, forecast); ``load`` gives all COLUMNS.
CORE_COLUMNS = ["clip", "frame", "agent_id", "agent_type", "x", "y"]


def validate(table: pd.DataFrame, name: str = "table", columns=COLUMNS, gaps: bool = False) -> pd.DataFrame:
    """Check a canonical table; return it unchanged or raise DataError (a ValueError) naming the clip, agent and
    frame, or a TypeError when ``table`` is not a DataFrame. The one check of every table: ``load`` runs it on
    what it read (``columns`` = ``COLUMNS``), and every API entry taking a DataFrame on what it is given
    (``CORE_COLUMNS``): columns, numbers, whole frames and ids, known agent types (lower case), finite
    positions, frames >= 0, one row per (clip, agent, frame), no gaps (``gaps``: allowed, e.g. in a vehicle plan
    whose use checks the frames it needs), one type per agent."""
    if not isinstance(table, pd.DataFrame):
        raise TypeError(f"{name} must be a canonical table (a pandas DataFrame, e.g. from osp_pyro.data.load), "
                        f"got {type(table).__name__}")
    require_columns(table, columns, name)
    present = [c for c in ("frame", "agent_id", "x", "y", "t", "heading", "speed", "source_id") if c in table]
    for col in present:
        if pd.api.types.is_bool_dtype(table[col]) or not pd.api.types.is_numeric_dtype(table[col]):
            raise DataError(f"{where(name)}: column {col!r} holds {table[col].dtype} values, not numbers")
    if table["clip"].isna().any():
        raise DataError(f"{where(name)}, row {int(np.flatnonzero(table['clip'].isna())[0])}: blank clip name")
    clip_of = lambda r: f"{name} clip {r['clip']}"
    bad_type = ~table["agent_type"].isin(AGENT_TYPES) if "agent_type" in table else np.zeros(len(table), bool)
    if bad_type.any():
        r = table[bad_type].iloc[0]
        raise DataError(f"{where(clip_of(r), r.agent_id, r.frame)}: unknown agent_type {r.agent_type!r} in "
                        f"{int(bad_type.sum())} row(s) (expected one of {', '.join(AGENT_TYPES)}, lower case)")
    check_finite(table, ["x", "y", "frame", "agent_id", *(["t"] if "t" in table else [])], name, "agent_id", "frame")
    for col in ("frame", "agent_id"):
        v = table[col].to_numpy(dtype=float)
        bad = (v != np.round(v)) | (np.abs(v) > MAX_INTEGER)
        if bad.any():
            r = table[bad].iloc[0]
            raise DataError(f"{where(clip_of(r), r.agent_id, r.frame)}: {col} {v[bad][0]:g} is not a whole number")
    if (table["frame"] < 0).any():
        r = table[table["frame"] < 0].iloc[0]
        raise DataError(f"{where(clip_of(r), r.agent_id, r.frame)}: negative frame")
    check_tracks(table, name, "agent_id", "frame", clip_col="clip", gaps=gaps)
    if "agent_type" not in table:
        return table
    types = table.groupby(["clip", "agent_id"], sort=False)["agent_type"].nunique()
    if (types > 1).any():
        clip, agent = types[types > 1].index[0]
        raise DataError(f"{where(f'{name} clip {clip}', agent)}: has several agent types; give each agent one type")
    return table


DUT_SCENE_TYPES = ("intersection", "roundabout")


def default_site(clip: str) -> str:
    """The site of a clip without a ``site`` column: its DUT scene type (``roundabout_03`` -> ``roundabout``), else
    the clip name itself (each clip its own place)."""
    head, _, tail = str(clip).rpartition("_")
    return head if head in DUT_SCENE_TYPES and tail.isdigit() else str(clip)


def check_sites(table: pd.DataFrame, name: str) -> None:
    """The optional ``site`` column: a non-empty name on every row, one site per clip; else a DataError."""
    site = table["site"]
    blank = (site.isna() | site.astype(str).str.strip().isin(["", "nan", "NaN", "None"])).to_numpy()
    if blank.any():
        r = table.iloc[int(np.flatnonzero(blank)[0])]
        raise DataError(f"{where(name + ' clip ' + str(r['clip']), r['agent_id'], r['frame'])}: column 'site' is "
                        "empty or NaN (give every row its site's name, or drop the column)")
    several = table.groupby("clip")["site"].nunique()
    if (several > 1).any():
        clip = several[several > 1].index[0]
        raise DataError(f"{where(name + ' clip ' + str(clip))}: column 'site' has several values "
                        f"{sorted(table.loc[table['clip'] == clip, 'site'].astype(str).unique())}; a clip is at one site")


def finish(parts: list[pd.DataFrame], name: str) -> pd.DataFrame:
    """Concatenate per-clip tables into one validated canonical table, sorted by clip, frame, agent (and the
    optional ``site`` column kept after the others)."""
    table = pd.concat(parts, ignore_index=True)
    has_site = "site" in table.columns
    for col in ("heading", "speed"):
        if col not in table:
            table[col] = np.nan
    if "source_id" not in table:
        table["source_id"] = table["agent_id"]
    if has_site:
        check_sites(table, name)
    table = table[COLUMNS + (["site"] if has_site else [])].astype({"frame": "int64", "agent_id": "int64", "source_id": "int64",
                                   "x": "float64", "y": "float64", "t": "float64",
                                   "heading": "float64", "speed": "float64"})
    table["clip"] = table["clip"].astype(str)
    table["agent_type"] = table["agent_type"].astype(str)
    if has_site:
        table["site"] = table["site"].astype(str).str.strip()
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
