"""The data layer (``osp_pyro.data``): loaders, resampling, windows, errors.

Expected values are computed here independently of the package (plain loops and
``np.interp`` on the source files) or taken from the data root's ``README.md`` (the dataset's own
description). Tests on the shared data fail (never skip) when it is missing
(``data_root`` fixture in ``conftest.py``).
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from osp_pyro.data import DataError, Windows, dut_10hz_path, load, make_windows

DUT_FPS = 23.98
N_OBS, N_PRED = 30, 50
LENGTH = N_OBS + N_PRED


def wrap(a):
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi


def ref_resample(frames, values, f0, fps):
    """Reference 10 Hz resampling of one gap-free track: np.interp at t = 0.1 k, t = (frame - f0) / fps."""
    order = np.argsort(frames)
    t = (np.asarray(frames, float)[order] - f0) / fps
    k = np.arange(math.ceil(t[0] / 0.1 - 1e-9), math.floor(t[-1] / 0.1 + 1e-9) + 1)
    return k, np.interp(0.1 * k, t, np.asarray(values, float)[order])


def agent_rows(table, clip, agent_id):
    return table[(table["clip"] == clip) & (table["agent_id"] == agent_id)].sort_values("frame")


# --------------------------------------------------------------------------- shared-data fixtures

@pytest.fixture(scope="session")
def tt_dir(data_root):
    path = dut_10hz_path()
    assert path.is_dir(), f"10 Hz DUT copy {path} missing (OSP_DATA_DIR={data_root})"
    return path


@pytest.fixture(scope="session")
def tt_table(tt_dir):
    return load(tt_dir, "tt")


@pytest.fixture(scope="session")
def tt_windows(tt_table):
    return make_windows(tt_table)


@pytest.fixture(scope="session")
def tt_reference(tt_table):
    return reference_windows(tt_table)


@pytest.fixture(scope="session")
def dut_dir(data_root):
    return data_root / "dut"


@pytest.fixture(scope="session")
def dut_table(dut_dir):
    return load(dut_dir, "dut")


@pytest.fixture(scope="session")
def dut_windows(dut_table):
    return make_windows(dut_table)


def filtered(dut_dir, clip, kind):
    path = dut_dir / "data" / "trajectories_filtered" / f"{clip}_traj_{kind}_filtered.csv"
    return pd.read_csv(path) if path.exists() else None


def reference_windows(table, min_speed=0.5):
    """Protocol counts by plain loops: starts, pedestrian-windows, vehicles present / moving (observed frames)."""
    out = {"windows": 0, "ped_windows": 0, "peds": 0, "with_vehicle": 0, "with_moving": 0,
           "ped_windows_with_moving": 0, "stationary_pairs": {}, "stationary_vehicles": {}, "short": {}}
    for clip, ct in table.groupby("clip"):
        starts = {}
        short = 0
        vehicles = []
        for aid, g in ct.groupby("agent_id"):
            f = g["frame"].to_numpy()
            kind = g["agent_type"].iloc[0]
            if kind == "pedestrian":
                if len(f) < LENGTH:
                    short += 1
                    continue
                out["peds"] += 1
                for s in range(f.min(), f.max() - LENGTH + 2):
                    starts[s] = starts.get(s, 0) + 1
            elif kind == "vehicle":
                g = g.sort_values("frame")
                vehicles.append((aid, int(g["frame"].min()), int(g["frame"].max()), g[["x", "y"]].to_numpy()))
        out["short"][clip] = short
        stationary = set()
        pairs = 0
        for s, n in starts.items():
            out["windows"] += 1
            out["ped_windows"] += n
            present = moving = 0
            for aid, lo, hi, xy in vehicles:
                if lo <= s and s + LENGTH - 1 <= hi:
                    present += 1
                    obs = xy[s - lo: s - lo + N_OBS]
                    if (np.linalg.norm(np.diff(obs, axis=0), axis=1) / 0.1 > min_speed).any():
                        moving += 1
                    else:
                        stationary.add(aid)
                        pairs += 1
            out["with_vehicle"] += present > 0
            out["with_moving"] += moving > 0
            out["ped_windows_with_moving"] += n if moving else 0
        out["stationary_pairs"][clip] = pairs
        out["stationary_vehicles"][clip] = len(stationary)
    return out


# --------------------------------------------------------------------------- 1. window counts, 10 Hz copy

def test_window_counts_10hz_copy(tt_reference, tt_windows):
    s = tt_windows.summary()
    assert s["windows"] == 1979
    assert s["pedestrian_windows"] == 69_909
    assert s["distinct_pedestrians"] == 1004
    assert s["windows_with_vehicle"] == 1757
    assert s["windows_with_moving_vehicle"] == 1463
    assert s["pedestrian_windows_with_moving_vehicle"] == 55_939
    assert len(tt_windows) == 69_909 and len(tt_windows.scenes) == 1979
    # The same numbers from plain loops over the table.
    ref = tt_reference
    assert (ref["windows"], ref["ped_windows"], ref["peds"]) == (1979, 69_909, 1004)
    assert (ref["with_vehicle"], ref["with_moving"], ref["ped_windows_with_moving"]) == (1757, 1463, 55_939)
    # Scene table is consistent with the pedestrian-window index.
    assert int(tt_windows.scenes["n_pedestrians"].sum()) == 69_909
    assert not tt_windows.scenes.duplicated(["clip", "start_frame"]).any()
    assert (tt_windows.vehicle_mask.sum(1).numpy() == tt_windows.scenes["n_vehicles"].to_numpy()).all()


def test_10hz_copy_as_read(tt_dir, tt_table):
    """1793 pedestrians, 69 vehicles, 190,599 rows; y flipped, everything else as in the files."""
    assert len(tt_table) == 190_599
    assert tt_table["clip"].nunique() == 28
    per_agent = tt_table.groupby(["clip", "agent_id"])["agent_type"].first()
    assert (per_agent == "pedestrian").sum() == 1793 and (per_agent == "vehicle").sum() == 69
    raw = pd.read_csv(tt_dir / "roundabout_02.txt")
    mine = tt_table[tt_table["clip"] == "roundabout_02"].set_index(["agent_id", "frame"]).sort_index()
    raw = raw.set_index(["agent_id", "frame_id"]).sort_index()
    assert mine.index.equals(raw.index.set_names(["agent_id", "frame"]))
    np.testing.assert_array_equal(mine["x"].to_numpy(), raw["x"].to_numpy())
    np.testing.assert_array_equal(mine["y"].to_numpy(), -raw["y"].to_numpy())
    np.testing.assert_allclose(mine["t"].to_numpy(), 0.1 * mine.index.get_level_values("frame"), atol=1e-12)


# --------------------------------------------------------------------------- 2. native DUT

def test_native_dut_clips(dut_table, dut_windows, tt_table):
    assert dut_table["clip"].nunique() == 28
    assert sorted(dut_table["clip"].unique()) == sorted(tt_table["clip"].unique())
    per_agent = dut_table.groupby(["clip", "agent_id"])["agent_type"].first()
    assert (per_agent == "pedestrian").sum() == 1793 and (per_agent == "vehicle").sum() == 69
    s = dut_windows.summary()
    # make_windows reports the clips that have windows: 20 of the 28.
    assert s["clips"] == 20
    assert (s["windows"], s["pedestrian_windows"], s["distinct_pedestrians"]) == (1979, 69_909, 1004)
    windowless = set(dut_table["clip"]) - set(dut_windows.index["clip"])
    assert windowless == {"intersection_13", "intersection_14", "intersection_15", "intersection_17",
                          "roundabout_01", "roundabout_06", "roundabout_08", "roundabout_09"}
    # Their pedestrians are not lost silently: every one is in the exclusions.
    ex = dut_windows.exclusions
    short = ex[ex["agent_type"] == "pedestrian"].set_index("clip")["n_agents"]
    n_peds = dut_table[dut_table["agent_type"] == "pedestrian"].groupby("clip")["agent_id"].nunique()
    in_windows = dut_windows.index.groupby("clip")["agent_id"].nunique()
    for clip in n_peds.index:
        assert short.get(clip, 0) + in_windows.get(clip, 0) == n_peds[clip], clip
    for clip in windowless:
        assert short[clip] == n_peds[clip]


def test_native_pedestrians_equal_10hz_copy(dut_dir, dut_table, tt_table):
    """intersection_04 re-derived from the 23.98 fps file (README: 1e-14); and every clip matches the copy."""
    raw = filtered(dut_dir, "intersection_04", "ped")
    native = dut_table[(dut_table["clip"] == "intersection_04") & (dut_table["agent_type"] == "pedestrian")]
    copy = tt_table[(tt_table["clip"] == "intersection_04") & (tt_table["agent_type"] == "pedestrian")]
    a = native.set_index(["agent_id", "frame"]).sort_index()
    b = copy.set_index(["agent_id", "frame"]).sort_index()
    assert a.index.equals(b.index) and len(a) == 9799 and a.index.get_level_values(0).nunique() == 113
    np.testing.assert_allclose(a[["x", "y"]].to_numpy(), b[["x", "y"]].to_numpy(), rtol=0, atol=1e-9)
    # Independent derivation from the file: t = (frame - 1) / 23.98, y flipped.
    f0 = raw["frame"].min()
    for pid, g in raw.groupby("id"):
        k, x = ref_resample(g["frame"], g["x_est"], f0, DUT_FPS)
        _, y = ref_resample(g["frame"], g["y_est"], f0, DUT_FPS)
        rows = a.loc[pid]
        np.testing.assert_array_equal(rows.index.to_numpy(), k)
        np.testing.assert_allclose(rows["x"].to_numpy(), x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(rows["y"].to_numpy(), -y, rtol=0, atol=1e-9)
    # All clips: the pedestrians of the native load are the copy's pedestrians.
    key = ["clip", "agent_id", "frame"]
    a = dut_table[dut_table["agent_type"] == "pedestrian"].set_index(key).sort_index()
    b = tt_table[tt_table["agent_type"] == "pedestrian"].set_index(key).sort_index()
    assert a.index.equals(b.index)
    np.testing.assert_allclose(a[["x", "y"]].to_numpy(), b[["x", "y"]].to_numpy(), rtol=0, atol=1e-9)


@pytest.mark.parametrize("clip", ["roundabout_05", "roundabout_03"])
def test_missing_native_pedestrians_come_from_10hz_copy(dut_dir, dut_table, tt_table, clip):
    assert filtered(dut_dir, clip, "ped") is None  # as the README says: not in the shared copy
    a = dut_table[(dut_table["clip"] == clip) & (dut_table["agent_type"] == "pedestrian")]
    b = tt_table[(tt_table["clip"] == clip) & (tt_table["agent_type"] == "pedestrian")]
    a = a.set_index(["agent_id", "frame"]).sort_index()
    b = b.set_index(["agent_id", "frame"]).sort_index()
    assert len(a) > 0 and a.index.equals(b.index)
    np.testing.assert_array_equal(a[["x", "y"]].to_numpy(), b[["x", "y"]].to_numpy())
    assert a.index.get_level_values(0).nunique() == {"roundabout_05": 147, "roundabout_03": 456}[clip]
    # Vehicles still come from the native file, after the pedestrian ids.
    vehs = dut_table[(dut_table["clip"] == clip) & (dut_table["agent_type"] == "vehicle")]
    assert vehs["agent_id"].min() > a.index.get_level_values(0).max()
    assert vehs["agent_id"].nunique() == filtered(dut_dir, clip, "veh")["id"].nunique()


def test_native_vehicles_on_clip_time_base(dut_dir, dut_table):
    """Every clip: vehicles = filtered file on ONE time base (earliest ped or veh frame), y and heading flipped."""
    moving_err, moving_err_unflipped = [], []
    for clip in sorted(dut_table["clip"].unique()):
        veh = filtered(dut_dir, clip, "veh")
        ped = filtered(dut_dir, clip, "ped")
        raw_ped = dut_dir / "data" / "trajectories" / f"{clip}_traj_ped.csv"
        firsts = [veh["frame"].min()]
        if ped is not None:
            firsts.append(ped["frame"].min())
        elif raw_ped.exists():
            firsts.append(pd.read_csv(raw_ped)["frame"].min())
        f0 = min(firsts)
        table = dut_table[(dut_table["clip"] == clip) & (dut_table["agent_type"] == "vehicle")]
        for vid, g in veh.groupby("id"):
            rows = table[table["source_id"] == vid].sort_values("frame")
            k, x = ref_resample(g["frame"], g["x_est"], f0, DUT_FPS)
            _, y = ref_resample(g["frame"], g["y_est"], f0, DUT_FPS)
            _, psi = ref_resample(g["frame"], np.unwrap(g.sort_values("frame")["psi_est"].to_numpy()), f0, DUT_FPS)
            _, vel = ref_resample(g["frame"], g["vel_est"], f0, DUT_FPS)
            np.testing.assert_array_equal(rows["frame"].to_numpy(), k, err_msg=f"{clip} vehicle {vid}")
            np.testing.assert_allclose(rows["x"].to_numpy(), x, rtol=0, atol=1e-9)
            np.testing.assert_allclose(rows["y"].to_numpy(), -y, rtol=0, atol=1e-9)
            np.testing.assert_allclose(wrap(rows["heading"].to_numpy() + psi), 0, atol=1e-9)
            np.testing.assert_allclose(rows["speed"].to_numpy(), vel, rtol=0, atol=1e-9)
            # Physical check: heading follows the 10 Hz displacement direction in the canonical frame.
            d = np.diff(rows[["x", "y"]].to_numpy(), axis=0)
            fast = np.linalg.norm(d, axis=1) / 0.1 > 2.0
            direction = np.arctan2(d[:, 1], d[:, 0])
            h = rows["heading"].to_numpy()[:-1]
            moving_err.append(np.abs(wrap(h - direction))[fast])
            moving_err_unflipped.append(np.abs(wrap(-h - direction))[fast])
    moving_err, moving_err_unflipped = np.concatenate(moving_err), np.concatenate(moving_err_unflipped)
    assert len(moving_err) > 1000
    assert np.degrees(np.median(moving_err)) < 5.0
    assert np.degrees(np.median(moving_err_unflipped)) > 10.0


def test_vehicle_time_shift_fixed_roundabout_02(dut_dir, dut_table, tt_table):
    clip = "roundabout_02"
    veh = filtered(dut_dir, clip, "veh")
    assert (veh["frame"].min(), filtered(dut_dir, clip, "ped")["frame"].min()) == (80, 1)
    nat = dut_table[(dut_table["clip"] == clip) & (dut_table["agent_type"] == "vehicle")].sort_values("frame")
    cpy = tt_table[(tt_table["clip"] == clip) & (tt_table["agent_type"] == "vehicle")].sort_values("frame")
    assert nat["agent_id"].nunique() == 1 and cpy["agent_id"].nunique() == 1
    assert cpy["frame"].min() == 0 and nat["frame"].min() == 33
    # The copy re-based the vehicle on its own first frame (80); the native load uses the clip's (1).
    for rows, f0 in ((cpy, 80), (nat, 1)):
        k, x = ref_resample(veh["frame"], veh["x_est"], f0, DUT_FPS)
        _, y = ref_resample(veh["frame"], veh["y_est"], f0, DUT_FPS)
        np.testing.assert_array_equal(rows["frame"].to_numpy(), k)
        np.testing.assert_allclose(rows[["x", "y"]].to_numpy(), np.c_[x, -y], rtol=0, atol=1e-9)
    # So native = copy shifted by 79 / 23.98 s = 32.94 steps: the best whole-step shift is 33, and it
    # agrees only to a few cm (the 0.056-step remainder times the car speed), not to 1e-6.
    a = cpy.set_index("frame")[["x", "y"]]
    b = nat.set_index("frame")[["x", "y"]]

    def deviation(shift):
        bs = b.set_axis(b.index - shift)
        common = a.index.intersection(bs.index)
        return np.abs(a.loc[common].to_numpy() - bs.loc[common].to_numpy()).max() if len(common) > 20 else np.inf

    devs = {s: deviation(s) for s in range(-40, 41)}
    assert min(devs, key=devs.get) == 33
    assert devs[33] < 0.05 and devs[32] > 0.3 and devs[34] > 0.3

    def min_distance(table):
        g = table[table["clip"] == clip]
        m = g[g["agent_type"] == "pedestrian"].merge(g[g["agent_type"] == "vehicle"], on="frame")
        return np.hypot(m["x_x"] - m["x_y"], m["y_x"] - m["y_y"]).min()

    assert min_distance(dut_table) > 1.5      # README: 1.79 m
    assert min_distance(tt_table) < 0.6       # README: 0.57 m as shipped


# --------------------------------------------------------------------------- 3. VCI loader, synthetic

def vci_rows(kind, aid, frames, x, y, a, b):
    cols = (["id", "frame", "label", "x_est", "y_est", "vx_est", "vy_est"] if kind == "ped"
            else ["id", "frame", "label", "x_est", "y_est", "psi_est", "vel_est"])
    return pd.DataFrame(dict(zip(cols, [aid, frames, kind, x, y, a, b])))


def write_vci(folder: Path, clip: str, peds: list, vehs: list, rng):
    folder.mkdir(parents=True, exist_ok=True)
    for kind, parts in (("ped", peds), ("veh", vehs)):
        df = pd.concat(parts, ignore_index=True)
        df = df.iloc[rng.permutation(len(df))]
        df.to_csv(folder / f"{clip}_traj_{kind}_filtered.csv", index=False, float_format="%.17g")


# Analytic motions in the FILE frame (y down), t in s from the clip's earliest frame.
def line(x0, y0, vx, vy):
    return lambda t: (x0 + vx * t, y0 + vy * t, np.full_like(t, math.atan2(vy, vx)), np.full_like(t, math.hypot(vx, vy)))


def circle(cx, cy, r, theta0, omega):
    """Turning vehicle; heading = direction of motion = theta + sign(omega) pi / 2 (wrapped in the file)."""
    def arc(t):
        th = theta0 + omega * t
        return (cx + r * np.cos(th), cy + r * np.sin(th), th + math.copysign(np.pi / 2, omega),
                np.full_like(t, abs(r * omega)))
    return arc


# Both turning vehicles cross the +-pi wrap at t = 0.699 s: between two native frames with a 10 Hz sample
# strictly inside, at 25 fps (frames 17.475 in [17, 18], sample 17.5) and 29.97 fps (20.95 in [20, 21], 20.98).
T_WRAP = 0.699
VCI_CLIPS = {
    # f0 (the clip's time base) is a vehicle's first frame in cam_a, a pedestrian's in cam_b.
    # clip: (subfolder, f0, pedestrians {id: (first, duration s, motion)}, vehicles {id: (first, duration, motion)})
    "cam_a": ("", 3,
              {7: (5, 6.0, line(1.0, 2.0, 1.2, 0.5)), 9: (12, 4.0, line(10.0, 4.0, -0.8, 0.3)),
               12: (8, 2.0, line(3.0, 9.0, 0.1, -1.1))},
              {7: (3, 5.0, circle(20.0, 10.0, 8.0, np.pi / 2 - 0.6 * T_WRAP, 0.6)), 11: (4, 4.0, line(30.0, 5.0, -3.0, 0.2))}),
    "cam_b": ("nested/deeper", 2,
              {7: (2, 5.0, line(4.0, 1.0, 0.0, 1.4)), 8: (6, 3.0, line(6.0, 6.0, 1.0, 1.0))},
              {7: (9, 4.0, circle(15.0, 15.0, 6.0, -np.pi / 2 + 0.7 * T_WRAP, -0.7)), 8: (4, 3.0, line(0.0, 3.0, 2.5, -0.4))}),
}


@pytest.fixture(params=[25.0, 29.97], ids=["25fps", "29.97fps"])
def vci_case(request, tmp_path):
    fps = request.param
    rng = np.random.default_rng(int(fps * 100))
    for clip, (sub, f0, peds, vehs) in VCI_CLIPS.items():
        ped_parts, veh_parts = [], []
        for aid, (first, dur, motion) in peds.items():
            frames = np.arange(first, first + round(dur * fps) + 1)
            x, y, _, _ = motion((frames - f0) / fps)
            ped_parts.append(vci_rows("ped", aid, frames, x, y, 0.0, 0.0))
        for aid, (first, dur, motion) in vehs.items():
            frames = np.arange(first, first + round(dur * fps) + 1)
            x, y, psi, vel = motion((frames - f0) / fps)
            veh_parts.append(vci_rows("veh", aid, frames, x, y, wrap(psi), vel))
        write_vci(tmp_path / sub if sub else tmp_path, clip, ped_parts, veh_parts, rng)
    return tmp_path, fps


def test_vci_synthetic_exact(vci_case):
    root, fps = vci_case
    table = load(root, "vci", fps=fps)
    assert sorted(table["clip"].unique()) == ["cam_a", "cam_b"]       # the nested clip is found
    ratio = fps / 10
    crossings = 0
    for clip, (_sub, f0, peds, vehs) in VCI_CLIPS.items():
        ct = table[table["clip"] == clip]
        ped_ids = set(ct.loc[ct["agent_type"] == "pedestrian", "agent_id"])
        veh_ids = set(ct.loc[ct["agent_type"] == "vehicle", "agent_id"])
        assert ped_ids == set(peds) and not ped_ids & veh_ids        # pedestrians keep ids; vehicles never collide
        assert set(ct.loc[ct["agent_type"] == "vehicle", "source_id"]) == set(vehs)
        for kind, agents in (("pedestrian", peds), ("vehicle", vehs)):
            for aid, (first, dur, motion) in agents.items():
                rows = ct[(ct["agent_type"] == kind) & (ct["source_id"] == aid)].sort_values("frame")
                last = first + round(dur * fps)
                k = np.arange(math.ceil((first - f0) / ratio - 1e-9), math.floor((last - f0) / ratio + 1e-9) + 1)
                np.testing.assert_array_equal(rows["frame"].to_numpy(), k, err_msg=f"{clip} {kind} {aid}")
                np.testing.assert_allclose(rows["t"].to_numpy(), 0.1 * k, atol=1e-12)
                x, y, psi, vel = motion(0.1 * k)                          # analytic, at t = 0.1 k on the clip base
                if motion.__name__ != "arc":       # straight lines: exact
                    np.testing.assert_allclose(rows["x"].to_numpy(), x, rtol=0, atol=1e-9)
                    np.testing.assert_allclose(rows["y"].to_numpy(), -y, rtol=0, atol=1e-9)
                else:   # arc: exact linear interpolation of the samples, chord error R (w dt)^2 / 8 from the circle
                    frames = np.arange(first, last + 1)
                    fx, fy, _, _ = motion((frames - f0) / fps)
                    np.testing.assert_allclose(rows["x"].to_numpy(), np.interp(0.1 * k, (frames - f0) / fps, fx),
                                               rtol=0, atol=1e-9)
                    np.testing.assert_allclose(rows["y"].to_numpy(), -np.interp(0.1 * k, (frames - f0) / fps, fy),
                                               rtol=0, atol=1e-9)
                    np.testing.assert_allclose(rows["x"].to_numpy(), x, rtol=0, atol=2e-3)
                    np.testing.assert_allclose(rows["y"].to_numpy(), -y, rtol=0, atol=2e-3)
                if kind == "pedestrian":
                    assert rows["heading"].isna().all() and rows["speed"].isna().all()
                    continue
                # Heading is linear in t, so interpolating the unwrapped heading is exact.
                h = rows["heading"].to_numpy()
                assert (h >= -np.pi).all() and (h < np.pi).all()
                np.testing.assert_allclose(wrap(h + psi), 0, atol=1e-9)   # canonical heading = -file heading
                np.testing.assert_allclose(rows["speed"].to_numpy(), vel, rtol=0, atol=1e-9)
                if motion.__name__ == "arc":
                    # The wrap is crossed between native frames, and a naive interpolation is off there by
                    # 2 pi x (distance of the sample to the nearer frame): pi at 25 fps, 0.13 rad at 29.97.
                    frames = np.arange(first, last + 1)
                    file_psi = wrap(motion((frames - f0) / fps)[2])
                    assert np.abs(np.diff(file_psi)).max() > np.pi
                    naive = np.interp(0.1 * k, (frames - f0) / fps, file_psi)
                    crossings += np.abs(wrap(-naive - h)).max() > 0.05
    assert crossings == 2


def test_vci_single_file_and_ids(vci_case):
    root, fps = vci_case
    one = load(root / "nested" / "deeper" / "cam_b_traj_veh_filtered.csv", "vci", fps=fps)
    assert list(one["clip"].unique()) == ["cam_b"]
    both = load(root, "vci", fps=fps)
    pd.testing.assert_frame_equal(one.reset_index(drop=True),
                                  both[both["clip"] == "cam_b"].reset_index(drop=True))


# --------------------------------------------------------------------------- 4. inD loader, synthetic

IND_TRACKS = {
    # trackId: (class, first frame, last frame, x0, y0, vx, vy, heading0 deg, heading rate deg/s)
    0: ("car", 0, 300, 5.0, -3.0, 4.0, 1.0, 350.0, 10 / 1.29),  # heading crosses 360 -> 0 at t = 1.29 s
    1: ("truck_bus", 20, 270, 40.0, 10.0, -2.0, 0.0, 180.0, 0.0),
    2: ("pedestrian", 10, 280, 15.0, 2.0, 1.3, -0.4, 90.0, 0.0),
    3: ("bicycle", 0, 300, 0.0, 1.0, 5.0, 0.1, 1.0, 0.0),
    4: ("pedestrian", 50, 100, 20.0, 20.0, 0.5, 0.5, 0.0, 0.0),  # 2 s: too short for a window
}
IND_FPS = 25.0


def ind_motion(spec, t):
    _, first, last, x0, y0, vx, vy, h0, dh = spec
    return x0 + vx * t, y0 + vy * t, (h0 + dh * t) % 360.0


def write_ind(folder: Path, stem="07", frame_rate=IND_FPS):
    rows, meta = [], []
    for tid, spec in IND_TRACKS.items():
        cls, first, last, *_ = spec
        frames = np.arange(first, last + 1)
        x, y, h = ind_motion(spec, frames / IND_FPS)
        vru = cls in ("pedestrian", "bicycle")
        n = len(frames)
        rows.append(pd.DataFrame({
            "recordingId": 7, "trackId": tid, "frame": frames, "trackLifetime": frames - first,
            "xCenter": x, "yCenter": y, "heading": h, "width": 0.0 if vru else 1.8, "length": 0.0 if vru else 4.5,
            "xVelocity": spec[5], "yVelocity": spec[6], "xAcceleration": 0.0, "yAcceleration": 0.0,
            "lonVelocity": np.full(n, math.hypot(spec[5], spec[6])), "latVelocity": 0.0,
            "lonAcceleration": 0.0, "latAcceleration": 0.0}))
        meta.append({"recordingId": 7, "trackId": tid, "initialFrame": first, "finalFrame": last, "numFrames": n,
                     "width": 0.0 if vru else 1.8, "length": 0.0 if vru else 4.5, "class": cls})
    folder.mkdir(parents=True, exist_ok=True)
    pd.concat(rows).sort_values(["frame", "trackId"]).to_csv(folder / f"{stem}_tracks.csv", index=False,
                                                             float_format="%.17g")
    pd.DataFrame(meta).to_csv(folder / f"{stem}_tracksMeta.csv", index=False)
    pd.DataFrame([{"recordingId": 7, "locationId": 1, "frameRate": frame_rate, "speedLimit": 13.89,
                   "weekday": "monday", "startTime": 9, "duration": 12.0, "numTracks": len(IND_TRACKS),
                   "numVehicles": 2, "numVRUs": 3, "latLocation": 50.78, "lonLocation": 6.06,
                   "xUtmOrigin": 293487.0, "yUtmOrigin": 5629711.0, "orthoPxToMeter": 0.0126}]).to_csv(
        folder / f"{stem}_recordingMeta.csv", index=False)
    return folder / f"{stem}_tracks.csv"


def test_ind_synthetic(tmp_path):
    write_ind(tmp_path)
    table = load(tmp_path, "ind")
    assert list(table["clip"].unique()) == ["ind_07"]
    kinds = table.groupby("agent_id")["agent_type"].first().to_dict()
    assert kinds == {0: "vehicle", 1: "vehicle", 2: "pedestrian", 3: "bicycle", 4: "pedestrian"}
    for tid, spec in IND_TRACKS.items():
        rows = agent_rows(table, "ind_07", tid)
        first, last = spec[1], spec[2]
        k = np.arange(math.ceil(first / 2.5 - 1e-9), math.floor(last / 2.5 + 1e-9) + 1)
        np.testing.assert_array_equal(rows["frame"].to_numpy(), k)
        x, y, h = ind_motion(spec, 0.1 * k)
        np.testing.assert_allclose(rows["x"].to_numpy(), x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(rows["y"].to_numpy(), y, rtol=0, atol=1e-9)   # already y up: no flip
        if kinds[tid] == "vehicle":
            np.testing.assert_allclose(wrap(rows["heading"].to_numpy() - np.deg2rad(h)), 0, atol=1e-9)
            np.testing.assert_allclose(rows["speed"].to_numpy(), math.hypot(spec[5], spec[6]), atol=1e-9)
        else:
            assert rows["heading"].isna().all() and rows["speed"].isna().all()
    # The car's heading wraps between frames 32 and 33 (t = 1.29 s) and the 10 Hz sample at frame 32.5 lies
    # between them: interpolating the file's degrees naively would be off by about pi there.
    car = agent_rows(table, "ind_07", 0)
    frames = np.arange(0, 301)
    file_deg = ind_motion(IND_TRACKS[0], frames / IND_FPS)[2]
    naive = np.deg2rad(np.interp(0.1 * car["frame"].to_numpy(), frames / IND_FPS, file_deg))
    assert np.abs(wrap(naive - car["heading"].to_numpy())).max() > 3.0

    w = make_windows(table)
    assert set(w.index["agent_id"]) == {2}                          # the bicycle is not a pedestrian
    n_starts = (112 - 4 + 1) - LENGTH + 1
    assert len(w) == n_starts == 30
    ex = w.exclusions.set_index("agent_type")
    assert ex.loc["bicycle", "n_agents"] == 1 and "bicycle" in ex.loc["bicycle", "reason"]
    assert ex.loc["pedestrian", "n_agents"] == 1                    # track 4
    starts = w.scenes["start_frame"].to_numpy()
    expected_vehicles = 1 + ((starts >= 8) & (starts + LENGTH - 1 <= 108))   # car always, truck when present
    assert (w.scenes["n_vehicles"].to_numpy() + w.scenes["n_vehicles_stationary"].to_numpy()
            == expected_vehicles).all()
    bike = agent_rows(table, "ind_07", 3).set_index("frame")[["x", "y"]]
    veh, mask = w.vehicle_tracks()
    for i in range(len(w)):
        s = w.index["start_frame"][i]
        bike_xy = torch.tensor(bike.loc[s:s + LENGTH - 1].to_numpy())
        for v in range(veh.shape[1]):
            assert not (mask[i, v] and torch.allclose(veh[i, v], bike_xy))


# --------------------------------------------------------------------------- 5. bad input

TT_HEADER = "frame_id,agent_id,x,y,type_id\n"
PED_HEADER = "id,frame,label,x_est,y_est,vx_est,vy_est\n"
VEH_HEADER = "id,frame,label,x_est,y_est,psi_est,vel_est\n"


def tt_text(rows):
    return TT_HEADER + "".join(f"{f},{a},{x},{y},{t}\n" for f, a, x, y, t in rows)


def good_tt():
    return [(f, a, 1.0 + 0.1 * f + a, 2.0, 0) for a in (2, 3, 4) for f in range(0, 15)]


def ped_text(rows):
    return PED_HEADER + "".join(f"{i},{f},ped,{x},{y},0,0\n" for i, f, x, y in rows)


def veh_text(rows):
    return VEH_HEADER + "".join(f"{i},{f},veh,{x},{y},{p},{v}\n" for i, f, x, y, p, v in rows)


def good_ped():
    return [(i, f, 1.0 + 0.05 * f, 2.0 + i) for i in (7, 8) for f in range(1, 20)]


def good_veh():
    return [(3, f, 10.0 + 0.2 * f, 5.0, 0.0, 5.0) for f in range(2, 18)]


def tt_case(text):
    def make(tmp):
        p = tmp / "clip_x.txt"
        p.write_text(text)
        return p, "tt", None, p
    return make


def vci_case_files(ped=None, veh=None, fps=25.0, bad="ped"):
    def make(tmp):
        folder = tmp / "scene"
        folder.mkdir()
        files = {"ped": folder / "c1_traj_ped_filtered.csv", "veh": folder / "c1_traj_veh_filtered.csv"}
        files["ped"].write_text(ped if ped is not None else ped_text(good_ped()))
        files["veh"].write_text(veh if veh is not None else veh_text(good_veh()))
        return folder, "vci", fps, files[bad]
    return make


def ind_case(edit=None, frame_rate=IND_FPS, bad="tracks"):
    def make(tmp):
        tracks = write_ind(tmp, frame_rate=frame_rate)
        if edit:
            edit(pd.read_csv(tracks)).to_csv(tracks, index=False)
        return tmp, "ind", None, {"tracks": tracks, "rec": tmp / "07_recordingMeta.csv"}[bad]
    return make


def _rows(df, tid, frame):
    return (df["trackId"] == tid) & (df["frame"] == frame)


def _nan(df, tid, frame, col):
    df.loc[_rows(df, tid, frame), col] = np.nan
    return df


def _veh_rows(edit):
    rows = good_veh()
    edit(rows)
    return veh_text(rows)


BAD_CASES = {
    # name: (maker, regex patterns the message must contain besides the file name)
    "tt missing column": (tt_case(tt_text(good_tt()).replace(",y,", ",z,", 1)), [r"missing column", r"'y'"]),
    "tt nan": (tt_case(tt_text([r if (r[0], r[1]) != (12, 3) else (12, 3, "nan", 2.0, 0) for r in good_tt()])),
               [r"agent 3, frame 12\b", r"non-finite x"]),
    "tt duplicate": (tt_case(tt_text(good_tt() + [(5, 2, 9.0, 9.0, 0)])), [r"agent 2, frame 5\b", r"duplicate"]),
    "tt empty 0 bytes": (tt_case(""), [r"empty"]),
    "tt header only": (tt_case(TT_HEADER), [r"no rows"]),
    "tt gap": (tt_case(tt_text([r for r in good_tt() if (r[0], r[1]) != (11, 4)])), [r"agent 4, frame 10\b", r"gap"]),
    "tt unknown type": (tt_case(tt_text(good_tt() + [(0, 9, 1.0, 1.0, 5)])), [r"agent 9, frame 0\b", r"type_id"]),
    "vci ped missing column": (vci_case_files(ped=ped_text(good_ped()).replace("y_est", "yy", 1)),
                               [r"missing column", r"'y_est'"]),
    "vci veh missing column": (vci_case_files(veh=veh_text(good_veh()).replace("psi_est", "yaw", 1), bad="veh"),
                               [r"missing column", r"'psi_est'"]),
    "vci ped nan": (vci_case_files(ped=ped_text([r if r[:2] != (8, 6) else (8, 6, 1.3, "nan") for r in good_ped()])),
                    [r"agent 8, frame 6\b", r"non-finite y_est"]),
    "vci veh nan": (vci_case_files(veh=_veh_rows(lambda r: r.__setitem__(2, (3, 4, 10.8, 5.0, 0.0, "nan"))),
                                   bad="veh"), [r"agent 3, frame 4\b", r"non-finite vel_est"]),
    "vci ped duplicate": (vci_case_files(ped=ped_text(good_ped() + [(7, 3, 0.0, 0.0)])),
                          [r"agent 7, frame 3\b", r"duplicate"]),
    "vci veh duplicate": (vci_case_files(veh=veh_text(good_veh() + [(3, 4, 0.0, 0.0, 0.0, 1.0)]), bad="veh"),
                          [r"agent 3, frame 4\b", r"duplicate"]),
    "vci ped gap": (vci_case_files(ped=ped_text([r for r in good_ped() if r[:2] != (8, 10)])),
                    [r"agent 8, frame 9\b", r"gap"]),
    "vci veh gap": (vci_case_files(veh=_veh_rows(lambda r: r.pop(5)), bad="veh"), [r"agent 3, frame 6\b", r"gap"]),
    "vci ped empty 0 bytes": (vci_case_files(ped=""), [r"empty"]),
    "vci veh empty 0 bytes": (vci_case_files(veh="", bad="veh"), [r"empty"]),
    "vci ped header only": (vci_case_files(ped=PED_HEADER), [r"no rows"]),
    "vci veh header only": (vci_case_files(veh=VEH_HEADER, bad="veh"), [r"no rows"]),
    "vci fps 0": (vci_case_files(fps=0.0), [r"frame rate", r"\b0(\.0)?\b"]),
    "vci fps -1": (vci_case_files(fps=-1.0), [r"frame rate", r"-1"]),
    "vci fps nan": (vci_case_files(fps=float("nan")), [r"frame rate", r"nan"]),
    "ind missing column": (ind_case(lambda df: df.drop(columns=["yCenter"])), [r"missing column", r"'yCenter'"]),
    "ind nan": (ind_case(lambda df: _nan(df, 1, 30, "xCenter")), [r"agent 1, frame 30\b", r"non-finite xCenter"]),
    "ind duplicate": (ind_case(lambda df: pd.concat([df, df[_rows(df, 2, 40)]])), [r"agent 2, frame 40\b", r"duplicate"]),
    "ind gap": (ind_case(lambda df: df[~_rows(df, 1, 50)]), [r"agent 1, frame 49\b", r"gap"]),
    "ind frameRate 0": (ind_case(frame_rate=0, bad="rec"), [r"frameRate"]),
    "ind frameRate nan": (ind_case(frame_rate=float("nan"), bad="rec"), [r"frameRate"]),
}


@pytest.mark.parametrize("name", list(BAD_CASES))
def test_bad_input(tmp_path, name):
    maker, patterns = BAD_CASES[name]
    path, fmt, fps, bad_file = maker(tmp_path)
    with pytest.raises(DataError) as info:
        load(path, fmt, fps=fps)
    msg = str(info.value)
    assert str(bad_file) in msg, msg
    for pattern in patterns:
        assert re.search(pattern, msg), (pattern, msg)


def test_bad_input_formats_and_paths(tmp_path):
    p = tmp_path / "clip.txt"
    p.write_text(tt_text(good_tt()))
    with pytest.raises(DataError, match=r"unknown format 'parquet'") as info:
        load(p, "parquet")
    assert str(p) in str(info.value)
    missing = tmp_path / "nope"
    with pytest.raises(DataError, match="does not exist") as info:
        load(missing, "tt")
    assert str(missing) in str(info.value)
    with pytest.raises(DataError, match="fps") as info:
        load(tmp_path, "vci")                                   # vci needs an explicit frame rate
    assert str(tmp_path) in str(info.value)
    empty_dir = tmp_path / "empty_dir"
    empty_dir.mkdir()
    with pytest.raises(DataError, match="no tt-format files") as info:
        load(empty_dir, "tt")
    assert str(empty_dir) in str(info.value)


@pytest.mark.parametrize("fps", [0.0, -1.0])
def test_bad_fps_dut(dut_dir, fps):
    """A non-positive DUT frame rate is an error, not silently replaced by 23.98."""
    with pytest.raises(DataError, match="frame rate must be positive") as info:
        load(dut_dir, "dut", fps=fps)
    assert re.search(r"file \S+_traj_(ped|veh)_filtered\.csv", str(info.value))


# --------------------------------------------------------------------------- 6. nothing dropped silently

def test_exclusions_10hz_copy(tt_reference, tt_windows):
    ex = tt_windows.exclusions
    assert {"clip", "agent_type", "n_agents", "reason"} <= set(ex.columns)
    assert set(ex["agent_type"]) == {"pedestrian", "vehicle"}
    peds = ex[ex["agent_type"] == "pedestrian"]
    assert peds["n_agents"].sum() == 1793 - 1004 == 789
    ref = tt_reference
    assert peds.set_index("clip")["n_agents"].to_dict() == {c: n for c, n in ref["short"].items() if n}
    assert peds["reason"].str.contains("shorter than 80 frames").all()
    vehs = ex[ex["agent_type"] == "vehicle"].set_index("clip")
    assert vehs["n_agents"].to_dict() == {c: n for c, n in ref["stationary_vehicles"].items() if n}
    assert vehs["n_agents"].sum() == 22
    pairs = tt_windows.scenes.groupby("clip")["n_vehicles_stationary"].sum()
    for clip, row in vehs.iterrows():
        assert pairs[clip] == ref["stationary_pairs"][clip]
        if "n_pairs" in vehs.columns:
            assert row["n_pairs"] == ref["stationary_pairs"][clip]
        assert "slower than 0.5 m/s" in row["reason"]
    assert sum(ref["stationary_pairs"].values()) == int(tt_windows.scenes["n_vehicles_stationary"].sum())


# --------------------------------------------------------------------------- 7. window tensors

def test_window_tensors(tt_table, tt_windows):
    w = tt_windows
    B, W = len(w), len(w.scenes)
    assert w.observed.dtype == w.future.dtype == w.vehicles.dtype == torch.float64
    assert w.observed.shape == (B, N_OBS, 2) and w.future.shape == (B, N_PRED, 2)
    assert w.n_obs == N_OBS and w.n_pred == N_PRED and w.dt == pytest.approx(0.1)
    assert w.scene.dtype == torch.int64 and w.scene.shape == (B,)
    assert int(w.scene.min()) == 0 and int(w.scene.max()) == W - 1
    V = w.vehicles.shape[1]
    assert w.vehicles.shape == (W, V, LENGTH, 2) and w.vehicle_mask.shape == (W, V)
    assert w.vehicle_mask.dtype == torch.bool
    assert torch.isfinite(w.observed).all() and torch.isfinite(w.future).all() and torch.isfinite(w.vehicles).all()
    assert (w.vehicles[~w.vehicle_mask] == 0).all()                  # padded / dropped vehicles are zeros
    m = w.vehicle_mask.int()
    assert (m[:, 1:] <= m[:, :-1]).all()                             # present-and-moving vehicles come first
    # Index and scenes agree.
    sc = w.scenes.iloc[w.scene.numpy()]
    assert (sc["clip"].to_numpy() == w.index["clip"].to_numpy()).all()
    assert (sc["start_frame"].to_numpy() == w.index["start_frame"].to_numpy()).all()
    assert (w.index["scene"].to_numpy() == w.scene.numpy()).all()

    vt, vm = w.vehicle_tracks()
    assert vt.shape == (B, V, LENGTH, 2) and vm.shape == (B, V)

    rng = np.random.default_rng(0)
    picks = rng.choice(B, size=25, replace=False)
    picked = set(zip(w.index["clip"].iloc[picks], w.index["agent_id"].iloc[picks]))
    sub = tt_table[tt_table["clip"].isin(w.index["clip"].iloc[picks])]
    keep = (sub["agent_type"] == "vehicle") | pd.Series(list(zip(sub["clip"], sub["agent_id"])), index=sub.index).isin(picked)
    sub = sub[keep]
    by_agent = {key: g.set_index("frame") for key, g in sub.groupby(["clip", "agent_id"])}
    vehicles_of = {clip: [a for (c, a), g in by_agent.items() if c == clip and g["agent_type"].iloc[0] == "vehicle"]
                   for clip in sub["clip"].unique()}
    for i in picks:
        clip, start, aid = w.index.loc[i, ["clip", "start_frame", "agent_id"]]
        rows = by_agent[(clip, aid)]
        assert rows["agent_type"].iloc[0] == "pedestrian"
        xy = rows.loc[start:start + LENGTH - 1, ["x", "y"]].to_numpy()
        assert xy.shape == (LENGTH, 2)
        np.testing.assert_array_equal(w.observed[i].numpy(), xy[:N_OBS])
        np.testing.assert_array_equal(w.future[i].numpy(), xy[N_OBS:])
        # Vehicles of this window: the present ones moving while observed, as tracks from the table.
        expected = []
        for vid in vehicles_of[clip]:
            v = by_agent[(clip, vid)]
            if v.index.min() <= start and start + LENGTH - 1 <= v.index.max():
                vxy = v.loc[start:start + LENGTH - 1, ["x", "y"]].to_numpy()
                if (np.linalg.norm(np.diff(vxy[:N_OBS], axis=0), axis=1) / 0.1 > 0.5).any():
                    expected.append(vxy)
        got = [vt[i, j].numpy() for j in range(V) if vm[i, j]]
        assert len(got) == len(expected) == w.scenes["n_vehicles"].iloc[int(w.scene[i])]
        for e in expected:
            assert sum(np.array_equal(e, g) for g in got) == 1


def test_select_and_chunks(tt_windows):
    w = tt_windows
    idx = torch.tensor([5, 0, 777, 69_908, 12_345])
    s = w.select(idx)
    assert isinstance(s, Windows) and len(s) == 5
    assert torch.equal(s.observed, w.observed[idx]) and torch.equal(s.future, w.future[idx])
    assert torch.equal(s.scene, w.scene[idx])
    pd.testing.assert_frame_equal(s.index, w.index.iloc[idx.numpy()].reset_index(drop=True))
    vt, vm = w.vehicle_tracks()
    svt, svm = s.vehicle_tracks()
    assert torch.equal(svt, vt[idx]) and torch.equal(svm, vm[idx])
    assert s.scenes is w.scenes and s.vehicles is w.vehicles       # scene arrays shared, not copied

    mask = torch.zeros(len(w), dtype=torch.bool)
    mask[[3, 10, 2000, 50_000]] = True
    sm = w.select(mask)
    assert torch.equal(sm.observed, w.observed[mask])
    assert sm.index["agent_id"].tolist() == w.index["agent_id"][[3, 10, 2000, 50_000]].tolist()
    sn = w.select(np.array([9, 1]))
    assert torch.equal(sn.future, w.future[[9, 1]])

    chunks = list(w.chunks(10_000))
    assert [len(c) for c in chunks] == [10_000] * 6 + [9_909]
    assert torch.equal(torch.cat([c.observed for c in chunks]), w.observed)
    assert torch.equal(torch.cat([c.future for c in chunks]), w.future)
    assert torch.equal(torch.cat([c.scene for c in chunks]), w.scene)
    pd.testing.assert_frame_equal(pd.concat([c.index for c in chunks], ignore_index=True), w.index)


# --------------------------------------------------------------------------- 8. the table format (your own data)

TABLE_COLUMNS = ["clip", "frame", "agent_id", "agent_type", "x", "y"]


def test_table_format_round_trip(tt_dut, tmp_path):
    """A canonical table saved as CSV or Parquet (one file, or a folder of them) reads back unchanged at 10 Hz."""
    a, b = (load(tt_dut / f"{c}.txt", "tt") for c in ("intersection_05", "roundabout_02"))
    a.to_csv(tmp_path / "a.csv", index=False)
    pd.testing.assert_frame_equal(load(tmp_path / "a.csv", "table", fps=10), a)
    b.to_parquet(tmp_path / "b.parquet")
    pd.testing.assert_frame_equal(load(tmp_path / "b.parquet", "table", fps=10), b)
    both = pd.concat([a, b], ignore_index=True).sort_values(["clip", "frame", "agent_id"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(load(tmp_path, "table", fps=10), both)


def test_table_format_resamples_on_frame_zero(tmp_path):
    """At 25 Hz the one resampler interpolates every track at t = 0.1 k, t = frame / fps (time 0 at frame 0)."""
    rows = [("s", f, 7, "Pedestrian", 0.3 * f + 0.01 * f * f, -0.2 * f) for f in range(13, 90)] + \
           [("s", f, 8, "vehicle", 2.0 * f, 5.0) for f in range(0, 61)]
    pd.DataFrame(rows, columns=TABLE_COLUMNS).to_csv(tmp_path / "s.csv", index=False)
    table = load(tmp_path / "s.csv", "table", fps=25)
    ped = agent_rows(table, "s", 7)
    k, x = ref_resample(range(13, 90), [0.3 * f + 0.01 * f * f for f in range(13, 90)], 0, 25)
    assert ped["frame"].tolist() == k.tolist() and np.allclose(ped["x"], x, atol=1e-12)
    assert set(table["agent_type"]) == {"pedestrian", "vehicle"}               # type names in any case
    assert table["heading"].isna().all() and table["speed"].isna().all()       # optional columns left out


def test_table_format_defaults_and_bicycles(tmp_path):
    """No clip column: the file name is the clip. Bicycles stay in the table and the windows report them."""
    rows = [(f, 1, "pedestrian", 0.1 * f, 0.0) for f in range(90)] + [(f, 2, "bicycle", 0.5 * f, 1.0) for f in range(90)]
    pd.DataFrame(rows, columns=TABLE_COLUMNS[1:]).to_csv(tmp_path / "my_scene.csv", index=False)
    table = load(tmp_path / "my_scene.csv", "table", fps=10)
    assert set(table["clip"]) == {"my_scene"} and (table["agent_type"] == "bicycle").sum() == 90
    from osp_pyro.data import make_live_windows
    for w in (make_windows(table), make_live_windows(table)):
        bikes = w.exclusions[w.exclusions["agent_type"] == "bicycle"]
        assert bikes["n_agents"].tolist() == [1] and bikes["reason"].str.contains("neither pedestrians").all()


def _table_case(text: str | None = None, frame: pd.DataFrame | None = None, name: str = "t.csv", fps=10.0):
    """A maker for BAD_TABLE: writes one table file (text, or a DataFrame as CSV / Parquet)."""
    def make(tmp_path):
        p = tmp_path / name
        if text is not None:
            p.write_text(text)
        elif name.endswith(".parquet"):
            frame.to_parquet(p, index=False)
        else:
            frame.to_csv(p, index=False)
        return p, fps
    return make


GOOD_TABLE = "clip,frame,agent_id,agent_type,x,y\n" + "".join(f"c,{f},1,pedestrian,{0.1 * f},0\n" for f in range(5))
BAD_TABLE = {
    "missing column": (_table_case(GOOD_TABLE.replace(",x,", ",xx,", 1)), [r"missing column", r"'x'"]),
    "unknown type": (_table_case(GOOD_TABLE.replace("3,1,pedestrian", "3,1,cyclist")),
                     [r"line 5, column 'agent_type'", r"'cyclist' is not one of pedestrian, vehicle, bicycle"]),
    "text in x": (_table_case(GOOD_TABLE.replace(",0.2,", ",abc,")), [r"line 4, column 'x'", r"'abc' is not a number"]),
    "fractional frame": (_table_case(GOOD_TABLE.replace("c,2,", "c,2.5,")), [r"line 4, column 'frame'", r"whole number"]),
    "negative frame": (_table_case(GOOD_TABLE.replace("c,0,", "c,-1,")), [r"line 2, column 'frame'", r"negative"]),
    "nan y": (_table_case(GOOD_TABLE.replace("c,4,1,pedestrian,0.4,0", "c,4,1,pedestrian,0.4,")),
              [r"agent 1, frame 4\b", r"non-finite y"]),
    "gap": (_table_case(GOOD_TABLE.replace("c,2,1,pedestrian,0.2,0\n", "")), [r"clip c, agent 1, frame 1\b", r"gap"]),
    "two types": (_table_case(GOOD_TABLE.replace("4,1,pedestrian", "4,1,vehicle")),
                  [r"clip c, agent 1\b", r"several agent types \['pedestrian', 'vehicle'\]"]),
    "parquet text in x": (_table_case(frame=pd.DataFrame({"frame": [0, 1], "agent_id": [1, 1], "agent_type": "vehicle",
                                                          "x": ["1.0", "zz"], "y": [0.0, 0.0]}), name="t.parquet"),
                          [r"row 2, column 'x'", r"'zz' is not a number"]),
    "not parquet": (_table_case("clip,frame\n", name="t.parquet"), [r"not a readable Parquet file"]),
    "fps 0": (_table_case(GOOD_TABLE, fps=0.0), [r"frame rate must be positive"]),
    "fps missing": (_table_case(GOOD_TABLE, fps=None), [r"the table format needs --fps"]),
}


@pytest.mark.parametrize("name", list(BAD_TABLE))
def test_bad_table_input(tmp_path, name):
    maker, patterns = BAD_TABLE[name]
    path, fps = maker(tmp_path)
    with pytest.raises(DataError) as info:
        load(path, "table", fps=fps)
    msg = str(info.value)
    assert str(path) in msg, msg
    for pattern in patterns:
        assert re.search(pattern, msg), (pattern, msg)


def test_bad_table_folder(tmp_path):
    with pytest.raises(DataError, match=r"no table files \(\*\.csv, \*\.parquet\) found"):
        load(tmp_path, "table", fps=10)
    (tmp_path / "a.csv").write_text(GOOD_TABLE)
    (tmp_path / "b.csv").write_text(GOOD_TABLE)
    with pytest.raises(DataError, match=r"b\.csv: clip 'c' is also in \S+a\.csv; a clip lives in one file"):
        load(tmp_path, "table", fps=10)


# --------------------------------------------------------------------------- 9. the place of each window (site)

def test_site_defaults_to_the_dut_scene_type_else_the_clip(tt_dut):
    """Without a site column: the DUT scene type from the clip name, else the clip name itself."""
    from osp_pyro.data.table import default_site
    assert default_site("roundabout_03") == "roundabout" and default_site("intersection_12") == "intersection"
    assert default_site("back_interaction_01") == "back_interaction_01" and default_site("my_scene") == "my_scene"
    w = make_windows(load(tt_dut / "intersection_05.txt", "tt"))
    assert set(w.sites) == {"intersection"} and len(w.sites) == len(w)


def test_site_column_reaches_the_windows(tmp_path):
    """A table's site column is kept (one value per clip) and every window of the clip carries it."""
    rows = [("a", f, 1, "pedestrian", 0.1 * f, 0.0, "plaza") for f in range(90)] + \
           [("b", f, 1, "pedestrian", 0.1 * f, 1.0, "crossing") for f in range(90)]
    pd.DataFrame(rows, columns=TABLE_COLUMNS + ["site"]).to_csv(tmp_path / "s.csv", index=False)
    table = load(tmp_path / "s.csv", "table", fps=10)
    assert table.groupby("clip")["site"].first().to_dict() == {"a": "plaza", "b": "crossing"}
    w = make_windows(table)
    assert dict(zip(w.index["clip"], w.sites)) == {"a": "plaza", "b": "crossing"}
    assert (w.select(torch.tensor([0])).sites == w.sites[:1]).all()


@pytest.mark.parametrize("bad", ["", None, float("nan")])
def test_site_column_with_empty_or_nan_values_is_an_error(tmp_path, bad):
    rows = [("a", f, 1, "pedestrian", 0.1 * f, 0.0, "plaza" if f != 40 else bad) for f in range(90)]
    pd.DataFrame(rows, columns=TABLE_COLUMNS + ["site"]).to_csv(tmp_path / "s.csv", index=False)
    with pytest.raises(DataError, match=r"s\.csv, line 42, column 'site': empty or NaN"):
        load(tmp_path / "s.csv", "table", fps=10)


def test_cli_site_column_with_nan_exits_2(tmp_path, capsys):
    from inference.cli.main import main
    rows = [("a", f, 1, "pedestrian", 0.1 * f, 0.0, "plaza" if f else None) for f in range(90)]
    pd.DataFrame(rows, columns=TABLE_COLUMNS + ["site"]).to_csv(tmp_path / "s.csv", index=False)
    assert main(["data", "--data", str(tmp_path / "s.csv"), "--format", "table", "--fps", "10"]) == 2
    assert "column 'site': empty or NaN" in capsys.readouterr().err


def test_site_column_with_two_sites_in_one_clip_is_an_error(tmp_path):
    rows = [("a", f, 1, "pedestrian", 0.1 * f, 0.0, "plaza" if f < 45 else "street") for f in range(90)]
    pd.DataFrame(rows, columns=TABLE_COLUMNS + ["site"]).to_csv(tmp_path / "s.csv", index=False)
    with pytest.raises(DataError, match="several values"):
        load(tmp_path / "s.csv", "table", fps=10)
