"""One step of the pedestrian's decision: attention ``r_t`` and yielding ``q_t`` (paper, Sec. III-B).

Written once and used everywhere (the Pyro model, simulation, importance
sampling, training): given the state at t-1 (position ``x``, desired
velocity ``v``) and the vehicles at t-1, it returns

* ``log_attention``  log p(r_t = i) = log softmax_{i in R_t} risk^i, -inf off R_t;
* ``log_continue`` / ``log_yield``  log P(q_t = 1 | r_t = i), log P(q_t = 0 | r_t = i),
  with risk^i = -beta . z^i, so P(q = 0 | i) = sigmoid(risk^i);
* ``influence``  f_u(x_perp^i), the fraction of v kept when yielding to i.

Because the velocity does not depend on ``r`` when ``q = 1``, one step is a
mixture of V + 1 velocity factors: ``g = 1`` (continue, any vehicle, or no
candidate) and ``g = f_u^i`` (yield to vehicle i). ``mixture`` returns that
mixture's log weights and factors, ``[..., V + 1]`` with the continue
component last; the transition is ``x_t = x_{t-1} + g v_{t-1} dt``.

Shapes: ``x``, ``v`` [..., 2]; vehicles ``y``, ``y_v`` [..., V, 2]; ``mask``
[..., V]; outputs [..., V] (``mixture``: [..., V + 1]).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor
from torch.nn.functional import logsigmoid

from .functions import continue_logit, influence
from .geometry import candidates, risk_features, vehicle_frame
from .params import OSPParams

NEG_INF = float("-inf")


class Interaction(NamedTuple):
    candidate: Tensor       # [..., V] bool, i in R_t
    log_attention: Tensor   # [..., V] log p(r_t = i); -inf off R_t (all -inf when R_t is empty)
    log_continue: Tensor    # [..., V] log P(q_t = 1 | r_t = i)
    log_yield: Tensor       # [..., V] log P(q_t = 0 | r_t = i)
    influence: Tensor       # [..., V] f_u(x_perp^i)

    @property
    def any_candidate(self) -> Tensor:
        return self.candidate.any(-1)


def interaction(x: Tensor, v: Tensor, y: Tensor, y_v: Tensor, mask: Tensor, params: OSPParams,
                u: Tensor | None = None, beta: Tensor | None = None, l: float | None = None) -> Interaction:
    """Attention and yield distributions of one step; ``u``/``beta`` tensors override ``params`` (for gradients)."""
    if u is None or beta is None:
        pu, pb = params.tensors(x.dtype)
        u = pu if u is None else u
        beta = pb if beta is None else beta
    x, v = x.unsqueeze(-2), v.unsqueeze(-2)                           # broadcast against vehicles
    frame = vehicle_frame(x, v, y, y_v, min_speed=params.min_vehicle_speed)
    cand = candidates(frame, mask, l=params.l if l is None else l, u_max=params.u_max)
    feats = risk_features(x, v, y, y_v)
    logit = continue_logit(feats.log_tau, feats.log_d, beta, params.grid_lo, params.grid_hi)  # beta . z
    attention = torch.where(cand, -logit, torch.full_like(logit, NEG_INF))
    # log_softmax of an all -inf row is NaN; such rows have no candidate, so give them all -inf.
    any_c = cand.any(-1, keepdim=True)
    log_attention = torch.where(any_c, attention - torch.logsumexp(
        torch.where(any_c, attention, torch.zeros_like(attention)), -1, keepdim=True), attention)
    return Interaction(cand, log_attention, logsigmoid(logit), logsigmoid(-logit),
                       influence(frame.x_perp, u, params.u_max))


def mixture(inter: Interaction) -> tuple[Tensor, Tensor]:
    """The step's velocity-factor mixture: (log weights [..., V + 1], factors [..., V + 1]), continue last.

    log w_i = log p(r = i) + log P(q = 0 | i)  (yield to i, factor f_u^i);
    log w_V = log sum_i p(r = i) P(q = 1 | i), or 0 when R_t is empty (factor 1).
    """
    log_yield = inter.log_attention + inter.log_yield
    log_cont = torch.logsumexp(inter.log_attention + inter.log_continue, -1, keepdim=True)
    log_cont = torch.where(inter.any_candidate.unsqueeze(-1), log_cont, torch.zeros_like(log_cont))
    log_w = torch.cat([log_yield, log_cont], -1)
    factor = torch.cat([inter.influence, inter.influence.new_ones((*inter.influence.shape[:-1], 1))], -1)  # V may be 0
    return log_w, factor
