"""``osp-pyro bench model``: the Pyro model's two costs on the 10 Hz DUT copy, through the model itself.

(a) **log-likelihood with enumeration**: ``TraceEnum_ELBO(max_plate_nesting=1)`` of ``osp_model`` over the
    30 observed frames of every pedestrian-window (29 anchored steps, ``r_t`` and ``q_t`` summed out
    exactly), with ``v`` conditioned on the constant-velocity estimate (mean of the 29 observed one-step
    velocities, the paper's CV), float64, timed with 1 and 2 torch threads;
(b) **forward simulation**: 100 samples x 50 free steps for every pedestrian-window (``num_samples=100``)
    from ``xhat_29``, ``v_0`` conditioned on the last observed one-step velocity, the vehicles' true
    future (frames 29..79); ``r``, ``q``, ``v`` sampled by the model. Threads x dtype (float64, float32)
    are compared on a fixed probe subset of ``PROBE`` pedestrian-windows, then the whole set is run once
    with the fastest combination (reported as ``forward_threads`` / ``forward_dtype``).

Both are vectorised over pedestrians and samples: the only Python loops are over time steps (inside the
model) and over chunks. Chunks group pedestrian-windows by their number of vehicles and drop the
padding columns (exact: a masked vehicle is never a candidate, so it adds nothing but work).
Pyro's distribution-argument validation is switched off while timing. The machine's load average is
reported, because other processes sharing the cores distort multi-threaded timings badly.
``--quick``: the first 2,000 pedestrian-windows and a 256-window probe. ``--threads N``: only N threads.
"""
from __future__ import annotations

import os
import time

import pyro
import torch
from pyro import poutine
from pyro.infer import TraceEnum_ELBO

from inference.util.resources import peak_rss_mib
from osp_pyro.data import dut_10hz_path, load, make_windows
from osp_pyro.model import osp_model, sample_paths, velocity_data
from osp_pyro.params import get_params

LOGLIK_CHUNK = 8192        # pedestrian-windows per TraceEnum_ELBO call
FORWARD_CHUNK = 1024       # pedestrian-windows per forward call (x 100 samples)
PROBE = 1024               # pedestrian-windows of the forward threads/dtype probe
QUICK, QUICK_PROBE = 2000, 256
N_SAMPLES, N_FREE = 100, 50


def _no_guide(*args, **kwargs):
    pass


def chunks_by_vehicle_count(windows, size: int):
    """(part, vehicles [b, c, 80, 2], mask [b, c]) with c = the chunk's number of vehicles (padding dropped)."""
    count = windows.vehicle_mask[windows.scene].sum(1)                     # [B]
    for c in torch.unique(count).tolist():
        idx = torch.nonzero(count == c).squeeze(1)
        for start in range(0, len(idx), size):
            part = windows.select(idx[start:start + size])
            veh, vmask = part.vehicle_tracks()                             # [b, V, 80, 2], [b, V]
            order = torch.argsort((~vmask).int(), dim=1, stable=True)      # present vehicles first
            veh = torch.take_along_dim(veh, order[:, :, None, None], 1)[:, :c]
            vmask = torch.take_along_dim(vmask, order, 1)[:, :c]
            yield part, veh, vmask


def loglik(windows, params, chunk: int = LOGLIK_CHUNK) -> float:
    """Sum over pedestrian-windows of log p(xhat_1..29 | xhat_0, v) + log p(v), r and q enumerated."""
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    total = 0.0
    for part, veh, vmask in chunks_by_vehicle_count(windows, chunk):
        obs = part.observed                                                # [b, 30, 2]
        v_cv = (obs[:, -1] - obs[:, 0]) / ((part.n_obs - 1) * part.dt)     # [b, 2] mean one-step velocity
        v = v_cv[:, None].expand(-1, part.n_obs - 1, -1)                   # [b, 29, 2] v_0 .. v_28
        model = poutine.condition(osp_model, data=velocity_data(v))
        total -= elbo.loss(model, _no_guide, obs, veh[:, :, :part.n_obs], vmask, params)
    return total


def forward(windows, params, dtype=torch.float64, chunk: int = FORWARD_CHUNK) -> float:
    """``N_SAMPLES`` futures of ``N_FREE`` steps for every pedestrian-window; returns a checksum of the finals."""
    checksum, n_obs = 0.0, windows.n_obs
    for part, veh, vmask in chunks_by_vehicle_count(windows, chunk):
        obs = part.observed.to(dtype)
        v_last = (obs[:, -1] - obs[:, -2]) / part.dt                       # [b, 2]
        paths = sample_paths(obs[:, -1:], veh[:, :, n_obs - 1:n_obs + N_FREE].to(dtype), vmask, params,
                             n_free=N_FREE, num_samples=N_SAMPLES, data={"v_0": v_last})
        checksum += float(paths.x[..., -1, :].double().mean(0).sum())      # paths.x: [100, b, 50, 2]
    return checksum


def _timed(fn, *args, **kwargs) -> float:
    t = time.perf_counter()
    fn(*args, **kwargs)
    return time.perf_counter() - t


def run(args) -> dict:
    t0 = time.perf_counter()
    windows = make_windows(load(dut_10hz_path(), "tt"))
    quick = args.quick
    if quick:
        windows = windows.select(torch.arange(min(QUICK, len(windows))))
    probe = windows.select(torch.randperm(len(windows), generator=torch.Generator().manual_seed(0))
                           [:QUICK_PROBE if quick else PROBE])
    load_seconds = time.perf_counter() - t0
    params = get_params("anderson2020-ind")
    n, n_probe = len(windows), len(probe)
    threads = [args.threads] if args.threads else [1, 2]
    us = lambda s, k: round(1e6 * s / k, 1)  # noqa: E731  microseconds per pedestrian-window
    out: dict = {"pedestrian_windows": n, "params": "anderson2020-ind", "load_seconds": round(load_seconds, 2),
                 "load_average_1m_start": round(os.getloadavg()[0], 2)}
    before = torch.get_num_threads()
    try:
        with pyro.validation_enabled(False):
            ll_time = {}
            for th in threads:
                torch.set_num_threads(th)
                t = time.perf_counter()
                ll = loglik(windows, params)
                ll_time[th] = time.perf_counter() - t
                out[f"loglik_us_per_ped_window_{th}t"] = us(ll_time[th], n)
            probe_time = {}
            for th in threads:
                torch.set_num_threads(th)
                for name, dtype in (("float64", torch.float64), ("float32", torch.float32)):
                    torch.manual_seed(0)
                    probe_time[th, name] = _timed(forward, probe, params, dtype)
                    out[f"forward_probe_us_per_ped_window_{th}t_{name}"] = us(probe_time[th, name], n_probe)
            th_ll = min(ll_time, key=ll_time.get)
            th_fw, name_fw = min(probe_time, key=probe_time.get)
            torch.set_num_threads(th_fw)
            torch.manual_seed(0)
            t_fw = _timed(forward, windows, params, getattr(torch, name_fw))
    finally:
        torch.set_num_threads(before)
    out.update({
        "loglik_seconds": round(ll_time[th_ll], 3), "loglik_us_per_ped_window": us(ll_time[th_ll], n),
        "loglik_threads": th_ll, "loglik_dtype": "float64", "loglik_observed_steps": windows.n_obs - 1,
        "loglik_mean_per_ped_window": round(ll / n, 4),
        "forward_seconds": round(t_fw, 3), "forward_us_per_ped_window": us(t_fw, n),
        "forward_threads": th_fw, "forward_dtype": name_fw, "forward_samples": N_SAMPLES, "forward_steps": N_FREE,
        "forward_probe_pedestrian_windows": n_probe,
        "faster_threads_loglik": th_ll, "faster_threads_forward": th_fw,
        "threads_measured": threads, "seconds": round(ll_time[th_ll] + t_fw, 3),
        "load_average_1m_end": round(os.getloadavg()[0], 2), "peak_rss_mib": round(peak_rss_mib(), 1),
    })
    return out
