"""DUT as a whole: all 28 clips at 10 Hz with correct vehicle timing.

Vehicles always come from the native filtered files (23.98 fps), resampled on
the clip's time base. Pedestrians come from the native filtered files where
they exist; where they do not (``roundabout_03``, ``roundabout_05`` in the
shared copy) they come from the 10 Hz copy, whose pedestrians are exact
(its time base is the clip's first pedestrian frame). The time base is the
earliest native frame over pedestrians (filtered or raw file) and vehicles.
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from .table import DataError, check_finite, finish, read_csv, where
from .tt import read_tt_file
from .vci import VEH_SUFFIX, clip_files, read_native_pedestrians, read_native_vehicles, resample_native

DUT_FPS = 23.98


def dut_paths(path: Path) -> tuple[Path, Path]:
    """(folder of the native files, folder of the 10 Hz copy) from the DUT folder or the data root."""
    for base in (path, path / "dut"):
        if (base / "data" / "trajectories_filtered").is_dir():
            native = base / "data"
            return native, base.parent / "osp_sample_data" / "tt_format" / "10hz" / "dut"
    raise DataError(f"{where(path)}: no DUT folder (expected data/trajectories_filtered below it)")


def load_dut(path: str | Path, tt_path: str | Path | None = None, fps: float = DUT_FPS) -> pd.DataFrame:
    native, default_tt = dut_paths(Path(path))
    tt_root = Path(tt_path) if tt_path else default_tt
    files = clip_files(native / "trajectories_filtered")
    parts = []
    for clip, f in files.items():
        if "veh" not in f:
            raise DataError(f"{where(native / 'trajectories_filtered')}: clip {clip} has no {clip}{VEH_SUFFIX}")
        raw = native / "trajectories" / f"{clip}_traj_ped.csv"
        first_frames = []
        if "ped" in f:
            peds = read_native_pedestrians(f["ped"], clip)
            first_frames.append(peds["frame"].min())
        else:
            tt_file = tt_root / f"{clip}.txt"
            if not tt_file.exists():
                raise DataError(f"{where(f['veh'])}: clip {clip} has no native pedestrian file and no 10 Hz copy {tt_file}")
            tt = read_tt_file(tt_file, clip)
            peds = tt[tt["agent_type"] == "pedestrian"]
            if peds.empty:
                raise DataError(f"{where(tt_file)}: no pedestrians (type_id 0) for clip {clip}")
            if raw.exists():                # only its first frame is used: the time base (module docstring)
                raw_peds = read_csv(raw, ["id", "frame"], integer=["id", "frame"])
                check_finite(raw_peds, ["id", "frame"], raw, "id", "frame")
                first_frames.append(raw_peds["frame"].min())
        vehs = read_native_vehicles(f["veh"], clip, int(peds["agent_id"].max()) + 1)
        f0 = min(first_frames + [vehs["frame"].min()])
        if "ped" in f:
            parts.append(resample_native(peds, vehs, fps, f["ped"], f0=f0))
        else:
            parts.append(pd.concat([peds, resample_native(None, vehs, fps, f["veh"], f0=f0)], ignore_index=True))
    if not parts:
        raise DataError(f"{where(native)}: no clips found")
    return finish(parts, str(path))
