"""Estimating sigma_v (the paper's Section III-C): EM updates and the profile maximiser."""
from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

from inference.kalman.filter import check_inputs, marginal_log_likelihood, run_filter
from inference.kalman.model import DTYPE, NUM_AXES, LinearGaussianModel, SigmaVFit, position_velocity_model
from inference.kalman.smoother import run_smoother
from inference.optim import maximise_1d
from osp_pyro.model import V0_SCALE

# --------------------------------------------------------------------------------------
# Estimating sigma_v (Section III-C)
# --------------------------------------------------------------------------------------

def _last_observed(mask: Tensor) -> Tensor:
    """[B] index of each pedestrian's last observed frame, -1 if never observed."""
    T = mask.shape[1]
    last = T - 1 - mask.flip(1).to(torch.int8).argmax(dim=1)
    return torch.where(mask.any(dim=1), last, -1)


def _em_sigma_v_update(model: LinearGaussianModel, obs: Tensor, mask: Tensor) -> tuple[float, float]:
    """One EM step for the position-velocity model.  Returns (new sigma_v, loglik at old).

    E-step: smoother moments.  M-step (closed form, Q = sigma_v^2 e_v e_v^T):
        sigma_v^2 = mean over b, axes, transitions t of E[(v_t - v_{t-1})^2 | all]
        E[(v_t - v_{t-1})^2] = (m^s_{v,t} - m^s_{v,t-1})^2 + P^s_{vv,t} + P^s_{vv,t-1}
                               - 2 Cov(v_t, v_{t-1} | all)
    The covariance terms matter: dropping them (squared differences of a smoothed path,
    as in the original authors' alternation) makes sigma_v shrink at every pass.
    Transitions after a pedestrian's last observation are left out: those states are
    marginalised exactly, so this is still EM for the same likelihood, only faster.
    """
    _, f = run_filter(model, obs, mask, keep_history=True)
    assert f is not None
    mean, cov, cross = run_smoother(model, f)
    v = 1  # index of the velocity in the state (x, v)
    dm = mean[1:, v] - mean[:-1, v]  # [T-1, 2, B]
    var = cov[1:, v, v] + cov[:-1, v, v] - 2.0 * cross[:, v, v]  # [T-1, A, B]
    e_dv2 = dm**2 + var  # [T-1, 2, B]
    T = obs.shape[1]
    t_next = torch.arange(1, T)[:, None]  # transition into frame t_next
    counted = (t_next <= _last_observed(mask)[None, :]).to(DTYPE)  # [T-1, B]
    n_terms = NUM_AXES * counted.sum()
    if n_terms == 0:
        raise ValueError("no pedestrian has a transition before its last observed frame")
    sigma_v2 = (e_dv2 * counted[:, None, :]).sum() / n_terms
    return math.sqrt(sigma_v2.item()), f.log_likelihood.sum().item()


def _iterate_em(
    em_map, log_lik, u0: float, tol: float, max_iter: int, accelerate: bool
) -> tuple[float, int, bool]:
    """Iterate the EM map u -> M(u) (u = log sigma_v).  Returns (u, EM steps, converged).

    Each cycle takes two EM steps u0 -> u1 -> u2, so L(u0) <= L(u1) <= L(u2).  The ratio
    r = (u2 - u1) / (u1 - u0) estimates EM's linear rate, and the fixed point lies about
    |u2 - u1| r / (1 - r) beyond u2 (a geometric tail): we stop when that plus the last
    step, |u2 - u1| / (1 - r), is below tol.  (Once the steps are down at rounding level
    their ratio is noise; the last sensible rate is kept.)  With ``accelerate`` the next
    cycle starts from the Aitken extrapolation u2 + (u2 - u1) r / (1 - r) instead of u2,
    but only if its likelihood is at least L(u1), the last one recorded, so recorded
    likelihoods never decrease; a rejected jump costs one filter pass.
    """
    u, n_steps, rate = u0, 0, None
    while n_steps + 2 <= max_iter:
        u1, _ = em_map(u)
        u2, L1 = em_map(u1)
        n_steps += 2
        d1, d2 = u1 - u, u2 - u1
        if d1 != 0.0 and 0.0 <= d2 / d1 < 1.0:
            rate = d2 / d1
        if rate is not None and abs(d2) / (1.0 - rate) < tol:
            return u2, n_steps, True
        u = u2
        if accelerate and rate is not None and rate > 0.0:
            u_aitken = u2 + d2 * rate / (1.0 - rate)
            if log_lik(u_aitken) >= L1:
                u = u_aitken
    return u, n_steps, False


def fit_sigma_v(
    obs: Tensor,
    mask: Tensor,
    sigma_x: float,
    dt: float = 0.1,
    method: Literal["ml", "em"] = "ml",
    init: float = 0.05,
    tol: float = 1e-6,
    max_iter: int = 500,
    prior_pos_var_factor: float = 100.0,
    prior_vel_sd: float = V0_SCALE,
    accelerate: bool = True,
) -> SigmaVFit:
    """Maximum-likelihood sigma_v of the position-velocity model, all pedestrians jointly.

    The objective is L(sigma_v) = sum_b log p(observed xhat_b | sigma_v, sigma_x).

    method="ml": bracketing then Brent's method over log sigma_v (``optim.maximise_1d``,
        one batched filter pass per evaluation); stops when the bracket is narrower
        than ~2 tol in log sigma_v, i.e. sigma_v is known to relative precision ~tol.
    method="em": EM with the closed-form Q update (see _em_sigma_v_update).  Plain EM
        converges only linearly, and slowly here (rate ~0.95 for sigma_v = 0.03,
        sigma_x = 0.05: most of the information about v is hidden by the position
        noise), so by default it is Aitken-accelerated with a monotone safeguard (see
        _iterate_em); ``accelerate=False`` gives textbook EM.  Either way every
        recorded log-likelihood is >= the previous one, and it stops when the
        estimated distance to the fixed point is below tol in log sigma_v.  It is here
        as an independent check on the ML search.
    ``max_iter`` counts likelihood evaluations (ml) or EM steps (em).

    ``std_error`` is the observed-information standard error, from a central second
    difference of L in log sigma_v.
    """
    check_inputs(obs, mask)

    def total_log_lik(sigma_v: float) -> float:
        model = position_velocity_model(sigma_x, sigma_v, dt, prior_pos_var_factor, prior_vel_sd)
        return marginal_log_likelihood(model, obs, mask).sum().item()

    history: list[tuple[float, float]] = []
    if method == "ml":

        def f(u: float) -> float:
            val = total_log_lik(math.exp(u))
            history.append((math.exp(u), val))
            return val

        u, best, n_iter, converged = maximise_1d(
            f, math.log(init), step=0.5, tol=tol, max_eval=max_iter, lo=math.log(1e-8), hi=math.log(1e3)
        )
        sigma_v = math.exp(u)
    elif method == "em":

        def em_map(u: float) -> tuple[float, float]:
            model = position_velocity_model(sigma_x, math.exp(u), dt, prior_pos_var_factor, prior_vel_sd)
            new_sigma_v, log_lik = _em_sigma_v_update(model, obs, mask)
            history.append((math.exp(u), log_lik))
            return math.log(new_sigma_v), log_lik

        u, n_iter, converged = _iterate_em(
            em_map, lambda u: total_log_lik(math.exp(u)), math.log(init), tol, max_iter, accelerate
        )
        sigma_v = math.exp(u)
        best = total_log_lik(sigma_v)
        history.append((sigma_v, best))
    else:
        raise ValueError(f"method must be 'ml' or 'em', got {method!r}")

    h = 1e-2  # in log sigma_v; truncation error O(h^2), rounding far below
    curvature = (total_log_lik(sigma_v * math.exp(h)) - 2.0 * best + total_log_lik(sigma_v * math.exp(-h))) / h**2
    std_error = sigma_v / math.sqrt(-curvature) if curvature < 0 else math.inf
    return SigmaVFit(
        sigma_v=sigma_v,
        log_likelihood=best,
        n_iter=n_iter,
        converged=converged,
        method=method,
        std_error=std_error,
        history=history,
    )
