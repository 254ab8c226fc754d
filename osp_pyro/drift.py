"""Deterministic drifts of the free steps: the decay tables of a gap that closes by a factor rho per step, and the
preferred-speed drift (``OSPParams.preferred_speed``).

A pedestrian seen slowed (waiting for a vehicle to pass, starting off) speeds back up to a walking pace, and one seen
hurrying eases off: on the free steps the desired velocity gains ``(1 - rho^j) d`` at free step j (``j = 0`` the
last observed-window velocity), with ``d = (v* - |vbar|) vbar / |vbar|`` along the observed heading, vbar the mean
velocity over the last observed second. The drift is a function of the observed positions only (like
``geometry.vehicle_ahead``), so the q = 1 predictive stays linear-Gaussian (``inference.fit.scales``); it moves the
predictive's mean, not its spread.
"""
from __future__ import annotations

import torch
from torch import Tensor

from .geometry import AHEAD_STEPS

HEADING_EPS = 1e-9       # m/s: below it a window has no heading, and no drift


def decay_tables(rho, n_pred: int, dt: float) -> tuple[Tensor, Tensor]:
    """(1 - rho^j, dt (j - (1 - rho^j) / (1 - rho))) for j = 0..n_pred: the share of a unit gap the velocity of free
    step j has closed, and the position x_{m+j} gained by it (float64; ``rho`` < 1 a number, or a tensor [...] of
    each sample's, giving [..., n_pred + 1])."""
    j = torch.arange(n_pred + 1, dtype=torch.float64)
    if torch.is_tensor(rho):
        rho = rho.to(torch.float64)[..., None]
    lost = 1 - rho ** j
    return lost, dt * (j - lost / (1 - rho))


def observed_heading(observed: Tensor, dt: float, steps: int = AHEAD_STEPS) -> tuple[Tensor, Tensor]:
    """(speed [B], unit heading [B, 2]) of the mean velocity over the last ``steps`` observed steps of ``observed``
    [B, T_obs, 2] (all of them if fewer); a window slower than ``HEADING_EPS`` has heading 0."""
    m = min(steps, observed.shape[1] - 1)
    vbar = (observed[:, -1] - observed[:, -1 - m]) / (m * dt)                     # [B, 2]
    speed = vbar.norm(dim=-1)
    unit = torch.where((speed > HEADING_EPS)[:, None], vbar / speed.clamp_min(HEADING_EPS)[:, None],
                       torch.zeros_like(vbar))
    return speed, unit


def preferred_drift(observed: Tensor, params) -> Tensor:
    """[B, 2] ``d = (v* - |vbar|) vbar / |vbar|`` of each window (``OSPParams.preferred_speed`` v*; zeros when the
    parameters have no drift, ``OSPParams.drifting``)."""
    if observed.shape[1] < 2 or not params.drifting:
        return observed.new_zeros(observed.shape[0], 2)
    speed, unit = observed_heading(observed, params.dt)
    return (params.preferred_speed - speed)[:, None] * unit
