"""Native-rate tracks to the canonical 10 Hz grid, on one time base per clip.

The clip's time base is its earliest frame over pedestrians *and* vehicles,
``t = (frame - f0) / fps``; every agent is linearly interpolated at
``t = 0.1 k`` for each k inside its own track. Using one time base keeps
pedestrians and vehicles aligned (the 10 Hz copy shipped with the original
code re-based each file on its own first frame, which shifts vehicles in
8 DUT clips). Headings are unwrapped before interpolating.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from .table import DT, DataError, check_tracks, where

# Native frame rates accepted, in Hz. Below 10 Hz each native frame becomes several 10 Hz rows (20 at the
# lower bound), so a rate near 0 would ask for unbounded memory; no camera records faster than the upper one.
# An 8 s window (30 + 50 steps) then spans 4 to 8000 native frames.
FPS_MIN, FPS_MAX = 0.5, 1000.0


def check_fps(fps: float, file, name: str = "frame rate") -> None:
    if not FPS_MIN <= fps <= FPS_MAX:                              # NaN fails too
        raise DataError(f"{where(file)}: {name} must be positive, in [{FPS_MIN:g}, {FPS_MAX:g}] Hz "
                        f"(an 8 s window then spans at most {8 * FPS_MAX:.0f} native frames), got {fps}")


def resample_clip(native: pd.DataFrame, fps: float, file, f0: float | None = None) -> pd.DataFrame:
    """Interpolate one clip's native tracks to 10 Hz.

    ``native`` has columns clip, frame (native integer frames), agent_id,
    agent_type, x, y, heading, speed, source_id. Vectorised over agents.
    """
    check_fps(fps, file)
    check_tracks(native, file, "agent_id", "frame")
    native = native.sort_values(["agent_id", "frame"], kind="stable").reset_index(drop=True)
    frames = native["frame"].to_numpy(np.int64)
    if f0 is None:
        f0 = frames.min()
    ids = native["agent_id"].to_numpy()
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])      # first row of each agent
    ends = np.r_[starts[1:], len(native)] - 1                      # last row of each agent
    ratio = fps * DT                                               # native frames per 10 Hz step
    # 10 Hz steps covered by each track; the tolerance keeps exact hits on the grid.
    k_lo = np.ceil((frames[starts] - f0) / ratio - 1e-9).astype(np.int64)
    k_hi = np.floor((frames[ends] - f0) / ratio + 1e-9).astype(np.int64)
    counts = np.maximum(k_hi - k_lo + 1, 0)
    agent_of = np.repeat(np.arange(len(starts)), counts)
    k = np.repeat(k_lo, counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    pos = f0 + k * ratio - frames[starts][agent_of]               # fractional row offset in the track
    lo = np.clip(np.floor(pos + 1e-9).astype(np.int64), 0, None)
    lo = np.minimum(lo, ends[agent_of] - starts[agent_of])
    frac = np.clip(pos - lo, 0.0, 1.0)[:, None]
    i0 = starts[agent_of] + lo
    i1 = np.minimum(i0 + 1, ends[agent_of])

    values = native[["x", "y"]].to_numpy(np.float64)
    heading = native["heading"].to_numpy(np.float64)
    # Unwrap within each track: wrap each one-step difference to [-pi, pi), then cumulate.
    step = np.diff(heading, prepend=heading[:1])
    step = (step + np.pi) % (2 * np.pi) - np.pi
    step[starts] = 0.0
    group_cum = np.cumsum(np.nan_to_num(step))
    unwrapped = heading[starts][np.repeat(np.arange(len(starts)), ends - starts + 1)] + \
        group_cum - np.repeat(group_cum[starts], ends - starts + 1)
    extra = np.column_stack([unwrapped, native["speed"].to_numpy(np.float64)])
    interp = lambda a: a[i0] * (1 - frac) + a[i1] * frac
    xy, hs = interp(values), interp(extra)
    out = pd.DataFrame({
        "clip": native["clip"].iloc[0],
        "frame": k,
        "t": k * DT,
        "agent_id": ids[starts][agent_of],
        "agent_type": native["agent_type"].to_numpy()[starts][agent_of],
        "x": xy[:, 0],
        "y": xy[:, 1],
        "heading": (hs[:, 0] + np.pi) % (2 * np.pi) - np.pi,
        "speed": hs[:, 1],
        "source_id": native["source_id"].to_numpy()[starts][agent_of],
    })
    return out
