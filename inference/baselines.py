"""The baselines: the paper's constant velocity, a recent-velocity variant, their Gaussian versions and a Kalman
constant velocity.

``cv`` (the paper's): last observed position plus the *mean* of the 29
observed one-step displacements, per step. ``cv-recent``: the mean of the
last ``m`` displacements (``config.options["m"]``, default 10). Both are point
forecasts (K = 1): the proper scores rate them as point masses.

``cv-gauss`` / ``cv-recent-gauss``: the same point forecast plus an isotropic
Gaussian of sd ``sigma_t`` per predicted step, as ``config.n_samples`` keyed
draws, so that the probabilistic comparison is fair. ``sigma`` (option, [n_pred]
or one number) is fitted by ``tune`` on training windows (the ML spread of the
method's own errors at every step); without it, on the observed frames only
(``random_walk_position_sd``).

``kalman-cv``: a Kalman filter of the random-walk velocity model, then
``config.n_samples`` draws of its posterior predictive of the recorded positions
(option ``samples=False``: the predictive mean only).

``tune(method, windows, config)`` is the one place where a baseline's own
quantities are chosen from data (``TUNED``): cv-recent's ``m`` minimising the
mean E[d] over 1..5 s (``cv_recent_errors``), the Gaussian versions' ``sigma``
(``cv_step_sd``), kalman-cv's ML ``sigma_v`` on the observed frames.
Leave-clips-out evaluation calls it per fold with the training clips' windows
only (``inference.evaluation.crossval.fold_config``); an option given explicitly is never
overridden.
"""
from __future__ import annotations

import torch

from inference.optim import best_gaussian_sigma
from inference.options import SIGMA_X, CvGaussOptions, CvRecentGaussOptions, CvRecentOptions, KalmanCvOptions
from inference.types import HORIZON_STEPS, PredictConfig, Prediction
from osp_pyro.data import Windows
from osp_pyro.geometry import constant_velocity

# method -> the options ``tune`` chooses, in order (cv-recent-gauss: m first, then the spread of that m's errors)
TUNED = {"cv-recent": ("m",), "kalman-cv": ("sigma_v",), "cv-gauss": ("sigma",), "cv-recent-gauss": ("m", "sigma")}


def deterministic(pred: torch.Tensor) -> Prediction:
    return Prediction(samples=pred[:, None], weights=torch.ones(pred.shape[0], 1, dtype=pred.dtype))


def predict_cv(windows: Windows, params, config: PredictConfig) -> Prediction:
    return deterministic(constant_velocity(windows.observed, windows.n_pred))


def predict_cv_recent(windows: Windows, params, config: PredictConfig) -> Prediction:
    return deterministic(constant_velocity(windows.observed, windows.n_pred, CvRecentOptions.of(config).m))


def random_walk_position_sd(sigma_v: float, sigma_x: float, dt: float, n_obs: int, n_pred: int) -> torch.Tensor:
    """[n_pred]: sd per axis of a recorded position 1..n_pred steps past the window, under the random-walk velocity
    model (``kalman.position_velocity_model``) filtered on ``n_obs`` fully observed frames.

    The filter's covariance never depends on the positions, only on the mask, so this is one number per step for
    every window: the last filtered covariance P propagated by P <- F P F' + Q, plus the recording noise sigma_x^2.
    """
    from inference.kalman import kalman_filter, position_velocity_model
    model = position_velocity_model(sigma_x, float(sigma_v), dt)
    f = kalman_filter(model, torch.zeros(1, n_obs, 2, dtype=torch.float64), torch.ones(1, n_obs, dtype=torch.bool))
    P = f.cov[0, -1, 0]                                                           # [2, 2] (x, v) of one axis
    F = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=torch.float64)
    Q = torch.tensor([[0.0, 0.0], [0.0, float(sigma_v) ** 2]], dtype=torch.float64)
    out = []
    for _ in range(n_pred):
        P = F @ P @ F.T + Q
        out.append(P[0, 0] + sigma_x**2)
    return torch.stack(out).sqrt()


def cv_step_sd(windows: Windows, m: int | None = None, chunk_size: int = 8192) -> torch.Tensor:
    """[n_pred]: the maximum-likelihood isotropic sd of ``constant_velocity(m)``'s error at every predicted step,
    sqrt(mean_i |err_it|^2 / 2) (``optim.best_gaussian_sigma``). Uses the windows' *future* frames: callers pass
    training windows only (``tune``)."""
    if len(windows) == 0:
        raise ValueError("cv_step_sd: no windows to fit the spread on")
    se = [((constant_velocity(c.observed.double(), c.n_pred, m) - c.future.double()) ** 2).sum(-1)
          for c in windows.chunks(chunk_size)]                                    # [b, n_pred] each
    return best_gaussian_sigma(torch.cat(se))


def gauss_sigma(windows: Windows, config: PredictConfig) -> torch.Tensor:
    """[n_pred]: the Gaussian baselines' sd per step: option ``sigma`` (a number or one per step) if given
    (``tune`` fits it on training clips), else from the observed frames alone.

    Observed frames only (no ``--params cv:K``): no future frame of any window may shape the spread, so an
    error law of the future cannot be measured, only modelled. The random-walk velocity model is the one whose
    scale is identifiable from 3 s of positions (ML ``sigma_v``, as kalman-cv's, option ``sigma_v`` or fitted
    on these windows' observed frames) and it states how the spread grows with the horizon (~ t^1.5), which
    fitting the h-step CV error inside the observed 3 s (h <= 15 steps with half the frames) and extrapolating
    to 50 steps would have to guess. So the sd is ``random_walk_position_sd``: the Kalman forecast's spread,
    put around CV's mean.
    """
    opts = CvGaussOptions.of(config)
    if opts.sigma is not None:
        sigma = torch.tensor(opts.sigma, dtype=torch.float64)
        if len(sigma) == 1:
            sigma = sigma.expand(windows.n_pred)
        if len(sigma) != windows.n_pred:
            raise ValueError(f"option sigma: one positive sd or {windows.n_pred} (one per predicted step), "
                             f"got {len(sigma)}")
        return sigma
    sigma_v = opts.sigma_v or kalman_cv_sigma_v(windows, opts.sigma_x)
    return random_walk_position_sd(float(sigma_v), opts.sigma_x, windows.dt, windows.n_obs, windows.n_pred)


def gaussian_samples(mean: torch.Tensor, sigma: torch.Tensor, windows: Windows, config: PredictConfig) -> Prediction:
    """``config.n_samples`` equally weighted draws mean_t + sigma_t z (mean [B, n_pred, 2], sigma [n_pred]).

    One standard normal 2-vector z per sample for the whole path: each draw is a forecast off by a fixed
    direction that grows with sigma_t (as a velocity error does), so every step's marginal is N(mean_t,
    sigma_t^2 I) and the paths stay smooth. z is keyed by window (``inference.util.noise``): a window's samples do
    not depend on the batch it is predicted in.
    """
    from inference.util.noise import NoiseBank, window_keys
    K = config.n_samples
    z, _ = NoiseBank.create(config.seed, 1, 2).draw(window_keys(windows.index), K)     # [B, K, 1, 2]
    samples = mean[:, None] + sigma.to(mean.dtype)[None, None, :, None] * z.to(mean.dtype)
    weights = torch.full(samples.shape[:2], 1.0 / K, dtype=torch.float64)
    return Prediction(samples=samples, weights=weights, ess=torch.full((len(windows),), float(K)))


def predict_cv_gauss(windows: Windows, params, config: PredictConfig) -> Prediction:
    """cv's forecast with the Gaussian spread ``gauss_sigma``."""
    return gaussian_samples(constant_velocity(windows.observed, windows.n_pred), gauss_sigma(windows, config),
                            windows, config)


def predict_cv_recent_gauss(windows: Windows, params, config: PredictConfig) -> Prediction:
    """cv-recent's forecast (option ``m``) with the Gaussian spread ``gauss_sigma``."""
    mean = constant_velocity(windows.observed, windows.n_pred, CvRecentGaussOptions.of(config).m)
    return gaussian_samples(mean, gauss_sigma(windows, config), windows, config)


def kalman_cv_sigma_v(windows: Windows, sigma_x: float = SIGMA_X) -> float:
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
    """``config`` with ``method``'s own quantities (``TUNED``) chosen on ``windows``; unchanged otherwise.

    Callers pass training windows only: cv-recent's m and the Gaussian versions' sigma use their future frames.
    """
    for key in TUNED.get(method, ()):
        if key in config.options:
            continue
        if len(windows) == 0:
            raise ValueError(f"tune({method!r}): no training windows")
        if key == "m":
            config = config.with_options(m=int(cv_recent_errors(windows).argmin()) + 1)
        elif key == "sigma":
            m = CvRecentGaussOptions.of(config).m if method == "cv-recent-gauss" else None
            config = config.with_options(sigma=cv_step_sd(windows, m).tolist())
        else:
            config = config.with_options(
                sigma_v=kalman_cv_sigma_v(windows, KalmanCvOptions.of(config).sigma_x))
    return config


def predict_kalman_cv(windows: Windows, params, config: PredictConfig) -> Prediction:
    """Kalman constant velocity: filter (x, v) over the observed window, then predict forward.

    The model is OSP's with yielding off (``kalman.position_velocity_model``).
    ``options``: ``sigma_v`` (default: the ML value on the observed frames of
    these windows; it takes no OSP parameters; the CLI fits it once with
    ``tune``, on all windows or per fold on the training clips, so that it does
    not depend on the batch), ``sigma_x`` (0.05 m),
    ``samples`` (default True: ``config.n_samples`` equally weighted draws of the
    posterior predictive of the recorded positions, which the proper scores need;
    False: the deterministic predictive mean, a point mass).

    A draw: the filtered (x, v) at the last observed frame, the velocity's random
    walk forward, and the recording noise N(0, sigma_x^2) of each future position
    (the truths are recordings, which the model says carry that noise). Keyed by
    window (``inference.util.noise``), so independent of the batch.
    """
    from inference.kalman import kalman_filter, position_velocity_model
    from inference.util.noise import NoiseBank, window_keys
    opts = KalmanCvOptions.of(config)
    sigma_x = opts.sigma_x
    sigma_v = opts.sigma_v or kalman_cv_sigma_v(windows, sigma_x)
    dt, n_pred = windows.dt, windows.n_pred
    mask = torch.ones(windows.observed.shape[:2], dtype=torch.bool)
    f = kalman_filter(position_velocity_model(sigma_x, float(sigma_v), dt), windows.observed, mask)
    x0, v0 = f.mean[:, -1, :, 0], f.mean[:, -1, :, 1]                    # [B, 2]
    k = torch.arange(1, n_pred + 1, dtype=x0.dtype)
    mean = x0[:, None] + k[None, :, None] * dt * v0[:, None]             # [B, n_pred, 2]
    if not opts.samples:
        return deterministic(mean)
    # Draw the filtered state at the last observed frame, then the random walk forward, then the recording noise.
    K = config.n_samples
    bank = NoiseBank.create(config.seed, 2 * n_pred + 2, 2)
    eps, _ = bank.draw(window_keys(windows.index), K)                   # [B, K, 2 n_pred + 2, 2]
    cov = f.cov[:, -1]                                                   # [B, 2 axes, 2, 2]
    chol = torch.linalg.cholesky(cov + 1e-12 * torch.eye(2, dtype=cov.dtype))
    state = torch.stack([x0, v0], -1)[:, None] + \
        (chol[:, None] @ eps[:, :, :2].transpose(-1, -2)[..., None]).squeeze(-1)  # [B, K, 2 axes, 2]
    v = state[..., 1][:, :, None] + float(sigma_v) * eps[:, :, 2:n_pred + 2].cumsum(2)   # v_30 .. v_79 path
    v = torch.cat([state[..., 1][:, :, None], v[:, :, :-1]], 2)         # velocity used by each step
    samples = state[..., 0][:, :, None] + dt * v.cumsum(2) + sigma_x * eps[:, :, n_pred + 2:]   # [B, K, n_pred, 2]
    weights = torch.full(samples.shape[:2], 1.0 / K, dtype=samples.dtype)
    return Prediction(samples=samples, weights=weights, ess=torch.full((len(windows),), float(K)))
