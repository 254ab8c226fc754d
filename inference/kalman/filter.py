"""The one Kalman filter (batch-last recursions, shared covariances) and the marginal likelihood."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from inference.kalman.algebra import const_congruence, const_lmul, sym, to_internal_matrix
from inference.kalman.model import DTYPE, LOG_2PI, NUM_AXES, FilterResult, LinearGaussianModel

# --------------------------------------------------------------------------------------
# The one filter
# --------------------------------------------------------------------------------------


@dataclass
class _Dynamics:
    """The model's transition in the internal layout, prepared once per pass."""

    F: Tensor  # [n, n]
    FkronF: Tensor  # [n*n, n*n]
    Q: Tensor  # [n, n, A|1, B|1]

    @staticmethod
    def of(model: LinearGaussianModel) -> _Dynamics:
        return _Dynamics(model.F, torch.kron(model.F, model.F), to_internal_matrix(model.Q))

    def predict(self, m: Tensor, P: Tensor) -> tuple[Tensor, Tensor]:
        """m- = F m,  P- = F P F^T + Q (symmetrised)."""
        return const_lmul(self.F, m), sym(const_congruence(self.FkronF, P) + self.Q)


@dataclass
class History:
    """Filtered moments in the recursion's own layout; A = model.covariance_axes().

    Predictions are not stored: ``predicted(t)`` recomputes them from the filtered
    moments at t - 1 with the very same operations (so bit-identical), which halves the
    memory of the backward passes.
    """

    dynamics: _Dynamics
    prior_mean: Tensor  # [n, 2, B]
    prior_cov: Tensor  # [n, n, A, B]
    mean: Tensor  # [T, n, 2, B]
    cov: Tensor  # [T, n, n, A, B]
    log_likelihood: Tensor  # [B]

    def predicted(self, t: int) -> tuple[Tensor, Tensor]:
        if t == 0:
            return self.prior_mean, self.prior_cov
        return self.dynamics.predict(self.mean[t - 1], self.cov[t - 1])


def check_inputs(obs: Tensor, mask: Tensor) -> tuple[int, int]:
    if obs.dim() != 3 or obs.shape[-1] != NUM_AXES:
        raise ValueError(f"obs must be [B, T, 2], got {tuple(obs.shape)}")
    if obs.dtype != DTYPE:
        raise TypeError("obs must be float64")
    if mask.shape != obs.shape[:2] or mask.dtype != torch.bool:
        raise ValueError("mask must be a bool tensor of shape [B, T]")
    return obs.shape[0], obs.shape[1]


def _first_observed(obs: Tensor, mask: Tensor) -> Tensor:
    """[B, 2] value at each pedestrian's first observed frame (0 if never observed)."""
    first = mask.to(torch.int8).argmax(dim=1)  # argmax returns the first maximum
    value = obs.gather(1, first[:, None, None].expand(-1, 1, NUM_AXES))[:, 0]
    return torch.where(mask.any(dim=1)[:, None], value, 0.0)


def run_filter(
    model: LinearGaussianModel, obs: Tensor, mask: Tensor, keep_history: bool
) -> tuple[Tensor, History | None]:
    """Forward pass.  Returns (log_likelihood [B], batch-last history or None).

    Predict:  m- = F m,  P- = F P F^T + Q             (skipped at t = 1: the prior)
    Update (only where observed), with a scalar observation per axis:
        S = H P- H^T + R,   k = P- H^T / S,   e = y - H m-
        m = m- + k e,       P = P- - S k k^T
        log p(y_t | y_{1:t-1}) = -1/2 (log 2 pi S + e^2 / S)
    The covariance update is the rank-one downdate, computed exactly symmetric (and the
    prediction is symmetrised).  For the optimal gain it equals the Joseph form
    algebraically; its only cancellation is in the observed direction, where
    H P H^T = R H P- H^T / S is formed with relative error ~eps S / R, harmless unless
    R is below ~1e-12 of the predicted observation variance.
    """
    B, T = check_inputs(obs, mask)
    n, A = model.state_dim, model.covariance_axes()
    h = model.H  # [1, n]
    dynamics = _Dynamics.of(model)

    # Masked frames get a zero gain rather than a torch.where: x + 0 * d == x exactly,
    # and it is several times cheaper.  Their values may be NaN, so zero them first.
    observed = mask.T.contiguous()  # [T, B]
    y = obs.permute(1, 2, 0).contiguous()  # [T, 2, B]
    y.masked_fill_(~observed[:, None, :], 0.0)
    obs_weight = observed.to(DTYPE)  # [T, B]
    R = model.R.reshape((1,) * (3 - model.R.dim()) + model.R.shape)
    R = R.permute(1, 2, 0).contiguous()  # [T|1, A|1, B|1]

    y_first = _first_observed(obs, mask).T  # [2, B]
    m = model.prior_mean[:, None, None] + model.prior_obs_gain[:, None, None] * y_first  # [n, 2, B]
    P = torch.broadcast_to(to_internal_matrix(model.prior_cov), (n, n, A, B))
    log_lik = obs.new_zeros(B)

    hist = None
    if keep_history:
        hist = History(
            dynamics=dynamics,
            prior_mean=m,
            prior_cov=P,
            mean=obs.new_empty(T, n, NUM_AXES, B),
            cov=obs.new_empty(T, n, n, A, B),
            log_likelihood=log_lik,
        )

    for t in range(T):
        if t > 0:
            m, P = dynamics.predict(m, P)

        PHt = const_lmul(h, P)[0]  # [n, A, B]  (P symmetric: H P = (P H^T)^T)
        S = const_lmul(h, PHt)[0] + R[min(t, R.shape[0] - 1)]  # [A, B]
        e = y[t] - const_lmul(h, m)[0]  # [2, B]
        g = obs_weight[t] / S  # [A, B]: 1/S where observed, 0 where masked
        m = m + PHt * (g * e)  # m + k e with k = P H^T / S
        # P - S k k^T, as an outer product scaled once so that it stays exactly symmetric.
        P = P - (PHt.unsqueeze(1) * PHt.unsqueeze(0)) * g
        log_lik = log_lik - 0.5 * obs_weight[t] * (LOG_2PI + S.log() + e**2 / S).sum(0)

        if hist is not None:
            hist.mean[t] = m
            hist.cov[t] = P

    if hist is not None:
        hist.log_likelihood = log_lik
    return log_lik, hist


def vectors_out(x: Tensor) -> Tensor:
    """[T, n, 2, B] -> [B, T, 2, n] (a view)."""
    return x.permute(3, 0, 2, 1)


def matrices_out(x: Tensor) -> Tensor:
    """[T, n, n, A, B] -> [B, T, 2, n, n] (a view; a shared axis is expanded)."""
    x = x.permute(4, 0, 3, 1, 2)
    return x.expand(x.shape[:2] + (NUM_AXES,) + x.shape[3:])


def kalman_filter(model: LinearGaussianModel, obs: Tensor, mask: Tensor) -> FilterResult:
    """Batched Kalman filter.  obs [B, T, 2] float64, mask [B, T] bool.

    Masked frames (missing detections, frames with a candidate vehicle, the tail past a
    pedestrian's length) get the prediction step only.
    """
    _, f = run_filter(model, obs, mask, keep_history=True)
    assert f is not None
    pred_mean, pred_cov = torch.empty_like(f.mean), torch.empty_like(f.cov)
    for t in range(f.mean.shape[0]):
        pred_mean[t], pred_cov[t] = f.predicted(t)
    return FilterResult(
        mean=vectors_out(f.mean),
        cov=matrices_out(f.cov),
        pred_mean=vectors_out(pred_mean),
        pred_cov=matrices_out(pred_cov),
        log_likelihood=f.log_likelihood,
    )


def marginal_log_likelihood(model: LinearGaussianModel, obs: Tensor, mask: Tensor) -> Tensor:
    """[B] exact log p(observed frames); the filter's value without storing any history."""
    log_lik, _ = run_filter(model, obs, mask, keep_history=False)
    return log_lik
