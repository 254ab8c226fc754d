"""The VCI "filtered" CSV format (DUT, CITR): ``<clip>_traj_ped_filtered.csv`` and ``<clip>_traj_veh_filtered.csv``.

Pedestrian files: ``id,frame,label,x_est,y_est,vx_est,vy_est``; vehicle files:
``id,frame,label,x_est,y_est,psi_est,vel_est``. Any frame rate, any id
convention (ids need not start at 0, rows need not be sorted), clips may sit
in subfolders. Both files of a clip are resampled to 10 Hz on one time base
(``resample.py``). The image-aligned y-down frame is flipped to y-up
(y -> -y, psi -> -psi).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .resample import resample_clip
from .table import DataError, check_finite, check_tracks, finish, read_csv, where

PED_SUFFIX = "_traj_ped_filtered.csv"
VEH_SUFFIX = "_traj_veh_filtered.csv"


def read_native_pedestrians(path: Path, clip: str, flip_y: bool = True) -> pd.DataFrame:
    df = read_csv(path, ["id", "frame", "x_est", "y_est"], numeric=["x_est", "y_est"], integer=["id", "frame"])
    check_finite(df, ["id", "frame", "x_est", "y_est"], path, "id", "frame")
    check_tracks(df, path, "id", "frame")  # per file, so errors name this file and the id in it
    return pd.DataFrame({"clip": clip, "frame": df["frame"].astype(np.int64), "agent_id": df["id"].astype(np.int64),
                         "agent_type": "pedestrian", "x": df["x_est"], "y": -df["y_est"] if flip_y else df["y_est"],
                         "heading": np.nan, "speed": np.nan, "source_id": df["id"].astype(np.int64)})


def read_native_vehicles(path: Path, clip: str, id_offset: int, flip_y: bool = True) -> pd.DataFrame:
    """Vehicle rows; their agent ids are shifted by ``id_offset`` so they never collide with pedestrians."""
    df = read_csv(path, ["id", "frame", "x_est", "y_est", "psi_est", "vel_est"],
                  numeric=["x_est", "y_est", "psi_est", "vel_est"], integer=["id", "frame"])
    check_finite(df, ["id", "frame", "x_est", "y_est", "psi_est", "vel_est"], path, "id", "frame")
    check_tracks(df, path, "id", "frame")  # per file, so errors name this file and the id in it
    rank = df["id"].rank(method="dense").astype(np.int64) - 1
    sign = -1.0 if flip_y else 1.0
    return pd.DataFrame({"clip": clip, "frame": df["frame"].astype(np.int64), "agent_id": id_offset + rank,
                         "agent_type": "vehicle", "x": df["x_est"], "y": sign * df["y_est"],
                         "heading": sign * df["psi_est"], "speed": df["vel_est"],
                         "source_id": df["id"].astype(np.int64)})


def clip_files(root: Path) -> dict[str, dict[str, Path]]:
    """{clip: {"ped": path, "veh": path}} for every filtered file under ``root``."""
    files: dict[str, dict[str, Path]] = {}
    for p in sorted(p for p in root.rglob("*_filtered.csv") if p.is_file()):
        for kind, suffix in (("ped", PED_SUFFIX), ("veh", VEH_SUFFIX)):
            if p.name.endswith(suffix):
                files.setdefault(p.name[: -len(suffix)], {})[kind] = p
    return files


def resample_native(peds: pd.DataFrame | None, vehs: pd.DataFrame | None, fps: float, file,
                    f0: float | None = None) -> pd.DataFrame:
    """Pedestrian and vehicle native rows of one clip to 10 Hz, on one time base."""
    parts = [p for p in (peds, vehs) if p is not None and len(p)]
    native = pd.concat(parts, ignore_index=True)
    return resample_clip(native, fps, file, f0=f0)


def load_vci(path: str | Path, fps: float, flip_y: bool = True) -> pd.DataFrame:
    """All clips under ``path`` (a folder, searched recursively, or one of a clip's two files)."""
    path = Path(path)
    root = path.parent if path.is_file() else path
    files = clip_files(root)
    if path.is_file():
        files = {c: f for c, f in files.items() if path in f.values()}
    if not files:
        raise DataError(f"{where(path)}: no *{PED_SUFFIX} / *{VEH_SUFFIX} files found")
    parts = []
    for clip, f in files.items():
        if "ped" not in f:
            raise DataError(f"{where(f['veh'])}: clip {clip} has no pedestrian file {clip}{PED_SUFFIX}")
        peds = read_native_pedestrians(f["ped"], clip, flip_y)
        vehs = read_native_vehicles(f["veh"], clip, int(peds["agent_id"].max()) + 1, flip_y) if "veh" in f else None
        parts.append(resample_native(peds, vehs, fps, f["ped"]))
    return finish(parts, str(path))
