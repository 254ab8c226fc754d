"""The inD format (``XX_tracks.csv``, ``XX_tracksMeta.csv``, ``XX_recordingMeta.csv``; 25 Hz).

The data is not public; the loader is tested on files the tests write.
Classes: ``car``/``truck_bus`` -> vehicle, ``pedestrian``, ``bicycle``.
inD is already right-handed with y up; headings are in degrees.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .resample import check_fps, resample_clip
from .table import DataError, check_finite, file_line, finish, read_csv, where

CLASSES = {"car": "vehicle", "truck_bus": "vehicle", "truck": "vehicle", "bus": "vehicle", "van": "vehicle",
           "pedestrian": "pedestrian", "bicycle": "bicycle"}


def read_recording(tracks_file: Path) -> pd.DataFrame:
    stem = tracks_file.name[: -len("_tracks.csv")]
    meta_file = tracks_file.with_name(f"{stem}_tracksMeta.csv")
    rec_file = tracks_file.with_name(f"{stem}_recordingMeta.csv")
    for f in (meta_file, rec_file):
        if not f.exists():
            raise DataError(f"{where(f)}: missing (needed beside {tracks_file.name})")
    rec = read_csv(rec_file, ["frameRate"], numeric=["frameRate"])
    fps = float(rec["frameRate"].iloc[0])
    check_fps(fps, rec_file, "frameRate")
    meta = read_csv(meta_file, ["trackId", "class"], integer=["trackId"])
    twice = meta["trackId"].duplicated(keep=False)
    if twice.any():
        first = meta["trackId"][twice].iloc[0]
        lines = [file_line(meta_file, r) for r in np.flatnonzero(meta["trackId"].isin([first]).to_numpy())]
        raise DataError(f"{where(meta_file)}, line {lines[1]}, column 'trackId': track {first:g} is listed "
                        f"more than once (lines {', '.join(map(str, lines))}); each track needs one class")
    tracks = read_csv(tracks_file, ["trackId", "frame", "xCenter", "yCenter"],
                      numeric=["xCenter", "yCenter", "heading", "xVelocity", "yVelocity"], integer=["trackId", "frame"])
    check_finite(tracks, ["trackId", "frame", "xCenter", "yCenter"], tracks_file, "trackId", "frame")
    cls = meta.set_index("trackId")["class"].astype(str).str.lower()
    unknown = sorted(set(cls) - set(CLASSES))
    if unknown:
        raise DataError(f"{where(meta_file)}: unknown class(es) {unknown}")
    missing = ~tracks["trackId"].isin(cls.index)
    if missing.any():
        r = tracks[missing].iloc[0]
        raise DataError(f"{where(tracks_file, r.trackId, r.frame)}: track not in {meta_file.name}")
    kind = tracks["trackId"].map(cls).map(CLASSES)
    is_vehicle = (kind == "vehicle").to_numpy()
    heading = np.deg2rad(tracks["heading"].to_numpy(float)) if "heading" in tracks else np.full(len(tracks), np.nan)
    speed = (np.hypot(tracks["xVelocity"], tracks["yVelocity"]).to_numpy(float)
             if {"xVelocity", "yVelocity"} <= set(tracks.columns) else np.full(len(tracks), np.nan))
    native = pd.DataFrame({
        "clip": f"ind_{stem}", "frame": tracks["frame"].astype(np.int64), "agent_id": tracks["trackId"].astype(np.int64),
        "agent_type": kind, "x": tracks["xCenter"].astype(float), "y": tracks["yCenter"].astype(float),
        "heading": np.where(is_vehicle, heading, np.nan), "speed": np.where(is_vehicle, speed, np.nan),
        "source_id": tracks["trackId"].astype(np.int64)})
    return resample_clip(native, fps, tracks_file)


def load_ind(path: str | Path) -> pd.DataFrame:
    """A folder (searched recursively) or one ``XX_tracks.csv`` file."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(path.rglob("*_tracks.csv"))
    if not files:
        raise DataError(f"{where(path)}: no *_tracks.csv files found")
    return finish([read_recording(f) for f in files], str(path))
