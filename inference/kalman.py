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
    x_1 ~ N(xhat_first, 100 sigma_x^2),   v_1 ~ N(0, V0_SCALE^2)   (independent; osp_pyro.model.V0_SCALE = 2 m/s)

``xhat_first`` is the pedestrian's first *observed* position on that axis.  The prior
sits on the state at frame index 0 even when that frame is masked (then the filtered
moments of the leading masked frames already "know" ``xhat_first``: the anchor is not
causal).  Because the prior mean is read from the data, the log-likelihood reported is
``log p(observed xhat | prior)``, computed exactly.  When the first observed frame is
frame 0 it contributes ``log N(0; 0, 101 sigma_x^2)`` per axis, a constant that does not
depend on ``sigma_v`` and so does not bias :func:`fit_sigma_v`.

The anchored (velocity-only) model
----------------------------------
The importance sampler conditions on positions and works with finite-difference
velocities ``y_t = (xhat_{t+1} - xhat_t) / dt``.  Since ``x_{t+1} - x_t = v_t dt``
exactly, ``y_t = v_t + noise``, which we model as ``v_t = v_{t-1} + N(0, sigma_v^2)``,
``y_t = v_t + N(0, r^2)``, ``v_1 ~ N(0, V0_SCALE^2)``.  (The true differencing noise has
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

Speed note: each time step is ~30 small ops, memory-bound.  For B = 70,000, T = 30 one
likelihood pass takes ~0.2 s on one core.  Intra-op threading gains at most ~1.7x on two
idle cores but is 10x *slower* when the cores are shared with other work (OpenMP
barriers), so callers doing many passes should consider ``torch.set_num_threads(1)``;
this module does not touch the global setting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from osp_pyro.model import V0_SCALE

from inference.optim import maximise_1d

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
    "BackwardGains",
    "backward_gains",
    "backward_deviations",
    "fit_sigma_v",
    "class_covariance",
    "class_log_evidence",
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
    prior_vel_sd: float = V0_SCALE,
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
    prior_vel_sd: float = V0_SCALE,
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
    n_iter: int  # likelihood evaluations (ml) or EM steps (em)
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
    k_dim = -(M.dim() - 1)  # the k index of x, counted from the right
    out = M[:, 0] * x.select(k_dim, 0).unsqueeze(k_dim)
    for k in range(1, M.shape[1]):  # n is tiny: unrolled sums beat a broadcast-and-reduce
        out = out + M[:, k] * x.select(k_dim, k).unsqueeze(k_dim)
    return out


def _matmul(A: Tensor, B: Tensor) -> Tensor:
    """(A B)_ij = sum_k A_ik B_kj.   A [n, k, *b], B [k, m, *b] -> [n, m, *b]."""
    out = A[:, 0].unsqueeze(1) * B[0].unsqueeze(0)
    for k in range(1, A.shape[1]):
        out = out + A[:, k].unsqueeze(1) * B[k].unsqueeze(0)
    return out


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
    if n == 2:  # Cramer's rule
        a, b, d = A[0, 0], A[0, 1], A[1, 1]
        det = a * d - b * b
        return torch.stack([d * G[0] - b * G[1], a * G[1] - b * G[0]]) / det
    perm = tuple(range(2, A.dim())) + (0, 1)
    inv_perm = (A.dim() - 2, A.dim() - 1) + tuple(range(A.dim() - 2))
    return torch.linalg.solve(A.permute(perm), G.permute(perm)).permute(inv_perm)


def _psd_sqrt(C: Tensor) -> Tensor:
    """L with L L^T = C for symmetric PSD C [n, n, *b], tolerating exact singularity.

    Needed for singular matrices such as the position-velocity Q = diag(0, sigma_v^2).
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


def _row_factor(M: Tensor) -> Tensor:
    """Lower-triangular L [n, n, *b] with L L^T = M M^T, for M [n, k, *b], without forming M M^T.

    Gram-Schmidt on the rows of M (M = L W with orthonormal rows W), i.e. an LQ
    decomposition.  When M M^T is singular the dependent rows leave residuals of size
    eps |M| rather than the sqrt(eps) |M| a factorisation of the rounded product gives.
    """
    n = M.shape[0]
    L = M.new_zeros((n, n) + M.shape[2:])
    basis: list[Tensor] = []
    for i in range(n):
        r = M[i]
        for j, w in enumerate(basis):
            L[i, j] = (r * w).sum(0)
            r = r - L[i, j] * w
        norm = (r * r).sum(0).sqrt()
        L[i, i] = norm
        basis.append(torch.where(norm > 0, r / norm, 0.0))
    return L


def _to_internal_matrix(X: Tensor) -> Tensor:
    """User [..., n, n] broadcastable to [B, 2, n, n]  ->  [n, n, A|1, B|1]."""
    X = X.reshape((1,) * (4 - X.dim()) + X.shape)
    return X.permute(2, 3, 1, 0).contiguous()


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
        return _Dynamics(model.F, torch.kron(model.F, model.F), _to_internal_matrix(model.Q))

    def predict(self, m: Tensor, P: Tensor) -> tuple[Tensor, Tensor]:
        """m- = F m,  P- = F P F^T + Q (symmetrised)."""
        return _const_lmul(self.F, m), _sym(_const_congruence(self.FkronF, P) + self.Q)


@dataclass
class _History:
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
    The covariance update is the rank-one downdate, computed exactly symmetric (and the
    prediction is symmetrised).  For the optimal gain it equals the Joseph form
    algebraically; its only cancellation is in the observed direction, where
    H P H^T = R H P- H^T / S is formed with relative error ~eps S / R, harmless unless
    R is below ~1e-12 of the predicted observation variance.
    """
    B, T = _check_inputs(obs, mask)
    n, A = model.state_dim, model.covariance_axes()
    h = model.H  # [1, n]
    dynamics = _Dynamics.of(model)

    # Masked frames get a zero gain rather than a torch.where: x + 0 * d == x exactly,
    # and it is several times cheaper.  Their values may be NaN, so zero them first.
    observed = mask.T.contiguous()  # [T, B]
    y = obs.permute(1, 2, 0).contiguous()  # [T, 2, B]
    y.masked_fill_(~observed[:, None, :], 0.0)
    obs_weight = observed.to(_DTYPE)  # [T, B]
    R = model.R.reshape((1,) * (3 - model.R.dim()) + model.R.shape)
    R = R.permute(1, 2, 0).contiguous()  # [T|1, A|1, B|1]

    y_first = _first_observed(obs, mask).T  # [2, B]
    m = model.prior_mean[:, None, None] + model.prior_obs_gain[:, None, None] * y_first  # [n, 2, B]
    P = torch.broadcast_to(_to_internal_matrix(model.prior_cov), (n, n, A, B))
    log_lik = obs.new_zeros(B)

    hist = None
    if keep_history:
        hist = _History(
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

        PHt = _const_lmul(h, P)[0]  # [n, A, B]  (P symmetric: H P = (P H^T)^T)
        S = _const_lmul(h, PHt)[0] + R[min(t, R.shape[0] - 1)]  # [A, B]
        e = y[t] - _const_lmul(h, m)[0]  # [2, B]
        g = obs_weight[t] / S  # [A, B]: 1/S where observed, 0 where masked
        m = m + PHt * (g * e)  # m + k e with k = P H^T / S
        # P - S k k^T, as an outer product scaled once so that it stays exactly symmetric.
        P = P - (PHt.unsqueeze(1) * PHt.unsqueeze(0)) * g
        log_lik = log_lik - 0.5 * obs_weight[t] * (_LOG_2PI + S.log() + e**2 / S).sum(0)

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
    pred_mean, pred_cov = torch.empty_like(f.mean), torch.empty_like(f.cov)
    for t in range(f.mean.shape[0]):
        pred_mean[t], pred_cov[t] = f.predicted(t)
    return FilterResult(
        mean=_vectors_out(f.mean),
        cov=_matrices_out(f.cov),
        pred_mean=_vectors_out(pred_mean),
        pred_cov=_matrices_out(pred_cov),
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
        m_pred, P_pred = f.predicted(t + 1)
        J = _smoother_gain(model.F, f.cov[t], P_pred)
        cross[t] = _matmul(Ps, _mT(J))
        ms = f.mean[t] + _matvec(J, ms - m_pred)
        Ps = _sym(f.cov[t] + _matmul(_matmul(J, Ps - P_pred), _mT(J)))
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
    _, f = _run_filter(model, obs, mask, keep_history=True)
    assert f is not None
    T, n, _, B = f.mean.shape
    F = model.F
    eye = torch.eye(n, dtype=_DTYPE)[:, :, None, None]
    L_Q = _psd_sqrt(f.dynamics.Q)
    out = obs.new_empty(T, num_samples, n, NUM_AXES, B)

    def noise() -> Tensor:
        return torch.randn(num_samples, n, NUM_AXES, B, dtype=_DTYPE, generator=generator)

    s = f.mean[T - 1] + _matvec(_psd_sqrt(f.cov[T - 1]), noise())  # [S, n, 2, B]
    out[T - 1] = s
    for t in range(T - 2, -1, -1):
        m_pred, P_pred = f.predicted(t + 1)
        J = _smoother_gain(F, f.cov[t], P_pred)
        I_JF = eye - _matmul(J, F[:, :, None, None])
        M = torch.cat(torch.broadcast_tensors(_matmul(I_JF, _psd_sqrt(f.cov[t])), _matmul(J, L_Q)), dim=1)
        s = f.mean[t] + _matvec(J, s - m_pred) + _matvec(_row_factor(M), noise())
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
    f = kalman_filter(model, torch.zeros(*mask.shape, NUM_AXES, dtype=_DTYPE), mask)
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


def class_log_evidence(y: Tensor, sigmas: Tensor, obs_sd: float, outer: Tensor | None = None) -> Tensor:
    """[B, J] log N(y; 0, C_c + obs_sd^2 I), both axes, for the random-walk sds ``sigmas`` [J] (y [B, m, 2]).

    ``outer``: optional [B, m * m] flattened sum over axes of y y^T (the quadratic forms are then one matvec)."""
    B, m, _ = y.shape
    if outer is None:
        outer = torch.einsum("bic,bjc->bij", y, y).reshape(B, m * m)
    out = []
    for sigma in sigmas:
        L = torch.linalg.cholesky(class_covariance(m, sigma) + obs_sd ** 2 * torch.eye(m, dtype=torch.float64))
        quad = outer @ torch.cholesky_inverse(L).reshape(-1)
        out.append(-0.5 * quad - 2 * torch.log(torch.diagonal(L)).sum() - m * math.log(2 * math.pi))
    return torch.stack(out, -1)
