"""Batched linear-Gaussian Kalman filter, RTS smoother and backward sampler for OSP.

Where this sits in the paper
----------------------------
OSP (Anderson et al., "Off the Sidewalk Predictions", arXiv:2006.00962) models each
pedestrian with a latent *desired velocity* ``v_t`` that follows a random walk, a true
position ``x_t`` that integrates it, and a binary yielding indicator ``q_t``.  When
``q_t = 1`` (not yielding) the model is linear-Gaussian, so in Section III-C the
authors estimate the pedestrian-only parameters by Kalman smoothing the frames in which
no vehicle can interact with the pedestrian.  This module is that smoothing step.  It
knows nothing about vehicles: the *caller* decides which frames are interaction-free
and passes every other frame (a candidate vehicle is near, the detection is missing, or
the frame lies past the end of the track) as ``mask == False``.  A masked frame gets the
prediction step only, which is exactly marginalising its observation out.

The position-velocity model (per axis; x and y are independent and identical)
-----------------------------------------------------------------------------
State ``s_t = (x_t, v_t)``, time step ``dt`` (0.1 s in the OSP data)::

    x_t    = x_{t-1} + v_{t-1} dt                       (position integrates velocity)
    v_t    = v_{t-1} + w_t,        w_t ~ N(0, sigma_v^2) (sigma_v in m/s per step)
    xhat_t = x_t + e_t,            e_t ~ N(0, sigma_x^2) (only where mask[b, t])
    x_1 ~ N(xhat_first, 100 sigma_x^2),   v_1 ~ N(0, 2.0^2)   (independent)

``xhat_first`` is the pedestrian's first *observed* position on that axis.  The prior
sits on the state at frame index 0 even when that frame is masked; it is diffuse enough
that this does not matter.  Because the prior mean is read from the data, the
log-likelihood reported here is ``log p(observed xhat | prior)``, computed exactly; the
first frame always contributes ``log N(0; 0, 101 sigma_x^2)``, which does not depend on
``sigma_v`` and so does not bias :func:`fit_sigma_v`.

The anchored (velocity-only) model
----------------------------------
The importance sampler conditions on positions and works with finite-difference
velocities ``y_t = (xhat_{t+1} - xhat_t) / dt``.  Since ``x_{t+1} - x_t = v_t dt``
exactly, ``y_t = v_t + noise``, which we model as ``v_t = v_{t-1} + N(0, sigma_v^2)``,
``y_t = v_t + N(0, r^2)``, ``v_1 ~ N(0, 2.0^2)``.  (The true differencing noise has
variance ``2 sigma_x^2 / dt^2`` and lag-one correlation -1/2; treating it as white is
the approximation this design makes.  See :func:`finite_difference_velocities`.)

One filter for both designs
---------------------------
Both are instances of :class:`LinearGaussianModel` (state dimension ``n``, transition
``F``, process noise ``Q``, a single observation row ``H`` and scalar noise variance
``R``), so there is one filter, one smoother and one backward sampler.  Observations
are scalar per axis, so the update divides by the innovation variance instead of
inverting a matrix.

Shapes: ``B`` pedestrians, ``T`` frames, ``2`` axes (x, y), ``n`` state dimension,
``S`` posterior samples.  The two axes are an extra batch dimension.  The loop over time
is in Python; everything else is vectorised.  Internally the recursions use a
time-major, batch-last layout (vectors ``[T, n, 2, B]``, matrices ``[T, n, n, 2, B]``) so
that each step is a handful of long contiguous elementwise ops and tiny GEMMs rather than
a batched matmul over millions of 2x2 matrices.  When ``Q``, ``R`` and the prior
covariance are the same for both axes (the usual case) the covariance recursion -- which
never depends on the data, only on the mask -- is run once and shared by the axes.

Speed note: the per-step work is many small batched 2x2 products, which PyTorch's
intra-op threading does not help and sometimes hurts; ``torch.set_num_threads(1)`` is
worth trying (we do not change the global setting here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

__all__ = [
    "LinearGaussianModel",
    "FilterResult",
    "SmootherResult",
    "SigmaVFit",
    "position_velocity_model",
    "velocity_model",
    "finite_difference_velocities",
    "kalman_filter",
    "marginal_log_likelihood",
    "rts_smoother",
    "sample_posterior",
    "fit_sigma_v",
]

NUM_AXES = 2
_LOG_2PI = math.log(2.0 * math.pi)
_DTYPE = torch.float64


# --------------------------------------------------------------------------------------
# Model description
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinearGaussianModel:
    """A linear-Gaussian state-space model with one scalar observation per axis.

    For every pedestrian ``b`` and axis ``a`` independently::

        s_1 ~ N(prior_mean + prior_obs_gain * y_first, prior_cov)
        s_t = F s_{t-1} + w_t,          w_t ~ N(0, Q)            (t >= 2)
        y_t = H s_t + e_t,              e_t ~ N(0, R[b, t, a])   (only where mask[b, t])

    where ``y_first`` is the first observed value of ``y`` for that pedestrian and axis
    (0 if it has none).  ``prior_obs_gain`` is how the position-velocity model centres
    its diffuse position prior on the data.

    Fields (float64 tensors; "broadcastable" means with torch broadcasting rules):
        F:              [n, n]   transition matrix
        Q:              [..., n, n] broadcastable to [B, 2, n, n]  process noise covariance
        H:              [1, n]   observation row
        R:              broadcastable to [B, T, 2]  observation noise *variance*
        prior_mean:     [n]
        prior_cov:      [..., n, n] broadcastable to [B, 2, n, n]
        prior_obs_gain: [n]

    Build it with :func:`position_velocity_model` or :func:`velocity_model`.
    """

    F: Tensor
    Q: Tensor
    H: Tensor
    R: Tensor
    prior_mean: Tensor
    prior_cov: Tensor
    prior_obs_gain: Tensor

    def __post_init__(self) -> None:
        n = self.F.shape[-1]
        if self.F.shape != (n, n):
            raise ValueError(f"F must be [n, n], got {tuple(self.F.shape)}")
        if self.H.shape != (1, n):
            raise ValueError(f"H must be [1, {n}], got {tuple(self.H.shape)}")
        for name in ("Q", "prior_cov"):
            if getattr(self, name).shape[-2:] != (n, n):
                raise ValueError(f"{name} must end in [{n}, {n}]")
        for name in ("prior_mean", "prior_obs_gain"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must be [{n}]")
        for name in ("F", "Q", "H", "R", "prior_mean", "prior_cov", "prior_obs_gain"):
            if getattr(self, name).dtype != _DTYPE:
                raise TypeError(f"{name} must be float64")

    @property
    def state_dim(self) -> int:
        return self.F.shape[-1]

    def covariance_axes(self) -> int:
        """1 if Q, R and prior_cov are identical for x and y (covariances shared), else 2."""
        q_axes = self.Q.shape[-3] if self.Q.dim() >= 3 else 1
        r_axes = self.R.shape[-1] if self.R.dim() >= 1 else 1
        p_axes = self.prior_cov.shape[-3] if self.prior_cov.dim() >= 3 else 1
        return max(q_axes, r_axes, p_axes)


def _as_tensor(x: float | Tensor) -> Tensor:
    return torch.as_tensor(x, dtype=_DTYPE)


def position_velocity_model(
    sigma_x: float | Tensor,
    sigma_v: float | Tensor,
    dt: float = 0.1,
    prior_pos_var_factor: float = 100.0,
    prior_vel_sd: float = 2.0,
) -> LinearGaussianModel:
    """OSP's pedestrian model with yielding off: state (x, v), observe x.

    ``x_t = x_{t-1} + v_{t-1} dt``, ``v_t = v_{t-1} + N(0, sigma_v^2)``,
    ``xhat_t = x_t + N(0, sigma_x^2)``, prior ``x_1 ~ N(xhat_first,
    prior_pos_var_factor * sigma_x^2)``, ``v_1 ~ N(0, prior_vel_sd^2)``.

    ``sigma_x`` and ``sigma_v`` are floats or tensors broadcastable to [B, 2] (per
    pedestrian and axis, e.g. shape [B, 1]).
    """
    sigma_x, sigma_v = _as_tensor(sigma_x), _as_tensor(sigma_v)
    var_x, var_v = sigma_x**2, sigma_v**2
    F = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=_DTYPE)
    # The position row of Q is exactly zero: position is a deterministic integral.
    e_vv = torch.tensor([[0.0, 0.0], [0.0, 1.0]], dtype=_DTYPE)
    e_xx = torch.tensor([[1.0, 0.0], [0.0, 0.0]], dtype=_DTYPE)
    Q = var_v[..., None, None] * e_vv
    prior_cov = prior_pos_var_factor * var_x[..., None, None] * e_xx + prior_vel_sd**2 * e_vv
    # R must broadcast against [B, T, 2]: put the per-pedestrian [B, 2] shape around T.
    R = var_x.unsqueeze(-2) if var_x.dim() >= 2 else var_x
    return LinearGaussianModel(
        F=F,
        Q=Q,
        H=torch.tensor([[1.0, 0.0]], dtype=_DTYPE),
        R=R,
        prior_mean=torch.zeros(2, dtype=_DTYPE),
        prior_cov=prior_cov,
        prior_obs_gain=torch.tensor([1.0, 0.0], dtype=_DTYPE),
    )


def velocity_model(
    obs_sd: float | Tensor,
    sigma_v: float | Tensor,
    prior_vel_sd: float = 2.0,
    prior_vel_mean: float = 0.0,
) -> LinearGaussianModel:
    """The anchored design: state v only, observe ``y_t = v_t + N(0, obs_sd^2)``.

    ``v_t = v_{t-1} + N(0, sigma_v^2)``, ``v_1 ~ N(prior_vel_mean, prior_vel_sd^2)``.
    ``obs_sd`` is a float or a tensor broadcastable to [B, T, 2] (may vary over time);
    ``sigma_v`` a float or a tensor broadcastable to [B, 2].
    """
    obs_sd, sigma_v = _as_tensor(obs_sd), _as_tensor(sigma_v)
    return LinearGaussianModel(
        F=torch.ones(1, 1, dtype=_DTYPE),
        Q=(sigma_v**2)[..., None, None],
        H=torch.ones(1, 1, dtype=_DTYPE),
        R=obs_sd**2,
        prior_mean=torch.full((1,), prior_vel_mean, dtype=_DTYPE),
        prior_cov=torch.full((1, 1), prior_vel_sd**2, dtype=_DTYPE),
        prior_obs_gain=torch.zeros(1, dtype=_DTYPE),
    )


def finite_difference_velocities(
    positions: Tensor, mask: Tensor, dt: float = 0.1
) -> tuple[Tensor, Tensor]:
    """Observations for :func:`velocity_model`: ``y_t = (xhat_{t+1} - xhat_t) / dt``.

    positions [B, T, 2], mask [B, T] -> (y [B, T, 2], y_mask [B, T]).  ``y_t`` needs both
    frames t and t+1, so the last frame is always masked and frame indices stay aligned
    with the positions.  If positions have white noise sigma_x, y has noise variance
    ``2 sigma_x^2 / dt^2`` with correlation -1/2 between neighbours.
    """
    y = torch.zeros_like(positions)
    y_mask = torch.zeros_like(mask)
    both = mask[:, 1:] & mask[:, :-1]
    diff = (positions[:, 1:] - positions[:, :-1]) / dt
    y[:, :-1] = torch.where(both[..., None], diff, 0.0)
    y_mask[:, :-1] = both
    return y, y_mask


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------
# Result tensors are permuted views of the buffers used by the recursion (covariances
# shared by the two axes are, in addition, expanded views): treat them as read-only and
# call .contiguous() before writing into them or using .view().


@dataclass
class FilterResult:
    """Kalman filter output (means/covariances of s_t given y_1..y_t)."""

    mean: Tensor  # [B, T, 2, n]     E[s_t | y_{1:t}]
    cov: Tensor  # [B, T, 2, n, n]   Cov[s_t | y_{1:t}]
    pred_mean: Tensor  # [B, T, 2, n]     E[s_t | y_{1:t-1}]  (t = 1: the prior)
    pred_cov: Tensor  # [B, T, 2, n, n]
    log_likelihood: Tensor  # [B]  log p(observed y), both axes summed


@dataclass
class SmootherResult:
    """RTS smoother output (moments of s_t given all observed frames)."""

    mean: Tensor  # [B, T, 2, n]
    cov: Tensor  # [B, T, 2, n, n]
    cross_cov: Tensor  # [B, T-1, 2, n, n]  Cov(s_{t+1}, s_t | all)
    log_likelihood: Tensor  # [B]


@dataclass
class SigmaVFit:
    """Result of :func:`fit_sigma_v`."""

    sigma_v: float
    log_likelihood: float  # total over pedestrians, at sigma_v
    n_iter: int  # golden-section iterations (ml) or EM iterations (em)
    converged: bool
    method: str
    std_error: float  # from the observed information: sigma_v / sqrt(-d^2 L / d(log sigma_v)^2)
    history: list[tuple[float, float]] = field(default_factory=list)  # (sigma_v, loglik) per evaluation


# --------------------------------------------------------------------------------------
# Small-matrix algebra in the batch-last layout
# --------------------------------------------------------------------------------------
# Inside the recursions a vector is [n, ..., B] and a matrix is [n, n, ..., B]: the small
# state indices come first and the big batch last, so every elementwise op runs over long
# contiguous rows.  (Batched [B, n, n] matmuls on 2x2 matrices are several times slower:
# the per-matrix overhead dominates.)  The helpers below contract the leading indices;
# extra leading dimensions of x (e.g. samples) broadcast.


def _matvec(M: Tensor, x: Tensor) -> Tensor:
    """(M x)_i = sum_k M_ik x_k.   M [n, k, *b], x [..., k, *b] -> [..., n, *b]."""
    return (M * x.unsqueeze(-M.dim())).sum(-M.dim() + 1)


def _matmul(A: Tensor, B: Tensor) -> Tensor:
    """(A B)_ij = sum_k A_ik B_kj.   A [n, k, *b], B [k, m, *b] -> [n, m, *b]."""
    return (A.unsqueeze(2) * B.unsqueeze(0)).sum(1)


def _mT(A: Tensor) -> Tensor:
    return A.transpose(0, 1)


def _sym(A: Tensor) -> Tensor:
    return 0.5 * (A + _mT(A))


def _const_lmul(M: Tensor, X: Tensor) -> Tensor:
    """M X for a constant (unbatched) M [r, n] and X [n, *rest]: one GEMM."""
    return (M @ X.reshape(X.shape[0], -1)).reshape((M.shape[0],) + X.shape[1:])


def _const_congruence(FkronF: Tensor, P: Tensor) -> Tensor:
    """F P F^T via vec(F P F^T) = (F kron F) vec(P) (row-major vec): one GEMM."""
    return (FkronF @ P.reshape(FkronF.shape[0], -1)).reshape(P.shape)


def _solve_spd(A: Tensor, G: Tensor) -> Tensor:
    """A^{-1} G for batched symmetric positive-definite A [n, n, *b], G [n, m, *b].

    n = 1 and 2 (the two OSP designs) are written out; larger n falls back to LAPACK.
    """
    n = A.shape[0]
    if n == 1:
        return G / A
    if n == 2:
        a, b, d = A[0, 0], A[0, 1], A[1, 1]
        inv = torch.stack([torch.stack([d, -b]), torch.stack([-b, a])]) / (a * d - b * b)
        return _matmul(inv, G)
    perm = tuple(range(2, A.dim())) + (0, 1)
    inv_perm = (A.dim() - 2, A.dim() - 1) + tuple(range(A.dim() - 2))
    return torch.linalg.solve(A.permute(perm), G.permute(perm)).permute(inv_perm)


def _psd_sqrt(C: Tensor) -> Tensor:
    """L with L L^T = C for symmetric PSD C [n, n, *b], tolerating exact singularity.

    The backward-sampling conditional Cov(s_t | s_{t+1}) of the position-velocity model
    is singular (x_{t+1} = x_t + v_t dt holds exactly), so plain Cholesky would fail.
    For n = 2 this is Cholesky with the pivots clamped at 0 (a PSD matrix with a = 0 has
    b = 0, so dropping b / sqrt(a) there is exact); otherwise an eigendecomposition.
    """
    n = C.shape[0]
    if n == 1:
        return C.clamp_min(0.0).sqrt()
    if n == 2:
        a, b, d = C[0, 0].clamp_min(0.0), C[0, 1], C[1, 1]
        l11 = a.sqrt()
        l21 = torch.where(a > 0, b / l11, 0.0)
        l22 = (d - l21**2).clamp_min(0.0).sqrt()
        zero = torch.zeros_like(l11)
        return torch.stack([torch.stack([l11, zero]), torch.stack([l21, l22])])
    perm = tuple(range(2, C.dim())) + (0, 1)
    inv_perm = (C.dim() - 2, C.dim() - 1) + tuple(range(C.dim() - 2))
    evals, evecs = torch.linalg.eigh(C.permute(perm))
    return (evecs * evals.clamp_min(0.0).sqrt()[..., None, :]).permute(inv_perm)


def _to_internal_matrix(X: Tensor) -> Tensor:
    """User [..., n, n] broadcastable to [B, 2, n, n]  ->  [n, n, A|1, B|1]."""
    X = X.reshape((1,) * (4 - X.dim()) + X.shape)
    return X.permute(2, 3, 1, 0).contiguous()


# --------------------------------------------------------------------------------------
# The one filter
# --------------------------------------------------------------------------------------


@dataclass
class _History:
    """Filter output in the recursion's own layout; A = model.covariance_axes()."""

    mean: Tensor  # [T, n, 2, B]
    cov: Tensor  # [T, n, n, A, B]
    pred_mean: Tensor  # [T, n, 2, B]
    pred_cov: Tensor  # [T, n, n, A, B]
    log_likelihood: Tensor  # [B]


def _check_inputs(obs: Tensor, mask: Tensor) -> tuple[int, int]:
    if obs.dim() != 3 or obs.shape[-1] != NUM_AXES:
        raise ValueError(f"obs must be [B, T, 2], got {tuple(obs.shape)}")
    if obs.dtype != _DTYPE:
        raise TypeError("obs must be float64")
    if mask.shape != obs.shape[:2] or mask.dtype != torch.bool:
        raise ValueError("mask must be a bool tensor of shape [B, T]")
    return obs.shape[0], obs.shape[1]


def _first_observed(obs: Tensor, mask: Tensor) -> Tensor:
    """[B, 2] value at each pedestrian's first observed frame (0 if never observed)."""
    first = mask.to(torch.int8).argmax(dim=1)  # argmax returns the first maximum
    value = obs.gather(1, first[:, None, None].expand(-1, 1, NUM_AXES))[:, 0]
    return torch.where(mask.any(dim=1)[:, None], value, 0.0)


def _run_filter(
    model: LinearGaussianModel, obs: Tensor, mask: Tensor, keep_history: bool
) -> tuple[Tensor, _History | None]:
    """Forward pass.  Returns (log_likelihood [B], batch-last history or None).

    Predict:  m- = F m,  P- = F P F^T + Q             (skipped at t = 1: the prior)
    Update (only where observed), with a scalar observation per axis:
        S = H P- H^T + R,   k = P- H^T / S,   e = y - H m-
        m = m- + k e,       P = P- - S k k^T
        log p(y_t | y_{1:t-1}) = -1/2 (log 2 pi S + e^2 / S)
    The covariance update is the rank-one downdate, symmetric by construction; with the
    optimal gain it equals the Joseph form, and S >= R > 0 so nothing is ill-conditioned.
    """
    B, T = _check_inputs(obs, mask)
    n, A = model.state_dim, model.covariance_axes()
    F, h = model.F, model.H  # h [1, n]
    FkronF = torch.kron(F, F)

    # Masked frames may hold NaN; zero them so nothing can leak through torch.where.
    y = torch.where(mask[..., None], obs, 0.0).permute(1, 2, 0).contiguous()  # [T, 2, B]
    observed = mask.T.contiguous()  # [T, B]: broadcasts against [..., B] for free
    R = model.R.reshape((1,) * (3 - model.R.dim()) + model.R.shape)
    R = R.permute(1, 2, 0).contiguous()  # [T|1, A|1, B|1]
    Q = _to_internal_matrix(model.Q)  # [n, n, A|1, B|1]

    y_first = _first_observed(obs, mask).T  # [2, B]
    m = model.prior_mean[:, None, None] + model.prior_obs_gain[:, None, None] * y_first  # [n, 2, B]
    P = torch.broadcast_to(_to_internal_matrix(model.prior_cov), (n, n, A, B))
    log_lik = obs.new_zeros(B)

    hist = None
    if keep_history:
        hist = _History(
            mean=obs.new_empty(T, n, NUM_AXES, B),
            cov=obs.new_empty(T, n, n, A, B),
            pred_mean=obs.new_empty(T, n, NUM_AXES, B),
            pred_cov=obs.new_empty(T, n, n, A, B),
            log_likelihood=log_lik,
        )

    for t in range(T):
        if t > 0:
            m = _const_lmul(F, m)
            P = _const_congruence(FkronF, P) + Q
        if hist is not None:
            hist.pred_mean[t] = m
            hist.pred_cov[t] = P

        PHt = _const_lmul(h, P)[0]  # [n, A, B]  (P symmetric: H P = (P H^T)^T)
        S = _const_lmul(h, PHt)[0] + R[min(t, R.shape[0] - 1)]  # [A, B]
        e = y[t] - _const_lmul(h, m)[0]  # [2, B]
        k = PHt / S  # [n, A, B]

        o = observed[t]  # [B]
        m = torch.where(o, m + k * e, m)
        P = torch.where(o, P - PHt.unsqueeze(1) * k.unsqueeze(0), P)
        log_lik = log_lik + torch.where(o, -0.5 * (_LOG_2PI + S.log() + e**2 / S), 0.0).sum(0)

        if hist is not None:
            hist.mean[t] = m
            hist.cov[t] = P

    if hist is not None:
        hist.log_likelihood = log_lik
    return log_lik, hist


def _vectors_out(x: Tensor) -> Tensor:
    """[T, n, 2, B] -> [B, T, 2, n] (a view)."""
    return x.permute(3, 0, 2, 1)


def _matrices_out(x: Tensor) -> Tensor:
    """[T, n, n, A, B] -> [B, T, 2, n, n] (a view; a shared axis is expanded)."""
    x = x.permute(4, 0, 3, 1, 2)
    return x.expand(x.shape[:2] + (NUM_AXES,) + x.shape[3:])


def kalman_filter(model: LinearGaussianModel, obs: Tensor, mask: Tensor) -> FilterResult:
    """Batched Kalman filter.  obs [B, T, 2] float64, mask [B, T] bool.

    Masked frames (missing detections, frames with a candidate vehicle, the tail past a
    pedestrian's length) get the prediction step only.
    """
    _, f = _run_filter(model, obs, mask, keep_history=True)
    assert f is not None
    return FilterResult(
        mean=_vectors_out(f.mean),
        cov=_matrices_out(f.cov),
        pred_mean=_vectors_out(f.pred_mean),
        pred_cov=_matrices_out(f.pred_cov),
        log_likelihood=f.log_likelihood,
    )


def marginal_log_likelihood(model: LinearGaussianModel, obs: Tensor, mask: Tensor) -> Tensor:
    """[B] exact log p(observed frames); the filter's value without storing any history."""
    log_lik, _ = _run_filter(model, obs, mask, keep_history=False)
    return log_lik


# --------------------------------------------------------------------------------------
# Backward passes: RTS smoother and forward-filter backward-sample
# --------------------------------------------------------------------------------------


def _smoother_gain(F: Tensor, P_filt: Tensor, P_pred_next: Tensor) -> Tensor:
    """J_t = P_t F^T (P-_{t+1})^{-1}, computed as (P-^{-1} F P_t)^T (both symmetric)."""
    return _mT(_solve_spd(P_pred_next, _const_lmul(F, P_filt)))


def _run_smoother(model: LinearGaussianModel, f: _History) -> tuple[Tensor, Tensor, Tensor]:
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
        J = _smoother_gain(model.F, f.cov[t], f.pred_cov[t + 1])
        cross[t] = _matmul(Ps, _mT(J))
        ms = f.mean[t] + _matvec(J, ms - f.pred_mean[t + 1])
        Ps = _sym(f.cov[t] + _matmul(_matmul(J, Ps - f.pred_cov[t + 1]), _mT(J)))
        mean[t], cov[t] = ms, Ps
    return mean, cov, cross


def rts_smoother(model: LinearGaussianModel, obs: Tensor, mask: Tensor) -> SmootherResult:
    """Rauch-Tung-Striebel smoother: moments of s_t given every observed frame."""
    _, f = _run_filter(model, obs, mask, keep_history=True)
    assert f is not None
    mean, cov, cross = _run_smoother(model, f)
    return SmootherResult(
        mean=_vectors_out(mean),
        cov=_matrices_out(cov),
        cross_cov=_matrices_out(cross),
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
        s_t | s_{t+1} ~ N(m_t + J_t (s_{t+1} - m-_{t+1}),  P_t - J_t F P_t).
    The conditional covariance does not depend on the sample, so its square root is
    computed once per step and shared by all S samples.
    """
    _, f = _run_filter(model, obs, mask, keep_history=True)
    assert f is not None
    T, n, _, B = f.mean.shape
    out = obs.new_empty(T, num_samples, n, NUM_AXES, B)

    def noise() -> Tensor:
        return torch.randn(num_samples, n, NUM_AXES, B, dtype=_DTYPE, generator=generator)

    s = f.mean[T - 1] + _matvec(_psd_sqrt(f.cov[T - 1]), noise())  # [S, n, 2, B]
    out[T - 1] = s
    for t in range(T - 2, -1, -1):
        J = _smoother_gain(model.F, f.cov[t], f.pred_cov[t + 1])
        cond_cov = _sym(f.cov[t] - _matmul(J, _const_lmul(model.F, f.cov[t])))
        s = f.mean[t] + _matvec(J, s - f.pred_mean[t + 1]) + _matvec(_psd_sqrt(cond_cov), noise())
        out[t] = s
    return out.permute(1, 4, 0, 3, 2)


# --------------------------------------------------------------------------------------
# Estimating sigma_v (Section III-C)
# --------------------------------------------------------------------------------------

_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0  # 0.618...: golden-section shrink factor
_PHI = 1.0 + _INV_PHI  # 1.618...: bracket growth factor (keeps the middle point golden)


def _last_observed(mask: Tensor) -> Tensor:
    """[B] index of each pedestrian's last observed frame, -1 if never observed."""
    T = mask.shape[1]
    last = T - 1 - mask.flip(1).to(torch.int8).argmax(dim=1)
    return torch.where(mask.any(dim=1), last, -1)


def _maximise_log_scale(
    f, u0: float, step: float, tol: float, max_iter: int, u_min: float, u_max: float
) -> tuple[float, float, int, bool]:
    """Maximise f(u) by bracketing then golden-section search.  Returns (u, f(u), iters, ok).

    Bracketing walks uphill with steps growing by phi until f drops, giving
    a < b < c (or reversed) with f(b) >= f(a), f(c).  Golden-section keeps such a
    triple at every iteration and shrinks |c - a| by 1/phi, so after k iterations a
    local maximum lies within |c - a| = O(phi^-k) of b: convergence is guaranteed for
    any continuous f.  ``ok`` is False if the maximum is at a search bound or
    max_iter ran out.
    """
    def clamp(u: float) -> float:
        return min(max(u, u_min), u_max)

    a, b = u0, clamp(u0 + step)
    fa, fb = f(a), f(b)
    if fb < fa:  # walk in the uphill direction
        a, b, fa, fb = b, a, fb, fa
    while True:
        c = clamp(b + _PHI * (b - a))
        fc = f(c)
        if fc <= fb:
            break
        if c in (u_min, u_max):  # still rising at a bound: the maximum is on it
            return c, fc, 0, False
        a, b, fa, fb = b, c, fb, fc
    if c == b:  # b sits on a bound and c could not move past it
        return b, fb, 0, False

    it = 0
    while abs(c - a) > 2.0 * tol and it < max_iter:
        it += 1
        # Probe the larger of the two sub-intervals at its golden point.
        if abs(c - b) > abs(b - a):
            x = b + (1.0 - _INV_PHI) * (c - b)
            fx = f(x)
            if fx > fb:
                a, b, fb = b, x, fx
            else:
                c = x
        else:
            x = b - (1.0 - _INV_PHI) * (b - a)
            fx = f(x)
            if fx > fb:
                c, b, fb = b, x, fx
            else:
                a = x
    return b, fb, it, abs(c - a) <= 2.0 * tol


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
    _, f = _run_filter(model, obs, mask, keep_history=True)
    assert f is not None
    mean, cov, cross = _run_smoother(model, f)
    v = 1  # index of the velocity in the state (x, v)
    dm = mean[1:, v] - mean[:-1, v]  # [T-1, 2, B]
    var = cov[1:, v, v] + cov[:-1, v, v] - 2.0 * cross[:, v, v]  # [T-1, A, B]
    e_dv2 = dm**2 + var  # [T-1, 2, B]
    T = obs.shape[1]
    t_next = torch.arange(1, T)[:, None]  # transition into frame t_next
    counted = (t_next <= _last_observed(mask)[None, :]).to(_DTYPE)  # [T-1, B]
    n_terms = NUM_AXES * counted.sum()
    if n_terms == 0:
        raise ValueError("no pedestrian has a transition before its last observed frame")
    sigma_v2 = (e_dv2 * counted[:, None, :]).sum() / n_terms
    return math.sqrt(sigma_v2.item()), f.log_likelihood.sum().item()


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
    prior_vel_sd: float = 2.0,
) -> SigmaVFit:
    """Maximum-likelihood sigma_v of the position-velocity model, all pedestrians jointly.

    The objective is L(sigma_v) = sum_b log p(observed xhat_b | sigma_v, sigma_x).

    method="ml": bracketed golden-section search over log sigma_v (one batched filter
        pass per evaluation); stops when the bracket is narrower than 2 tol in
        log sigma_v, i.e. sigma_v is known to relative precision ~tol.
    method="em": EM with the closed-form Q update (see _em_sigma_v_update); stops when
        |log sigma_v| changes by less than tol.  EM is monotone in L but converges only
        linearly, so it is slower; it is here as an independent check.

    ``std_error`` is the observed-information standard error, from a central second
    difference of L in log sigma_v.
    """
    _check_inputs(obs, mask)

    def total_log_lik(sigma_v: float) -> float:
        model = position_velocity_model(sigma_x, sigma_v, dt, prior_pos_var_factor, prior_vel_sd)
        return marginal_log_likelihood(model, obs, mask).sum().item()

    history: list[tuple[float, float]] = []
    if method == "ml":

        def f(u: float) -> float:
            val = total_log_lik(math.exp(u))
            history.append((math.exp(u), val))
            return val

        u, best, n_iter, converged = _maximise_log_scale(
            f, math.log(init), step=0.5, tol=tol, max_iter=max_iter,
            u_min=math.log(1e-8), u_max=math.log(1e3),
        )
        sigma_v = math.exp(u)
    elif method == "em":
        sigma_v, converged, n_iter = init, False, 0
        while n_iter < max_iter:
            model = position_velocity_model(sigma_x, sigma_v, dt, prior_pos_var_factor, prior_vel_sd)
            new_sigma_v, log_lik = _em_sigma_v_update(model, obs, mask)
            history.append((sigma_v, log_lik))
            n_iter += 1
            step = abs(math.log(new_sigma_v) - math.log(sigma_v))
            sigma_v = new_sigma_v
            if step < tol:
                converged = True
                break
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
