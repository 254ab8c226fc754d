"""The evidence log p(observed window) = log p(xhat_1 .. xhat_29 | xhat_0, vehicles): a route's estimate and a
large-sample reference.

    p(xhat) = E_q[ p(v) prod_t L_t(v_{t-1}) / q(v) ],   log Z_hat = log mean_k exp(log w_k)

for draws v^k ~ q of v_0 .. v_29 (``docs/design.md``: ``L_t`` the anchored step likelihood with (r_t, q_t) summed
out, ``osp_pyro.interaction.step_log_likelihood``; ``p(v)`` the random-walk prior; everything in float64 and
normalised, so Z_hat is a density of the observed positions). ``log_weights`` evaluates ``log w`` for any draws
and Gaussian proposal mixture; ``route_log_evidence`` uses the ``osp`` route's own draws and the proposal each
window kept (q = 1 or gain h: the Kalman posterior of ``N(dxhat_t; h v dt, sigma_x^2 I)``), and
``reference_log_evidence`` draws 100,000 fresh v from the defensive mixture of all five gain proposals, which
covers the yield-while-observed mode the q = 1 proposal misses. J = 1 (one random walk) only, for now.

``log Z_hat`` is unbiased in Z, and biased down in log Z by about var(w) / (2 K mean(w)^2).
"""
from __future__ import annotations

import math
from dataclasses import replace

import torch
from torch import Tensor

from inference.lab.draws import STEP_GAIN, osp_draws
from inference.nuts.whitening import GaussianProposal, gain_proposal
from inference.sampling.proposal import GAINS
from inference.types import PredictConfig
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.geometry import vehicle_velocities
from osp_pyro.interaction import step_log_likelihood
from osp_pyro.model import random_walk_covariance
from osp_pyro.params import OSPParams

DTYPE = torch.float64
REFERENCE_DRAWS = 100_000


def gaussian_log_pdf(v: Tensor, mean: Tensor, tril: Tensor, log_det: Tensor) -> Tensor:
    """[B, K]: log N(v; mean, cov) summed over both axes; v [B, K, T, 2], mean [B, T, 2] (or [T, 2]), cov = L L^T."""
    diff = (v - mean.unsqueeze(-3)).transpose(-1, -2)                      # [B, K, 2, T]
    z = diff @ torch.linalg.inv(tril).T                                     # L^-1 (v - mean) per axis
    quad = z.square().sum((-1, -2))                                         # [B, K]
    T = v.shape[-2]
    return -0.5 * quad - log_det - T * math.log(2 * math.pi)


def log_likelihood(windows: Windows, v: Tensor, params: OSPParams) -> Tensor:
    """[B, K] sum_t log L_t(v_{t-1}) over the observed steps t = 1 .. n_obs - 1 (positions relative to xhat_29).

    A step where no vehicle can be a candidate for any v (R_t's v-free part: moving, x_par >= -l, |x_perp| <=
    u_max) has r_t = none, q_t = 1, so L_t = N(dxhat_t; v_{t-1} dt, sigma_x^2 I) in closed form; the others go
    through ``step_log_likelihood``."""
    n, dt, sx = windows.n_obs - 1, params.dt, params.sigma_x
    origin = windows.observed[:, -1].to(DTYPE)
    obs = windows.observed.to(DTYPE) - origin[:, None]
    veh, mask = windows.vehicle_tracks()
    veh = veh[:, :, :windows.n_obs].to(DTYPE)
    vel = vehicle_velocities(veh, dt)[:, :, :n].permute(0, 2, 1, 3)                  # [B, n, V, 2] at frames t-1
    rel = (veh - origin[:, None, None])[:, :, :n].permute(0, 2, 1, 3)
    m = mask[:, None, :].expand(-1, n, -1)
    vt = v[:, :, :n].to(DTYPE)                                                     # [B, K, n, 2]
    d = (obs[:, 1:] - obs[:, :-1])[:, None]                                       # [B, 1, n, 2]
    out = ((d - vt * dt).square().sum(-1) * (-0.5 / sx ** 2) - 2 * math.log(sx * math.sqrt(2 * math.pi)))
    speed = vel.norm(dim=-1)
    head = vel / speed.clamp_min(params.min_vehicle_speed)[..., None]
    off = obs[:, :-1, None] - rel                                                 # [B, n, V, 2] x_{t-1} - y_{t-1}
    par = (off * head).sum(-1)
    lat = off[..., 0] * head[..., 1] - off[..., 1] * head[..., 0]
    maybe = (m & (speed > params.min_vehicle_speed) & (par >= -params.l) & (lat.abs() <= params.u_max)).any(-1)
    b, t = maybe.nonzero(as_tuple=True)
    if len(b):
        ll = step_log_likelihood(obs[b, t][:, None], obs[b, t + 1][:, None], vt[b, :, t], rel[b, t][:, None],
                                 vel[b, t][:, None], m[b, t][:, None], params)        # [P, K]
        out[b, :, t] = ll
    return out.sum(-1)


def log_weights(windows: Windows, v: Tensor, params: OSPParams, proposals: list[GaussianProposal],
                mix: Tensor | None = None) -> Tensor:
    """[B, K] log p(v) + sum_t log L_t - log q(v), q = sum_j mix_j q_j (``mix`` [J] or [B, J]; default equal)."""
    if params.n_scales != 1:
        raise NotImplementedError("inference.lab.evidence: J > 1 scale classes are not handled yet")
    T = v.shape[-2]
    C = torch.linalg.cholesky(random_walk_covariance(T, params.sigma_v, DTYPE))
    log_prior = gaussian_log_pdf(v, v.new_zeros(T, 2), C, 2 * torch.log(torch.diagonal(C)).sum())
    J = len(proposals)
    mix = torch.full((J,), 1.0 / J, dtype=DTYPE) if mix is None else mix.to(DTYPE)
    comps = torch.stack([gaussian_log_pdf(v, q.mean, q.tril, q.log_det) for q in proposals], -1)   # [B, K, J]
    log_q = torch.logsumexp(comps + mix.log().unsqueeze(-2), -1)
    return log_prior + log_likelihood(windows, v, params) - log_q


def log_mean_exp(a: Tensor) -> Tensor:
    return torch.logsumexp(a, -1) - math.log(a.shape[-1])


def route_log_evidence(windows: Windows, params: OSPParams, config: PredictConfig | None = None,
                       method: str = "osp") -> Tensor:
    """[B] the ``osp`` (or ``osp-csis``) route's log p(observed window): log mean of its K draws' weights under the
    proposal each window kept (module docstring). Its log weights differ from the route's by a constant per window.
    ``osp-smc``: the particle filter's own estimate (``Draws.log_evidence``, the log of its weights' sum).
    ``osp-guide``: ``guide_log_evidence``."""
    if method == "osp-guide":
        return guide_log_evidence(windows, params, config)
    if method == "osp-smc":
        from inference.smc.route import run_smc
        return run_smc(windows, params, config or PredictConfig())[1].log_evidence.to(DTYPE)
    d = osp_draws(windows, params, config, method=method)
    out = torch.empty(len(windows), dtype=DTYPE)
    with torch_threads(1):
        for h in d.gain.unique().tolist():
            idx = (d.gain == h).nonzero().squeeze(-1)
            w = windows.select(idx)
            if h == STEP_GAIN:      # the mixture's log weights are sum_t log L_t / N_t - log(q_mix / q_1): + log Z_1
                out[idx] = log_mean_exp(d.log_weights[idx] + q1_log_evidence(w.observed, params)[:, None])
            else:
                out[idx] = log_mean_exp(log_weights(w, d.v[idx], params, [gain_proposal(w.observed, params, h)]))
    return out


def guide_log_evidence(windows: Windows, params: OSPParams, config: PredictConfig | None = None) -> Tensor:
    """[B] the ``osp-guide`` route's log p(observed window): log mean of its K weights. They are full importance
    weights against the exact model, ``log p(v) + sum_t log L_t(v_{t-1}) - log q_b(v)``, and the guide q_b is
    fitted on bank rows disjoint from its proposal draws, so given q_b their mean is unbiased for p(xhat). A window
    the guide does not fit (no possible candidate at any observed step) has weights 0 on the q = 1 Kalman
    posterior, its exact posterior: its evidence is ``q1_log_evidence``."""
    from inference.evaluation.methods import get_predictor
    predictor, cfg, params = get_predictor("osp-guide", config or PredictConfig(), params)
    info = predictor(windows, params, cfg).info
    out = log_mean_exp(info["log_weights"].to(DTYPE))
    fitted = info["fitted"]
    if (~fitted).any():
        out[~fitted] = q1_log_evidence(windows.observed[~fitted], params)
    return out


def q1_log_evidence(observed: Tensor, params: OSPParams) -> Tensor:
    """[B] log Z_1 = log of the integral of p(v) prod_t N(dxhat_t; v_{t-1} dt, sigma_x^2 I) over v (the q = 1 model's
    evidence): log p(v) + sum_t log N_t(v) - log q_1(v) at q_1's mean, where it is the same for every v."""
    obs = observed.to(DTYPE)
    T = obs.shape[1]
    q = gain_proposal(obs, params, 1.0)
    v = q.mean[:, None]                                                    # [B, 1, T, 2]
    C = torch.linalg.cholesky(random_walk_covariance(T, params.sigma_v, DTYPE))
    log_prior = gaussian_log_pdf(v, v.new_zeros(T, 2), C, 2 * torch.log(torch.diagonal(C)).sum())
    d = (obs[:, 1:] - obs[:, :-1])[:, None]
    sx = params.sigma_x
    log_n = ((d - v[:, :, :-1] * params.dt).square().sum(-1) * (-0.5 / sx ** 2)
             - 2 * math.log(sx * math.sqrt(2 * math.pi))).sum(-1)
    return (log_prior + log_n - gaussian_log_pdf(v, q.mean, q.tril, q.log_det))[:, 0]


def reference_log_evidence(windows: Windows, params: OSPParams, n_draws: int = REFERENCE_DRAWS, seed: int = 0,
                           chunk: int = 10_000) -> tuple[Tensor, Tensor]:
    """([B] log Z from ``n_draws`` iid draws of the equal mixture of the q = 1 and gain-h proposals, [B] its ESS)."""
    gen = torch.Generator().manual_seed(int(seed))
    out = [reference_window(windows.select([b]), params, n_draws, chunk, gen) for b in range(len(windows))]
    return tuple(torch.stack(f) for f in zip(*out))


def reference_window(w: Windows, params: OSPParams, n_draws: int, chunk: int,
                     generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """(log Z, ESS) of one window ``w`` by ``reference_log_evidence``'s mixture, in chunks of draws."""
    gains = (1.0, *GAINS)
    props = [gain_proposal(w.observed, params, h) for h in gains]
    parts = []
    with torch_threads(1):             # small tensors: one thread is faster, and far faster on a loaded machine
        for a in range(0, n_draws, chunk):
            k = min(chunk, n_draws - a)
            comp = torch.randint(len(gains), (k,), generator=generator)
            z = torch.randn(k, w.n_obs, 2, generator=generator, dtype=DTYPE)
            v = torch.empty(1, k, w.n_obs, 2, dtype=DTYPE)
            for j, q in enumerate(props):
                sel = comp == j
                v[0, sel] = q.mean[0] + torch.einsum("st,ktc->ksc", q.tril, z[sel])
            parts.append(log_weights(w, v, params, props)[0])
    lw = torch.cat(parts)
    p = torch.softmax(lw, 0)
    return log_mean_exp(lw), 1.0 / (p * p).sum()


def evidence_bias(windows: Windows, params: OSPParams, seeds=range(10), n_reference: int = REFERENCE_DRAWS,
                  config: PredictConfig | None = None, method: str = "osp",
                  reference: tuple[Tensor, Tensor] | None = None) -> dict:
    """The ``osp`` route's log-evidence against the reference on every window, over ``seeds`` (the route's noise
    bank): per window the reference, its ESS, the mean and sd over seeds of ``route - reference``; overall
    ``logz_bias`` (mean over windows of the per-window bias) and ``logz_sd`` (mean over windows of the sd).
    ``reference``: (log Z, ESS) of ``reference_log_evidence(windows, params, n_reference)`` if already computed
    (the table compares every route on the same windows against one reference)."""
    config = config or PredictConfig()
    ref, ref_ess = reference if reference is not None else reference_log_evidence(windows, params, n_reference)
    est = torch.stack([route_log_evidence(windows, params, replace(config, seed=int(s)), method)
                       for s in seeds])                                                              # [S, B]
    err = est - ref
    return {"reference": ref, "reference_ess": ref_ess, "bias": err.mean(0), "sd": err.std(0),
            "logz_bias": float(err.mean()), "logz_sd": float(err.std(0).mean()), "windows": len(windows),
            "seeds": len(est)}


__all__ = [
    "REFERENCE_DRAWS",
    "evidence_bias",
    "gaussian_log_pdf",
    "guide_log_evidence",
    "log_likelihood",
    "log_mean_exp",
    "log_weights",
    "q1_log_evidence",
    "reference_log_evidence",
    "reference_window",
    "route_log_evidence",
]
