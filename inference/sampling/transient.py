"""The importance sampler's pieces for the desired velocity's transient (``OSPParams.transient_scale`` > 0).

With the transient the pedestrian moves at ``u_t = v_t + e_t`` (``osp_pyro.model``): v the random walk, e a
stationary AR(1) while observed that decays, ``e_t = rho e_{t-1}``, once the forecast starts. The observed steps
see ``u`` only, so the sampler's particles are paths of u, drawn from the exact q = 1 posterior of the
linear-Gaussian model with the prior covariance ``C = C_rw + C_e`` (dense, n_obs x n_obs: no Kalman recursion
needed), and the weights ``prod_t L_t / N_t`` stay the proper ratio (the proposal is the q = 1 posterior under the
same prior). The free steps need the transient at frame 29 as well: ``e_29 | u_0..u_29`` is Gaussian, its mean
linear in the sampled path and its sd one number, drawn with the bank's last normal (unused by the other draws).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch
from torch import Tensor

from inference.sampling.proposal import Proposal, doubled
from inference.util.noise import NoiseBank
from osp_pyro.model import random_walk_covariance, transient_covariance


@dataclass(frozen=True)
class TransientProposal:
    """A gain-h proposal over the u paths with the transient, and the map from a path to its e_29."""
    proposal: Proposal
    e_gain: Tensor       # [n_obs] E[e_29 | u_0..u_29] = e_gain . u  (float64)
    e_dev: Tensor        # [M, 2] e_gain . dev + sd(e_29 | u) z of every bank row (float64)


def prior_covariance(n_obs: int, sigma_v: float, scale: float, rho: float) -> Tensor:
    """[n_obs, n_obs] prior covariance of u_0..u_{n_obs-1} per axis: the random walk's plus the transient's."""
    return random_walk_covariance(n_obs, sigma_v) + transient_covariance(n_obs, scale, rho, n_obs - 1)


@lru_cache(maxsize=64)
def transient_proposal(seed: int, steps: int, n_obs: int, sigma_v: float, obs_sd: float, gain: float,
                       dtype: torch.dtype, scale: float, rho: float, first: int = 0,
                       antithetic: bool = False, along: float | None = None) -> TransientProposal:
    """The gain-``gain`` proposal of every row of the bank of ``seed``: u | y under the prior ``prior_covariance``,
    observing ``y_t / h`` with sd ``obs_sd / h`` at frames ``first .. first + n_obs - 2`` (``proposal.make_proposal``'s
    layout); draws ``dev = chol(P) z`` with the bank's normals of frames 0..n_obs-1. ``along`` b (None: isotropic):
    the transient in the heading frame (``sampling.heading``: axis 0 along, sd x b; axis 1 across, / b), so the
    smoother [n_obs, n_obs - 1, 2] and ``e_gain`` [n_obs, 2] are per axis."""
    bank = NoiseBank.create(seed, steps, 2, antithetic=antithetic)
    z = bank.normal[:, :n_obs].to(torch.float64)                         # [M, n_obs, 2]
    last = bank.normal[:, steps - 1].to(torch.float64)                   # [M, 2]
    if along is None:
        smoother, L, e_gain, e_sd = _axis_pieces(n_obs, sigma_v, obs_sd, gain, scale, rho, first)
        dev = torch.einsum("ts,msc->mtc", L, z)
        # e_29 | u, y = e_29 | u (y observes u only): the path's share plus its own spread, drawn with the bank's last
        # normal, which no other draw of the sampler uses (the forward's innovations stop one step short of it)
        e_dev = torch.einsum("t,mtc->mc", e_gain, dev) + e_sd * last
    else:
        pieces = [_axis_pieces(n_obs, sigma_v, obs_sd, gain, scale * f, rho, first) for f in (along, 1 / along)]
        dev = torch.stack([torch.einsum("ts,ms->mt", pc[1], z[..., a]) for a, pc in enumerate(pieces)], -1)
        smoother = torch.stack([pc[0] for pc in pieces], -1)                          # [n_obs, m, 2]
        e_gain = torch.stack([pc[2] for pc in pieces], -1)                            # [n_obs, 2]
        e_dev = torch.stack([torch.einsum("t,mt->m", pc[2], dev[..., a]) + pc[3] * last[:, a]
                             for a, pc in enumerate(pieces)], -1)
    prop = Proposal(gain, smoother.contiguous(), dev, doubled(dev[..., 0], dtype), doubled(dev[..., 1], dtype),
                    dev.norm(dim=-1).amax(0), doubled(dev[:, :-1].square().sum((1, 2))[:, None], dtype))
    return TransientProposal(prop, e_gain, e_dev)


def _axis_pieces(n_obs: int, sigma_v: float, obs_sd: float, gain: float, scale: float, rho: float,
                 first: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(smoother [n_obs, m] of y / h, chol of the posterior covariance [n_obs, n_obs], e_gain [n_obs], sd of e_29
    given the path []) of one axis whose transient has ``scale``."""
    C = prior_covariance(n_obs, sigma_v, scale, rho)
    m = n_obs - 1
    o = torch.arange(first, first + m)
    R = (obs_sd / gain) ** 2 * torch.eye(m, dtype=torch.float64)
    Cyy = C[o][:, o] + R
    K = torch.linalg.solve(Cyy, C[o]).T                                  # [n_obs, m]: E[u | y / h] = K (y / h)
    P = C - K @ C[o]
    L = torch.linalg.cholesky(0.5 * (P + P.T) + 1e-12 * torch.eye(n_obs, dtype=torch.float64))
    Ce = transient_covariance(n_obs, scale, rho, n_obs - 1)[-1]         # Cov(e_29, u_t) = Cov(e_29, e_t)
    e_gain = torch.linalg.solve(C, Ce)
    e_sd = (Ce[-1] - Ce @ e_gain).clamp_min(0.0).sqrt()                   # sd of e_29 given the whole path u
    return K / gain, L, e_gain, e_sd


def transient_mean(e_gain: Tensor, means: Tensor) -> Tensor:
    """[B, 2] E[e_29 | mean path] = e_gain . mean of the proposal's means [B, n_obs, 2] (``e_gain`` [n_obs], or
    [n_obs, 2] per axis)."""
    if e_gain.dim() == 1:
        return torch.einsum("t,btc->bc", e_gain, means)
    return torch.einsum("tc,btc->bc", e_gain, means)


def transient_log_evidence(y: Tensor, sigmas: Tensor, obs_sd: float, scales, rhos, along=None) -> Tensor:
    """[B, J] log N(y; 0, C_c + obs_sd^2 I), both axes, with ``C_c`` the class's random walk (sd ``sigmas[c]``) plus
    its transient (y [B, m, 2]; ``scales``, ``rhos`` one per class: ``OSPParams.transients``); the q = 1 class
    evidence the proposal allocates by. ``along`` (one b_c per class, ``OSPParams.transient_along``; None: all 1):
    y in the heading frame (``sampling.heading``), axis 0's transient sd x b_c, axis 1's / b_c."""
    B, m, _ = y.shape
    outer = torch.einsum("bic,bjc->bij", y, y).reshape(B, m * m)
    axis_outer = None
    out = []
    for c, (sigma, sc, r) in enumerate(zip(sigmas, scales, rhos, strict=True)):
        b = 1.0 if along is None else float(along[c])
        if b == 1.0:
            C = prior_covariance(m, float(sigma), sc, r)         # u_0..u_{m-1}: the observed ones
            L = torch.linalg.cholesky(C + obs_sd ** 2 * torch.eye(m, dtype=torch.float64))
            quad = outer @ torch.cholesky_inverse(L).reshape(-1)
            out.append(-0.5 * quad - 2 * torch.log(torch.diagonal(L)).sum() - m * math.log(2 * math.pi))
            continue
        if axis_outer is None:                                   # [2, B, m^2]: each axis's y y'
            axis_outer = torch.einsum("bic,bjc->cbij", y, y).reshape(2, B, m * m)
        ll = -m * math.log(2 * math.pi)
        for a, f in enumerate((b, 1 / b)):
            C = prior_covariance(m, float(sigma), sc * f, r)
            L = torch.linalg.cholesky(C + obs_sd ** 2 * torch.eye(m, dtype=torch.float64))
            ll = ll - 0.5 * axis_outer[a] @ torch.cholesky_inverse(L).reshape(-1) - torch.log(torch.diagonal(L)).sum()
        out.append(ll)
    return torch.stack(out, -1)
