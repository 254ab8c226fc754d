"""The anchored velocity model's exact posterior: the q = 1 (and gain-h) proposal of every sampler.

With q = 1 at every observed step the observed window is the linear-Gaussian model ``y_t = v_t + N(0, r^2 I)``
on ``y_t = (xhat_{t+1} - xhat_t) / dt`` (``velocity_model``, prior ``v_0 ~ N(0, V0_SCALE^2 I)``, r = sigma_x / dt);
the gain-h model observes ``y_t / h`` with sd ``r / h``. Every window shares the model and the observation mask,
so the posterior's pieces are common to all of them: the smoother's linear map S (``E[v | y] = S y``), the FFBS
backward gains (a draw is ``S y + A z``, ``backward_deviations``) and the per-axis covariance.
``velocity_posterior`` builds them once: the importance sampler's bank proposals (``inference.sampling.proposal``),
the original code's (``sampling.compat``), the guide's start and covariance (``posterior.guide_proposal``) and the
default v of ``posterior.discrete``.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import torch
from torch import Tensor

from inference.kalman.model import velocity_model
from inference.kalman.smoother import BackwardGains, backward_gains, rts_smoother
from osp_pyro.model import V0_SCALE, random_walk_covariance


@dataclass(frozen=True)
class VelocityPosterior:
    """The posterior of v_0..v_{n_obs-1} given n_obs - 1 velocity observations, shared by all windows."""
    smoother: Tensor          # [n_obs, n_obs - 1] E[v_t | y] = sum_j S[t, j] y_j (y the observations / h)
    gains: BackwardGains      # FFBS backward gains: deviations A z from standard normals z
    covariance: Tensor        # [n_obs, n_obs] per-axis posterior covariance

    def mean(self, y: Tensor) -> Tensor:
        """[B, n_obs, 2]: E[v_t | y] of observations ``y`` [B, n_obs - 1, 2]."""
        return torch.einsum("tj,bjc->btc", self.smoother, y)


@lru_cache(maxsize=32)
def velocity_posterior(n_obs: int, sigma_v: float, obs_sd: float, gain: float = 1.0,
                       first: int = 0) -> VelocityPosterior:
    """The gain-``gain`` posterior: the velocity model observing ``y_t / h`` with sd ``obs_sd / h`` at frames
    ``first .. first + n_obs - 2`` (default 0: y_t observes v_t and v_{n_obs-1} is unobserved). ``smoother``
    acts on y itself (the 1 / h is in it). Cached per arguments (read-only)."""
    model = velocity_model(obs_sd / gain, sigma_v, prior_vel_sd=V0_SCALE)
    m = n_obs - 1
    mask = torch.zeros(m, n_obs, dtype=torch.bool)
    mask[:, first:first + m] = True
    # The smoothed mean is linear in y (prior mean 0): column j is the response to a unit y_j.
    obs = torch.zeros(m, n_obs, 2, dtype=torch.float64)
    obs[:, first:first + m, 0] = torch.eye(m, dtype=torch.float64)
    S = rts_smoother(model, obs, mask).mean[..., 0, 0].T.contiguous()              # [n_obs (t), m (impulse j)]
    C = random_walk_covariance(n_obs, sigma_v, torch.float64)
    H = torch.eye(n_obs, dtype=torch.float64)[first:first + m]
    cov = torch.linalg.inv(torch.linalg.inv(C) + H.T @ H / (obs_sd / gain) ** 2)
    return VelocityPosterior(S / gain, backward_gains(model, mask[:1]), 0.5 * (cov + cov.T))
