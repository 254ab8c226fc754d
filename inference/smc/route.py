"""``osp-smc``: the particle filter (``smc.filter``) over each window's observed frames, then the osp sampler's
forward sampling (``sampling.forward``) from each particle's v_29, scale class and weight.

What every route returns: weighted draws (v and the future positions), the decision marginals (exact given each
draw, ``posterior.discrete.decisions_given_draws``), a log-evidence estimate and the ESS. The filter's noise is
keyed by the window (``smc.keyed``), the forward's by the sampler's bank rows: results do not depend on chunking.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from inference.importance import DecisionMarginals
from inference.posterior.discrete import decisions_given_draws
from inference.sampling.context import Context, make_context, read_options
from inference.sampling.forward import forward
from inference.sampling.sampler import check_observed, relative_observations
from inference.sampling.vehicles import Vehicles
from inference.smc.filter import DTYPE, Draws, Particles, StepInputs
from inference.types import PredictConfig, Prediction, check_prediction
from inference.util.noise import window_keys
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.geometry import vehicle_ahead
from osp_pyro.params import OSPParams

CHUNK = 256                 # most windows per filter batch (its mixture weights hold K x K numbers per window)


class WindowFilter(NamedTuple):
    """The filter's result on a batch of windows, with what forward sampling needs."""
    draws: Draws
    origin: Tensor           # [B, 2] xhat_29 (float64; positions below are relative to it)
    vehicles: Vehicles
    log_prior: Tensor        # [B, J] log p(c | window) (the vehicle-ahead covariate included)


def log_class_prior(params: OSPParams, obs: Tensor, veh: Vehicles) -> Tensor:
    """[B, J] log pi_c(a) of windows ``obs`` (relative, as ``veh``)."""
    ahead = vehicle_ahead(obs, veh.pos, veh.mask, params) if params.ahead_scale_probs else None
    return params.scale_prior(ahead).log().expand(len(obs), params.n_scales)


def window_steps(obs: Tensor, veh: Vehicles, params: OSPParams, l: float) -> list[StepInputs]:
    """The observed steps t = 1 .. n_obs - 1 of windows ``obs`` [B, n_obs, 2] (relative, as ``veh``)."""
    n = obs.shape[1] - 1
    geo = veh.geometry(obs[:, :n], l, params.u_max).geo                                # [B, V, n]
    return [StepInputs(obs[:, t - 1], obs[:, t] - obs[:, t - 1], veh.pos[:, :, t - 1], veh.vel[:, :, t - 1],
                       veh.mask, geo[:, :, t - 1]) for t in range(1, n + 1)]


def filter_windows(windows: Windows, params: OSPParams, config: PredictConfig, l: float | None = None) -> WindowFilter:
    """The filter over every observed step of ``windows`` (one batch), K = ``config.n_samples`` particles."""
    origin, obs = relative_observations(windows)
    veh = Vehicles.of(windows, config.vehicles, params.min_vehicle_speed, origin)
    log_prior = log_class_prior(params, obs, veh)
    keys = window_keys(windows.index)
    state = Particles.new(params, config.seed, torch.arange(len(windows)), keys, config.n_samples, log_prior)
    for inp in window_steps(obs, veh, params, params.l if l is None else l):
        state.step(inp)
    return WindowFilter(state.finish(), origin, veh, log_prior)


def decisions(windows: Windows, params: OSPParams, config: PredictConfig, draws: Draws,
              log_prior: Tensor) -> DecisionMarginals:
    """sum_k w_k P(r_t, q_t, c | v^k, data) at the observed steps, exact given each draw of v_0 .. v_29."""
    pos, vel, mask = windows.scenario_vehicles(config.vehicles)
    s = windows.scene
    present = mask[s][..., None].expand(-1, -1, pos.shape[2])
    return decisions_given_draws(windows.observed.to(DTYPE), pos[s], vel[s], present, params, draws.v,
                                 draws.log_weights, log_prior)


def forward_samples(ctx: Context, windows: Windows, wf: WindowFilter, out: Tensor | None = None) -> Tensor:
    """[B, K, n_pred, 2] float64: the sampler's forward from each particle's v_29 (and class's f_c), bank rows of
    the window's key (as ``osp``)."""
    d = wf.draws
    B, K = d.log_weights.shape
    rows = ctx.bank.bank.rows(window_keys(windows.index), K)
    w = d.weights
    v_last = d.v[:, :, -1]                                                             # [B, K, 2] v_29
    centre = (w[..., None] * v_last).sum(1)
    if ctx.random_walk:
        v29 = v_last
    else:
        v29 = centre[:, None].expand(B, K, 2)
    scale = None
    if ctx.params.n_scales > 1 and ctx.random_walk:
        scale = torch.tensor(ctx.params.free_scales, dtype=DTYPE)[d.scale]
    samples, _ = forward(ctx, wf.origin, v29, wf.vehicles, rows, windows.n_obs, windows.n_pred, centre, out, scale)
    return samples


def predict_chunk(windows: Windows, params: OSPParams, config: PredictConfig, ctx: Context) -> tuple[Prediction, Draws]:
    """The route on one batch: (its Prediction, the filter's draws)."""
    wf = filter_windows(windows, params, config, ctx.kernel.l)
    d = wf.draws
    samples = forward_samples(ctx, windows, wf)
    K = config.n_samples
    weights = d.weights if ctx.random_walk else torch.full_like(d.weights, 1.0 / K)
    info = {"n_windows": len(windows), "ess_sum": float(d.ess.sum()), "resamples": int(d.resamples.sum()),
            "collapsed": int((d.ess < ctx.options.collapse_fraction * K).sum())}
    pred = Prediction(samples=samples, weights=weights.to(windows.observed.dtype), ess=d.ess, info=info,
                      log_weights=d.log_weights if ctx.random_walk else None)
    if ctx.decisions:
        m = decisions(windows, params, config, d, wf.log_prior)
        pred.p_attention, pred.p_none, pred.p_yield, pred.p_scale = m.p_attention, m.p_none, m.p_yield, m.p_scale
    return pred, d


def run_smc(windows: Windows, params: OSPParams, config: PredictConfig) -> tuple[Prediction, Draws]:
    """(Prediction, draws) of every window, batches of ``chunk_size`` (at most ``CHUNK``) windows, ``threads``
    torch threads (the sampler's options; default one)."""
    check_observed(windows, params)
    if not len(windows):
        raise ValueError("osp-smc: no windows to predict")
    opts = read_options(config)
    chunk = min(opts.chunk_size, CHUNK)
    preds, draws = [], []
    with torch_threads(opts.threads), torch.inference_mode():
        ctx = make_context(params, config, windows.n_obs, windows.n_pred, options=opts)
        for a in range(0, len(windows), chunk):
            part = windows.select(torch.arange(a, min(a + chunk, len(windows))))
            p, d = predict_chunk(part, params, config, ctx)
            preds.append(p)
            draws.append(d)
    return join(preds), Draws(*(torch.cat(f) for f in zip(*draws)))


def join(preds: list[Prediction]) -> Prediction:
    """One Prediction of consecutive batches."""
    cat = lambda name: None if getattr(preds[0], name) is None else torch.cat([getattr(p, name) for p in preds])  # noqa: E731
    info: dict = {}
    for p in preds:
        for k, v in p.info.items():
            info[k] = info.get(k, 0) + v
    out = Prediction(cat("samples"), cat("weights"), cat("ess"), None, info, cat("log_weights"))
    out.p_attention, out.p_none, out.p_yield, out.p_scale = (cat(n) for n in ("p_attention", "p_none", "p_yield",
                                                                                "p_scale"))
    return out


def predict_smc(windows: Windows, params: OSPParams, config: PredictConfig) -> Prediction:
    """``osp-smc``: weighted samples [B, K, n_pred, 2] of the posterior predictive by the particle filter (module
    docstring); the log-evidence of each window is in ``run_smc``'s draws (``Draws.log_evidence``)."""
    pred, _ = run_smc(windows, params, config)
    return check_prediction(windows, pred)


__all__ = ["WindowFilter", "decisions", "filter_windows", "predict_smc", "run_smc", "window_steps"]
