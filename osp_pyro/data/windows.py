"""The paper's evaluation windows as batched tensors.

Protocol (the paper's and the original code's): a window starts at every 10 Hz frame
(stride 1) and spans ``n_obs + n_pred`` = 30 + 50 frames. An agent takes part
only if it is present in all 80 frames; a window counts if it has at least
one such pedestrian. Vehicles that move slower than ``min_vehicle_speed``
(0.5 m/s) in every *observed* frame of the window are dropped (masked), as in
the original code (its counts, 1463 windows with a moving vehicle and 55,939
pedestrian-windows, come out only with the observed frames: no look-ahead). On the 10 Hz DUT copy this gives 1979 windows, 69,909
pedestrian-windows and 1004 distinct pedestrians.

Pedestrian-windows index into per-window ("scene") vehicle arrays, so the
vehicles of a scene are stored once however many pedestrians share it.

Live windows (``live.py``) have the same layout but no recorded future:
``has_future`` is False and ``future`` is NaN, so a score computed from them
is NaN, never a number; ``has_vehicle_future`` says whether the vehicles'
predicted frames were given (else they are NaN and only the ``cv`` and
``none`` scenarios exist).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from ..geometry import extrapolate_vehicles, vehicle_velocities
from .table import CORE_COLUMNS, DT, DataError, default_site, validate

# make_windows holds each clip as a dense [agents, frames, 2] float64 array (16 bytes a cell): refuse a
# clip larger than this many agent-frames (1.6 GB) instead of exhausting memory. The largest DUT clip has 3e5.
MAX_AGENT_FRAMES = 10**8


def index_tensor(idx) -> torch.Tensor:
    """``idx`` (a boolean mask, an index array or tensor) as a 1-d tensor of indices."""
    idx = torch.as_tensor(idx)
    return idx.nonzero().squeeze(-1) if idx.dtype == torch.bool else idx


@dataclass(frozen=True)
class Windows:
    observed: Tensor       # [B, n_obs, 2]   pedestrian positions, m
    future: Tensor         # [B, n_pred, 2]  ground truth
    scene: Tensor          # [B] long        row of the scene arrays below
    vehicles: Tensor       # [W, V, n_obs + n_pred, 2] vehicle positions (zeros where padded)
    vehicle_mask: Tensor   # [W, V] bool     present in all frames and moving while observed
    index: pd.DataFrame    # B rows: clip, start_frame, agent_id, scene, site (the place: ``table.default_site``)
    scenes: pd.DataFrame   # W rows: clip, start_frame, n_pedestrians, n_vehicles, n_vehicles_stationary
    exclusions: pd.DataFrame = field(default_factory=pd.DataFrame)  # clip, agent_type, n_agents, n_pairs, reason
    dt: float = DT
    has_future: bool = True          # False: live windows, ``future`` is NaN (nothing to score against)
    has_vehicle_future: bool = True  # False: the vehicles' predicted frames are NaN (not given)

    @property
    def n_obs(self) -> int:
        return self.observed.shape[1]

    @property
    def n_pred(self) -> int:
        return self.future.shape[1]

    def __len__(self) -> int:
        return self.observed.shape[0]

    def select(self, idx) -> Windows:
        """The pedestrian-windows ``idx`` (index tensor, array or boolean mask); scene arrays are shared."""
        idx = index_tensor(idx)
        return replace(self, observed=self.observed[idx], future=self.future[idx], scene=self.scene[idx],
                       index=self.index.iloc[idx.numpy()].reset_index(drop=True))

    @property
    def with_vehicle(self) -> Tensor:
        """[B] bool: the window's scene has a vehicle present in all frames and moving while observed."""
        return self.vehicle_mask[self.scene].any(-1)

    @property
    def sites(self) -> np.ndarray:
        """[B] str: the site (place) of each pedestrian-window (the table's ``site`` column, else
        ``table.default_site`` of its clip)."""
        if "site" in self.index.columns:
            return self.index["site"].astype(str).to_numpy()
        return np.array([default_site(c) for c in self.index["clip"]], dtype=object).astype(str)

    def chunks(self, size: int):
        """Consecutive chunks of at most ``size`` pedestrian-windows."""
        for start in range(0, len(self), size):
            yield self.select(torch.arange(start, min(start + size, len(self))))

    def vehicle_tracks(self) -> tuple[Tensor, Tensor]:
        """Per pedestrian-window vehicle positions [B, V, n_obs + n_pred, 2] and mask [B, V]."""
        return self.vehicles[self.scene], self.vehicle_mask[self.scene]

    def scenario_vehicles(self, scenario: str, scenes: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Per-scene vehicle positions [W, V, L, 2], velocities [W, V, L, 2] and mask [W, V] for a scenario (of the
        scenes ``scenes`` [W] only, in that order; None: every scene).

        ``cv``: observed part kept, then constant velocity from the last observed one-step difference;
        ``true``: the recorded (or, for live windows, given) future: the AV scenario; ``none``: every
        vehicle masked. Only ``cv`` and ``none`` exist without a vehicle future (``has_vehicle_future``).
        """
        pos, mask = self.vehicles, self.vehicle_mask
        if scenes is not None:
            pos, mask = pos[scenes], mask[scenes]
        if scenario not in ("cv", "true", "none"):
            raise ValueError(f"vehicles must be 'cv', 'true' or 'none', got {scenario!r}")
        if scenario == "true" and not self.has_vehicle_future:
            raise ValueError("vehicles 'true' (the AV scenario) needs the vehicles' future, and these live windows "
                             "have none: give it (make_live_windows(vehicle_future=...), --vehicle-future) "
                             "or predict with vehicles 'cv'")
        # Without a given future the predicted frames are NaN: 'none' masks them but they must stay finite.
        if scenario == "cv" or not self.has_vehicle_future:
            pos = extrapolate_vehicles(pos, self.n_obs, self.dt)
        if scenario == "none":
            mask = torch.zeros_like(mask)
        return pos, vehicle_velocities(pos, self.dt), mask

    def summary(self) -> dict:
        """Counts for reports (``osp-pyro data``)."""
        moving = self.vehicle_mask.any(-1)
        has_moving = moving[self.scene]
        return {
            "clips": int(self.index["clip"].nunique()),
            "windows": int(len(self.scenes)),
            "pedestrian_windows": int(len(self)),
            "distinct_pedestrians": int(self.index.groupby(["clip", "agent_id"]).ngroups),
            "windows_with_vehicle": int(((self.scenes["n_vehicles"] + self.scenes["n_vehicles_stationary"]) > 0).sum()),
            "windows_with_moving_vehicle": int(moving.sum()),
            "pedestrian_windows_with_moving_vehicle": int(has_moving.sum()),
            "max_vehicles_per_window": int(self.vehicle_mask.shape[1]),
        }


def track_spans(table: pd.DataFrame) -> pd.DataFrame:
    """First and last frame of every agent of one clip (tracks have no gaps: validated on load)."""
    g = table.groupby("agent_id", sort=True)
    return pd.DataFrame({"first": g["frame"].min(), "last": g["frame"].max(), "type": g["agent_type"].first()})


BICYCLE_REASON = "bicycles are neither pedestrians nor vehicles in OSP: ignored"


class NoWindows(DataError):
    """A table in which no pedestrian fills a window (too short, or live data: ``make_live_windows``)."""


def check_window_arguments(caller: str, table, min_vehicle_speed, **frames) -> None:
    """The entry checks of ``make_windows`` and ``make_live_windows``, before any work: the table by ``validate``
    (the one table check, as ``load`` runs it), ``frames``: name -> a count of frames, the speed threshold."""
    if not isinstance(table, pd.DataFrame):
        raise TypeError(f"{caller}: table must be a canonical table (a pandas DataFrame from osp_pyro.data.load), "
                        f"got {type(table).__name__}")
    for name, value in frames.items():
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
            raise ValueError(f"{caller}: {name} must be a whole number of 10 Hz frames >= 1, got {value!r}")
    if (isinstance(min_vehicle_speed, bool) or not isinstance(min_vehicle_speed, numbers.Real)
            or not 0 <= min_vehicle_speed < math.inf):
        raise ValueError(f"{caller}: min_vehicle_speed must be a number in [0, inf) m/s, got {min_vehicle_speed!r}")
    validate(table, "table", CORE_COLUMNS)


def make_windows(table: pd.DataFrame, n_obs: int = 30, n_pred: int = 50, stride: int = 1,
                 min_vehicle_speed: float = 0.5) -> Windows:
    """Every window of the protocol, for all clips of a canonical table (checked by ``validate`` first)."""
    check_window_arguments("make_windows", table, min_vehicle_speed, n_obs=n_obs, n_pred=n_pred, stride=stride)
    parts, exclusions = [], []
    for clip, ct in table.groupby("clip", sort=True):
        part = clip_windows(clip, ct, n_obs, n_pred, stride, min_vehicle_speed, exclusions)
        if part is not None:
            parts.append(part)
    if not parts:
        raise NoWindows(f"no pedestrian is present in {n_obs + n_pred} consecutive frames: no windows (a live "
                        "table? make_live_windows / predict --at predict from the last frames)")
    base, index = 0, []
    for part in parts:                                   # scene numbers run on over the clips
        index.append(part["index"].assign(scene=part["index"]["scene"] + base))
        base += len(part["scenes"])
    vehicles, masks = pad_scenes([p["vehicles"] for p in parts], [p["moving"] for p in parts])
    observed, future = window_positions(parts, n_obs, n_pred)
    index = pd.concat(index, ignore_index=True)
    return Windows(
        observed=torch.from_numpy(observed),
        future=torch.from_numpy(future),
        scene=torch.tensor(index["scene"].to_numpy(np.int64)),
        vehicles=torch.from_numpy(np.ascontiguousarray(vehicles)),
        vehicle_mask=torch.from_numpy(masks),
        index=index,
        scenes=pd.concat([p["scenes"] for p in parts], ignore_index=True),
        exclusions=pd.DataFrame(exclusions, columns=["clip", "agent_type", "n_agents", "n_pairs", "reason"]),
    )


def window_positions(parts: list[dict], n_obs: int, n_pred: int) -> tuple[np.ndarray, np.ndarray]:
    """(observed [B, n_obs, 2], future [B, n_pred, 2]) of the clips' windows, each gathered straight from its
    clip's dense positions into its place (no [B, L, 2] array to copy apart: a third of make_windows' time)."""
    B = sum(len(p["first_row"]) for p in parts)
    observed, future = np.empty((B, n_obs, 2)), np.empty((B, n_pred, 2))
    a = 0
    for p in parts:
        flat, rows = p["dense"].reshape(-1, 2), p["first_row"][:, None]          # [agents frames, 2], [B_c, 1]
        b = a + len(rows)
        np.take(flat, rows + np.arange(n_obs), axis=0, out=observed[a:b])
        np.take(flat, rows + np.arange(n_obs, n_obs + n_pred), axis=0, out=future[a:b])
        a = b
    return observed, future


def clip_windows(clip, ct: pd.DataFrame, n_obs: int, n_pred: int, stride: int, min_vehicle_speed: float,
                 exclusions: list) -> dict | None:
    """One clip's windows: its dense positions [agents, frames, 2] with each window's first row in them
    (``window_positions``), index (scene numbered within the clip), scenes, vehicles [W_c, Vc, L, 2] and their
    moving mask [W_c, Vc]; what it excludes appended to ``exclusions``."""
    length = n_obs + n_pred
    spans = track_spans(ct)
    f_min = int(ct["frame"].min())
    n_frames = int(ct["frame"].max()) - f_min + 1
    if len(spans) * n_frames > MAX_AGENT_FRAMES:
        raise DataError(f"table clip {clip}: {len(spans)} agents over {n_frames} frames is more than "
                        f"{MAX_AGENT_FRAMES:.0e} agent-frames; split it into shorter clips")
    ids = spans.index.to_numpy()
    row_of = pd.Series(np.arange(len(ids)), index=ids)
    dense = np.full((len(ids), n_frames, 2), np.nan)
    dense[row_of[ct["agent_id"]].to_numpy(), ct["frame"].to_numpy(np.int64) - f_min] = ct[["x", "y"]].to_numpy()
    first = spans["first"].to_numpy(np.int64) - f_min
    last = spans["last"].to_numpy(np.int64) - f_min
    is_ped = (spans["type"] == "pedestrian").to_numpy()
    is_veh = (spans["type"] == "vehicle").to_numpy()

    # Each pedestrian contributes the starts s with first <= s and s + length - 1 <= last.
    n_starts = np.where(is_ped, np.maximum(last - first - length + 2, 0), 0)
    n_starts = (n_starts + stride - 1) // stride
    agent = np.repeat(np.arange(len(ids)), n_starts)
    offset = np.arange(n_starts.sum()) - np.repeat(np.cumsum(n_starts) - n_starts, n_starts)
    start = first[agent] + stride * offset
    short = is_ped & (n_starts == 0)
    if short.any():
        exclusions.append({"clip": clip, "agent_type": "pedestrian", "n_agents": int(short.sum()),
                           "reason": f"track shorter than {length} frames ({length * DT:.1f} s): in no window"})
    if (spans["type"] == "bicycle").any():
        exclusions.append({"clip": clip, "agent_type": "bicycle", "n_agents": int((spans["type"] == "bicycle").sum()),
                           "reason": BICYCLE_REASON})
    if len(start) == 0:
        return None
    starts = np.unique(start)
    frames = starts[:, None] + np.arange(length)                    # [W_c, L]
    # Vehicles present in all frames of a window, and moving in at least one observed frame.
    veh = np.flatnonzero(is_veh)
    present = (first[veh][None, :] <= starts[:, None]) & (last[veh][None, :] >= starts[:, None] + length - 1)
    vpos = dense[veh][:, frames] if len(veh) else np.zeros((0, len(starts), length, 2))  # [Vc, W_c, L, 2]
    vpos = np.transpose(vpos, (1, 0, 2, 3))                          # [W_c, Vc, L, 2]
    speed = np.linalg.norm(np.diff(vpos[:, :, :n_obs], axis=2), axis=-1) / DT
    moving = present & (np.nan_to_num(speed, nan=0.0) > min_vehicle_speed).any(-1)
    stationary = present & ~moving
    n_stat = int(stationary.sum())
    if n_stat:
        exclusions.append({"clip": clip, "agent_type": "vehicle", "n_agents": int(stationary.any(0).sum()),
                           "n_pairs": n_stat,
                           "reason": f"slower than {min_vehicle_speed} m/s in every observed frame of a window: "
                                     "dropped from those windows"})
    w_of = np.searchsorted(starts, start)
    site = str(ct["site"].iloc[0]) if "site" in ct.columns else default_site(clip)
    return {"dense": dense, "first_row": agent * n_frames + start,
            "index": pd.DataFrame({"clip": clip, "start_frame": start + f_min, "agent_id": ids[agent],
                                   "scene": w_of, "site": site}),
            "scenes": pd.DataFrame({"clip": clip, "start_frame": starts + f_min,
                                    "n_pedestrians": np.bincount(w_of, minlength=len(starts)),
                                    "n_vehicles": moving.sum(1), "n_vehicles_stationary": stationary.sum(1)}),
            "vehicles": np.where(moving[..., None, None], vpos, 0.0), "moving": moving}


def pad_scenes(blocks: list[np.ndarray], moving: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The clips' scene vehicles [W_c, Vc, L, 2] as one [W, V, L, 2] array and mask [W, V]: each scene's moving
    vehicles first, padded (zeros, masked) to the largest count of moving vehicles in a scene."""
    v_max = max(b.shape[1] for b in blocks)
    vehicles, masks = [], []
    for vpos, mov in zip(blocks, moving, strict=True):
        order = np.argsort(~mov, axis=1, kind="stable")
        vpos = np.take_along_axis(vpos, order[:, :, None, None], axis=1)
        mov = np.take_along_axis(mov, order, axis=1)
        pad = v_max - vpos.shape[1]
        vehicles.append(np.pad(vpos, ((0, 0), (0, pad), (0, 0), (0, 0))))
        masks.append(np.pad(mov, ((0, 0), (0, pad))))
    v_used = max(int(m.sum(1).max()) if m.size else 0 for m in masks)
    return np.concatenate(vehicles)[:, :v_used], np.concatenate(masks)[:, :v_used]
