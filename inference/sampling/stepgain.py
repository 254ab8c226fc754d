"""The per-step-gain mixture proposal of windows where the pedestrian likely yielded while observed (issue 28).

Why. The q = 1 and gain-h proposals observe every step through one gain. Where the pedestrian yielded at some
observed steps and walked at others, the posterior of v has a "slowed by yielding" part that neither covers:
no draw lands there, the weights look healthy and the posterior is too narrow (SBC, ``inference.lab.sbc``).

The proposal. From the first pass's decision marginals (``DecisionMarginals``, the weighted draws'
``P(r_t, q_t | data)``) each observed step gets the moments of its velocity factor,

    E[g_t] = 1 - P(q_t = 0) (1 - fbar_t),   E[g_t^2] = 1 - P(q_t = 0) (1 - fbar2_t),

``fbar_t``, ``fbar2_t`` the attention-weighted f_u, f_u^2 of the candidates at xhat_{t-1}; the velocity model
observed through these per-step gains (``proposal.step_gain_gaussian``: the Gaussian of the expected complete-data
log-likelihood, an EM-like refinement) is ``q_g``, refined ``ROUNDS`` times, each from the previous mixture's
decisions. Each window triggered (some observed step with ``P(q_t = 0) > TRIGGER``) draws K/2 samples from the
q = 1 proposal (its class mixture with J > 1) and K/2 from ``q_g`` (same class probabilities), and weighs them all
against the deterministic mixture (the balance heuristic, Veach and Guibas 1995; Owen and Zhou 2000):

    w_k ∝ p(c, v^k, data) / (q_1(c, v^k) / 2 + q_g(c, v^k) / 2)
        ∝ exp(sum_t log L_t / N_t) / (1/2 + exp(log q_g - log q_1) / 2),

since ``p(c, v, data) / q_1(c, v)`` is ``prod_t L_t / N_t`` up to a window constant (``weights``' claim). Every
draw of either half is weighed by the same mixture density, so the estimator is consistent whatever q_g is: no
choice is made on the samples. The proposal's randomness is the bank's: the q = 1 half reads rows 0 .. K/2 - 1 of
the window's rows, q_g the normals of the other K/2.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import NamedTuple

import torch
from torch import Tensor

from inference.importance import DecisionMarginals, normalise
from inference.kalman import class_covariance
from inference.sampling.context import Context
from inference.sampling.decisions import reduce_decisions, scale_posterior
from inference.sampling.kernel import Kernel
from inference.sampling.proposal import Proposal, StepGainGaussian, step_gain_gaussian
from inference.sampling.vehicles import Vehicles
from inference.sampling.weights import (
    ObservedWeights,
    allocate,
    class_draws,
    class_log_posterior,
    observed_log_ratio,
    observed_weights,
)
from osp_pyro.functions import influence
from osp_pyro.geometry import vehicle_ahead

DTYPE = torch.float64
ROUNDS = 2             # EM-like refinements of the gains (chosen on SBC seeds 1 and 2, not the reported seed 0)
TRIGGER = 0.1          # a window is refined if the first pass gives some observed step P(q_t = 0) above this


class MixedDraws(NamedTuple):
    """The draws of the windows that took the mixture proposal."""
    idx: Tensor          # [W] their rows in the chunk
    v: Tensor            # [W, K, n_obs, 2] float64
    cls: Tensor          # [W, K] long scale class of each draw


def expected_gains(ctx: Context, obs: Tensor, veh: Vehicles, dec: DecisionMarginals) -> tuple[Tensor, Tensor]:
    """(E[g_t], E[g_t^2]) [B, n_obs - 1] of the observed steps' velocity factors under the decisions ``dec``."""
    p, n = ctx.params, obs.shape[1] - 1
    lat = veh.geometry(obs[:, :n], ctx.kernel.l, p.u_max).lat                       # [B, V, n]
    f = influence(lat, torch.tensor(p.u, dtype=DTYPE), p.u_max).transpose(1, 2)      # [B, n, V]
    att = dec.p_attention
    total = att.sum(-1)
    norm = torch.where(total > 0, total, 1.0)
    fbar = torch.where(total > 0, (att * f).sum(-1) / norm, 1.0)
    f2bar = torch.where(total > 0, (att * f * f).sum(-1) / norm, 1.0)
    py = dec.p_yield
    return 1.0 - py * (1.0 - fbar), 1.0 - py * (1.0 - f2bar)


def class_priors(ctx: Context, n_obs: int) -> tuple[Tensor, Tensor]:
    """(prior precisions [U, n_obs, n_obs] of the distinct observed random-walk sds, [J] long class -> its index)."""
    p = ctx.params
    sds = sorted(set(p.velocity_scales))
    index = torch.tensor([sds.index(s) for s in p.velocity_scales])
    prec = torch.stack([torch.linalg.inv(class_covariance(n_obs, torch.tensor(s * p.sigma_v, dtype=DTYPE)))
                        for s in sds])
    return 0.5 * (prec + prec.mT), index


def mixture_draws(ctx: Context, y: Tensor, rows: Tensor, log_prior: Tensor,
                  q_g: StepGainGaussian, index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(v [W, K, n_obs, 2] float64, classes [W, K], centre [W, n_obs, 2] = E_q[v]) of the mixture proposal: the
    q = 1 class mixture on rows[:, :K/2], q_g on the normals of rows[:, K/2:] (module docstring)."""
    W, K = rows.shape
    K1 = K // 2
    n_obs = y.shape[1] + 1
    vx, vy, cls1, centre1 = class_draws(ctx, y, rows[:, :K1], 1.0, log_prior)
    v1 = centre1[:, None] + torch.stack([vx, vy], -1).to(DTYPE).view(W, K1, n_obs, 2)
    cls2 = allocate(class_log_posterior(ctx, y, 1.0, log_prior), K - K1)
    v2 = q_g.draw(ctx.bank.bank.normal[rows[:, K1:], :n_obs].to(DTYPE), index[cls2])
    frac = torch.stack([(cls2 == c).double().mean(1) for c in range(len(index))], 1)      # [W, J]
    centre2 = torch.einsum("wj,wjtc->wtc", frac, q_g.mean[:, index])
    centre = (K1 * centre1 + (K - K1) * centre2) / K
    return torch.cat([v1, v2], 1), torch.cat([cls1, cls2], 1), centre


def mixture_weights(ctx: Context, obs: Tensor, y: Tensor, veh: Vehicles, rows: Tensor, log_prior: Tensor,
                    dec: DecisionMarginals) -> tuple[ObservedWeights, MixedDraws]:
    """The importance step of the mixture proposal for windows ``obs`` [W, n_obs, 2] whose first pass gave the
    decisions ``dec`` (module docstring): their ``ObservedWeights`` and draws."""
    W, K = rows.shape
    n_obs, V, p = obs.shape[1], veh.pos.shape[1], ctx.params
    prior_prec, index = class_priors(ctx, n_obs)
    g1, g2 = expected_gains(ctx, obs, veh, dec)
    q_g = step_gain_gaussian(prior_prec, y, g1, g2, ctx.obs_sd)
    ones = torch.ones_like(g1)
    q_1 = step_gain_gaussian(prior_prec, y, ones, ones, ctx.obs_sd)
    v, cls, centre = mixture_draws(ctx, y, rows, log_prior, q_g, index)
    dev = (v - centre[:, None]).reshape(W * K, n_obs, 2)
    prop = Proposal(1.0, None, None, dev[..., 0].T.to(ctx.dtype).contiguous(), dev[..., 1].T.to(ctx.dtype).contiguous(),
                    dev.norm(dim=-1).amax(0), None)
    lr = observed_log_ratio(ctx, prop, obs, veh, centre, torch.arange(W * K).view(W, K))
    K1 = K // 2
    d = q_g.log_prob(v, index[cls]) - q_1.log_prob(v, index[cls])               # log q_g(c, v) - log q_1(c, v)
    mix = torch.logaddexp(torch.full_like(d, math.log(K1 / K)), d + math.log((K - K1) / K))
    wt = normalise(lr.log_ratio.to(DTYPE) - mix)
    p_scale, scale = None, None
    if p.n_scales > 1:
        ss = torch.diff(v, dim=2).square().sum((-1, -2))                             # [W, K] sum_t |v_t - v_{t-1}|^2
        sigmas = torch.tensor(p.velocity_scales, dtype=DTYPE) * p.sigma_v
        p_scale = scale_posterior(ss, 2 * (n_obs - 1), sigmas, log_prior, wt.weights)
        scale = torch.tensor(p.free_scales, dtype=DTYPE)[cls]
    decisions = reduce_decisions(lr.blocks, wt.weights, n_obs - 1, V, p_scale) if ctx.decisions else None
    out = ObservedWeights(wt.log_ratio, wt.ess, centre, v[:, :, -1] - centre[:, None, -1], 0, lr.stats, scale,
                          decisions)
    return out, MixedDraws(torch.arange(W), v, cls)


def exact_context(ctx: Context) -> Context:
    """``ctx`` in float64 (cached in it): the mixture's log ratios are differences of terms of tens of nats, which
    float32 would leave at 1e-5 and at the mercy of how the pairs fall into blocks (chunking)."""
    if "float64" not in ctx.proposals:
        opts = replace(ctx.options, dtype="float64")
        ctx.proposals["float64"] = replace(ctx, options=opts, kernel=Kernel.of(ctx.params, ctx.kernel.l, DTYPE),
                                           proposals={})
    return ctx.proposals["float64"]


def step_gain_weights(ctx: Context, obs: Tensor, veh: Vehicles, rows: Tensor) -> tuple[ObservedWeights,
                                                                                        MixedDraws | None]:
    """``weights.observed_weights``, then the mixture proposal (module docstring) for the windows whose first pass
    says some observed step was likely yielded, written into the result at their rows; and their draws (None:
    no window triggered)."""
    w = observed_weights(ctx, obs, veh, rows)
    if w.decisions is None:
        raise ValueError("the step-gain proposal reads the first pass's decisions (Context.decisions)")
    trig = (w.decisions.p_yield.amax(-1) > TRIGGER).nonzero().squeeze(-1)
    if not len(trig):
        return w, None
    p = ctx.params
    y = (obs[trig, 1:] - obs[trig, :-1]) / p.dt
    sub = veh.select(trig)
    if p.n_scales > 1:
        ahead = vehicle_ahead(obs[trig], sub.pos, sub.mask, p) if p.ahead_scale_probs else None
        log_prior = p.scale_prior(ahead).log().expand(len(trig), p.n_scales)
    else:
        log_prior = torch.zeros(len(trig), 1, dtype=DTYPE)
    dec = w.decisions.select(trig)
    for _ in range(ROUNDS):                 # each round's gains from the previous round's decisions (EM-like)
        m, draws = mixture_weights(exact_context(ctx), obs[trig], y, sub, rows[trig], log_prior, dec)
        dec = m.decisions
    w.log_ratio[trig], w.ess[trig], w.vmean[trig], w.dev29[trig] = m.log_ratio, m.ess, m.vmean, m.dev29
    if w.scale is not None:
        w.scale[trig] = m.scale
    w.decisions.put(trig, m.decisions)
    stats = {**w.stats, "step_gain": len(trig), "obs_pairs": w.stats["obs_pairs"] + m.stats["obs_pairs"],
             "obs_elements": w.stats["obs_elements"] + m.stats["obs_elements"]}
    return w._replace(stats=stats), draws._replace(idx=trig)


__all__ = ["TRIGGER", "MixedDraws", "expected_gains", "mixture_weights", "step_gain_weights"]
