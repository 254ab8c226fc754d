"""The decisions of the observed window from the sampler's own weighted draws of v (a functional of the
importance step, ``inference.importance``).

Given a draw v^k the steps' decisions are independent and exact: the evaluation of the step's likelihood
``L_t = sum_{r, q} p(r_t, q_t | xhat_{t-1}, v_{t-1}) N(xhat_t; xhat_{t-1} + g v_{t-1} dt, sigma_x^2 I)`` already has
every term of it, so ``weights.observed_log_ratio`` keeps their responsibilities (``Responsibilities``: the
attention P(r_t = i | v^k, data) and the yield P(q_t = 0 | v^k, data) of each evaluated (window, step) pair and
draw); a step it does not evaluate has R_t empty for every draw (none, continue). Given v the scale class is
independent of the positions: P(c | v, data) ∝ pi_c(a) prod_t N(v_t - v_{t-1}; 0, (s_c sigma_v)^2 I)
(``scale_posterior``). Averaged with the draws' normalised importance weights these are the posterior marginals
of the model that made the samples (scale classes, vehicle-ahead prior, the chosen gain-h proposal included).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from inference.importance import DecisionMarginals, ess_of
from inference.util import kernels

DTYPE = torch.float64


class Responsibilities(NamedTuple):
    """One block of evaluated (window, step) pairs with g candidate slots each, per draw (hot dtype)."""
    b: Tensor            # [P] window
    t: Tensor            # [P] observed step index (step t + 1)
    slot: Tensor         # [P, g] the pairs' vehicle slots
    attention: Tensor    # [P, K, g] P(r_t = slot | v^k, data) (0 for every slot: R_t empty for this draw)
    yield_: Tensor       # [P, K] P(q_t = 0 | v^k, data)


def reduce_decisions(blocks: list[Responsibilities], weights: Tensor, n: int, V: int,
                     p_scale: Tensor | None = None) -> DecisionMarginals:
    """``sum_k w_k P(. | v^k, data)`` of every window (``weights`` [B, K]) at its ``n`` observed steps over ``V``
    vehicle slots, float64; ``p_scale`` [B, J] (None: J = 1). Each draw's attention is renormalised in float64 so
    that attention and none sum to 1 to rounding."""
    w = weights.to(DTYPE).contiguous()
    B = w.shape[0]
    p_att = torch.zeros(B, n, V, dtype=DTYPE)
    p_none = torch.ones(B, n, dtype=DTYPE)
    p_yield = torch.zeros(B, n, dtype=DTYPE)
    kern = kernels.fused()
    for r in blocks:
        _, K, g = r.attention.shape
        # steps.cpp: the same sums in torch's orders, where they are known (bmm's one-accumulator kernel below 400
        # multiply-adds, torch.sum's rows below 256 elements)
        if kern is not None and g < 4 and g * K < 400 and K < 256 and r.yield_.dtype == r.attention.dtype:
            kern.reduce_block(r.b.contiguous(), r.t.contiguous(), r.slot.contiguous(), r.attention.contiguous(),
                              r.yield_.contiguous(), w, p_att, p_none, p_yield)
            continue
        att = r.attention.to(DTYPE)
        total = att.sum(-1)                                            # [P, K] 1, or 0: no candidate
        some = (total > 0).to(DTYPE)
        norm = torch.where(total > 0, total, 1.0)
        wk = w[r.b]                                                    # [P, K]
        p_att[r.b[:, None], r.t[:, None], r.slot] = torch.einsum("pk,pkg->pg", wk, att / norm[..., None])
        p_none[r.b, r.t] = (wk * (1.0 - some)).sum(-1)
        p_yield[r.b, r.t] = (wk * r.yield_.to(DTYPE) / norm).sum(-1)
    if p_scale is None:
        p_scale = torch.ones(B, 1, dtype=DTYPE)
    return DecisionMarginals(p_att, p_none, p_yield, p_scale, ess_of(w))


def scale_posterior(ss: Tensor, m: int, sigmas: Tensor, log_prior: Tensor, weights: Tensor) -> Tensor:
    """[B, J]: sum_k w_k P(c | v^k), P(c | v) ∝ pi_c(a) prod_t N(v_t - v_{t-1}; 0, sigma_c^2 I), from each draw's
    sum of squared increments ``ss`` [B, K] over ``m`` increment coordinates (2 per step), the classes' sds
    ``sigmas`` [J], ``log_prior`` [B, J] log pi_c(a) and ``weights`` [B, K] (float64)."""
    # [B, J, K] (+ a constant): the softmax over J runs along rows of K (over a last dim of J it is several times
    # slower), and the normalisation of each draw's posterior folds into its weight
    ll = torch.addcmul((log_prior - m * sigmas.log())[..., None], (-0.5 / sigmas.square())[:, None], ss[:, None])
    e = ll.sub_(ll.amax(1, keepdim=True)).exp_()
    return torch.bmm(e, (weights.to(DTYPE) / e.sum(1))[..., None])[..., 0]
