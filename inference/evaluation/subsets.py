"""Standard subsets of pedestrian-windows, shared by every table.

"interacting": at some predicted step a vehicle moving faster than
``params.min_vehicle_speed`` (0.5 m/s) has the pedestrian in its candidate set R_t (the model's own rule, ``osp_pyro.geometry.candidates``)
evaluated on the *true* future positions and their one-step velocities, with
the vehicles' true future. It describes the windows, not a method, so every
method is scored on the same windows. On the 10 Hz DUT copy it flags 33.7 % of
the pedestrian-windows (the method notes' rough flag: 33.5 %).

"single-vehicle": the scene (window of frames) holds exactly one moving vehicle (``Windows.vehicle_mask``:
present in all 80 frames and moving while observed), the paper's "autonomous vehicle planning scenario" of
Table II, where that vehicle plays the AV and ``osp-av`` is given its true future.

"intersection", "roundabout": the windows at that site (``Windows.sites``: the ``site`` column, by default the DUT
scene type of the clip name), so that each DUT scene type is scored on its own.
"""
from __future__ import annotations

import numpy as np
import torch

from osp_pyro.data import Windows
from osp_pyro.geometry import meets_vehicles
from osp_pyro.params import OSPParams

SUBSETS = ("all", "interacting", "non-interacting", "single-vehicle", "intersection", "roundabout")
SITE_SUBSETS = ("intersection", "roundabout")


def interacting(windows: Windows, params: OSPParams | None = None) -> torch.Tensor:
    """[B] bool: some moving vehicle has the pedestrian among its candidates at some predicted step."""
    params = params or OSPParams()
    path = torch.cat([windows.observed[:, -1:], windows.future], 1)           # [B, 1 + n_pred, 2]
    out = torch.zeros(len(windows), dtype=torch.bool)
    for chunk_start in range(0, len(windows), 8192):
        sl = slice(chunk_start, chunk_start + 8192)
        s = windows.scene[sl]
        out[sl] = meets_vehicles(path[sl], windows.vehicles[s], windows.vehicle_mask[s], windows.n_obs - 1,
                                 windows.dt, params.l, params.u_max, params.min_vehicle_speed)
    return out


def subset_mask(windows: Windows, name: str, params: OSPParams | None = None) -> torch.Tensor:
    if name == "all":
        return torch.ones(len(windows), dtype=torch.bool)
    if name == "interacting":
        return interacting(windows, params)
    if name == "non-interacting":
        return ~interacting(windows, params)
    if name == "single-vehicle":
        return windows.vehicle_mask.sum(-1)[windows.scene] == 1
    if name in SITE_SUBSETS:
        return torch.from_numpy(np.asarray(windows.sites == name).copy())
    raise ValueError(f"unknown subset {name!r}; expected one of {SUBSETS}")
