"""Backward passes: the RTS smoother, forward-filter backward-sample, and the backward gains and deviations
that make keyed FFBS draws (``inference.sampling.proposal``)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from inference.kalman.algebra import const_lmul, matmul, matvec, mT, psd_sqrt, row_factor, solve_spd, sym
from inference.kalman.filter import History, kalman_filter, matrices_out, run_filter, vectors_out
from inference.kalman.model import DTYPE, NUM_AXES, LinearGaussianModel, SmootherResult

# --------------------------------------------------------------------------------------
# Backward passes: RTS smoother and forward-filter backward-sample
# --------------------------------------------------------------------------------------


def _smoother_gain(F: Tensor, P_filt: Tensor, P_pred_next: Tensor) -> Tensor:
    """J_t = P_t F^T (P-_{t+1})^{-1}, computed as (P-^{-1} F P_t)^T (both symmetric)."""
    return mT(solve_spd(P_pred_next, const_lmul(F, P_filt)))


def run_smoother(model: LinearGaussianModel, f: History) -> tuple[Tensor, Tensor, Tensor]:
    """RTS backward pass on a filter history.

        J_t   = P_t F^T (P-_{t+1})^{-1}
        m^s_t = m_t + J_t (m^s_{t+1} - m-_{t+1})
        P^s_t = P_t + J_t (P^s_{t+1} - P-_{t+1}) J_t^T
        Cov(s_{t+1}, s_t | all) = P^s_{t+1} J_t^T

    Returns batch-last (mean [T, n, 2, B], cov [T, n, n, A, B], cross [T-1, n, n, A, B]).
    """
    T = f.mean.shape[0]
    mean, cov = torch.empty_like(f.mean), torch.empty_like(f.cov)
    cross = f.cov.new_empty((max(T - 1, 0),) + f.cov.shape[1:])
    ms, Ps = f.mean[T - 1], f.cov[T - 1]
    mean[T - 1], cov[T - 1] = ms, Ps
    for t in range(T - 2, -1, -1):
        m_pred, P_pred = f.predicted(t + 1)
        J = _smoother_gain(model.F, f.cov[t], P_pred)
        cross[t] = matmul(Ps, mT(J))
        ms = f.mean[t] + matvec(J, ms - m_pred)
        Ps = sym(f.cov[t] + matmul(matmul(J, Ps - P_pred), mT(J)))
        mean[t], cov[t] = ms, Ps
    return mean, cov, cross


def rts_smoother(model: LinearGaussianModel, obs: Tensor, mask: Tensor) -> SmootherResult:
    """Rauch-Tung-Striebel smoother: moments of s_t given every observed frame."""
    _, f = run_filter(model, obs, mask, keep_history=True)
    assert f is not None
    mean, cov, cross = run_smoother(model, f)
    return SmootherResult(
        mean=vectors_out(mean),
        cov=matrices_out(cov),
        cross_cov=matrices_out(cross),
        log_likelihood=f.log_likelihood,
    )


def sample_posterior(
    model: LinearGaussianModel,
    obs: Tensor,
    mask: Tensor,
    num_samples: int,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Joint posterior samples of the whole state path, [S, B, T, 2, n].

    Forward-filter backward-sample: s_T ~ N(m_T, P_T), then for t = T-1 .. 1
        s_t | s_{t+1} ~ N(m_t + J_t (s_{t+1} - m-_{t+1}),  C_t),
        C_t = P_t - J_t F P_t = (I - J_t F) P_t (I - J_t F)^T + J_t Q J_t^T.
    The noise factor L_t (L_t L_t^T = C_t) is computed from the right-hand (Joseph)
    form, as the LQ factor of [(I - J_t F) L_P, J_t L_Q] with L_P L_P^T = P_t and
    L_Q L_Q^T = Q, never from C_t itself: for the position-velocity model C_t is
    singular (x_{t+1} = x_t + v_t dt holds exactly), and factorising the rounded C_t
    would turn O(eps) errors into O(sqrt(eps)) violations of that constraint.  L_t
    depends only on t, not on the sample, so all S samples share it.

    Cost note: drawing float64 normals dominates for large S (torch's float64 randn
    runs at a few 1e7 numbers per second per core).
    """
    _, f = run_filter(model, obs, mask, keep_history=True)
    assert f is not None
    T, n, _, B = f.mean.shape
    F = model.F
    eye = torch.eye(n, dtype=DTYPE)[:, :, None, None]
    L_Q = psd_sqrt(f.dynamics.Q)
    out = obs.new_empty(T, num_samples, n, NUM_AXES, B)

    def noise() -> Tensor:
        return torch.randn(num_samples, n, NUM_AXES, B, dtype=DTYPE, generator=generator)

    s = f.mean[T - 1] + matvec(psd_sqrt(f.cov[T - 1]), noise())  # [S, n, 2, B]
    out[T - 1] = s
    for t in range(T - 2, -1, -1):
        m_pred, P_pred = f.predicted(t + 1)
        J = _smoother_gain(F, f.cov[t], P_pred)
        I_JF = eye - matmul(J, F[:, :, None, None])
        M = torch.cat(torch.broadcast_tensors(matmul(I_JF, psd_sqrt(f.cov[t])), matmul(J, L_Q)), dim=1)
        s = f.mean[t] + matvec(J, s - m_pred) + matvec(row_factor(M), noise())
        out[t] = s
    return out.permute(1, 4, 0, 3, 2)


@dataclass(frozen=True)
class BackwardGains:
    """The backward pass of forward-filter backward-sample for a scalar state (``velocity_model``):

        s_t | s_{t+1}, y_{1:t} ~ N(m_t + J_t (s_{t+1} - m-_{t+1}), C_t),   J_t = F P_t / P-_{t+1},   C_t = P_t - J_t F P_t.

    The covariance recursion reads the mask, never the data, so the gains are computed once per mask and
    shared by every data set, sample and axis observed through it (:func:`backward_gains`).
    """

    gain: Tensor  # [B, T-1] J_t
    cond_sd: Tensor  # [B, T]   sqrt(C_t); the last entry is sqrt(P_T)


def backward_gains(model: LinearGaussianModel, mask: Tensor) -> BackwardGains:
    """FFBS gains of a scalar-state model under ``mask`` [B, T] (one filter run on zeros: covariances only)."""
    if model.state_dim != 1:
        raise ValueError("backward_gains needs a scalar state (velocity_model)")
    f = kalman_filter(model, torch.zeros(*mask.shape, NUM_AXES, dtype=DTYPE), mask)
    P, P_pred = f.cov[:, :, 0, 0, 0], f.pred_cov[:, :, 0, 0, 0]  # [B, T]: the axes share them
    F = float(model.F[0, 0])
    J = F * P[:, :-1] / P_pred[:, 1:]
    cond = torch.cat([(P[:, :-1] - J * F * P[:, :-1]).clamp_min(0.0), P[:, -1:]], 1).sqrt()
    return BackwardGains(J, cond)


def backward_deviations(gains: BackwardGains, z: Tensor) -> Tensor:
    """[..., T, 2]: the deviations e = s - E[s | y] of FFBS draws from standard normals ``z`` [..., T, 2],

        e_T = sqrt(C_T) z_T,   e_t = J_t e_{t+1} + sqrt(C_t) z_t,

    linear in z and free of the data: a draw is the smoothed mean (``rts_smoother``) plus e. The gains'
    leading dimensions broadcast against z's (``gain`` [..., T-1], ``cond_sd`` [..., T]).
    """
    # Time-major, so each step of the recursion reads and writes contiguous memory; numpy's broadcast_shapes,
    # since torch's imports sympy on first use (0.6 s of every process's start).
    lead = lambda a: a[(None,) * (z.dim() - a.dim() - 1) + (..., None)].movedim(-2, 0)     # [T-1 | T, ..., 1]
    J, c, zt = lead(gains.gain), lead(gains.cond_sd), z.movedim(-2, 0)                      # zt [T, ..., 2]
    e = torch.empty(np.broadcast_shapes(c.shape, zt.shape), dtype=z.dtype)
    torch.mul(c[-1], zt[-1], out=e[-1])
    for t in range(zt.shape[0] - 2, -1, -1):
        torch.add(J[t] * e[t + 1], c[t] * zt[t], out=e[t])
    return e.movedim(0, -2).contiguous()
