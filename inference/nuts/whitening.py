"""The q = 1 and gain-h Kalman posteriors of one window's desired velocities v_0 .. v_{T-1} in closed form: the
coordinates ``osp-nuts`` runs in and hops between (``inference.nuts.kernel``), and the proposals of the lab's
evidence reference (``inference.lab.evidence``).

Gain h is the posterior if every observed step moved the pedestrian by h v dt: q = 1 for h = 1, yielding with
influence f_u = h otherwise (``inference.sampling.proposal.GAINS``).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from osp_pyro.model import random_walk_covariance
from osp_pyro.params import OSPParams

DTYPE = torch.float64


class GaussianProposal(NamedTuple):
    """The gain-h Kalman posterior of v_0 .. v_{T-1} per axis, for a batch of windows: N(mean, cov) per axis."""
    mean: Tensor      # [B, T, 2]
    tril: Tensor      # [T, T] Cholesky factor of the per-axis covariance (shared by the windows)
    log_det: Tensor   # [] log det of the per-axis covariance


def gain_proposal(observed: Tensor, params: OSPParams, gain: float) -> GaussianProposal:
    """q_h(v) ∝ p(v) prod_t N(dxhat_t; h v_{t-1} dt, sigma_x^2 I) in closed form (dense, T = n_obs): precision
    C^-1 + (h dt / sigma_x)^2 H^T H, H the first T - 1 of T velocities."""
    obs = observed.to(DTYPE)
    T = obs.shape[1]
    a = (gain * params.dt / params.sigma_x) ** 2
    H = torch.eye(T, dtype=DTYPE)[:-1]
    prec = torch.linalg.inv(random_walk_covariance(T, params.sigma_v, DTYPE)) + a * H.T @ H
    cov = torch.linalg.inv(prec)
    cov = 0.5 * (cov + cov.T)
    dx = obs[:, 1:] - obs[:, :-1]                                          # [B, T-1, 2]
    mean = torch.einsum("st,btc->bsc", cov @ H.T, dx) * (gain * params.dt / params.sigma_x ** 2)
    L = torch.linalg.cholesky(cov)
    return GaussianProposal(mean, L, 2 * torch.log(torch.diagonal(L)).sum())


__all__ = ["GaussianProposal", "gain_proposal"]
