"""A place's observation noise integrated over its spread: the predictive as a mixture over sigma_x nodes.

At a place the model never saw, sigma_x = sigma_x(pop) exp(xi) with xi ~ N(m, s^2) (``osp_pyro.place``: the population's
spread, from the training clips). sigma_x is one number of a parameter set, so the sampler takes it at nodes:
Gauss-Hermite points sigma_x^n with prior weights w_n (``osp_pyro.place.noise_nodes``), and

    p(x_future | y) = sum_n p(n | y) p(x_future | y, sigma_x^n),

each node's predictive the sampler's at its sigma_x (its classes' posterior from the window as ever). The node
weights p(n | y) are the population's w_n by default (xi's likelihood from the observed window cut, Plummer 2015:
the place records ``noise_evidence`` false; ``osp_pyro.place.NOISE_EVIDENCE`` says why), or, with ``noise_evidence``,
each window's posterior w_n p(y | sigma_x^n) / sum_n' (..) from its own observed window (never its future), as the
scale classes' is. The evidence of node n is the q = 1 proposal's, exact up to the Monte Carlo mean of its
importance ratios (``weights``' claim: ``pi(v) = q(v) Z_q prod_t L_t / N_t``):

    log p(y | sigma_x^n) = log sum_c pi_c(a) N(y; 0, C_c + r_n^2 I) + log mean_k prod_t L_t / N_t (v^k)

(``kalman.class_log_evidence``; the same constant, the Jacobian from dxhat to y, in every node). The K output samples
are allocated to the nodes by stratified inverse CDF of p(n | y) (``weights.allocate``, as the classes' are): node n's
K_n are the evenly spaced draws ``floor((i + 1/2) K / K_n)`` of its own K-sample prediction (the sampler at sigma_x^n
on its own noise stream, ``node_seed``,
run only on the windows that give it a sample; results do not depend on which windows share a call), weighed by their
importance weights renormalised within the node, times p(n | y) (renormalised over the nodes that have samples). With
one node the prediction is the sampler's own. The decisions (and ``p_scale``) are the nodes' own Rao-Blackwellised
ones mixed by the same node weights, p(r_t | y) = sum_n p(n | y) p(r_t | y, sigma_x^n).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from inference.sampling.context import Context, make_context
from inference.sampling.stepgain import q1_context
from inference.sampling.vehicles import Vehicles
from inference.sampling.weights import allocate, class_evidence, observed_weights
from inference.types import MAX_SEED, PredictConfig, Prediction
from inference.util.noise import window_keys
from osp_pyro.data import Windows
from osp_pyro.geometry import vehicle_ahead
from osp_pyro.params import OSPParams
from osp_pyro.place import at_noise_node, noise_nodes


def log_evidence(ctx: Context, obs: Tensor, veh: Vehicles, rows: Tensor) -> Tensor:
    """[B] log p(y | ctx.params) of the observed windows ``obs`` [B, n_obs, 2] (relative to their origins, as
    ``veh``), up to a constant common to every parameter set of the same dt: the q = 1 class evidence plus the log
    mean of the q = 1 pass's importance ratios on bank rows ``rows`` [B, K] (module docstring)."""
    p = ctx.params
    y = (obs[:, 1:] - obs[:, :-1]) / p.dt                                        # [B, n_obs - 1, 2]
    ll = class_evidence(ctx, y)                                                   # [B, J]
    ahead = vehicle_ahead(obs, veh.pos, veh.mask, p) if p.ahead_scale_probs else None
    log_prior = p.scale_prior(ahead).log().expand(len(obs), p.n_scales)
    first = observed_weights(q1_context(ctx), obs, veh, rows).log_ratio.to(torch.float64)   # [B, K]
    return (ll + log_prior).logsumexp(-1) + first.logsumexp(-1) - math.log(rows.shape[1])


def node_slots(log_post: Tensor, K: int) -> tuple[Tensor, Tensor]:
    """(node of each output sample [B, K], the node's draw it takes [B, K]): ``allocate``'s stratified nodes (in order
    along k), the i-th of node n's K_n slots taking its draw floor((i + 1/2) K / K_n)."""
    node = allocate(log_post, K)                                                  # [B, K]
    N = log_post.shape[1]
    counts = torch.stack([(node == n).sum(1) for n in range(N)], 1)               # [B, N]
    start = counts.cumsum(1) - counts                                             # first slot of each node
    i = torch.arange(K)[None] - start.gather(1, node)                             # rank within the node
    kn = counts.gather(1, node)
    return node, ((2 * i + 1) * K).div(2 * kn, rounding_mode="floor").clamp_max_(K - 1)


@dataclass
class NoiseMixture:
    """What every chunk of a mixture prediction shares: one context per node, the nodes' log prior weights, the
    sampler's chunk function (``sampler.predict_chunk``). Called as ``chunk_fn`` is (``sampler.run_chunks``)."""
    contexts: list[Context]
    log_weights: Tensor          # [N]
    chunk_fn: Callable
    evidence: bool = True        # weigh the nodes by each window's observed evidence (else by ``log_weights`` alone)
    decisions: bool = True       # ``sampler.run_chunks`` reads it: a mixture prediction carries the mixed decisions

    def __call__(self, part: Windows, params: OSPParams, config: PredictConfig, ctx: Context,
                 out: Tensor | None = None) -> Prediction:
        return mixture_chunk(part, config, self, out)


def noise_mixture(params: OSPParams, config: PredictConfig, windows: Windows, options,
                  chunk_fn: Callable) -> Callable | None:
    """The chunk function of the mixture over ``params``' sigma_x nodes (``osp_pyro.place.noise_nodes``), called as
    ``chunk_fn`` is (``sampler.run_chunks``); None with one node (the sampler alone)."""
    sigmas, weights = noise_nodes(params)
    if len(sigmas) == 1:
        return None
    contexts = [make_context(at_noise_node(params, s), replace(config, seed=node_seed(config.seed, n)), windows.n_obs,
                             windows.n_pred, options=options) for n, s in enumerate(sigmas)]
    return NoiseMixture(contexts, torch.tensor(weights, dtype=torch.float64).log(), chunk_fn,
                        bool((params.place or {}).get("noise_evidence", False)))


def node_seed(seed: int, node: int) -> int:
    """The noise seed of node ``node``'s sampler: its own stream. The nodes' output slots take the same draw
    indices (``node_slots``), so on one stream two nodes' samples would be the same draws at two sigma_x, near
    copies that make the weighted samples look denser and less spread than independent draws (coverage and the
    energy score's E|X - X'| too low)."""
    return (int(seed) + node * 0x9E3779B97F4A7C15) % MAX_SEED


def mixture_chunk(windows: Windows, config: PredictConfig, mix: NoiseMixture, out: Tensor | None = None) -> Prediction:
    """The mixture prediction of one chunk (module docstring); ``out``: optional float64 buffer for the samples."""
    obs = windows.observed.to(torch.float64)
    origin = obs[:, -1].clone()
    obs = obs - origin[:, None]
    B, K = len(windows), config.n_samples
    keys = window_keys(windows.index)
    log_post = mix.log_weights.expand(B, len(mix.contexts))                        # [B, N]
    if mix.evidence:
        veh = Vehicles.of(windows, config.vehicles, mix.contexts[0].params.min_vehicle_speed, origin)
        log_post = log_post + torch.stack([log_evidence(ctx, obs, veh, ctx.bank.bank.rows(keys, K))
                                           for ctx in mix.contexts], 1)
    log_post = log_post - log_post.logsumexp(1, keepdim=True)
    node, draw = node_slots(log_post, K)
    onehot = torch.nn.functional.one_hot(node, len(mix.contexts)).to(torch.float64)        # [B, K, N]
    post = torch.where(onehot.sum(1) > 0, log_post.exp(), 0.0)     # p(n | y) over the nodes that have samples
    post = post / post.sum(1, keepdim=True)                                       # [B, N]
    samples = torch.empty(B, K, windows.n_pred, 2, dtype=torch.float64) if out is None else out
    raw = torch.zeros(B, K, dtype=torch.float64)
    info: dict = {}
    decisions: list[Tensor] | None = None      # p_attention [B, n, V], p_none, p_yield [B, n], p_scale [B, J]
    for n, ctx in enumerate(mix.contexts):
        wins = (node == n).any(1).nonzero().squeeze(-1)
        if not len(wins):
            continue
        pred = mix.chunk_fn(windows.select(wins), ctx.params, config, ctx)
        b, k = (node[wins] == n).nonzero(as_tuple=True)                           # slots of node n
        src = draw[wins][b, k]
        samples[wins[b], k] = pred.samples[b, src].to(samples.dtype)
        raw[wins[b], k] = pred.weights[b, src].to(torch.float64)
        decisions = mix_decisions(decisions, pred, wins, post[wins, n], B)
        for key, value in pred.info.items():
            info[key] = info.get(key, 0) + value
        info["noise_node_windows"] = info.get("noise_node_windows", 0) + len(wins)
    # within each node its draws' weights renormalised, times p(n | y) over the nodes that have samples
    node_sum = torch.einsum("bk,bkn->bn", raw, onehot)
    raw = torch.where(node_sum.gather(1, node) > 0, raw, 1.0)     # a node whose draws all underflowed: equal weights
    node_sum = torch.einsum("bk,bkn->bn", raw, onehot)
    scale = torch.where(node_sum > 0, post / node_sum.clamp_min(1e-300), 0.0)     # [B, N]
    weights = raw * scale.gather(1, node)
    weights = weights / weights.sum(1, keepdim=True)
    ess = 1.0 / weights.square().sum(1)
    opts = mix.contexts[0].options
    info.update(collapsed=int((ess < opts.collapse_fraction * K).sum()), ess_sum=float(ess.sum()), n_windows=B)
    pred = Prediction(samples=samples, weights=weights.to(windows.observed.dtype), ess=ess, info=info)
    if decisions is not None:
        pred.p_attention, pred.p_none, pred.p_yield, pred.p_scale = decisions
    return pred


def mix_decisions(total: list[Tensor] | None, pred: Prediction, wins: Tensor, weight: Tensor,
                  B: int) -> list[Tensor] | None:
    """``total`` plus node ``pred``'s decisions on windows ``wins`` weighed by that node's p(n | y) ``weight`` [W]
    (None while no node gave decisions, or when a node gives none)."""
    if pred.p_attention is None:
        return None
    parts = (pred.p_attention, pred.p_none, pred.p_yield, pred.p_scale)
    if total is None:
        total = [torch.zeros(B, *p.shape[1:], dtype=torch.float64) for p in parts]
    for t, p in zip(total, parts):
        t[wins] += weight.view(-1, *[1] * (p.dim() - 1)) * p.to(torch.float64)
    return total
