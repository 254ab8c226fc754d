"""Headroom: how much of a point forecast's error the window's own inputs could still remove.

A diagnostic for a method that misses a target (on the interacting windows, say): before refining the model, ask
whether its errors are predictable at all. For the weighted-mean forecast ``m_h`` of every pedestrian-window at
the horizons and the truth ``x_h``, in the forecast's own frame (axis 1 along the forecast's displacement from
the last observed position at the last horizon, axis 2 across it), the readings are the mean distance
``|prediction - x_h|`` (the E[d] of a point forecast) of

* ``forecast``: ``m_h`` itself;
* ``learned-linear`` / ``learned-mlp``: ``m_h + r(features)``, the correction ``r`` learned on the windows of
  the other folds (whole clips, ``inference.evaluation.crossval.folds``: no clip is both trained and scored) by minimising
  that same mean distance over the horizons, stopped early on one of those folds (``learned_correction``); a
  linear map and a one-hidden-layer MLP (``MLP_HIDDEN`` units);
* ``oracle-speed``: ``m_h`` moved along axis 1 to the truth's along-track coordinate. The error left is the
  cross-track error: no refinement that only changes the speed along the forecast (yielding, stopping,
  persistent yielding) can do better;
* ``oracle-heading``: ``m_h`` rotated about the last observed position onto the truth's bearing, its length
  kept. The error left is ``| |x_h - x_0| - |m_h - x_0| |``: the bound of a refinement that only turns.
* ``rule-wait``: the forecast delayed by the simplest persistent yield (``waiting``): where its path enters a
  moving vehicle's lane band before that vehicle (extrapolated at constant velocity) has passed, the pedestrian
  waits at the band's edge until it has, then goes on along the forecast. The band's half-width and how soon the
  vehicle must arrive are chosen per fold on the other folds' windows (``WAIT_GRID``). If stopping for vehicles
  were what the forecast misses, this reading would beat it.

The features (``features``), all in the forecast's frame and standardised on the training folds: the observed
track (every third frame, relative to the last position), the last and the mean one-step velocity of the last
second, the forecast at the horizons, and the position, velocity and presence of the two nearest moving
vehicles at the last observed frame. A learned correction that does not beat ``forecast`` on held-out clips
says that these inputs, read by these learners, predict none of the forecast's remaining error. It is not a
predictor of this package: it only measures.
"""
from __future__ import annotations

import copy
import math

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from inference.types import HORIZON_STEPS
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.geometry import vehicle_frame, vehicle_velocities
from osp_pyro.params import OSPParams

MLP_HIDDEN = 64
STEPS = 3000             # Adam steps per fold at most, learning rate decayed linearly to 0
BATCH = 512
CHECK = 100              # steps between checks of the held-out loss
N_VEHICLES = 2           # nearest moving vehicles in the features
WAIT_GRID = [(w, T) for w in (1.0, 2.0, 3.0) for T in (1.0, 2.0, 3.0, 5.0)]   # (half-width m, arrival within s)


def forecast_frame(x0: Tensor, forecast: Tensor) -> Tensor:
    """[B, 2, 2]: rows = the unit vectors along and across the forecast's last displacement ``forecast[:, -1] - x0``.

    A forecast that does not move (< 1 mm) gets the x axis.
    """
    disp = forecast[:, -1] - x0
    length = disp.norm(dim=-1, keepdim=True)
    along = torch.where(length > 1e-3, disp / length.clamp_min(1e-3), torch.tensor([1.0, 0.0], dtype=disp.dtype))
    across = torch.stack([-along[:, 1], along[:, 0]], -1)
    return torch.stack([along, across], 1)


def to_frame(frame: Tensor, x0: Tensor, points: Tensor) -> Tensor:
    """Points [B, ..., 2] in the frames [B, 2, 2] with origins x0 [B, 2]."""
    shape = (len(x0),) + (1,) * (points.dim() - 2) + (2,)
    rel = points - x0.view(shape)
    return torch.einsum("bij,b...j->b...i", frame, rel)


def oracle_errors(x0: Tensor, forecast: Tensor, truth: Tensor) -> dict[str, Tensor]:
    """{"oracle-speed", "oracle-heading"} -> [B, H] errors left (``forecast``, ``truth`` [B, H, 2])."""
    frame = forecast_frame(x0, forecast)
    err = to_frame(frame, x0, truth) - to_frame(frame, x0, forecast)             # [B, H, 2]: along, across
    reach = (truth - x0[:, None]).norm(dim=-1) - (forecast - x0[:, None]).norm(dim=-1)
    return {"oracle-speed": err[..., 1].abs(), "oracle-heading": reach.abs()}


def last_vehicle_state(windows: Windows, scene: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Position and velocity [b, V, 2] of the vehicles of scenes ``scene`` [b] at the last observed frame; the
    velocity is the last one-step difference, as ``osp_pyro.geometry.extrapolate_vehicles`` continues it."""
    n = windows.n_obs - 1
    veh = windows.vehicles[scene][:, :, n - 1:n + 1].to(dtype)                  # [b, V, 2 frames, 2]
    return veh[:, :, 1], vehicle_velocities(veh, windows.dt)[:, :, 1]


def features(windows: Windows, forecast: Tensor) -> Tensor:
    """[B, F] the learners' inputs for the point forecasts ``forecast`` [B, H, 2] (see the module docstring)."""
    obs = windows.observed.to(forecast.dtype)
    x0 = obs[:, -1]
    frame = forecast_frame(x0, forecast)
    steps = (obs[:, 1:] - obs[:, :-1]) / windows.dt
    velocity = torch.stack([steps[:, -1], steps[:, -10:].mean(1)], 1)            # [B, 2, 2]
    pos, vel = last_vehicle_state(windows, windows.scene, forecast.dtype)       # [B, V, 2] each
    mask = windows.vehicle_mask[windows.scene]                                  # [B, V]
    v_pos = to_frame(frame, x0, pos)                                             # [B, V, 2]
    v_vel = torch.einsum("bij,bvj->bvi", frame, vel)
    dist = torch.where(mask, v_pos.norm(dim=-1), torch.full(mask.shape, float("inf"), dtype=forecast.dtype))
    nearest = dist.argsort(-1)[:, :N_VEHICLES]                                   # [B, <=N]
    present = torch.gather(dist, 1, nearest).isfinite()[..., None]
    pick = nearest[..., None].expand(-1, -1, 2)
    vehicles = torch.cat([torch.gather(v_pos, 1, pick).clamp(-30, 30), torch.gather(v_vel, 1, pick),
                          present.to(forecast.dtype)], -1)
    vehicles = torch.where(present, vehicles, torch.zeros_like(vehicles))       # [B, <=N, 5]; absent: zeros
    if vehicles.shape[1] < N_VEHICLES:                                           # scenes with fewer vehicles
        vehicles = torch.cat([vehicles, vehicles.new_zeros(len(x0), N_VEHICLES - vehicles.shape[1], 5)], 1)
    track = to_frame(frame, x0, obs[:, ::3])                                     # [B, 10, 2]
    return torch.cat([track.flatten(1), torch.einsum("bij,bkj->bki", frame, velocity).flatten(1),
                      to_frame(frame, x0, forecast).flatten(1), vehicles.flatten(1)], 1)


def learned_correction(X: Tensor, forecast: Tensor, truth: Tensor, fold: Tensor, hidden: int, seed: int = 0,
                       steps: int = STEPS) -> Tensor:
    """[B, H, 2]: ``forecast + r(X)`` for each fold's rows, ``r`` learned without them (same frame as
    ``forecast`` / ``truth``); ``hidden`` = 0 is a linear map. Deterministic for a given seed.

    Of the other folds, one (the next) is held out to stop the training: ``r`` is trained on the rest and the
    state with the lowest held-out loss (checked every ``CHECK`` steps) is kept. A learner that fits the
    training clips' peculiarities is stopped by clips it has not seen, so its score is not an overfit's.
    """
    names = fold.unique().tolist()
    if len(names) < 3:
        raise ValueError(f"headroom: the learned corrections need at least 3 folds, got {len(names)}")
    out = forecast.clone()
    H = forecast.shape[1]

    def loss(net, rows, Z):
        return (forecast[rows] + net(Z[rows]).view(-1, H, 2) - truth[rows]).norm(dim=-1).mean()

    for i, f in enumerate(names):
        stop = fold == names[(i + 1) % len(names)]
        train, test = (fold != f) & ~stop, fold == f
        mu, sd = X[train].mean(0), X[train].std(0).clamp_min(1e-6)
        Z = (X - mu) / sd
        gen = torch.Generator().manual_seed(seed * 1000 + f)
        torch.manual_seed(seed * 1000 + f)                                      # the layers' initial weights
        net = (torch.nn.Linear(X.shape[1], 2 * H) if hidden == 0 else
               torch.nn.Sequential(torch.nn.Linear(X.shape[1], hidden), torch.nn.ReLU(),
                                   torch.nn.Linear(hidden, 2 * H))).to(X.dtype)
        torch.nn.init.zeros_(net.weight if hidden == 0 else net[-1].weight)      # start at the forecast itself
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        decay = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 1 - k / steps)
        rows, stop_rows = train.nonzero().squeeze(-1), stop.nonzero().squeeze(-1)
        with torch.no_grad():
            best, best_state = float(loss(net, stop_rows, Z)), copy.deepcopy(net.state_dict())
        for k in range(1, steps + 1):
            batch = rows[torch.randint(len(rows), (BATCH,), generator=gen)]
            opt.zero_grad()
            loss(net, batch, Z).backward()
            opt.step()
            decay.step()
            if k % CHECK == 0:
                with torch.no_grad():
                    held = float(loss(net, stop_rows, Z))
                if held < best:
                    best, best_state = held, copy.deepcopy(net.state_dict())
        net.load_state_dict(best_state)
        with torch.no_grad():
            out[test] = forecast[test] + net(Z[test]).view(-1, H, 2)
    return out


def waiting(windows: Windows, forecast: Tensor, horizons=HORIZON_STEPS, grid=WAIT_GRID,
            chunk_size: int = 4096) -> Tensor:
    """[G, B, H, 2]: ``forecast`` [B, H, 2] (at ``horizons``) delayed by waiting for vehicles, per ``grid`` point.

    The forecast's path ``p(t)`` is piecewise linear through ``x_0`` (time 0) and the horizons; every vehicle keeps
    its last observed velocity (``osp_pyro.geometry.extrapolate_vehicles``) and, if faster than
    ``OSPParams.min_vehicle_speed``, has a lane: the line through its last position along that velocity, in the
    frame of ``osp_pyro.geometry.vehicle_frame``. With grid point (``w``, ``T``): the path, starting more than ``w`` from
    the lane, first comes within ``w`` of it at ``t_in`` (on the dt grid); the vehicle reaches that point's
    along-lane coordinate at ``t_v`` (in front of it: ``t_v > 0``). If ``t_in < t_v <= T`` the pedestrian waits
    there from ``t_in`` to ``t_v`` (the earliest such vehicle counts); the prediction at horizon ``h`` is
    ``p(min(h, t_in) + max(0, h - t_v))``.
    """
    dt = windows.dt
    min_speed = OSPParams().min_vehicle_speed                                       # slower: no lane to wait for
    hz = torch.tensor([0] + list(horizons), dtype=forecast.dtype) * dt             # [H + 1] knot times
    t = torch.arange(0, max(horizons) + 1, dtype=forecast.dtype) * dt               # [S + 1] the dt grid from 0
    out = forecast.new_empty((len(grid), *forecast.shape))

    def path(knots: Tensor, times: Tensor) -> Tensor:
        """knots [b, H + 1, 2] at ``hz``, times [b, ...] -> positions [b, ..., 2] by linear interpolation."""
        j = (torch.searchsorted(hz, times.reshape(len(knots), -1).contiguous()) - 1).clamp(0, len(hz) - 2)
        frac = ((times.reshape(len(knots), -1) - hz[j]) / (hz[j + 1] - hz[j]))[..., None]
        a, b = (torch.gather(knots, 1, i[..., None].expand(-1, -1, 2)) for i in (j, j + 1))
        return (a + frac * (b - a)).reshape(*times.shape, 2)

    for lo in range(0, len(forecast), chunk_size):
        sl = slice(lo, lo + chunk_size)
        scene = windows.scene[sl]
        knots = torch.cat([windows.observed[sl, -1:].to(forecast.dtype), forecast[sl]], 1)   # [b, H + 1, 2]
        p = path(knots, t.expand(len(knots), -1))[:, None]                         # [b, 1, S + 1, 2]
        pos, vel = (a[:, :, None] for a in last_vehicle_state(windows, scene, forecast.dtype))   # [b, V, 1, 2]
        speed = vel.norm(dim=-1)                                                   # [b, V, 1]
        moving = windows.vehicle_mask[scene] & (speed[..., 0] > min_speed)
        frame = vehicle_frame(p, torch.zeros_like(p), pos, vel, min_speed)        # [b, V, S + 1]
        lateral, arrive = frame.x_perp.abs(), frame.x_par / speed.clamp_min(min_speed)
        for gi, (w, T) in enumerate(grid):
            inside = lateral[..., 1:] <= w
            k = torch.where(inside.any(-1), inside.to(torch.int8).argmax(-1) + 1, len(t) - 1)   # first step in the band
            t_in = t[k]
            t_v = torch.gather(arrive, 2, k[..., None]).squeeze(-1)
            wait = moving & (lateral[..., 0] > w) & inside.any(-1) & (t_v > t_in) & (t_v <= T)
            start = torch.where(wait, t_in, torch.full_like(t_in, math.inf))       # [b, V]
            first = start.argmin(-1, keepdim=True)
            t_in, t_v = start.gather(1, first), torch.where(wait, t_v, torch.zeros_like(t_v)).gather(1, first)
            h = hz[1:][None]                                                       # [1, H]
            walked = torch.where(t_in.isfinite(), torch.minimum(h, t_in) + (h - t_v).clamp_min(0), h)
            out[gi, sl] = path(knots, walked)
    return out


def wait_rule(windows: Windows, forecast: Tensor, truth: Tensor, fold: Tensor, horizons=HORIZON_STEPS) -> Tensor:
    """[B, H, 2]: ``waiting``'s prediction with, for each fold, the grid point of least mean distance over the
    horizons on the other folds' windows."""
    pred = waiting(windows, forecast, horizons)                                    # [G, B, H, 2]
    err = (pred - truth).norm(dim=-1).mean(-1)                                     # [G, B]
    out = forecast.clone()
    for f in fold.unique():
        test = fold == f
        best = int(err[:, ~test].mean(-1).argmin())
        out[test] = pred[best, test]
    return out


def headroom(windows: Windows, forecast: Tensor, fold: Tensor, masks: dict[str, Tensor],
             horizons=HORIZON_STEPS, seed: int = 0, threads: int = 1) -> pd.DataFrame:
    """One row per subset, horizon and reading: ``ed`` (mean distance of the point forecast) and ``gain``
    (``forecast``'s minus the reading's). ``forecast`` [B, H, 2] the weighted mean at ``horizons``; ``fold`` [B]
    the fold of each window's clip; ``masks`` subset name -> [B] bool."""
    idx = torch.tensor([h - 1 for h in horizons])
    truth = windows.future[:, idx].to(torch.float64)
    forecast = forecast.to(torch.float64)
    x0 = windows.observed[:, -1].to(torch.float64)
    frame = forecast_frame(x0, forecast)
    local_f, local_t = to_frame(frame, x0, forecast), to_frame(frame, x0, truth)
    with torch_threads(threads):
        X = features(windows, forecast)
        if not torch.isfinite(X).all():
            raise ValueError(f"headroom: non-finite features in {int((~torch.isfinite(X)).any(1).sum())} windows")
        learned = {name: learned_correction(X, local_f, local_t, fold, hidden, seed)
                   for name, hidden in (("learned-linear", 0), ("learned-mlp", MLP_HIDDEN))}
    errors = {"forecast": (local_f - local_t).norm(dim=-1),
              **{name: (pred - local_t).norm(dim=-1) for name, pred in learned.items()},
              **oracle_errors(x0, forecast, truth),
              "rule-wait": (wait_rule(windows, forecast, truth, fold, horizons) - truth).norm(dim=-1)}
    rows = []
    for subset, mask in masks.items():
        base = errors["forecast"][mask].mean(0)
        for name, err in errors.items():
            e = err[mask].mean(0)
            for j, h in enumerate(horizons):
                rows.append({"subset": subset, "n": int(mask.sum()), "reading": name,
                             "horizon_s": round(h * windows.dt, 6), "ed": float(e[j]), "gain": float(base[j] - e[j])})
    return pd.DataFrame(rows)


def fold_of(windows: Windows, fold_list: list[list[str]]) -> Tensor:
    """[B] the index in ``fold_list`` of each window's clip."""
    clip = windows.index["clip"].to_numpy()
    fold = np.full(len(clip), -1)
    for i, clips in enumerate(fold_list):
        fold[np.isin(clip, clips)] = i
    if (fold < 0).any():
        raise ValueError(f"headroom: clip(s) {sorted(set(clip[fold < 0]))} are in no fold")
    return torch.from_numpy(fold)
