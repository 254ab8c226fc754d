"""The per-step-gain mixture proposal of windows where the pedestrian likely yielded while observed (issue 28).

Why. The q = 1 and gain-h proposals observe every step through one gain. Where the pedestrian yielded at some
observed steps and walked at others, the posterior of v has a "slowed by yielding" part that neither covers:
no draw lands there, the weights look healthy and the posterior is too narrow (SBC, ``inference.lab.sbc``).

The proposal. From the q = 1 pass's decision marginals (``DecisionMarginals``, the weighted draws'
``P(r_t, q_t | data)``; the gain-h refinement runs only on the weak windows not triggered, and ``refine_fraction``
0 means the q = 1 proposal alone) each observed step gets the moments of its velocity factor,

    E[g_t] = 1 - P(q_t = 0) (1 - fbar_t),   E[g_t^2] = 1 - P(q_t = 0) (1 - fbar2_t),

``fbar_t``, ``fbar2_t`` the attention-weighted f_u, f_u^2 of the candidates at xhat_{t-1}; the velocity model
observed through these per-step gains (``proposal.step_gain_gaussian``: the Gaussian of the expected complete-data
log-likelihood, an EM-like refinement) is ``q_g``, refined ``ROUNDS`` times, each from the previous mixture's
decisions. Each window triggered (some observed step with ``P(q_t = 0) > TRIGGER``) draws a third of its K
samples from each of three components, q_1 (the q = 1 proposal), q_h (the gain-h proposal whose mean has the best
one-point evidence, ``best_gains``: the whole-window yield a local refinement cannot reach) and q_g, and weighs them
all against the deterministic mixture (the balance heuristic, Veach and Guibas 1995; Owen and Zhou 2000):

    w_k ∝ p(c, v^k, data) / sum_j (n_j / K) q_j(c, v^k),   q_j(c, v) = q_j(c | y) q_j(v | c)
        ∝ exp(sum_t log L_t / N_t) q_1(c, v^k) / sum_j (n_j / K) q_j(c, v^k),

since ``p(c, v, data) / q_1(c, v)`` is ``prod_t L_t / N_t`` up to a window constant (``weights``' claim). Each
component allocates its classes by its own class posterior ``q_j(c | y) ∝ pi_c(a) Z_{j,c}(y)``, Z_{j,c} the
closed-form evidence of y under its gains (``class_log_posteriors``), mixed with the class prior pi_c(a) at
``DEFENSIVE`` (``allocation``: a class no component's evidence favours still gets draws): a slowdown the q = 1
model explains by a rough random walk (a high-sigma class) the yield explains under a low-sigma one, and the q = 1
class posterior, given to every component, left that class almost no draws (SBC of ``osp-pyro-dut``). Every
draw of either half is weighed by the same mixture density, so the estimator is consistent whatever q_g is: no
choice is made on the samples. The proposal's randomness is the bank's: component j reads the normals of its
block of the window's rows. The step runs in float64 (``exact_context``).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import NamedTuple

import torch
from torch import Tensor

from inference.importance import DecisionMarginals, normalise
from inference.sampling.context import Context
from inference.sampling.decisions import reduce_decisions, scale_posterior
from inference.sampling.kernel import Kernel
from inference.sampling.proposal import (
    GAINS,
    Proposal,
    StepGainGaussian,
    random_walk_precision,
    relative_log_densities,
    step_gain_gaussian,
)
from inference.sampling.vehicles import Vehicles
from inference.sampling.weights import (
    BankDraws,
    ObservedWeights,
    allocate,
    class_fractions,
    class_log_posterior,
    observed_log_ratio,
    observed_weights,
)
from osp_pyro.functions import influence
from osp_pyro.geometry import vehicle_ahead
from osp_pyro.model import V0_SCALE

DTYPE = torch.float64
ROUNDS = 2             # EM-like refinements of the gains (chosen on SBC seeds 1 and 2, not the reported seed 0)
DEFENSIVE = 0.1       # share of the class prior in each component's class allocation (seeds 1, 2 of the DUT SBC:
#                        0.05 to 0.2 alike, 0 leaves a few windows' true class no draw)
TRIGGER = 0.3          # refine a window if its first pass gives some observed step P(q_t = 0) above this (seeds 1, 2
#                        pass at 0.1, 0.2, 0.3 alike; 0.3 triggers 140 of every 10th DUT window, 0.1 455)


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


def class_priors(ctx: Context, n_obs: int) -> tuple[tuple[Tensor, Tensor], Tensor]:
    """(the tridiagonal prior precisions of the distinct observed random-walk sds, ``proposal.random_walk_precision``;
    [J] long class -> its index)."""
    p = ctx.params
    sds = sorted(set(p.velocity_scales))
    index = torch.tensor([sds.index(s) for s in p.velocity_scales])
    return random_walk_precision(n_obs, torch.tensor(sds, dtype=DTYPE) * p.sigma_v, V0_SCALE), index


def sample_log_ratio(ctx: Context, obs: Tensor, veh: Vehicles, v: Tensor, centre: Tensor):
    """``weights.observed_log_ratio`` of arbitrary draws ``v`` [W, K, n_obs, 2] (float64) about ``centre``
    [W, n_obs, 2]: a ``Proposal`` whose tables hold the draws (window w's at columns w K .. w K + K - 1)."""
    W, K, n_obs, _ = v.shape
    dev = torch.empty(2, n_obs, W, K, dtype=v.dtype)                                # written axis- and step-major
    torch.sub(v.permute(3, 2, 0, 1), centre.permute(2, 1, 0)[..., None], out=dev)
    dev_x, dev_y = (a.to(ctx.dtype).view(n_obs, W * K) for a in dev)                 # [n_obs, W K] contiguous
    # max_dev per window [W, 1, n_obs] (its own K draws): fewer (window, step) pairs pass the skip test
    max_dev = torch.hypot(dev_x, dev_y).to(torch.float64).view(n_obs, W, K).amax(-1).T[:, None]
    prop = Proposal(1.0, None, None, dev_x, dev_y, max_dev, None)
    return observed_log_ratio(ctx, BankDraws(prop, torch.arange(W * K).view(W, K)), obs, veh, centre)


def best_gains(ctx: Context, obs: Tensor, y: Tensor, veh: Vehicles, prior_prec: tuple[Tensor, Tensor],
               u: Tensor) -> Tensor:
    """[W] the gain h in (1, ``proposal.GAINS``) whose proposal's mean m_h has the largest one-point evidence
    estimate ``log pi(m_h) - log q_h(m_h)`` (exact if pi were q_h's shape; Laplace-like), a function of the data
    only: the mixture's whole-window component (the class ``u`` [W]'s prior for every window)."""
    gains = (1.0, *GAINS)
    ones = torch.ones(y.shape[:2], dtype=DTYPE)
    comps = [step_gain_gaussian(prior_prec, y, h * ones, h * h * ones, ctx.obs_sd) for h in gains]
    pick = lambda q: q.mean[torch.arange(len(u)), u]                                # [W, n_obs, 2]
    m = torch.stack([pick(q) for q in comps], 1)                                    # [W, H, n_obs, 2]
    lr = sample_log_ratio(ctx, obs, veh, m, pick(comps[0])).log_ratio.to(DTYPE)     # [W, H]
    rel = relative_log_densities(comps, m, u[:, None].expand(len(u), len(gains)))  # [W, H (mean), H (component)]
    score = lr + rel[..., 0] - rel.diagonal(dim1=1, dim2=2)                          # log q_1(m_h) - log q_h(m_h)
    return torch.tensor(gains, dtype=DTYPE)[score.argmax(1)]


def tridiagonal_log_det(diag: Tensor, off: Tensor) -> Tensor:
    """[U]: log det of the symmetric tridiagonal matrices of diagonals ``diag`` [U, n], ``off`` [U, n - 1]."""
    d, out = diag[:, 0], diag[:, 0].log()
    for t in range(1, diag.shape[1]):                                # LDL^T pivots d_t = a_t - b_{t-1}^2 / d_{t-1}
        d = diag[:, t] - off[:, t - 1].square() / d
        out = out + d.log()
    return out


def class_log_posteriors(comps: list[StepGainGaussian], index: Tensor, log_prior: Tensor) -> Tensor:
    """[W, C, J] log q_j(c | y) ∝ log pi_c(a) + log Z_{j,c}(y) of each component j (``log_prior`` [W, J]).

    Z_{j,c} = int N(v; 0, C_c) exp(-v^T A_j v / 2 + b_j . v) dv, per axis
    ``(log det C_c^-1 - log det P_jc + b_j . m_jc) / 2`` (P = C^-1 + A, m = P^-1 b): the linear-Gaussian class
    evidence of y under the component's gains, up to a term free of the class (gains 1:
    ``weights.class_log_posterior``)."""
    ld = tridiagonal_log_det(*comps[0].prior)                                        # [U] per axis
    out = []
    for q in comps:
        log_z = ld - q.log_det + 0.5 * (q.mean * q.linear[:, None]).sum((-1, -2))    # [W, U] both axes
        ll = log_z[:, index] + log_prior
        out.append(ll - ll.logsumexp(-1, keepdim=True))
    return torch.stack(out, 1)


def allocation(log_post: Tensor, log_prior: Tensor) -> Tensor:
    """[W, C, J] the log class probabilities the components draw by: their class posteriors ``log_post`` [W, C, J]
    mixed with the class prior ``log_prior`` [W, J] at ``DEFENSIVE`` (defensive importance sampling, Hesterberg
    1995)."""
    prior = (log_prior - log_prior.logsumexp(-1, keepdim=True))[:, None]
    return torch.logaddexp(log_post + math.log1p(-DEFENSIVE), prior + math.log(DEFENSIVE))


def mixture_draws(ctx: Context, y: Tensor, rows: Tensor, log_post: Tensor, comps: list[StepGainGaussian],
                  index: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(v [W, K, n_obs, 2] float64, classes [W, K], component [K], centre [W, n_obs, 2] = E_q[v]) of the mixture
    of ``comps``: component j draws ``shares(K)[j]`` samples from the normals of its block of the window's rows,
    their classes stratified by its class probabilities ``log_post[:, j]`` (``allocation`` [W, C, J])."""
    W, K = rows.shape
    n_obs = y.shape[1] + 1
    vs, classes, centre, start = [], [], 0.0, 0
    sizes = shares(K, len(comps))
    for j, (q, k) in enumerate(zip(comps, sizes)):
        if k == 0:          # K below the number of components: this one has no draws and no mass (its class
            continue        # fractions would be 0 / 0)
        cls = allocate(log_post[:, j], k)
        vs.append(q.draw(ctx.bank.bank.normal[:, :n_obs][rows[:, start:start + k]].to(DTYPE), index[cls]))
        classes.append(cls)
        frac = class_fractions(cls, len(index))                                            # [W, J]
        centre = centre + (k / K) * torch.einsum("wj,wjtc->wtc", frac, q.mean[:, index])
        start += k
    comp = torch.repeat_interleave(torch.arange(len(comps)), torch.tensor(sizes))
    return torch.cat(vs, 1), torch.cat(classes, 1), comp, centre


def shares(K: int, n: int) -> list[int]:
    """The sample counts of ``n`` components among K (as equal as can be, the first ones larger)."""
    return [K // n + (j < K % n) for j in range(n)]


def mixture_log_ratio(comps: list[StepGainGaussian], v: Tensor, u: Tensor, log_class: Tensor,
                      log_q1: Tensor) -> Tensor:
    """[W, K] log q_1(c, v) - log sum_j (n_j / K) q_j(c, v) of the draws ``v`` under their classes' priors ``u``
    [W, K], ``q_j(c, v) = q_j(c | y) q_j(v | c)``: ``log_class`` [W, K, C] the log q_j(c | y) the components drew
    each draw's class by, ``log_q1`` [W, K] the q = 1 proposal's own (the numerator is the target's identity,
    ``weights``' claim, whatever the allocation); the components' shared prior term cancels
    (``proposal.relative_log_densities``); the n_j are ``shares`` (a component of no draws, when K is below their
    number, has no mass)."""
    K = v.shape[1]
    rel = relative_log_densities(comps, v, u)                                        # [W, K, C]
    sizes = shares(K, len(comps))
    log_share = torch.tensor([math.log(k / K) if k > 0 else -math.inf for k in sizes], dtype=rel.dtype)
    return rel[..., 0] + log_q1 - torch.logsumexp(rel + log_class + log_share, -1)


def mixture_weights(ctx: Context, obs: Tensor, y: Tensor, veh: Vehicles, rows: Tensor, log_prior: Tensor,
                    gains: tuple[Tensor, Tensor], kept: Tensor,
                    extra: tuple[Tensor, Tensor] | None = None) -> tuple[ObservedWeights, MixedDraws]:
    """The importance step of the mixture proposal for windows ``obs`` [W, n_obs, 2] with the whole-window gain
    ``kept`` [W] (``best_gains``) and the per-step gain moments ``gains`` (E[g_t], E[g_t^2]) [W, n_obs - 1]
    (module docstring): their ``ObservedWeights`` and draws, a third of the K draws from each of q_1, q_h, q_g;
    ``extra``: the gain moments of a fourth per-step-gain component (then a quarter each)."""
    W, K = rows.shape
    n_obs, V, p = obs.shape[1], veh.pos.shape[1], ctx.params
    prior_prec, index = class_priors(ctx, n_obs)
    g1, g2 = gains
    ones = torch.ones_like(g1)
    h = kept[:, None].expand_as(g1)
    moments = [(ones, ones), (h, h * h), (g1, g2)] + ([extra] if extra is not None else [])
    comps = [step_gain_gaussian(prior_prec, y, a, b, ctx.obs_sd) for a, b in moments]
    log_post = allocation(class_log_posteriors(comps, index, log_prior), log_prior)  # [W, C, J]
    v, cls, _, centre = mixture_draws(ctx, y, rows, log_post, comps, index)
    lr = sample_log_ratio(ctx, obs, veh, v, centre)
    log_class = log_post.gather(2, cls[:, None].expand(W, len(comps), K)).transpose(1, 2)   # [W, K, C]
    log_q1 = class_log_posterior(ctx, y, 1.0, log_prior).gather(1, cls)             # [W, K]
    wt = normalise(lr.log_ratio.to(DTYPE) + mixture_log_ratio(comps, v, index[cls], log_class, log_q1))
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
    if "float64" not in ctx.derived:
        opts = replace(ctx.options, dtype="float64")
        ctx.derived["float64"] = replace(ctx, options=opts, kernel=Kernel.of(ctx.params, ctx.kernel.l, DTYPE),
                                           derived={})
    return ctx.derived["float64"]


def window_inputs(ctx: Context, obs: Tensor, veh: Vehicles, idx: Tensor) -> tuple[Tensor, Vehicles, Tensor, Tensor]:
    """(observed velocities y [W, n_obs - 1, 2], vehicles, log pi_c(a) [W, J], the whole-window gain [W]) of the
    windows ``idx`` (``best_gains`` under the class the q = 1 pass finds likeliest)."""
    p = ctx.params
    y = (obs[idx, 1:] - obs[idx, :-1]) / p.dt
    sub = veh.select(idx)
    if p.n_scales > 1:
        ahead = vehicle_ahead(obs[idx], sub.pos, sub.mask, p) if p.ahead_scale_probs else None
        log_prior = p.scale_prior(ahead).log().expand(len(idx), p.n_scales)
    else:
        log_prior = torch.zeros(len(idx), 1, dtype=DTYPE)
    prior_prec, index = class_priors(ctx, obs.shape[1])
    u = index[class_log_posterior(ctx, y, 1.0, log_prior).argmax(1)]
    return y, sub, log_prior, best_gains(exact_context(ctx), obs[idx], y, sub, prior_prec, u)


def merge(w: ObservedWeights, idx: Tensor, m: ObservedWeights, draws: MixedDraws) -> tuple[ObservedWeights,
                                                                                           MixedDraws]:
    """``m``'s windows written into ``w`` at rows ``idx``, in place (and the counts summed); their draws."""
    w.log_ratio[idx], w.ess[idx], w.vmean[idx], w.dev29[idx] = m.log_ratio, m.ess, m.vmean, m.dev29
    if w.scale is not None:
        w.scale[idx] = m.scale
    if w.decisions is not None:
        w.decisions.put(idx, m.decisions)
    stats = {**w.stats, "step_gain": w.stats.get("step_gain", 0) + len(idx),
             **{k: w.stats.get(k, 0) + m.stats[k] for k in ("obs_pairs", "obs_elements")}}
    return w._replace(stats=stats), draws._replace(idx=idx)


def q1_context(ctx: Context) -> Context:
    """``ctx`` without the gain-h refinement (cached in it): the trigger and the E-step read the q = 1 pass, so
    a triggered window's result does not depend on ``refine_fraction``."""
    if "q1" not in ctx.derived:
        ctx.derived["q1"] = replace(ctx, options=replace(ctx.options, refine_fraction=0.0))
    return ctx.derived["q1"]


def step_gain_weights(ctx: Context, obs: Tensor, veh: Vehicles, rows: Tensor,
                      extra: Callable[[Tensor], tuple[Tensor, Tensor]] | None = None) -> tuple[ObservedWeights,
                                                                                                MixedDraws | None]:
    """The q = 1 pass (``weights.observed_weights`` without refinement); the mixture proposal (module docstring)
    for the windows whose q = 1 pass says some observed step was likely yielded; ``observed_weights``' gain-h
    refinement for the other weak windows; all written into one result at their rows, and the mixture's draws
    (None: no window triggered). ``extra``: the triggered windows' (rows ``trig`` [T]) per-step gain moments of a
    fourth component that joins the last round's mixture (``osp-csis``'s network, ``sampling.csis``)."""
    w = observed_weights(q1_context(ctx), obs, veh, rows)
    if w.decisions is None:
        raise ValueError("the step-gain proposal reads the first pass's decisions (Context.decisions)")
    # refine_fraction 0: no refinement at all, the q = 1 proposal alone (SamplerOptions: "0: never")
    # the mixture's components have the random walk's prior, not the transient's (class_priors): with a transient
    # the gain-h class proposals, which have it exactly, refine the weak windows instead
    hit = (w.decisions.p_yield.amax(-1) > TRIGGER) & (ctx.options.refine_fraction > 0) & (not ctx.params.has_transient)
    weak = ((w.ess < ctx.options.refine_fraction * rows.shape[1]) & ~hit).nonzero().squeeze(-1)
    if len(weak):                                   # the gain-h refinement, as observed_weights does it
        r = observed_weights(ctx, obs[weak], veh.select(weak), rows[weak])
        w.log_ratio[weak], w.ess[weak], w.vmean[weak], w.dev29[weak] = r.log_ratio, r.ess, r.vmean, r.dev29
        if w.scale is not None:
            w.scale[weak] = r.scale
        for name in ("transient", "e_rho"):         # the refined draws' transients, with their draws
            if getattr(w, name) is not None:
                getattr(w, name)[weak] = getattr(r, name)
        w.decisions.put(weak, r.decisions)
        w = w._replace(refined=r.refined)
    trig = hit.nonzero().squeeze(-1)
    if not len(trig):
        return w, None
    y, sub, log_prior, kept = window_inputs(ctx, obs, veh, trig)
    dec = w.decisions.select(trig)
    for r in range(ROUNDS):                 # each round's gains from the previous round's decisions (EM-like)
        last = extra(trig) if extra is not None and r == ROUNDS - 1 else None
        m, draws = mixture_weights(exact_context(ctx), obs[trig], y, sub, rows[trig], log_prior,
                                   expected_gains(ctx, obs[trig], sub, dec), kept, extra=last)
        dec = m.decisions
    return merge(w, trig, m, draws)


__all__ = ["DEFENSIVE", "TRIGGER", "MixedDraws", "expected_gains", "mixture_weights", "step_gain_weights"]
