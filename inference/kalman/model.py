"""The linear-Gaussian models of OSP's velocities (position-velocity and anchored velocity-only), the
result types, the finite-difference velocities (``inference.kalman``'s docstring has the models)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from osp_pyro.model import V0_SCALE

NUM_AXES = 2
LOG_2PI = math.log(2.0 * math.pi)
DTYPE = torch.float64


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
            if getattr(self, name).dtype != DTYPE:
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
    return torch.as_tensor(x, dtype=DTYPE)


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
    F = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=DTYPE)
    # The position row of Q is exactly zero: position is a deterministic integral.
    e_vv = torch.tensor([[0.0, 0.0], [0.0, 1.0]], dtype=DTYPE)
    e_xx = torch.tensor([[1.0, 0.0], [0.0, 0.0]], dtype=DTYPE)
    Q = var_v[..., None, None] * e_vv
    prior_cov = prior_pos_var_factor * var_x[..., None, None] * e_xx + prior_vel_sd**2 * e_vv
    # R must broadcast against [B, T, 2]: put the per-pedestrian [B, 2] shape around T.
    R = var_x.unsqueeze(-2) if var_x.dim() >= 2 else var_x
    return LinearGaussianModel(
        F=F,
        Q=Q,
        H=torch.tensor([[1.0, 0.0]], dtype=DTYPE),
        R=R,
        prior_mean=torch.zeros(2, dtype=DTYPE),
        prior_cov=prior_cov,
        prior_obs_gain=torch.tensor([1.0, 0.0], dtype=DTYPE),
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
        F=torch.ones(1, 1, dtype=DTYPE),
        Q=(sigma_v**2)[..., None, None],
        H=torch.ones(1, 1, dtype=DTYPE),
        R=obs_sd**2,
        prior_mean=torch.full((1,), prior_vel_mean, dtype=DTYPE),
        prior_cov=torch.full((1, 1), prior_vel_sd**2, dtype=DTYPE),
        prior_obs_gain=torch.zeros(1, dtype=DTYPE),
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
