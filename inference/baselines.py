"""The baselines: the paper's constant velocity, a recent-velocity variant and a Kalman constant velocity.

``cv`` (the paper's): last observed position plus the *mean* of the 29
observed one-step displacements, per step. ``cv-recent``: the mean of the
last ``m`` displacements (``config.options["m"]``, default 10). ``kalman-cv``:
a Kalman filter of the random-walk velocity model, then its predictive mean.

``tune(method, windows, config)`` is the one place where a baseline's own
quantity is chosen from data (``TUNED``): cv-recent's ``m`` minimising the
mean E[d] over 1..5 s (``cv_recent_errors``), kalman-cv's ML ``sigma_v`` on
the observed frames. Leave-clips-out evaluation calls it per fold with the
training clips' windows only (``inference.crossval.fold_config``); an option
given explicitly is never overridden.
"""
from __future__ import annotations

import torch

from osp_pyro.data import Windows
from osp_pyro.geometry import constant_velocity
from inference.types import HORIZON_STEPS
from inference.types import Prediction, PredictConfig

TUNED = {"cv-recent": "m", "kalman-cv": "sigma_v"}      # method -> the option ``tune`` chooses


def deterministic(pred: torch.Tensor) -> Prediction:
    return Prediction(samples=pred[:, None], weights=torch.ones(pred.shape[0], 1, dtype=pred.dtype))


def predict_cv(windows: Windows, params, config: PredictConfig) -> Prediction:
    return deterministic(constant_velocity(windows.observed, windows.n_pred))


def predict_cv_recent(windows: Windows, params, config: PredictConfig) -> Prediction:
    return deterministic(constant_velocity(windows.observed, windows.n_pred, int(config.options.get("m", 10))))


def kalman_cv_sigma_v(windows: Windows, sigma_x: float = 0.05) -> float:
    """Maximum-likelihood sigma_v of the random-walk velocity model on the *observed* frames only."""
    from inference.kalman import fit_sigma_v
    mask = torch.ones(windows.observed.shape[:2], dtype=torch.bool)
    return fit_sigma_v(windows.observed, mask, sigma_x, windows.dt).sigma_v


def cv_recent_errors(windows: Windows, chunk_size: int = 8192) -> torch.Tensor:
    """[n_obs - 1]: cv-recent's mean E[d] over the horizons 1..5 s for m = 1 .. n_obs - 1 (entry m - 1).

    Every m at once: the mean of the last m displacements is a cumulative sum of the reversed
    displacements. Each pedestrian-window counts once, as in every metric here.
    """
    if len(windows) == 0:
        raise ValueError("cv_recent_errors: no windows to choose m on")
    h = torch.tensor([s for s in HORIZON_STEPS if s <= windows.n_pred])
    total = torch.zeros(windows.n_obs - 1, dtype=torch.float64)
    for c in windows.chunks(chunk_size):
        obs, fut = c.observed.to(torch.float64), c.future.to(torch.float64)
        steps = (obs[:, 1:] - obs[:, :-1]).flip(1)                                   # most recent first
        vel = steps.cumsum(1) / torch.arange(1, steps.shape[1] + 1, dtype=obs.dtype)[:, None]   # [b, M, 2]
        pred = obs[:, -1, None, None] + h.to(obs.dtype)[None, None, :, None] * vel[:, :, None]  # [b, M, H, 2]
        total += (pred - fut[:, None, h - 1]).norm(dim=-1).mean(-1).sum(0)
    return total / len(windows)


def tune(method: str, windows: Windows, config: PredictConfig) -> PredictConfig:
    """``config`` with ``method``'s own quantity (``TUNED``) chosen on ``windows``; unchanged otherwise.

    Callers pass training windows only: cv-recent's criterion uses their future frames.
    """
    key = TUNED.get(method)
    if key is None or key in config.options:
        return config
    if len(windows) == 0:
        raise ValueError(f"tune({method!r}): no training windows")
    if method == "cv-recent":
        return config.with_options(m=int(cv_recent_errors(windows).argmin()) + 1)
    return config.with_options(sigma_v=kalman_cv_sigma_v(windows, float(config.options.get("sigma_x", 0.05))))


def predict_kalman_cv(windows: Windows, params, config: PredictConfig) -> Prediction:
    """Kalman constant velocity: filter (x, v) over the observed window, then predict forward.

    The model is OSP's with yielding off (``kalman.position_velocity_model``).
    ``options``: ``sigma_v`` (default: ``params.sigma_v`` if given, else the ML
    value on the observed frames of these windows; the CLI fits it once with
    ``tune``, on all windows or per fold on the training clips, so that it does
    not depend on the batch), ``sigma_x`` (0.05 m),
    ``samples`` (False: the deterministic predictive mean; True:
    ``config.n_samples`` equally weighted draws of the predictive distribution).
    """
    from inference.kalman import kalman_filter, position_velocity_model
    from inference.util.noise import NoiseBank, window_keys
    opts = config.options
    sigma_x = float(opts.get("sigma_x", 0.05))
    sigma_v = opts.get("sigma_v") or (params.sigma_v if params is not None else kalman_cv_sigma_v(windows, sigma_x))
    dt, n_pred = windows.dt, windows.n_pred
    mask = torch.ones(windows.observed.shape[:2], dtype=torch.bool)
    f = kalman_filter(position_velocity_model(sigma_x, float(sigma_v), dt), windows.observed, mask)
    x0, v0 = f.mean[:, -1, :, 0], f.mean[:, -1, :, 1]                    # [B, 2]
    k = torch.arange(1, n_pred + 1, dtype=x0.dtype)
    mean = x0[:, None] + k[None, :, None] * dt * v0[:, None]             # [B, n_pred, 2]
    if not opts.get("samples", False):
        return deterministic(mean)
    # Draw the filtered state at the last observed frame, then the random walk forward.
    K = config.n_samples
    bank = NoiseBank.create(config.seed, n_pred + 2, 2)
    eps, _ = bank.draw(window_keys(windows.index), K)                   # [B, K, n_pred + 2, 2]
    cov = f.cov[:, -1]                                                   # [B, 2 axes, 2, 2]
    chol = torch.linalg.cholesky(cov + 1e-12 * torch.eye(2, dtype=cov.dtype))
    state = torch.stack([x0, v0], -1)[:, None] + \
        (chol[:, None] @ eps[:, :, :2].transpose(-1, -2)[..., None]).squeeze(-1)  # [B, K, 2 axes, 2]
    v = state[..., 1][:, :, None] + float(sigma_v) * eps[:, :, 2:].cumsum(2)      # v_30 .. v_78 path
    v = torch.cat([state[..., 1][:, :, None], v[:, :, :-1]], 2)         # velocity used by each step
    samples = state[..., 0][:, :, None] + dt * v.cumsum(2)
    weights = torch.full(samples.shape[:2], 1.0 / K, dtype=samples.dtype)
    return Prediction(samples=samples, weights=weights, ess=torch.full((len(windows),), float(K)))
