"""The interacting / non-interacting subsets on hand-built scenes, and how their CSV rows add up on DUT."""
import pandas as pd
import pytest
import torch

from inference.evaluation.subsets import SUBSETS, interacting, subset_mask
from osp_pyro.data import Windows

pytestmark = pytest.mark.usefixtures("one_thread")

DT = 0.1


def scene(ped_start, ped_vel, veh_start, veh_vel, n_obs=30, n_pred=50):
    """One pedestrian-window and one vehicle, both at constant velocity."""
    t = torch.arange(n_obs + n_pred, dtype=torch.float64)[:, None] * DT
    ped = torch.tensor(ped_start, dtype=torch.float64) + t * torch.tensor(ped_vel, dtype=torch.float64)
    veh = torch.tensor(veh_start, dtype=torch.float64) + t * torch.tensor(veh_vel, dtype=torch.float64)
    return ped, veh


def windows_of(cases):
    peds, vehs = zip(*(scene(*c) for c in cases))
    B = len(cases)
    return Windows(observed=torch.stack(peds)[:, :30], future=torch.stack(peds)[:, 30:],
                   scene=torch.arange(B), vehicles=torch.stack(vehs)[:, None],
                   vehicle_mask=torch.ones(B, 1, dtype=torch.bool),
                   index=pd.DataFrame({"clip": "hand", "start_frame": range(B), "agent_id": 0, "scene": range(B)}),
                   scenes=pd.DataFrame({"clip": "hand", "start_frame": range(B)}))


def test_interacting_on_hand_built_scenes():
    cases = [
        # walks toward the path of a car coming at it: interacting
        ((10.0, 3.0), (0.0, -1.0), (-20.0, 0.0), (5.0, 0.0)),
        # same walk, car driving away from the pedestrian (pedestrian behind it): not interacting
        ((-10.0, 3.0), (0.0, -1.0), (-5.0, 0.0), (5.0, 0.0)),
        # walks away from the car's path: not interacting
        ((10.0, 3.0), (0.0, 1.0), (-20.0, 0.0), (5.0, 0.0)),
        # walks toward the path but 10 m off laterally through the whole future: not interacting (u_max = 6 m)
        ((10.0, 20.0), (0.0, -1.0), (-20.0, 0.0), (5.0, 0.0)),
        # the car is too slow (0.3 m/s) to be a candidate: not interacting
        ((10.0, 3.0), (0.0, -1.0), (-20.0, 0.0), (0.3, 0.0)),
    ]
    w = windows_of(cases)
    assert interacting(w).tolist() == [True, False, False, False, False]
    assert subset_mask(w, "non-interacting").tolist() == [False, True, True, True, True]
    assert subset_mask(w, "all").all()


def test_interacting_only_counts_predicted_steps_of_a_moving_vehicle():
    cases = [
        # a car overtakes the slowly approaching pedestrian: a candidate (x_par >= -l) until t = 1.7 s, i.e. only
        # in the observed frames: not interacting
        ((10.0, 5.0), (0.0, -0.3), (-5.0, 0.0), (10.0, 0.0)),
        # the same scene with a slower car, still behind the pedestrian's x_par >= -l line until t = 4.25 s,
        # i.e. into the predicted steps: interacting
        ((10.0, 5.0), (0.0, -0.3), (-5.0, 0.0), (4.0, 0.0)),
        # the pedestrian enters the u_max = 6 m band only at frame 75 (the last 4 predicted steps): interacting
        ((10.0, 13.5), (0.0, -1.0), (-20.0, 0.0), (2.0, 0.0)),
        # the same walk starting 0.6 m further off ends 0.2 m outside the band: not interacting
        ((10.0, 14.1), (0.0, -1.0), (-20.0, 0.0), (2.0, 0.0)),
        # a parked car (speed 0, no heading) right in the pedestrian's path: not interacting
        ((10.0, 3.0), (0.0, -1.0), (10.0, 0.0), (0.0, 0.0)),
        # just above min_vehicle_speed (0.6 m/s against 0.5): interacting, where 0.3 m/s is not (above)
        ((10.0, 3.0), (0.0, -1.0), (-20.0, 0.0), (0.6, 0.0)),
    ]
    assert interacting(windows_of(cases)).tolist() == [False, True, True, False, False, True]


def test_subsets_partition_the_windows():
    w = windows_of([((10.0, 3.0), (0.0, -1.0), (-20.0, 0.0), (5.0, 0.0)),
                    ((10.0, 3.0), (0.0, 1.0), (-20.0, 0.0), (5.0, 0.0)),
                    ((10.0, 13.5), (0.0, -1.0), (-20.0, 0.0), (2.0, 0.0))])
    inter, non, every = (subset_mask(w, s) for s in ("interacting", "non-interacting", "all"))
    assert inter.any() and non.any()
    assert torch.equal(inter | non, every) and not (inter & non).any()


def test_subset_rows_add_up_on_dut(tt_dut):
    """The CSV's subset rows: n and E[d] of "all" are the n-weighted sum of the two halves (and the scene types' n add up)."""
    from inference.evaluation.evaluate import evaluate
    from osp_pyro.data import load, make_windows
    windows = make_windows(load(tt_dut, "tt"))
    windows = windows.select(torch.arange(0, len(windows), 10))
    df = evaluate(windows, ["cv"], subsets=SUBSETS, progress=False).set_index(["subset", "horizon_s"])
    a, i, o, one, inter, rb = (df.xs(s) for s in SUBSETS)
    assert 0 < one["n"].iloc[0] < a["n"].iloc[0]
    assert (a["n"] == inter["n"] + rb["n"]).all() and (inter["n"] > 0).all()
    assert (i["n"] > 0).all() and (o["n"] > 0).all()
    assert (a["n"] == i["n"] + o["n"]).all() and (a["n"] == len(windows)).all()
    assert torch.allclose(torch.tensor((a["ed"] * a["n"]).to_numpy()),
                          torch.tensor((i["ed"] * i["n"] + o["ed"] * o["n"]).to_numpy()), rtol=1e-9)


def test_masked_vehicle_never_interacts():
    w = windows_of([((10.0, 3.0), (0.0, -1.0), (-20.0, 0.0), (5.0, 0.0))])
    masked = Windows(**{**w.__dict__, "vehicle_mask": torch.zeros(1, 1, dtype=torch.bool)})
    assert interacting(w).item() and not interacting(masked).item()


def test_single_vehicle_counts_the_moving_vehicles_of_the_scene():
    """Table II's subset: exactly one moving vehicle in the pedestrian-window's scene (padded or stationary
    vehicles, masked out, do not count)."""
    ped, veh = scene((10.0, 3.0), (0.0, -1.0), (-20.0, 0.0), (5.0, 0.0))
    mask = torch.tensor([[False, False], [True, False], [False, True], [True, True]])
    w = Windows(observed=ped[:30].expand(6, 30, 2), future=ped[30:].expand(6, 50, 2),
                scene=torch.tensor([0, 1, 2, 3, 1, 3]), vehicles=torch.stack([veh, veh])[None].expand(4, 2, 80, 2),
                vehicle_mask=mask,
                index=pd.DataFrame({"clip": "hand", "start_frame": [0, 1, 2, 3, 1, 3], "agent_id": range(6),
                                    "scene": [0, 1, 2, 3, 1, 3]}),
                scenes=pd.DataFrame({"clip": "hand", "start_frame": range(4)}))
    assert subset_mask(w, "single-vehicle").tolist() == [False, True, True, False, True, False]


def test_site_subsets_select_each_scene_type(tt_dut):
    """intersection / roundabout: the windows of each DUT scene type, from the site of each window."""
    from osp_pyro.data import load, make_windows
    w = make_windows(pd.concat([load(tt_dut / f"{c}.txt", "tt") for c in ("intersection_05", "roundabout_02")]))
    inter, rb = subset_mask(w, "intersection"), subset_mask(w, "roundabout")
    assert "intersection" in SUBSETS and "roundabout" in SUBSETS
    assert (inter == torch.from_numpy((w.index["clip"] == "intersection_05").to_numpy(copy=True))).all()
    assert (inter ^ rb).all() and inter.any() and rb.any()
