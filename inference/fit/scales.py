"""The scale classes of the desired-velocity random walk: (pi, s, f, sigma_v, sigma_x) by maximum composite predictive
likelihood.

The model (``osp_pyro.model``): per window a class ``c ~ Cat(pi)`` and ``v_t ~ N(v_{t-1}, (s_c sigma_v)^2 I)`` while
observed, ``(f_c sigma_v)^2 I`` on the free steps (``future_scales``; f = s for tied classes), ``s_1 = 1``. Under q = 1 (no yield) the window is linear-Gaussian per axis: with ``y_t = (xhat_{t+1} - xhat_t) / dt``
(t = 0..T_obs-2), ``y_t = v_t + N(0, r^2)``, ``r = sigma_x / dt``, and the future displacement
``z_h = x_{T_obs-1+h} - xhat_{T_obs-1} = dt sum_{j=T_obs-1}^{T_obs-2+h} v_j``. Per class, ``v_0..v_{T-2}`` has the
covariance ``C_c[i, j] = V0_SCALE^2 + (s_c sigma_v)^2 min(i, j, T_obs-1) + (f_c sigma_v)^2 max(0, min(i, j) - T_obs + 1)``,
(with ``free_rho`` < 1 the free part is ``(f_c sigma_v)^2`` times the damped deviation's covariance,
``osp_pyro.model.free_step_covariance``, instead of ``max(0, min(i, j) - T_obs + 1)``), so in closed form

    p(c | y) ∝ pi_c(a) N(y; 0, C_c[obs] + r^2 I)                    (per axis, the two axes multiply)
    p(z_h | y) = sum_c p(c | y) N(z_h; G_{c,h} y, var_{c,h} I),     G, var the Gaussian conditioning of z_h on y.

Objective: the composite predictive log likelihood ``sum_windows sum_{h in horizons} log p(z_h | y)`` over the
TRAINING windows (horizons 1..5 s by default), maximised by Adam over (log sigma_v, log s_2.., logits pi) and, by
default, log sigma_x: the observation noise sets how closely the velocity estimate follows the last observed
steps, so it is a source of predictive spread like the others and is fitted on the same objective
(``fit_sigma_x=False`` keeps the given one). Why
this and not EM on whole tracks: the class is per *window* in the model (a track's windows may differ) and
what the class must get right is the 1..5 s predictive spread, which the 10 Hz one-step likelihood of whole
tracks hardly sees (it is dominated by the observation noise); the composite objective is the predictive
likelihood of exactly the quantity the evaluation scores, and needs no latent-class bookkeeping. u and beta
do not enter (q = 1), so this step follows the route's fit of u, beta unchanged.

The prior pi(a) (``ahead``, ``OSPParams.ahead_scale_probs``) is one table for the windows with a vehicle ahead
(``geometry.vehicle_ahead`` with the vehicles' constant-velocity future, the default prediction's) and one for the
others, with the sds shared. Why: under q = 1 one prior for all windows, calibrated over all of them, is
over-confident where a vehicle is in the way (people there stop, wait and swerve more) and a little wide
elsewhere; the test is of the inputs only, and flags most of those windows (docs/results, the predictive distribution).

With ``heading`` (``fit_scales``) every class's mean also moves by the preferred-speed drift's displacement
(``preferred_shift``, ``osp_pyro.drift``), a function of the observed positions: its v* and rate are fitted on the
same objective.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import pandas as pd
import torch
from torch import Tensor

from inference.fit import AHEAD_RULE_CHOICES, DEFAULT_CLASSES, DEFAULT_PAST_CLASSES, TRANSIENT_AXES
from inference.kalman import class_covariance
from inference.optim import ClippedAdam
from osp_pyro.data import make_windows
from osp_pyro.drift import decay_tables, observed_heading
from osp_pyro.geometry import vehicle_ahead, vehicle_context
from osp_pyro.model import free_step_variance, transient_covariance, transient_frame
from osp_pyro.params import AHEAD_RULES, ALL_AHEAD_RULES, OSPParams

HORIZON_STEPS = (10, 20, 30, 40, 50)      # 1..5 s at 10 Hz
# A class whose random-walk sd exceeds this many sigma_v fits a handful of odd windows, not a kind of walker: a
# pedestrian's velocity changing by more than this in 0.1 s is no gait (said as a warning, the fit is kept).
DEGENERATE_SCALE = 25.0
log = logging.getLogger(__name__)


@dataclass
class ScaleFit:
    params: OSPParams         # the input with sigma_v, sigma_x and the scale classes (s, f, pi, pi(ahead)) replaced
    loss: float               # mean over windows of -sum_h log p(z_h | y) at the optimum (2-D densities, m)
    loss_start: float         # the same at the start (s, pi of the initialisation)
    windows: int
    record: dict


def window_data(windows, horizons=HORIZON_STEPS) -> tuple[Tensor, Tensor]:
    """(y [B, T_obs - 1, 2] observed velocities, z [B, H, 2] future displacements from xhat_{T_obs-1}), float64."""
    obs = windows.observed.to(torch.float64)
    dt = windows.dt
    y = (obs[:, 1:] - obs[:, :-1]) / dt
    z = windows.future.to(torch.float64)[:, torch.tensor(horizons) - 1] - obs[:, -1:]
    return y, z


def displacement_map(m: int, horizons, dt: float) -> Tensor:
    """[H, m + max(horizons)]: z_h = dt (v_m + .. v_{m+h-1}) as a row over the velocities v_0 .. (m observed)."""
    A = torch.zeros(len(horizons), m + max(horizons), dtype=torch.float64)
    for i, h in enumerate(horizons):
        A[i, m:m + h] = dt                                                     # v_{T_obs-1} .. v_{T_obs-2+h}
    return A


def predictive(y: Tensor, sigmas: Tensor, log_pi: Tensor, obs_sd: Tensor | float, dt: float, horizons=HORIZON_STEPS,
               outer: Tensor | None = None, free_sigmas: Tensor | None = None, shared: int = 1,
               transient: tuple | None = None, expand: bool = True, free_rho: Tensor | float | None = None):
    """(log p(c | y) [B, J], means [B, J, H, 2], variances [J, H]) of z_h under the q = 1 model (``y`` [B, m, 2]; or
    [B, m, 1], one axis: means [B, J, H, 1]); ``free_sigmas``
    [J]: the classes' sd on the free steps (innovations of v_k, k >= T_obs), default ``sigmas``; ``shared``: runs of
    that many consecutive classes have one observed-window sd (``_unpack``'s layout), whose evidence and means are
    computed once (``expand=False``: the means [B, J / shared, H, 2] of each run);
    ``transient`` (scale, rho[, free_rho]): the velocity is v + e with the transient e
    (``osp_pyro.model.transient_covariance``; free_rho its decay on the free steps);
    ``free_rho`` (None: the walk): the free steps' deviation damped (``OSPParams.free_rho``), whose share of each
    variance, ``(f_c sigma_v)^2 free_step_variance``, is added to the rest (free innovations are independent of y)."""
    B, m, axes = y.shape                     # axes: 2 (both, one law), or 1 (one axis of ``heading_nll``)
    yt = y.transpose(1, 2).reshape(axes * B, m)
    n_v = m + max(horizons)
    A = displacement_map(m, horizons, dt)                                      # [H, n_v]
    free_sigmas = sigmas if free_sigmas is None else free_sigmas
    damped_sigmas = None
    if free_rho is not None:        # the free steps' variance added below, from the damped covariance
        damped_sigmas, free_sigmas = free_sigmas, torch.zeros_like(free_sigmas)
    # all classes at once: v_0..v_{T_obs-1} move with the class's observed-window sd, v_{T_obs}.. with its free-step sd
    C = class_covariance(n_v, sigmas[:, None, None], free_sigmas[:, None, None], switch=m)      # [J, n_v, n_v]
    if transient is not None:
        scale, rho, *free = transient          # (scale, rho[, the free steps' decay])
        C = C + transient_covariance(n_v, scale, rho, m, free[0] if free else None)
    L = torch.linalg.cholesky(C[:, :m, :m] + obs_sd ** 2 * torch.eye(m, dtype=torch.float64))
    Czy = A @ C[:, :, :m]                                                      # [J, H, m]
    G = torch.cholesky_solve(Czy.transpose(1, 2), L).transpose(1, 2)           # [J, H, m]
    # the mean depends on the observed-window sd only (the free steps' innovations are independent of the past)
    Gs = G[::shared]                                                           # [J / shared, H, m]
    means = torch.einsum("nm,jhm->njh", yt, Gs).view(B, axes, len(Gs), -1).permute(0, 2, 3, 1)   # [B, J / s, H, 2]
    means = means.repeat_interleave(shared, 1) if expand else means
    variances = torch.diagonal(A @ C @ A.T, dim1=-2, dim2=-1) - (G * Czy).sum(-1)               # [J, H]
    if damped_sigmas is not None:
        variances = variances + damped_sigmas[:, None].square() * free_step_variance(horizons, free_rho, dt)
    # the evidence N(y; 0, C_c[obs] + r^2 I) (inference.kalman.class_log_evidence) from the Cholesky factors above:
    # one matrix product over the [B, m^2] outer products for every observed-window sd
    outer = torch.einsum("bic,bjc->bij", y, y).reshape(B, m * m) if outer is None else outer
    Ls = L[::shared]
    quad = outer @ torch.cholesky_inverse(Ls).reshape(len(Ls), -1).T                                  # [B, J / shared]
    logdet = 2 * torch.log(torch.diagonal(Ls, dim1=-2, dim2=-1)).sum(-1)
    half = axes / 2                          # 1.0 for both axes (exact: the 2-D expression as it was)
    ll = (-0.5 * quad - half * logdet - half * m * math.log(2 * math.pi)).repeat_interleave(shared, -1) + log_pi
    return ll - ll.logsumexp(-1, keepdim=True), means, variances


def composite_nll(y: Tensor, z: Tensor, sigmas: Tensor, log_pi: Tensor, obs_sd: Tensor | float, dt: float,
                  horizons=HORIZON_STEPS, outer: Tensor | None = None, free_sigmas: Tensor | None = None,
                  shared: int = 1, transient: tuple | None = None, free_rho: Tensor | float | None = None,
                  shift: Tensor | None = None) -> Tensor:
    """[B]: -sum_h log p(z_h | y), the mixture over classes of isotropic 2-D Gaussians; ``shift`` [B, H, 2]: a
    displacement every class's mean moves by (``preferred_shift``)."""
    lpc, mean, var = predictive(y, sigmas, log_pi, obs_sd, dt, horizons, outer, free_sigmas, shared, transient,
                                expand=False, free_rho=free_rho)
    if shift is not None:
        mean = mean + shift[:, None]
    d2 = (z[:, None] - mean).square().sum(-1).repeat_interleave(shared, 1)     # [B, J, H]
    lg = -0.5 * d2 / var - torch.log(2 * math.pi * var)
    return -torch.logsumexp(lpc[..., None] + lg, 1).sum(-1)


def heading_nll(y: Tensor, z: Tensor, frame: Tensor, sigmas: Tensor, log_pi: Tensor, obs_sd: Tensor | float, dt: float,
                horizons=HORIZON_STEPS, free_sigmas: Tensor | None = None, shared: int = 1,
                transient: tuple | None = None, along: Tensor | None = None, free_rho: Tensor | float | None = None,
                shift: Tensor | None = None) -> Tensor:
    """[B]: ``composite_nll`` with the transient anisotropic in each window's heading frame (``frame`` [B, 2], the
    along axis, ``osp_pyro.model.transient_frame``): the axes are independent given the class, the along one with the
    transient's scale x ``along`` [J] (b_c), the across one / b_c, so each is ``predictive`` on one axis."""
    normal = torch.stack([-frame[:, 1], frame[:, 0]], -1)
    rot = lambda a: torch.stack([(a * frame[:, None]).sum(-1), (a * normal[:, None]).sum(-1)], -1)   # noqa: E731
    yr, zr = rot(y), rot(z)                                                    # [B, m, 2], [B, H, 2]: (along, across)
    scale, *rest = transient
    zero = torch.zeros_like(log_pi)          # the prior enters once, below
    parts = [predictive(yr[..., a:a + 1], sigmas, zero, obs_sd, dt, horizons, None, free_sigmas, shared,
                        (scale * f[:, None, None], *rest), expand=False, free_rho=free_rho)
             for a, f in ((0, along), (1, 1 / along))]
    lpc = torch.log_softmax(parts[0][0] + parts[1][0] + log_pi, -1)           # [B, J]
    mean = torch.cat([parts[0][1], parts[1][1]], -1)                           # [B, J / shared, H, 2]
    if shift is not None:
        mean = mean + rot(shift)[:, None]
    var = torch.stack([parts[0][2], parts[1][2]], -1)                          # [J, H, 2]
    d2 = ((zr[:, None] - mean).square().repeat_interleave(shared, 1) / var).sum(-1)      # [B, J, H]
    lg = -0.5 * d2 - 0.5 * torch.log(var).sum(-1) - math.log(2 * math.pi)
    return -torch.logsumexp(lpc[..., None] + lg, 1).sum(-1)


def preferred_shift(heading: tuple[Tensor, Tensor], v_star: Tensor, rho: Tensor, dt: float,
                    horizons=HORIZON_STEPS) -> Tensor:
    """[B, H, 2] the preferred-speed drift's displacement of z_h (``osp_pyro.drift``): ``xgain_h (v* - |vbar|)
    vbar / |vbar|``, ``heading`` = (speed [B], unit [B, 2]) from ``osp_pyro.drift.observed_heading``."""
    speed, unit = heading
    xgain = decay_tables(rho, max(horizons), dt)[1][torch.tensor(horizons)]             # [H]
    return (v_star - speed)[:, None, None] * xgain[None, :, None] * unit[:, None]


def _transient_of(theta: dict, transient, shared: int) -> tuple | None:
    """The transient's (scale, rho[, free-step decay]) of ``theta``: 0-d (shared) or [P J, 1, 1] (class k = (p, j) has
    transient p; tied classes: k); None without one."""
    if not transient:
        return None
    scale, rho = theta["log_transient"].exp(), torch.sigmoid(theta["logit_rho"])
    if transient != "class":
        return scale, rho
    out = [a.repeat_interleave(shared)[:, None, None] for a in (scale, rho)]
    if "logit_rho_f" in theta:
        out.append(torch.sigmoid(theta["logit_rho_f"]).repeat_interleave(shared)[:, None, None])
    return tuple(out)


def _unpack(theta: dict, J: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(observed-window sds [P J], free-step sds [P J], log pi [P J] or [2, P J] (rows: no vehicle ahead, one
    ahead), velocity observation sd sigma_x / dt []).

    Class k = (p, j), p = k // J: the observed window's sd, one of P; j = k % J: the free steps', one of J. With
    no ``log_p`` (tied classes) P = 1 and a class's free-step sd is its observed one."""
    one = torch.zeros(1, dtype=torch.float64)
    free = torch.cat([one, theta["log_s"]]).exp() * theta["log_sigma"].exp()             # [J]
    log_pi = torch.log_softmax(theta["logit_pi"], -1)
    if "log_p" not in theta:
        return free, free, log_pi, theta["log_obs"].exp()
    past = torch.cat([one, theta["log_p"]]).exp() * theta["log_past"].exp()              # [P]
    return past.repeat_interleave(J), free.repeat(len(past)), log_pi, theta["log_obs"].exp()


def _start(params: OSPParams, n_classes: int, past_classes: int | None, tables: int, transient, damped: bool,
           preferred: bool = False, along: bool = False, free_decay: bool = False) -> dict:
    """``fit_scales``' starting values (``_unpack``'s layout; the transient's and the damping's a priori)."""
    d = torch.float64
    P = past_classes or 1
    theta = {"log_sigma": torch.tensor(math.log(params.sigma_v), dtype=d),
             "log_s": torch.linspace(-0.7, 0.7, n_classes - 1, dtype=d) if n_classes > 2
             else torch.full((n_classes - 1,), 0.7, dtype=d),
             "logit_pi": torch.zeros((tables, P * n_classes) if tables > 1 else (P * n_classes,), dtype=d),
             "log_obs": torch.tensor(math.log(params.sigma_x / params.dt), dtype=d)}
    if past_classes is not None:
        theta["log_past"] = torch.tensor(math.log(params.sigma_v), dtype=d)
        theta["log_p"] = torch.linspace(0.7, 1.4, P - 1, dtype=d)       # distinct: equal classes would stay equal
    if transient not in (False, True, "class"):
        raise ValueError(f"transient must be False, True or 'class', got {transient!r}")
    # "class": one transient per observed-window sd (P of them; tied classes: one per class), OSPParams.class_transient
    shape = (P if past_classes is not None else n_classes,) if transient == "class" else ()
    if transient:             # start: a transient of sd 0.05 m/s per step decaying by 0.9 per step (a priori)
        theta["log_transient"] = torch.full(shape, math.log(0.05), dtype=d)
        theta["logit_rho"] = torch.full(shape, math.log(0.9 / 0.1), dtype=d)
    if damped:                # start: a deviation that forgets 3 % per step (a priori; the walk is 1)
        theta["logit_free_rho"] = torch.tensor(math.log(0.97 / 0.03), dtype=d)
    if preferred:             # start: a walking pace of 1.3 m/s, the gap closing by 3 % per step (a priori)
        theta["log_v_star"] = torch.tensor(math.log(1.3), dtype=d)
        theta["logit_preferred_rho"] = torch.tensor(math.log(0.97 / 0.03), dtype=d)
    if along:                 # start: isotropic, b = 1 (the transient's along factor, ``heading_nll``)
        if not transient:
            raise ValueError("a heading-frame transient (fit_scales' frame) needs a transient")
        theta["log_b"] = torch.zeros_like(theta["log_transient"])
    if free_decay:            # start: the observed rho's a priori value (the model without it)
        if transient != "class":
            raise ValueError("the transient's own decay on the free steps (free_decay) needs class transients")
        theta["logit_rho_f"] = theta["logit_rho"].clone()
    return theta


def fit_scales(y: Tensor, z: Tensor, params: OSPParams, n_classes: int = DEFAULT_CLASSES, iters: int = 200,
               lr: float = 0.05, horizons=HORIZON_STEPS, fit_sigma_x: bool = True,
               past_classes: int | None = DEFAULT_PAST_CLASSES, ahead: Tensor | None = None,
               transient: bool = False, damped: bool = False,
               heading: tuple[Tensor, Tensor] | None = None, frame: Tensor | None = None,
               free_decay: bool = False) -> tuple[OSPParams, dict]:
    """Maximise the composite predictive likelihood of (y, z) over the classes' sds, pi and (with ``fit_sigma_x``)
    sigma_x. ``damped``: the free steps' damping ``free_rho`` too (``OSPParams.free_rho``), jointly with the free-step sds;
    else the walk (``free_rho`` = 1). ``heading`` (speed [B], unit [B, 2], ``osp_pyro.drift.observed_heading``):
    the preferred-speed drift's v* and rate too (``OSPParams.preferred_speed``, ``preferred_shift``); None: none.
    ``ahead`` [B] bool (``geometry.vehicle_ahead`` of each window): one prior table for the windows with a vehicle
    ahead and one for the others (``OSPParams.ahead_scale_probs``, ``scale_probs``); long (``vehicle_context``'s
    levels): a third for a vehicle along the walking line (``inline_scale_probs``); None: one table.
    ``frame`` [B, 2] (``osp_pyro.model.transient_frame``): the transient anisotropic in that frame, its along factor
    b per transient fitted too (``OSPParams.transient_along``, ``heading_nll``); needs ``transient``. ``free_decay``:
    each class transient's decay on the free steps fitted on its own (``OSPParams.class_transient_free_rhos``).

    ``past_classes`` P: the classes are the pairs (observed-window sd, one of P) x (free-step sd, one of
    ``n_classes``), with a joint prior table pi; the free-step sd of a window is then inferred from its observed
    steps only as far as the table ties the two (``OSPParams.future_scales``). ``None``: ``n_classes`` classes whose
    free-step sd is their observed one."""
    if n_classes < 1 or (past_classes is not None and past_classes < 1):
        raise ValueError(f"n_classes and past_classes must be >= 1, got {n_classes} and {past_classes}")
    dt, P = params.dt, past_classes or 1
    tables = 1 if ahead is None else 2 if ahead.dtype == torch.bool else 3     # long: vehicle_context's levels
    theta = _start(params, n_classes, past_classes, tables, transient, damped, heading is not None, frame is not None,
                   free_decay)
    free = [k for k in theta if fit_sigma_x or k != "log_obs"]
    theta = {k: v.clone().requires_grad_(k in free) for k, v in theta.items()}
    opt = ClippedAdam([theta[k] for k in free], lr=lr)                # Adam, no clipping, no decay
    outer = torch.einsum("bic,bjc->bij", y, y).reshape(len(y), -1)
    row = None if ahead is None else ahead.long()
    shared = n_classes if past_classes is not None else 1              # P J classes: J of them per observed sd

    transient_of = lambda: _transient_of(theta, transient, shared)   # noqa: E731

    def along_of() -> Tensor:                 # [P J] b_c of every class
        return theta["log_b"].exp().repeat_interleave(shared if transient == "class" else P * n_classes)

    def loss_of() -> Tensor:
        past, fut, log_pi, obs_sd = _unpack(theta, n_classes)
        log_pi = log_pi if row is None else log_pi[row]                                  # [P J] or [B, P J]
        rho = torch.sigmoid(theta["logit_free_rho"]) if damped else None
        shift = None if heading is None else preferred_shift(heading, theta["log_v_star"].exp(),
                                                             torch.sigmoid(theta["logit_preferred_rho"]), dt, horizons)
        if frame is not None:
            return heading_nll(y, z, frame, past, log_pi, obs_sd, dt, horizons, fut, shared, transient_of(),
                               along_of(), rho, shift).mean()
        return composite_nll(y, z, past, log_pi, obs_sd, dt, horizons, outer, fut, shared, transient_of(),
                             rho, shift).mean()

    with torch.no_grad():
        start = float(loss_of())
    for _ in range(iters):
        opt.step(torch.autograd.grad(loss_of(), [theta[k] for k in free]))
    with torch.no_grad():
        final = float(loss_of())
        past, fut, log_pi, obs_sd = _unpack(theta, n_classes)
    probs = log_pi.exp().double().view(-1, P * n_classes)
    probs = [tuple(float(p) for p in table / table.sum()) for table in probs]
    fitted = params.replace(sigma_v=float(past[0]), velocity_scales=tuple(float(s / past[0]) for s in past),
                            future_scales=() if past_classes is None else tuple(float(s / past[0]) for s in fut),
                            scale_probs=probs[0], ahead_scale_probs=() if ahead is None else probs[1],
                            inline_scale_probs=probs[2] if tables == 3 else (), sigma_x=float(obs_sd) * dt,
                            free_rho=float(torch.sigmoid(theta["logit_free_rho"]).detach()) if damped else 1.0)
    with torch.no_grad():
        tr, along = transient_of(), along_of() if frame is not None else None
    fitted = with_shape(with_transient(fitted, tr, transient == "class"), theta, heading is not None, along)
    record = {"loss": final, "loss_start": start, "iters": iters, "lr": lr, "horizons": list(horizons),
              "sigma_x_fitted": bool(fit_sigma_x), "sigma_x_before": params.sigma_x,
              "past_classes": past_classes, "free_classes": n_classes,
              "windows_ahead": None if ahead is None else int((ahead > 0).sum()),
              "transient": transient if transient == "class" else bool(transient)}
    # the options' records only when on (the walk's record as before: a default fit's file is unchanged)
    record.update({k: v for k, v, on in (("free_steps", "damped", damped), ("preferred_speed", True, heading is not None),
                                         ("transient_axes", "heading", frame is not None),
                                         ("transient_free_decay", True, free_decay)) if on})
    return fitted, record


def with_shape(params: OSPParams, theta: dict, preferred: bool, along: Tensor | None) -> OSPParams:
    """``params`` with ``fit_scales``' fitted preferred-speed drift (``preferred``: v*, rate from ``theta``) and the
    transient's along factors ``along`` [P J] (None: isotropic)."""
    if along is not None:
        params = params.replace(transient_along=tuple(float(b) for b in along))
    if preferred:
        params = params.replace(preferred_speed=float(theta["log_v_star"].detach().exp()),
                                preferred_rho=float(torch.sigmoid(theta["logit_preferred_rho"]).detach()))
    return params


def with_transient(params: OSPParams, tr: tuple | None, per_class: bool) -> OSPParams:
    """``params`` with the fitted transient ``tr`` (scale, rho; None: none): one shared, or one per class
    (``OSPParams.class_transient_scales``, the [P J, 1, 1] tensors of ``fit_scales``' ``transient_of``; a third: the
    free steps' decay, ``class_transient_free_rhos``)."""
    if per_class:
        return params.replace(transient_scale=0.0, transient_rho=0.0,
                              class_transient_scales=tuple(float(a) for a in tr[0].flatten()),
                              class_transient_rhos=tuple(float(a) for a in tr[1].flatten()),
                              class_transient_free_rhos=tuple(float(a) for a in tr[2].flatten()) if len(tr) > 2 else ())
    return params.replace(transient_scale=0.0 if tr is None else float(tr[0]),
                          transient_rho=0.0 if tr is None else float(tr[1]), class_transient_scales=(),
                          class_transient_rhos=())


def fit_scale_classes(table: pd.DataFrame, params: OSPParams, n_classes: int = DEFAULT_CLASSES, every: int = 8,
                      iters: int = 200, lr: float = 0.05, fit_sigma_x: bool = True,
                      past_classes: int | None = DEFAULT_PAST_CLASSES, ahead_prior: bool = True,
                      transient: bool = False, damped: bool = False, preferred: bool = False,
                      inline: bool = False, axes: str = "isotropic", free_decay: bool = False) -> ScaleFit:
    """Fit (pi, s, sigma_v) on every ``every``-th window of ``table`` (the training clips only: the caller selects
    them); ``params`` gives sigma_x, dt and the starting sigma_v. With no window (tracks too short) the input is
    returned with J = 1 and the reason in the record. ``ahead_prior``: a second prior table for the windows with a
    vehicle ahead (``fit_scales(ahead=...)``), unless none or all of the windows have one (then one table, said in
    the record); ``damped``: the free steps' damping too (``fit_scales``); ``preferred``: the preferred-speed drift
    too (``fit_scales(heading=...)``); ``inline``: three prior tables (``geometry.vehicle_context``: none, a vehicle
    ahead crossing, one along the walking line; two if a level has no window); ``axes`` (``TRANSIENT_AXES``):
    ``"heading"``, the transient anisotropic in the observed heading's frame (``fit_scales(frame=...)``);
    ``free_decay``: the class transients' own decay on the free steps (``fit_scales(free_decay=True)``)."""
    if axes not in TRANSIENT_AXES:
        raise ValueError(f"transient_axes must be one of {list(TRANSIENT_AXES)}, got {axes!r}")
    windows = make_windows(table, min_vehicle_speed=params.min_vehicle_speed)
    params.check_dt(windows.dt, "the fitting windows")
    idx = torch.arange(0, len(windows), max(1, int(every)))
    if len(idx) == 0:
        record = {"method": "composite predictive, q = 1", "skipped": "no window (tracks shorter than a window)",
                  "windows": 0}
        return ScaleFit(params.single_walk(), math.nan, math.nan, 0, record)
    chosen = windows.select(idx)
    y, z = window_data(chosen)
    ahead = None
    if ahead_prior:
        pos, _, mask = chosen.scenario_vehicles("cv")
        ahead = (vehicle_context if inline else vehicle_ahead)(chosen.observed.double(), pos[chosen.scene].double(),
                                                               mask[chosen.scene], params)
        if inline and not all(bool((ahead == k).any()) for k in range(3)):   # a table no window informs: two
            ahead = ahead > 0
        ahead = ahead if 0 < int((ahead > 0).sum()) < len(ahead) else None
    log.info(f"fitting {n_classes} scale classes on {len(idx)} windows (every {every}th of {len(windows)})")
    heading = observed_heading(chosen.observed.double(), windows.dt) if preferred else None
    frame = transient_frame(chosen.observed.double(), params) if axes == "heading" else None
    fitted, info = fit_scales(y, z, params, n_classes, iters, lr, fit_sigma_x=fit_sigma_x, past_classes=past_classes,
                              ahead=ahead, transient=transient, damped=damped, heading=heading, frame=frame,
                              free_decay=free_decay)
    info = {**info, "warnings": degenerate_classes(fitted, len(idx))}
    for line in info["warnings"]:
        log.warning(line)
    record = {"method": "composite predictive likelihood of x at 1..5 s under q = 1 (inference.fit.scales)",
              "windows": int(len(idx)), "every": int(every), "sigma_v_before": params.sigma_v,
              "ahead_prior": bool(ahead_prior), **info}
    return ScaleFit(fitted, info["loss"], info["loss_start"], int(len(idx)), record)


def degenerate_classes(params: OSPParams, n_windows: int, limit: float = DEGENERATE_SCALE) -> list[str]:
    """One line per scale class whose observed-window or free-step sd is over ``limit`` x sigma_v (a degenerate
    fit: too few or too odd windows for that many classes)."""
    out = []
    for c, (s, f) in enumerate(zip(params.velocity_scales, params.free_scales, strict=True)):
        worst = max(s, f)
        if worst > limit:
            out.append(f"scale class {c + 1} of {params.n_scales} has a random-walk sd of {worst:.0f} x sigma_v "
                       f"(over {limit:.0f} x): a degenerate fit on {n_windows} windows; give more clips, or fewer "
                       "classes (--scale-classes)")
    return out


# The two choices among the rules by training loss (``class_step``): the rules each fits under
RULE_CHOICES = {"auto": AHEAD_RULES, "auto-scene": ALL_AHEAD_RULES}


def class_step(table: pd.DataFrame, params: OSPParams, n_classes: int, ahead_rule: str | None = None,
                  **kwargs) -> ScaleFit:
    """``fit_scale_classes`` under ``ahead_rule`` (``OSPParams.ahead_rule``; None: the rule ``params`` has).

    ``"auto"``: under each rule of ``AHEAD_RULES`` (``"auto-scene"``: also the scene rule, ``ALL_AHEAD_RULES``),
    keeping the fit of the lower training loss (the same parameters
    either way, two prior tables, so the likelihood compares them fairly; a tie keeps the first, the candidate
    rule); the record gives both losses."""
    rules = class_step_rules(ahead_rule) or (params.ahead_rule,)
    fits = [fit_scale_classes(table, params.replace(ahead_rule=r), n_classes, **kwargs) for r in rules]
    best = min(fits, key=lambda f: f.loss)
    if len(fits) > 1:
        best.record["ahead_rule_loss"] = {r: f.loss for r, f in zip(rules, fits, strict=True)}
    return best


def class_step_rules(ahead_rule: str | None) -> tuple[str, ...]:
    """The rules ``class_step`` fits under for ``ahead_rule`` (None: none given, the parameters' own)."""
    if ahead_rule is not None and ahead_rule not in AHEAD_RULE_CHOICES:
        raise ValueError(f"ahead_rule must be one of {list(AHEAD_RULE_CHOICES)} or None, got {ahead_rule!r}")
    return RULE_CHOICES.get(ahead_rule, (ahead_rule,) if ahead_rule else ())
