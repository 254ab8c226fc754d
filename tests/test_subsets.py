"""The interacting / non-interacting subsets on hand-built scenes."""
import pandas as pd
import torch

from inference.subsets import interacting, subset_mask
from osp_pyro.data import Windows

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


def test_masked_vehicle_never_interacts():
    w = windows_of([((10.0, 3.0), (0.0, -1.0), (-20.0, 0.0), (5.0, 0.0))])
    masked = Windows(**{**w.__dict__, "vehicle_mask": torch.zeros(1, 1, dtype=torch.bool)})
    assert interacting(w).item() and not interacting(masked).item()
