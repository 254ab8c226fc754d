"""Simulated parameter recovery: block descent against the Pyro SVI routes, errors against the amount of data.

``recovery(sizes, seeds)`` draws, for every size n (pedestrians) and seed, one scene from known parameters
(``osp_pyro.simulate.simulate_scene``: clips of 20 pedestrians, 2-3 vehicles, the model's own forward run),
fits it by every route of ``inference.fit.routes`` (the same scene for all routes, the truth's fixed settings --
sigma_x, dt, l, u_max, grids, priors -- known to every fit, u / beta / sigma_v not) and scores each fit against
the truth:

* ``sigma_v``: the fitted value and its relative error (both routes take the Kalman ML of ``fit.smooth``);
* ``u_rms``: rms error of the 7 f_u nodes (|x_perp| = 0..6 m); ``u_rms_inner`` over 0..4 m (the nodes most
  steps inform), ``u_max_err`` the largest node error;
* ``p_continue_rms``: rms error of P(continue | candidate) = sigmoid(beta . z) over every (step, candidate
  vehicle) of the scene at the *true* states (x_t, v_t, the vehicles at t): the decisions the simulator actually
  made, the same evaluation set for every route. This is what beta is for; beta itself is not compared node by
  node, since grid nodes outside the data's (tau, d) range are set by the prior alone;
* ``pedestrians_used`` of ``pedestrians_total`` and the fit's wall-clock ``seconds``.

``osp-pyro recovery --sizes 40,160,640 --seeds 0,1 --json`` prints the table (means over seeds) and one JSON
line with every row. ``sigma_x`` (default 0.01 m, the tracks' own jitter on DUT; 0.05 m = the paper's value)
is the simulation's position noise and the value every fit is told.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pandas as pd
import torch

from inference.fit.routes import FIT_METHODS, fit_route
from inference.fit.tracks import make_tracks
from osp_pyro.interaction import interaction
from osp_pyro.params import OSPParams
from osp_pyro.simulate import SIMULATION_PARAMS, SimulatedScene, simulate_scene

DTYPE = torch.float64
METRICS = ("sigma_v", "sigma_v_rel_err", "u_rms", "u_rms_inner", "u_max_err", "p_continue_rms")


def truth_params(sigma_x: float = 0.01) -> OSPParams:
    """The simulator's ground truth at position noise ``sigma_x``."""
    return SIMULATION_PARAMS.replace(sigma_x=float(sigma_x))


def scene_of_size(n: int, truth: OSPParams, seed: int) -> SimulatedScene:
    """About ``n`` pedestrians: ceil(n / 20) clips of min(n, 20) pedestrians (the tests' scenes)."""
    per_clip = min(int(n), 20)
    return simulate_scene(n_clips=max(1, math.ceil(n / per_clip)), pedestrians_per_clip=per_clip, params=truth,
                          seed=seed)


def true_candidates(scene: SimulatedScene) -> dict:
    """Every (step, candidate vehicle) pair at the scene's true states: positions x_t, velocities v_t [N, 2],
    vehicles [N, 1, 2] (position and ``geometry.vehicle_velocities`` velocity at t, as ``fit.make_tracks``), and
    the pedestrian row / frame index ``ped``, ``t`` [N] of ``fit.make_tracks``' layout."""
    lat = scene.latent
    truth_table = scene.table.copy()
    ped = (truth_table["agent_type"] == "pedestrian").to_numpy()
    # latent rows are the pedestrian rows of the table, in the same order (simulate.py)
    truth_table.loc[ped, "x"] = lat["x_true"].to_numpy()
    truth_table.loc[ped, "y"] = lat["y_true"].to_numpy()
    tracks = make_tracks(truth_table, scene.params.dt)
    row = {k: i for i, k in enumerate(zip(tracks.index["clip"], tracks.index["agent_id"], strict=True))}
    p = torch.tensor([row[k] for k in zip(lat["clip"], lat["agent_id"], strict=True)], dtype=torch.long)
    first = torch.tensor(tracks.index["first_frame"].to_numpy(np.int64))
    t = torch.tensor(lat["frame"].to_numpy(np.int64)) - first[p]
    v = torch.zeros(*tracks.pos.shape, dtype=DTYPE)
    v[p, t] = torch.tensor(lat[["v_x", "v_y"]].to_numpy(np.float64))
    length = torch.tensor(tracks.index["length"].to_numpy(np.int64))
    # a transition leaves frame t only if the track goes on to t + 1
    keep = tracks.pair_t < length[tracks.pair_ped] - 1
    pp, tt = tracks.pair_ped[keep], tracks.pair_t[keep]
    x, vv = tracks.pos[pp, tt], v[pp, tt]
    y, yv = tracks.veh_pos[keep][:, None], tracks.veh_vel[keep][:, None]
    inter = interaction(x, vv, y, yv, torch.ones(len(x), 1, dtype=torch.bool), scene.params)
    c = inter.candidate[:, 0]
    return {"x": x[c], "v": vv[c], "y": y[c], "y_v": yv[c], "ped": pp[c], "t": tt[c]}


def p_continue(params: OSPParams, cand: dict, settings: OSPParams) -> torch.Tensor:
    """P(continue | candidate) at the given pairs under ``params``' (u, beta) and ``settings``' geometry."""
    u, beta = params.tensors(DTYPE)
    inter = interaction(cand["x"], cand["v"], cand["y"], cand["y_v"], torch.ones(len(cand["x"]), 1, dtype=torch.bool),
                        settings, u=u, beta=beta)
    return inter.log_continue[:, 0].exp()


def errors(fitted: OSPParams, truth: OSPParams, cand: dict) -> dict:
    u, ut = (torch.tensor(p.u, dtype=DTYPE) for p in (fitted, truth))
    du = u - ut
    dp = p_continue(fitted, cand, truth) - p_continue(truth, cand, truth)
    return {"sigma_v": fitted.sigma_v, "sigma_v_rel_err": abs(fitted.sigma_v - truth.sigma_v) / truth.sigma_v,
            "u_rms": float(du.pow(2).mean().sqrt()), "u_rms_inner": float(du[:5].pow(2).mean().sqrt()),
            "u_max_err": float(du.abs().max()), "p_continue_rms": float(dp.pow(2).mean().sqrt())}


def recovery(sizes=(40, 160, 640), seeds=(0,), routes=FIT_METHODS, *, sigma_x: float = 0.01,
             use_all: bool = False, fit_options: dict | None = None, progress: bool = False) -> pd.DataFrame:
    """One row per (size, seed, route): counts, seconds and the errors of the module docstring.

    ``fit_options``: per route name, keyword arguments for its function (e.g. ``{"svi-map": {"epochs": 5}}``).
    ``use_all`` applies to the SVI routes.
    """
    truth = truth_params(sigma_x)
    # the fits know the fixed settings, not the answer: u, beta at the neutral start, sigma_v estimated
    settings = truth.replace(u=(1.0,) * truth.n_u, beta=(0.0,) * len(truth.beta))
    fit_options = fit_options or {}
    rows = []
    for n in sizes:
        for seed in seeds:
            t0 = time.perf_counter()
            scene = scene_of_size(n, truth, seed)
            cand = true_candidates(scene)
            sim_seconds = time.perf_counter() - t0
            for route in routes:
                res = fit_route(scene.table, route, settings, seed=seed, progress=progress,
                                use_all=use_all and route != "block-descent", **fit_options.get(route, {}))
                rows.append({"size": int(n), "seed": int(seed), "route": route + ("+all" if res.use_all else ""),
                             "sigma_x": truth.sigma_x, "pedestrians_used": res.pedestrians_used,
                             "pedestrians_total": res.pedestrians_total, "candidate_pairs": len(cand["x"]),
                             "seconds": round(res.seconds, 3), "simulate_seconds": round(sim_seconds, 3),
                             **errors(res.params, truth, cand)})
    return pd.DataFrame(rows)


def summary(df: pd.DataFrame) -> pd.DataFrame:
    """Means over seeds per (size, route)."""
    cols = ["pedestrians_used", "pedestrians_total", "seconds", *METRICS]
    return df.groupby(["size", "route"], sort=False)[cols].mean().reset_index()
