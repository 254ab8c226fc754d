"""The random-walk velocity model in dense form, per scale class: covariances and closed-form evidence
(``inference.fit.scales``, ``inference.sampling.weights``)."""
from __future__ import annotations

import math

import torch
from torch import Tensor

from osp_pyro.model import V0_SCALE


# --------------------------------------------------------------------------------------------------
# The random-walk velocity model in dense form, per scale class (inference.fit.scales, inference.sampling)
# --------------------------------------------------------------------------------------------------
def class_covariance(n_v: int, sigma: Tensor, free_sigma: Tensor | None = None, switch: int | None = None) -> Tensor:
    """[n_v, n_v] prior covariance of v_0..v_{n_v-1} per axis with random-walk sd ``sigma`` (a tensor); with
    ``free_sigma`` the innovations of v_k, k > ``switch``, have that sd instead (a class's free steps)."""
    i = torch.arange(n_v, dtype=torch.float64)
    lo = torch.minimum(i[:, None], i[None, :])
    if free_sigma is None:
        return V0_SCALE ** 2 + sigma ** 2 * lo
    return V0_SCALE ** 2 + sigma ** 2 * lo.clamp_max(switch) + free_sigma ** 2 * (lo - switch).clamp_min(0)


def class_log_evidence(y: Tensor, sigmas: Tensor, obs_sd: float, block: int = 128) -> Tensor:
    """[B, J] log N(y; 0, C_c + obs_sd^2 I), both axes, for the random-walk sds ``sigmas`` [J] (y [B, m, 2]).

    The quadratic forms are matvecs of the flattened sum over axes of y y^T, ``block`` windows at a time (their
    [block, m * m] stays in cache for every class). Keep ``block`` a multiple of 4: the matvec sums rows in groups
    of 4 and the last few rows otherwise, so then every window gets the sums of one call over all windows.
    """
    B, m, _ = y.shape
    eye = obs_sd ** 2 * torch.eye(m, dtype=torch.float64)
    factors = [torch.linalg.cholesky(class_covariance(m, sigma) + eye) for sigma in sigmas]
    precisions = [torch.cholesky_inverse(L).reshape(-1) for L in factors]
    quad = torch.empty(len(factors), B, dtype=torch.float64)
    for a in range(0, B, block):
        outer = torch.einsum("bic,bjc->bij", y[a:a + block], y[a:a + block]).reshape(-1, m * m)
        for q, prec in zip(quad, precisions):
            torch.mv(outer, prec, out=q[a:a + block])
    return torch.stack([-0.5 * q - 2 * torch.log(torch.diagonal(L)).sum() - m * math.log(2 * math.pi)
                        for q, L in zip(quad, factors)], -1)
