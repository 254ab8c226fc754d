"""A route's weighted posterior draws of the latents, for validation: v, the scale class, the observed decisions.

The ``osp`` route's public result, ``Prediction``, holds the future positions and their weights. Validation also
needs what the importance sampler holds behind them: each draw's desired velocities v_0 .. v_29 and scale class.
``osp_draws`` runs the route (``inference.evaluation.methods``), then re-derives those from the same keyed noise
bank through the sampler's own functions (``observed_weights``: deterministic given the window's key, so the
same draws), identifies the proposal each window kept (q = 1 or gain h; with J > 1 the class mixture) by its
v_29 deviations, and checks that the weights it re-derived are the Prediction's. When the importance step exposes
its draws (issue 25), this module shrinks to reading them.

Decisions at the observed steps given v are exact and cheap (``osp_pyro.interaction.step_log_joint``: the steps'
(r_t, q_t) are independent given v in the anchored model), so ``observed_yields`` draws them for every v.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from inference.evaluation.methods import get_predictor
from inference.sampling.context import Context, make_context, read_options
from inference.sampling.csis import csis_weights, find_net
from inference.sampling.proposal import GAINS
from inference.sampling.sampler import relative_observations
from inference.sampling.stepgain import step_gain_weights
from inference.sampling.vehicles import Vehicles
from inference.sampling.weights import class_draws
from inference.types import PredictConfig
from inference.util.noise import window_keys
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.geometry import vehicle_ahead, vehicle_velocities
from osp_pyro.interaction import step_log_joint
from osp_pyro.params import OSPParams

DTYPE = torch.float64
ROUTES = ("osp", "osp-csis", "osp-smc")
STEP_GAIN = 0.0          # RouteDraws.gain of a window on the step-gain mixture proposal (sampling.stepgain)


class RouteDraws(NamedTuple):
    """K weighted draws of the posterior of every window (``weights`` = softmax of ``log_weights`` per row)."""
    log_weights: Tensor   # [B, K] float64 the route's log importance weights (up to a constant per window)
    v: Tensor             # [B, K, n_obs, 2] float64 v_0 .. v_{n_obs-1} of each draw, m/s
    scale: Tensor         # [B, K] long scale class of each draw (0 if J = 1)
    gain: Tensor          # [B] float64 the gain h of the proposal the window kept (1: q = 1; STEP_GAIN: the mixture)
    samples: Tensor       # [B, K, n_pred, 2] the future positions (Prediction.samples)
    ess: Tensor           # [B]

    @property
    def weights(self) -> Tensor:
        return torch.softmax(self.log_weights, -1)


def proposal_paths(ctx: Context, obs: Tensor, veh: Vehicles, rows: Tensor, gain: float) -> tuple[Tensor, Tensor]:
    """(v [B, K, n_obs, 2] float64, classes [B, K]) of the gain-h proposal for windows ``obs`` (relative)."""
    p = ctx.params
    B, K = rows.shape
    y = (obs[:, 1:] - obs[:, :-1]) / p.dt
    if p.n_scales == 1:
        prop = ctx.proposal(gain)
        return prop.mean(y)[:, None] + prop.dev[rows], torch.zeros(B, K, dtype=torch.long)
    ahead = vehicle_ahead(obs, veh.pos, veh.mask, p) if p.ahead_scale_probs else None
    log_prior = p.scale_prior(ahead).log().expand(B, p.n_scales)
    vx, vy, cls, centre = class_draws(ctx, y, rows, gain, log_prior)
    dev = torch.stack([vx, vy], -1).to(DTYPE).view(B, K, -1, 2)
    return centre[:, None] + dev, cls


def chunk_draws(ctx: Context, windows: Windows, config: PredictConfig,
                weigh=step_gain_weights) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """(log weights, v, classes, gain, ess) of one chunk: the sampler's observed step ``weigh`` (``osp``'s, or
    ``osp-csis``'s ``csis_weights``) and the proposal it kept."""
    p = ctx.params
    origin, obs = relative_observations(windows)
    B, K = len(windows), config.n_samples
    rows = ctx.bank.bank.rows(window_keys(windows.index), K)
    veh = Vehicles.of(windows, config.vehicles, p.min_vehicle_speed, origin)
    w, mixed = weigh(ctx, obs, veh, rows)
    v29 = w.vmean[:, -1][:, None] + w.dev29                                       # what predict_chunk moves on
    v = torch.full((B, K, obs.shape[1], 2), float("nan"), dtype=DTYPE)
    cls = torch.zeros(B, K, dtype=torch.long)
    gain = torch.full((B,), float("nan"), dtype=DTYPE)
    if mixed is not None:                         # the step-gain mixture's windows: its own draws (gain 0 marks it)
        v[mixed.idx], cls[mixed.idx], gain[mixed.idx] = mixed.v, mixed.cls, STEP_GAIN
    for h in (1.0, *GAINS):
        todo = gain.isnan().nonzero().squeeze(-1)
        if not len(todo):
            break
        vh, ch = proposal_paths(ctx, obs[todo], veh.select(todo), rows[todo], h)
        same = (vh[:, :, -1] - v29[todo]).abs().amax((1, 2)) <= 1e-9 * (1 + v29[todo].abs().amax((1, 2)))
        hit = todo[same]
        v[hit], cls[hit], gain[hit] = vh[same], ch[same], h
    if gain.isnan().any():
        raise RuntimeError("inference.lab.draws: the sampler kept a proposal this adapter does not know "
                           f"({int(gain.isnan().sum())} windows); update proposal_paths")
    return w.log_ratio.to(DTYPE), v, cls, gain, w.ess


def osp_draws(windows: Windows, params: OSPParams, config: PredictConfig | None = None,
              chunk: int = 256, method: str = "osp") -> RouteDraws:
    """The ``osp`` (or ``osp-csis``) route's weighted draws (module docstring); ``config.options["forward"]`` must
    be ``"sample"`` (the model's posterior predictive; ``"posterior-mean"`` is no posterior of the future)."""
    if method not in ("osp", "osp-csis"):
        raise ValueError(f"route draws: method {method!r} is not an importance-sampling route; routes: "
                         f"{', '.join(ROUTES)}")
    config = config or PredictConfig()
    predictor, cfg, params = get_predictor(method, config, params)
    weigh = step_gain_weights
    if method == "osp-csis":
        net = find_net(params)
        weigh = lambda c, o, v, r: csis_weights(c, o, v, r, net)
    opts = read_options(cfg)
    if opts.forward != "sample":
        raise ValueError(f"osp_draws needs forward 'sample' (the model's posterior predictive), got {opts.forward!r}")
    pred = predictor(windows, params, cfg)
    with torch_threads(1):             # small tensors: one thread is faster, and far faster on a loaded machine
        ctx = make_context(params, cfg, windows.n_obs, windows.n_pred, options=opts)
        parts = [chunk_draws(ctx, windows.select(torch.arange(a, min(a + chunk, len(windows)))), cfg, weigh)
                 for a in range(0, len(windows), chunk)]
    logw, v, cls, gain, ess = (torch.cat(f) for f in zip(*parts))
    if not torch.allclose(torch.softmax(logw, -1), pred.weights.to(DTYPE), rtol=1e-6, atol=1e-9):
        raise RuntimeError("inference.lab.draws: the re-derived weights are not the Prediction's; the sampler "
                           "changed under this adapter")
    return RouteDraws(logw, v, cls, gain, pred.samples, ess)


def smc_draws(windows: Windows, params: OSPParams, config: PredictConfig | None = None) -> RouteDraws:
    """The ``osp-smc`` route's weighted draws: the particle filter exposes them (``inference.smc.run_smc``)."""
    from inference.smc.route import run_smc
    pred, d = run_smc(windows, params, config or PredictConfig())
    return RouteDraws(d.log_weights, d.v, d.scale, torch.ones(len(windows), dtype=DTYPE), pred.samples, d.ess)


def route_draws(method: str, windows: Windows, params: OSPParams, config: PredictConfig | None = None) -> RouteDraws:
    """The weighted draws of route ``method`` (one of ``ROUTES``)."""
    if method not in ROUTES:
        raise ValueError(f"no draws for method {method!r}; routes: {', '.join(ROUTES)}")
    if method == "osp-smc":
        return smc_draws(windows, params, config)
    return osp_draws(windows, params, config, method=method)


def observed_yields(windows: Windows, v: Tensor, generator: torch.Generator, params: OSPParams,
                    chunk: int = 64) -> Tensor:
    """[B, K] long: the number of yielding steps among t = 1 .. n_obs - 1, one exact draw from
    p(q | v, data) per draw of ``v`` [B, K, >= n_obs - 1, 2] (each step's (r_t, q_t) given v_{t-1}: the softmax of
    ``step_log_joint``; steps are independent given v)."""
    out = torch.empty(v.shape[:2], dtype=torch.long)
    with torch_threads(1):
        return yields_into(out, windows, v, generator, params, chunk)


def yields_into(out: Tensor, windows: Windows, v: Tensor, generator: torch.Generator, params: OSPParams,
                chunk: int) -> Tensor:
    """``observed_yields`` chunk by chunk of windows, into ``out`` [B, K]."""
    B, n = len(windows), windows.n_obs - 1
    for a in range(0, B, chunk):
        b = min(a + chunk, B)
        w = windows.select(torch.arange(a, b))
        origin = w.observed[:, -1].to(DTYPE)
        obs = w.observed.to(DTYPE) - origin[:, None]
        veh, mask = w.vehicle_tracks()
        veh = veh[:, :, :windows.n_obs].to(DTYPE)
        vel = vehicle_velocities(veh, params.dt)[:, :, :n].permute(0, 2, 1, 3)     # [b, n, V, 2] at frames t-1
        rel = (veh - origin[:, None, None])[:, :, :n].permute(0, 2, 1, 3)
        m = mask[:, None, :].expand(-1, n, -1)
        joint = step_log_joint(obs[:, None, :-1], obs[:, None, 1:], v[a:b, :, :n].to(DTYPE), rel[:, None],
                               vel[:, None], m[:, None], params)                       # [b, K, n, V+1, 2]
        flat = joint.flatten(-2)
        gumbel = -torch.log(-torch.log(torch.rand(flat.shape, generator=generator, dtype=DTYPE)))
        pick = (flat + gumbel).argmax(-1)                                            # component (i, j) = i * 2 + j
        out[a:b] = (pick % 2 == 0).sum(-1)
    return out


__all__ = ["ROUTES", "STEP_GAIN", "RouteDraws", "observed_yields", "osp_draws", "proposal_paths", "route_draws",
           "smc_draws"]
