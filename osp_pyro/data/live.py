"""Live windows: forecast from now on, with no future recorded.

``make_live_windows(table, at)`` gives, for every clip, one scene whose last
observed frame is ``at`` ("last": each clip's last frame) and every pedestrian
present in all ``n_obs`` observed frames ending there. Its index rows
(clip, start_frame, agent_id) are those ``make_windows`` gives the evaluation
window ending at ``at``, so the keyed noise (``inference.util.noise``) and
therefore the samples are the same as in an evaluation of that window.

What is not known is not made up:

* pedestrians: ``future`` is NaN and ``has_future`` is False, so a score of a
  live window is NaN, never a number (evaluate with ``make_windows``);
* vehicles: every vehicle present in all observed frames and faster than
  ``min_vehicle_speed`` in one of them (``make_windows``' rule, which looks at
  observed frames only). Their predicted frames are NaN, for the ``cv``
  scenario to extrapolate from the observed ones (``Windows.scenario_vehicles``),
  or given by ``vehicle_future`` (a table with the planned positions: the AV
  scenario, ``true``), in which case every such vehicle needs all of them.

A vehicle present in all 80 frames of an evaluation window is present in its
30 observed ones, so on a table cut at ``at`` the live scene has the same
vehicles as the evaluation window when none of them leaves during the
predicted frames (an evaluation window drops a vehicle that does).
"""
from __future__ import annotations

import numbers

import numpy as np
import pandas as pd
import torch

from .table import DT, DataError, validate
from .windows import BICYCLE_REASON, NoWindows, Windows, check_window_arguments, track_spans

# A planned vehicle position more than this far from the vehicle's last observed one (m, one 0.1 s step: 100 m/s)
# is no plan of that vehicle: another frame, another vehicle or other units (millimetres).
MAX_PLAN_JUMP_M = 10.0


def make_live_windows(table: pd.DataFrame, at: str | int = "last", n_obs: int = 30, n_pred: int = 50,
                      vehicle_future: pd.DataFrame | None = None, min_vehicle_speed: float = 0.5) -> Windows:
    """One live scene per clip ending at 10 Hz frame ``at`` ("last" or a frame number); see the module docstring.

    ``vehicle_future``: rows (clip, frame, agent_id, x, y) of vehicles at frames ``at + 1 .. at + n_pred``
    (other rows are ignored; checked by ``validate`` as every table is); None leaves the vehicles' future to the
    ``cv`` extrapolation.
    """
    check_window_arguments("make_live_windows", table, min_vehicle_speed, n_obs=n_obs, n_pred=n_pred)
    if not (at == "last" or (isinstance(at, numbers.Integral) and not isinstance(at, bool) and at >= 0)):
        raise ValueError(f"make_live_windows: at must be 'last' or a 10 Hz frame number >= 0, got {at!r}")
    if vehicle_future is not None:
        if not isinstance(vehicle_future, pd.DataFrame):
            raise TypeError("make_live_windows: vehicle_future must be a table (a pandas DataFrame, e.g. "
                            f"osp_pyro.data.load(path, 'table', fps)) or None, got {type(vehicle_future).__name__}")
        validate(vehicle_future, "vehicle_future", ["clip", "frame", "agent_id", "x", "y"], gaps=True)
    index, observed, scene_rows, vehicle_blocks, exclusions = [], [], [], [], []
    for clip, ct in table.groupby("clip", sort=True):
        scene = live_scene(clip, ct, at, n_obs, n_pred, vehicle_future, min_vehicle_speed, exclusions)
        if scene is None:
            continue
        peds, ped_pos, block, row = scene
        index.append(pd.DataFrame({"clip": clip, "start_frame": np.full(len(peds), row["start_frame"], np.int64),
                                   "agent_id": peds.to_numpy(np.int64), "scene": len(scene_rows)}))
        observed.append(ped_pos)
        vehicle_blocks.append(block)
        scene_rows.append(row)
    if not index:
        raise NoWindows(f"no pedestrian is present in the {n_obs} frames up to frame {at} of any clip: "
                        "no live windows")
    # Pad every scene to the largest vehicle count, padding masked (zeros), as make_windows does.
    v_max = max(len(b) for b in vehicle_blocks)
    vehicles = np.zeros((len(vehicle_blocks), v_max, n_obs + n_pred, 2))  # [W, V, L, 2]
    mask = np.zeros((len(vehicle_blocks), v_max), dtype=bool)              # [W, V]
    for w, block in enumerate(vehicle_blocks):
        vehicles[w, :len(block)], mask[w, :len(block)] = block, True
    observed = np.concatenate(observed)                                    # [B, n_obs, 2]
    index = pd.concat(index, ignore_index=True)
    return Windows(
        observed=torch.from_numpy(observed),
        future=torch.full((len(observed), n_pred, 2), float("nan"), dtype=torch.float64),
        scene=torch.tensor(index["scene"].to_numpy(np.int64)),
        vehicles=torch.from_numpy(vehicles),
        vehicle_mask=torch.from_numpy(mask),
        index=index,
        scenes=pd.DataFrame(scene_rows, columns=["clip", "start_frame", "n_pedestrians", "n_vehicles",
                                                 "n_vehicles_stationary"]),
        exclusions=pd.DataFrame(exclusions, columns=["clip", "agent_type", "n_agents", "n_pairs", "reason"]),
        has_future=False,
        has_vehicle_future=vehicle_future is not None,
    )


def live_scene(clip, ct: pd.DataFrame, at, n_obs: int, n_pred: int, vehicle_future, min_vehicle_speed: float,
               exclusions: list):
    """One clip's live scene: (pedestrian ids, their positions [P, n_obs, 2], vehicles [V, L, 2], scene row), or
    None when no pedestrian has the observed frames; what it leaves out appended to ``exclusions``."""
    end = int(ct["frame"].max()) if at == "last" else int(at)           # last observed frame
    start = end - n_obs + 1
    spans = track_spans(ct[ct["frame"] <= end])                         # nothing after ``end`` is used
    whole = ((spans["first"] <= start) & (spans["last"] >= end)).to_numpy()   # tracks have no gaps
    # seen in the observed frames at all: an agent that is there for part of them is listed, not silently lost
    seen = ((spans["last"] >= start) & (spans["first"] <= end)).to_numpy()
    at_end = (spans["last"] >= end).to_numpy()
    is_ped = (spans["type"] == "pedestrian").to_numpy()
    is_veh = (spans["type"] == "vehicle").to_numpy()
    peds, vehs = spans.index[is_ped & whole], spans.index[is_veh & whole]
    # Reasons name no clip-specific frame, so that reports can sum them over clips.
    note = lambda kind, n, reason, pairs=None: exclusions.append(
        {"clip": clip, "agent_type": kind, "n_agents": int(n), "n_pairs": pairs, "reason": reason})
    if (is_ped & at_end & ~whole).any():
        note("pedestrian", (is_ped & at_end & ~whole).sum(),
             f"observed for fewer than {n_obs} frames ({n_obs * DT:.1f} s) up to frame at: not predicted")
    if (is_veh & seen & ~whole).any():
        note("vehicle", (is_veh & seen & ~whole).sum(),
             f"present in only some of the {n_obs} observed frames: not used")
    is_bike = (spans["type"] == "bicycle").to_numpy() & at_end
    if is_bike.any():
        note("bicycle", is_bike.sum(), BICYCLE_REASON)
    if len(peds) == 0:
        if not (is_ped & at_end).any():
            note("pedestrian", 0, "no pedestrian at frame at: the clip has no live scene")
        return None
    obs = ct[(ct["frame"] >= start) & (ct["frame"] <= end)]
    ped_pos = positions(obs, peds, start, n_obs)                        # [P, n_obs, 2]
    veh_pos = positions(obs, vehs, start, n_obs)                        # [V, n_obs, 2]
    speed = np.linalg.norm(np.diff(veh_pos, axis=1), axis=-1) / DT      # [V, n_obs - 1]
    moving = (speed > min_vehicle_speed).any(-1)                        # [V]
    if (~moving).any():
        note("vehicle", (~moving).sum(), f"slower than {min_vehicle_speed} m/s in every observed frame: "
                                         "not used", pairs=int((~moving).sum()))
    vehs, veh_pos = vehs[moving], veh_pos[moving]                       # moving ones, by agent_id
    future = np.full((len(vehs), n_pred, 2), np.nan)                    # [V, n_pred, 2]
    if vehicle_future is not None and len(vehs):
        future = given_future(vehicle_future, clip, vehs, end, n_pred)
        check_plan(clip, vehs, veh_pos[:, -1], future[:, 0], end)
    row = {"clip": clip, "start_frame": start, "n_pedestrians": len(peds), "n_vehicles": len(vehs),
           "n_vehicles_stationary": int((~moving).sum())}
    return peds, ped_pos, np.concatenate([veh_pos, future], axis=1), row


def check_plan(clip, vehicles: pd.Index, last: np.ndarray, first_planned: np.ndarray, end: int) -> None:
    """A DataError naming the first vehicle whose planned position at frame ``end + 1`` is more than
    ``MAX_PLAN_JUMP_M`` from its observed one at ``end`` (``last``, ``first_planned``: [V, 2])."""
    jump = np.linalg.norm(first_planned - last, axis=-1)
    if (jump > MAX_PLAN_JUMP_M).any():
        i = int(np.flatnonzero(jump > MAX_PLAN_JUMP_M)[0])
        raise DataError(f"vehicle_future clip {clip}, agent {vehicles[i]}, frame {end + 1}: the plan starts "
                        f"{jump[i]:.4g} m from the vehicle's observed position at frame {end} (at most "
                        f"{MAX_PLAN_JUMP_M:g} m in one 0.1 s step): another vehicle, another frame or other units "
                        "(metres expected)?")


def positions(rows: pd.DataFrame, agents: pd.Index, first_frame: int, n_frames: int) -> np.ndarray:
    """[len(agents), n_frames, 2] positions of ``agents`` at frames first_frame.. (each present in all of them)."""
    rows = rows[rows["agent_id"].isin(agents)]
    out = np.full((len(agents), n_frames, 2), np.nan)
    out[agents.get_indexer(rows["agent_id"]), rows["frame"].to_numpy() - first_frame] = rows[["x", "y"]].to_numpy()
    return out


def given_future(vehicle_future: pd.DataFrame, clip: str, vehicles: pd.Index, end: int, n_pred: int) -> np.ndarray:
    """[V, n_pred, 2] positions of ``vehicles`` at frames end + 1 .. end + n_pred, or a DataError naming the first
    vehicle without all of them."""
    frames = vehicle_future["frame"]
    rows = vehicle_future[(vehicle_future["clip"].astype(str) == str(clip)) & (frames > end)
                          & (frames <= end + n_pred) & vehicle_future["agent_id"].isin(vehicles)]
    twice = rows.duplicated(["agent_id", "frame"])
    if twice.any():
        r = rows[twice].iloc[0]
        raise DataError(f"vehicle_future clip {clip}, agent {r.agent_id}, frame {r.frame}: duplicate (agent, frame) row")
    for v in vehicles:
        have = set(rows.loc[rows["agent_id"] == v, "frame"].astype(int))
        missing = [f for f in range(end + 1, end + n_pred + 1) if f not in have]
        if missing:
            shown = ", ".join(map(str, missing[:5])) + (", ..." if len(missing) > 5 else "")
            raise DataError(f"vehicle_future clip {clip}, agent {v}: {len(missing)} of the {n_pred} predicted frames "
                            f"{end + 1}..{end + n_pred} missing ({shown}); the AV scenario needs every moving "
                            "vehicle's position at each of them")
    return positions(rows, vehicles, end + 1, n_pred)
