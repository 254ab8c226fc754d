"""Prediction with a per-window SVI-fitted Gaussian guide over v as the importance proposal (method ``osp-guide``).

Proposal: per window a Gaussian over ``v_0 .. v_29``, ``q(v) = N(mu_b, Sigma)`` with ``Sigma`` the exact
posterior covariance of the q = 1 (no-yield) model (shared by all windows: same model, same mask) and ``mu_b``
fitted by SVI on the time-plated model with r/q summed out (``collapsed_model``: the ELBO of ``TraceEnum_ELBO`` on
``osp_pyro.model.osp_steps_model``, ``v_mode="joint"``, r/q enumerated; vectorised reparameterised particles,
ClippedAdam with a decaying rate, on all windows at once -- the loss is a sum of per-window terms, so the fits are
independent), starting from the Kalman mean and
parameterised in whitened coordinates ``mu_b = m_b + chol(Sigma) eta_b``. With ``guide_steps=0`` it *is* the
default sampler's proposal (the Kalman posterior): the honest baseline for the diagnostics. Fitting per-frame
scales as well is an option; it does worse (the ELBO shrinks the proposal and the weights get heavier tails), so
only the mean is fitted by default. Windows with no geometrically possible candidate in the observed frames have
the Kalman posterior as exact posterior: they are not fitted (equal weights, Pareto-k NaN). Weights
``log p(v) + sum_t log L_t(v_{t-1}) - log q(v)`` (``osp_pyro.interaction.step_log_likelihood``), self-normalised
over the K samples; ``Prediction.info`` has the ESS counts and the PSIS Pareto-k (``pareto_k``, pyro's
``psis_diagnostic`` recipe vectorised over windows; it needs K >= 50), the full log weights (``log_weights``: their
log mean is the evidence, ``inference.lab.evidence.guide_log_evidence``) and which windows were fitted (``fitted``).
The futures: ``osp_model`` forward (``sample_paths``) from ``xhat_29``, the model's own transition (vehicles
``config.vehicles`` as in ``inference.sampling.sampler``), with the same two readings of the desired velocity as ``osp``
(``options["forward"]``): ``"posterior-mean"`` (default) conditions every sample on the importance estimate of
``E[v_29 | data]``, held constant, so the samples differ in their attention / yield decisions only and are
equally weighted; ``"sample"`` conditions ``v_28, v_29`` on each sample and continues the random walk (weighted
samples). Randomness: only the keyed bank of ``inference.util.noise`` (``window_keys``, ``config.seed``), as the
default sampler: a window's bank rows give its proposal normals, its forward innovations, its forward (r, q)
uniforms (inverse CDF inside ``osp_model``'s own transition, ``_InverseCDF``) and, in rows disjoint from those,
the particles of its guide fit (reparameterised by hand). The fit's loss is a sum of per-window terms and
ClippedAdam acts per coordinate, so a window's result does not depend on the batch, the chunking or the order
(up to floating-point summation order; tested). Cost: ~100 SVI steps per chunk of windows.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import NamedTuple

import pyro
import pyro.distributions as dist
import torch
from pyro.infer import SVI, Trace_ELBO
from pyro.poutine.messenger import Messenger
from torch import Tensor

from inference.fit.steps import DTYPE, StepData, step_data_from_windows
from inference.importance import DecisionMarginals, Step, importance_step
from inference.options import GuideOptions
from inference.posterior.discrete import decisions_given_draws, kalman_velocity_posterior
from inference.types import PredictConfig, Prediction
from inference.util.noise import NoiseBank, window_keys
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.geometry import possible_candidate, vehicle_frame, vehicle_velocities
from osp_pyro.interaction import step_log_likelihood
from osp_pyro.model import random_walk_covariance, sample_paths, velocity_data
from osp_pyro.params import OSPParams


def pareto_k(log_weights: Tensor) -> Tensor:
    """PSIS tail index k per row of ``log_weights`` [B, K] (``pyro.infer.importance.psis_diagnostic`` with
    ``pyro.ops.stats.fit_generalized_pareto``, vectorised over rows). NaN where the tail is degenerate
    (e.g. all weights equal: an exact proposal)."""
    lw = log_weights.to(DTYPE)
    B, K = lw.shape
    lw = torch.sort(lw - lw.max(-1, keepdim=True).values, -1).values
    M = int(math.ceil(min(0.2 * K, 3.0 * math.sqrt(K))))
    if M < 10:                                    # a tail of fewer than 10 draws (K < 50): no fit, k undefined
        return torch.full((B,), math.nan, dtype=lw.dtype)
    cutoff = lw[:, -M - 1].clamp_min(math.log(1e-15))
    tail = lw[:, -M:]                                                        # [B, M] ascending
    X = tail.exp() - cutoff.exp()[:, None]
    valid = (tail > cutoff[:, None]).all(-1) & (M >= 10)
    X = torch.where(valid[:, None], X, torch.ones_like(X))
    N = M
    Mg = 30 + int(math.sqrt(N))
    bs = 1.0 - math.sqrt(Mg) / (torch.arange(1, Mg + 1, dtype=DTYPE) - 0.5).sqrt()   # [Mg]
    bs = bs[None, :] / (3.0 * X[:, int(N / 4 - 0.5)])[:, None] + (1 / X[:, -1])[:, None]   # [B, Mg]
    ks = torch.log1p(-bs.unsqueeze(-1) * X.unsqueeze(-2)).mean(-1)          # [B, Mg]
    Ls = N * (torch.log(-bs / ks) - (ks + 1.0))
    w = 1.0 / torch.exp(Ls.unsqueeze(-2) - Ls.unsqueeze(-1)).sum(-1)         # [B, Mg]
    w = torch.where(w > 1e-30, w, torch.zeros_like(w))
    w = w / w.sum(-1, keepdim=True)
    b = (bs * w).sum(-1)
    k = torch.log1p(-b[:, None] * X).mean(-1)
    k = k * N / (N + 10.0) + 5.0 / (N + 10.0)
    return torch.where(valid, k, torch.full_like(k, math.nan))


def _window_vehicles(windows: Windows, mode: str) -> tuple[Tensor, Tensor]:
    """Per pedestrian-window vehicle positions [B, V, L, 2] and mask [B, V] of a scenario (cv / true / none)."""
    pos, _, mask = windows.scenario_vehicles(mode)
    return pos[windows.scene].to(DTYPE), mask[windows.scene].bool()


def fit_window_guide(sd: StepData, mean: Tensor, tril: Tensor, params: OSPParams, *, steps: int = 100,
                     lr: float = 0.05, particles: int = 4, learn_scale: bool = False,
                     lr_final: float = 0.1, noise=None) -> tuple[Tensor, Tensor]:
    """Fit the per-window Gaussian guide ``v_b ~ N(mu_b, S_b S_b')`` per axis, ``S_b = diag(exp(d_b)) tril``, by
    SVI (Trace_ELBO on ``collapsed_model``: v's random-walk prior and the steps' likelihood with r, q summed out,
    the ELBO of ``TraceEnum_ELBO`` on ``osp_steps_model`` with r, q enumerated; vectorised reparameterised
    particles; ClippedAdam, the learning rate decaying from ``lr`` to ``lr * lr_final``, so that the SGD noise of
    the final mean is small), from ``mu = mean`` [B, 2, T] and ``d = 0`` (the q = 1 Kalman posterior when ``tril``
    is its Cholesky factor). ``noise(step)``: the standard normals of the particles of SVI step ``step``,
    [particles, B, 2, T] (default: the global torch RNG). Returns (mu, d) [B, 2, T]."""
    d0 = torch.zeros_like(mean)
    if steps <= 0 or len(sd) == 0:
        return mean, d0
    T = mean.shape[-1]
    prior_tril = torch.linalg.cholesky(random_walk_covariance(T, params.sigma_v, DTYPE))
    if noise is None:
        def noise(_step):
            return torch.randn(particles, *mean.shape, dtype=mean.dtype)

    def model():
        collapsed_model(sd, params, prior_tril)

    # The mean is parameterised in whitened coordinates, mu = mean + tril eta: Adam's per-coordinate steps are
    # then in units of posterior sd along the Kalman factor (steps on mu itself would zig-zag the random walk).
    def shift(eta):
        return (tril @ eta.unsqueeze(-1)).squeeze(-1)

    current = {}

    # The particles are reparameterised by hand from the given normals (a Delta carrying the Gaussian's log
    # density: the same pathwise estimator as an rsample), so that a window's fit depends on its own noise only.
    def guide():
        eta = pyro.param("osp_guide_eta", d0.clone())
        d = pyro.param("osp_guide_log_scale", d0.clone()) if learn_scale else d0
        loc, scale = mean + shift(eta), d.exp().unsqueeze(-1) * tril                   # [B, 2, T], [B, 2, T, T]
        z = current["z"]                                                                # [P, B, 2, T]
        value = loc + (scale @ z.unsqueeze(-1)).squeeze(-1)
        if value.requires_grad:
            # geometry.risk_features takes sqrt(clamp_min(d2, 0)): where rounding makes d2 <= 0 (relative
            # position parallel to the relative velocity) its backward is 0 * inf = NaN; the clamp's gradient
            # there is 0, so NaN entries are zeroed (per particle, window and frame: nothing else is touched)
            value.register_hook(_finite_gradient)
        log_q = dist.MultivariateNormal(loc, scale_tril=scale).log_prob(value).sum(-1)  # [P, B]
        with pyro.plate("segments", len(sd), dim=-1):
            pyro.sample("v", dist.Delta(value, log_density=log_q, event_dim=2))

    names = ("osp_guide_eta", "osp_guide_log_scale")
    store = pyro.get_param_store()
    for name in names:
        if name in store:
            del store[name]
    optim = pyro.optim.ClippedAdam({"lr": lr, "lrd": lr_final ** (1.0 / steps), "clip_norm": 1e3})
    svi = SVI(model, guide, optim, Trace_ELBO(num_particles=particles, vectorize_particles=True, max_plate_nesting=1))
    for step in range(steps):
        current["z"] = noise(step)
        svi.step()
    mu = mean + shift(pyro.param("osp_guide_eta").detach())
    d = pyro.param("osp_guide_log_scale").detach().clone() if learn_scale else d0
    for name in names:
        if name in store:
            del store[name]
    return mu, d


def collapsed_model(sd: StepData, params: OSPParams, prior_tril: Tensor) -> None:
    """The time-plated model with the decisions summed out: ``v`` [*, B, 2, T] ~ the random-walk prior per axis,
    then ``factor(sum_t log L_t(v_{t-1}))`` (``step_log_likelihood``, the observed steps of ``sd``). Its ELBO for
    any guide over v is ``TraceEnum_ELBO``'s on ``osp_steps_model`` with r, q enumerated (``tests/test_guides.py``),
    at the cost of one batched likelihood instead of the enumeration's contraction."""
    T = prior_tril.shape[-1]
    with pyro.plate("segments", len(sd), dim=-1):
        v = pyro.sample("v", dist.MultivariateNormal(sd.anchor.new_zeros(T), scale_tril=prior_tril)
                        .expand([len(sd), 2]).to_event(1))                                # [*, B, 2, T]
        steps = v.transpose(-1, -2)[..., :T - 1, :].movedim(-2, -3)                        # [*, T-1, B, 2]
        ll = step_log_likelihood(sd.anchor, sd.obs, steps, sd.veh_pos, sd.veh_vel, sd.veh_mask, params)
        pyro.factor("steps", torch.where(sd.step_mask, ll, 0.0).sum(-2))                  # [*, B]


def _compact_vehicles(sd: StepData, keep: Tensor) -> StepData:
    """Keep per row only the vehicles with ``keep`` [N, V] (moved to the first slots): fewer enumerated values."""
    order = torch.argsort((~keep).to(torch.int8), dim=-1, stable=True)                # kept vehicles first
    V = max(1, int(keep.sum(-1).max()))
    order = order[:, :V]                                                              # [N, V']
    kept = torch.gather(keep, 1, order)                                               # [N, V']
    idx = order[None].expand(sd.length, -1, -1)                                       # [L, N, V']
    take = lambda a: torch.gather(a, 2, idx.unsqueeze(-1).expand(-1, -1, -1, 2))     # noqa: E731
    return replace(sd, veh_pos=take(sd.veh_pos), veh_vel=take(sd.veh_vel),
                   veh_mask=torch.gather(sd.veh_mask, 2, idx) & kept[None])


def _finite_gradient(g: Tensor) -> Tensor:
    return torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)


class _InverseCDF(Messenger):
    """Draw the named Categorical / Bernoulli sites by inverse CDF from given uniforms (shaped like the site's
    batch) instead of the global RNG: keyed noise for the model's own forward transition."""

    def __init__(self, uniforms: dict[str, Tensor]):
        super().__init__()
        self.uniforms = uniforms

    def _pyro_sample(self, msg):
        u = self.uniforms.get(msg["name"])
        if u is None or msg["is_observed"] or msg["value"] is not None:
            return
        fn = msg["fn"]
        if isinstance(fn, dist.Bernoulli):
            value = (u < fn.probs).to(fn.probs.dtype)
        elif isinstance(fn, dist.Categorical):
            cdf = fn.probs.cumsum(-1)
            # u scaled by the total: the draw is the first category whose cdf exceeds it, never a zero-mass one
            value = (cdf <= (u * cdf[..., -1]).unsqueeze(-1)).sum(-1).clamp_max(cdf.shape[-1] - 1)
        else:
            raise TypeError(f"_InverseCDF: site {msg['name']} is a {type(fn).__name__}")
        msg["value"] = value
        msg["done"] = True


class GuideFit(NamedTuple):
    """The per-window proposals of one batch: ``q_b(v) = N(mu_b, S_b S_b')`` per axis."""
    mu: Tensor           # [B, 2, T]
    factor: Tensor       # [B, 2, T, T] S_b (the Kalman factor, scaled)
    active: Tensor       # [A] windows with a geometrically possible candidate at some observed step
    steps: object        # StepData of the active windows (their candidate vehicles only), or None
    seconds: float       # wall clock of the fits


def fit_guides(obs: Tensor, veh: Tensor, vmask: Tensor, params: OSPParams, opt: GuideOptions, bank: NoiseBank,
               keys: Tensor, K: int) -> GuideFit:
    """The Kalman posterior of every window, then the SVI fit of its mean (``fit_window_guide``) where some
    vehicle passes ``geometry.possible_candidate`` at some observed step; the fit's particles from the bank rows
    after the window's K proposal rows (disjoint from them)."""
    T = obs.shape[1]
    M = bank.normal.shape[0]
    t0 = time.perf_counter()
    kmean, cov = kalman_velocity_posterior(obs, params)                       # [B, T, 2], [T, T]
    tril = torch.linalg.cholesky(cov)
    mean = kmean.transpose(1, 2).contiguous()                                 # [B, 2, T]
    sd_all = step_data_from_windows(obs, veh, vmask, params)
    fr = vehicle_frame(sd_all.anchor.unsqueeze(-2), torch.zeros_like(sd_all.anchor).unsqueeze(-2),
                       sd_all.veh_pos, sd_all.veh_vel, min_speed=params.min_vehicle_speed)
    geo = possible_candidate(sd_all.veh_mask & fr.has_heading, fr.x_par, fr.x_perp, params.l, params.u_max)
    active = geo.any(-1).any(0).nonzero().squeeze(-1)                         # [A]
    mu, logd = mean.clone(), torch.zeros_like(mean)
    sd = _compact_vehicles(sd_all.select(active), geo.any(0)[active]) if len(active) else None
    if len(active):
        P = opt.guide_particles
        fit_rows = (keys[active, None] + K + torch.arange(P)) % M            # [A, P] rows of SVI step 0

        def fit_noise(step: int) -> Tensor:                                   # [P, A, 2, T]
            return bank.normal[(fit_rows + step * P) % M, :T].permute(1, 0, 3, 2)

        mu[active], logd[active] = fit_window_guide(sd, mean[active], tril, params, steps=opt.guide_steps,
                                                    lr=opt.guide_lr, particles=P, learn_scale=opt.guide_learn_scale,
                                                    noise=fit_noise)
    factor = (logd.exp().unsqueeze(-1) * tril) * opt.guide_scale
    return GuideFit(mu, factor, active, sd, time.perf_counter() - t0)


def guide_step(fit: GuideFit, bank: NoiseBank, rows: Tensor, params: OSPParams) -> Step:
    """The importance step of the guide proposals: particles ``v = mu + S z`` [K, B, 2, T] (bank normals), log
    ratio ``log p(v) + sum_t log L_t(v_{t-1}) - log q(v)`` [B, K] (0 for the inactive windows, whose proposal is
    their exact posterior), normalise."""
    K = rows.shape[1]
    B, _, T = fit.mu.shape
    active, sd = fit.active, fit.steps

    def propose() -> Tensor:
        z = bank.normal[rows, :T].permute(1, 0, 3, 2).unsqueeze(-1)           # [K, B, 2, T, 1]
        return fit.mu + (fit.factor @ z).squeeze(-1)                          # [K, B, 2, T]

    def log_ratio(v: Tensor):
        log_w = torch.zeros(K, B, dtype=DTYPE)
        if len(active):
            q = dist.MultivariateNormal(fit.mu[active], scale_tril=fit.factor[active])
            prior = dist.MultivariateNormal(torch.zeros(T, dtype=DTYPE), scale_tril=torch.linalg.cholesky(
                random_walk_covariance(T, params.sigma_v, DTYPE)))
            va = v[:, active]                                                 # [K, A, 2, T]
            v_steps = va.permute(0, 3, 1, 2)[:, :T - 1]                      # [K, T-1, A, 2] v_{t-1}
            ll = step_log_likelihood(sd.anchor, sd.obs, v_steps, sd.veh_pos, sd.veh_vel, sd.veh_mask, params)
            ll = torch.where(sd.step_mask, ll, 0.0).sum(-2)                   # [K, A]
            log_w[:, active] = ll + prior.log_prob(va).sum(-1) - q.log_prob(va).sum(-1)
        return log_w.T, None

    return importance_step(propose, log_ratio)


def guide_decisions(obs: Tensor, veh: Tensor, vmask: Tensor, params: OSPParams, step: Step) -> DecisionMarginals:
    """The decisions of the guide's own weighted draws (``discrete.decisions_given_draws``)."""
    T = obs.shape[1]
    v = step.particles.permute(1, 0, 3, 2)                                    # [B, K, T, 2]
    present = vmask[..., None].expand(-1, -1, T)
    return decisions_given_draws(obs, veh[:, :, :T], vehicle_velocities(veh, params.dt)[:, :, :T], present, params,
                                 v, step.weighted.log_ratio)


def guide_futures(obs: Tensor, veh: Tensor, vmask: Tensor, params: OSPParams, fit: GuideFit, step: Step,
                  bank: NoiseBank, rows: Tensor, n_pred: int, forward: str) -> Tensor:
    """[K, B, n_pred, 2] futures: ``osp_model`` forward from xhat_{T-1} (a call with the last two frames observed,
    so its site t is frame T-2+t), (r_t, q_t) by inverse CDF from the bank's uniforms. ``"sample"``: v_0, v_1 =
    the sampled v_{T-2}, v_{T-1}, later v by the random walk on the bank's innovations. ``"posterior-mean"``:
    every v is the importance estimate of E[v_{T-1} | data] (as osp's: E_q[v] + sum_k (w_k - 1/K) dev_k, exact
    for equal weights), so the samples differ in their decisions only."""
    K, (B, T, _) = rows.shape[1], obs.shape
    vt = step.particles.transpose(-1, -2)                                     # [K, B, T, 2]
    if forward == "sample":
        innov = bank.normal[rows, T:T + n_pred - 1].transpose(0, 1)           # [K, B, n_pred - 1, 2]
        v_free = vt[:, :, T - 1:T] + params.sigma_v * innov.cumsum(-2)
    else:
        dev = vt[:, :, T - 1] - fit.mu[:, :, T - 1]                           # [K, B, 2]
        vc = fit.mu[:, :, T - 1] + ((step.weighted.weights.T - 1.0 / K)[..., None] * dev).sum(0)   # [B, 2]
        vt = vc[None, :, None].expand(K, B, T, 2)
        v_free = vc[None, :, None].expand(K, B, n_pred - 1, 2)
    u = bank.uniform[rows, T - 1:T + n_pred].transpose(0, 1)                  # [K, B, n_pred + 1, 2]
    draws = {}
    for t in range(1, n_pred + 2):
        draws[f"r_{t}"], draws[f"q_{t}"] = u[:, :, t - 1, 0], u[:, :, t - 1, 1]
    with _InverseCDF(draws):
        paths = sample_paths(obs[:, T - 2:], veh[:, :, T - 2:], vmask, params, n_free=n_pred, num_samples=K,
                             data=velocity_data(torch.cat([vt[:, :, T - 2:], v_free], -2)))
    return paths.x


def predict_guide(windows: Windows, params: OSPParams, config: PredictConfig) -> Prediction:
    """Importance sampling with a per-window SVI-fitted Gaussian guide over v as the proposal (module doc).

    Options (``config.options``): ``guide_steps`` (100; 0 = the Kalman posterior itself), ``guide_lr`` (0.05),
    ``guide_particles`` (4), ``guide_learn_scale`` (False; True also fits per-window, per-axis, per-frame log
    scales of the Kalman factor -- measured worse: the ELBO shrinks the proposal, heavier weight tails),
    ``guide_scale`` (1.0: a final inflation of the proposal's factor), ``forward`` (``"posterior-mean"``, the
    default here, not ``osp``'s, whose default is ``"sample"``: every sample moves with the importance estimate
    of E[v_{T-1} | data], decisions sampled, equal weights; ``"sample"``: the full posterior predictive, each
    sample its own v and random walk, its importance weight), ``collapse_fraction`` (0.05). Unlike ``osp`` there
    is no gain-h refinement of low-ESS windows: where the pedestrian yielded at many observed steps, the one
    Gaussian proposal (fitted or not) can collapse to a few draws. ``Prediction.ess`` is the importance weights' ESS;
    the decisions (``p_attention`` ...) are those of the guide's own weighted draws.
    """
    if params is None:
        raise ValueError("osp-guide needs parameters")
    if params.n_scales > 1:      # refused before any work: the guide's latent-v model has no scale class
        raise ValueError(f"osp-guide: the per-window guide is fitted to the one-random-walk model, but the parameters "
                         f"have {params.n_scales} scale classes; use osp, or parameters fitted with scale_classes=1 "
                         f"(osp-pyro fit --scale-classes 1, evaluate --fit-options '{{\"scale_classes\": 1}}')")
    opt = GuideOptions.of(config)
    K = config.n_samples
    obs = windows.observed.to(DTYPE)
    B, T, _ = obs.shape
    veh, vmask = _window_vehicles(windows, config.vehicles)
    # Keyed noise (inference.util.noise): bank step s holds the draws that enter frame s. Rows key .. key+K-1: the
    # proposal normals (steps 0..T-1), forward innovations (T..T+n_pred-2) and forward (r, q) uniforms
    # (T-1..T+n_pred-1); the next steps * particles rows: the guide fit's particles (disjoint from the proposal's
    # rows within a window, so the proposal's draws are independent of how its mean was fitted).
    bank = NoiseBank.create(int(config.seed), T + windows.n_pred, 2)
    M = bank.normal.shape[0]
    if K + max(opt.guide_steps, 0) * opt.guide_particles > M:
        raise ValueError(f"osp-guide: n_samples + guide_steps * guide_particles must be at most {M}")
    keys = window_keys(windows.index)                                         # [B]
    rows = bank.rows(keys, K)                                                 # [B, K]
    # small tensors: one torch thread (inference.util.threads); two threads were ~9x slower on a loaded 2-core machine
    with torch_threads(1):
        fit = fit_guides(obs, veh, vmask, params, opt, bank, keys, K)
    with torch.no_grad(), torch_threads(1):
        step = guide_step(fit, bank, rows, params)
        log_w, weights, ess = step.weighted
        k_hat = torch.full((B,), math.nan, dtype=DTYPE)
        if len(fit.active):
            k_hat[fit.active] = pareto_k(log_w[fit.active])
        paths = guide_futures(obs, veh, vmask, params, fit, step, bank, rows, windows.n_pred, opt.forward)
        samples = paths.transpose(0, 1).to(windows.observed.dtype)           # [B, K, n_pred, 2]
        d = guide_decisions(obs, veh, vmask, params, step)
    if opt.forward != "sample":
        weights = torch.full_like(weights, 1.0 / K)
    fitted = torch.zeros(B, dtype=torch.bool)
    fitted[fit.active] = True                    # the others: log weights 0 on their exact posterior (module doc)
    frac = opt.collapse_fraction
    finite = torch.isfinite(k_hat)
    info = {"n_windows": B, "guide_windows": int(len(fit.active)), "collapsed": int((ess < frac * K).sum()),
            "pareto_k_gt_0.5": int((k_hat[finite] > 0.5).sum()), "pareto_k_gt_0.7": int((k_hat[finite] > 0.7).sum()),
            "pareto_k_sum": float(k_hat[finite].sum()), "pareto_k_n": int(finite.sum()),
            "ess_sum": float(ess.sum()), "guide_seconds": round(fit.seconds, 3),
            "pareto_k": k_hat, "log_weights": log_w, "fitted": fitted}
    return Prediction(samples=samples, weights=weights.to(windows.observed.dtype), ess=ess, info=info,
                      p_attention=d.p_attention, p_yield=d.p_yield, p_none=d.p_none, p_scale=d.p_scale)
