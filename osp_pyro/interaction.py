"""One step of the pedestrian's decision: attention ``r_t`` and yielding ``q_t`` (paper, Sec. III-B).

Written once and used everywhere (the Pyro model, simulation, importance
sampling, training): given the state at t-1 (position ``x``, desired
velocity ``v``) and the vehicles at t-1, it returns

* ``log_attention``  log p(r_t = i) = log softmax_{i in R_t} risk^i, -inf off R_t;
* ``log_continue`` / ``log_yield``  log P(q_t = 1 | r_t = i), log P(q_t = 0 | r_t = i),
  with risk^i = -beta . z^i, so P(q = 0 | i) = sigmoid(risk^i);
* ``influence``  f_u(x_perp^i), the fraction of v kept when yielding to i.

Over r in {vehicle 0, ..., vehicle V-1, "none"} (none last) these become the
three tables of the Pyro model's sample sites (``attention_logits``,
``continue_logits``, ``velocity_factors``, ``[..., V + 1]``), and with the
anchored observation ``xhat_t ~ N(xhat_{t-1} + g v_{t-1} dt, sigma_x^2 I)`` the
step's likelihood (the paper's eq. x_transition, attention and yield summed out)::

    L_t = sum_{r, q} p(r_t, q_t | xhat_{t-1}, v_{t-1}) N(xhat_t; xhat_{t-1} + g(r, q) v_{t-1} dt, sigma_x^2 I)

``step_log_joint`` gives its ``(V + 1) x 2`` terms (the discrete posterior of the
step given v is their softmax) and ``step_log_likelihood`` their log-sum: the
one L_t that the enumerated model, the SVI fit, the guide proposal's weights
and the posterior marginals compute.

Because the velocity does not depend on ``r`` when ``q = 1``, one step is also a
mixture of V + 1 velocity factors: ``g = 1`` (continue, any vehicle, or no
candidate) and ``g = f_u^i`` (yield to vehicle i). ``mixture`` returns that
mixture's log weights and factors, ``[..., V + 1]`` with the continue
component last; the transition is ``x_t = x_{t-1} + g v_{t-1} dt``.

Shapes: ``x``, ``v`` [..., 2]; vehicles ``y``, ``y_v`` [..., V, 2]; ``mask``
[..., V]; outputs [..., V] (``mixture`` and the tables: [..., V + 1]).

Impossible categories get the finite logit ``-BIG_LOGIT`` (``BIG_LOGIT = 1e4``)
instead of ``-inf``: a vehicle not in ``R_t``, the "none" category when ``R_t``
is non-empty, and ``q_t = 0`` given ``r_t = none`` (continue is forced).
``exp(-1e4)`` is exactly 0 in float32 and float64, so the probabilities are the
paper's, while enumeration, ``log_softmax`` and their gradients stay finite (an
all ``-inf`` row or ``0 * inf`` would give NaN).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor
from torch.nn.functional import logsigmoid

from .functions import continue_logit, influence
from .geometry import candidates, risk_features, vehicle_frame
from .params import OSPParams

NEG_INF = float("-inf")
BIG_LOGIT = 1e4          # stands in for +-inf in the tables' logits (module docstring)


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


# --------------------------------------------------------------------------------------------------
# The three tables of one step over r in {vehicle 0, ..., vehicle V-1, none}, and its likelihood
# --------------------------------------------------------------------------------------------------
def attention_logits(inter: Interaction) -> Tensor:
    """Logits of ``r_t`` over V vehicles + "none": [..., V + 1].

    ``log softmax_{R_t}(risk)`` on candidates, ``-BIG_LOGIT`` elsewhere; "none" (last) gets 0 when
    ``R_t`` is empty (so all mass is there) and ``-BIG_LOGIT`` otherwise.
    """
    log_att = inter.log_attention.clamp_min(-BIG_LOGIT)                        # [..., V]
    none = torch.where(inter.any_candidate, -BIG_LOGIT, 0.0).to(log_att.dtype)  # [...]
    return torch.cat([log_att, none.unsqueeze(-1)], -1)


def continue_logits(inter: Interaction) -> Tensor:
    """``logit P(q_t = 1 | r_t)`` = ``beta . z^{r}`` for each vehicle, ``+BIG_LOGIT`` for "none": [..., V + 1]."""
    logit = inter.log_continue - inter.log_yield                               # = beta . z (logsigmoid identity)
    return torch.cat([logit, logit.new_full((*logit.shape[:-1], 1), BIG_LOGIT)], -1)   # (V may be 0)


def velocity_factors(inter: Interaction) -> Tensor:
    """``f_u(x_perp^{r})`` when yielding to each vehicle, 1 for "none": [..., V + 1]."""
    f = inter.influence
    return torch.cat([f, f.new_ones((*f.shape[:-1], 1))], -1)


def step_mean(x_prev: Tensor, g: Tensor, v: Tensor, dt: float) -> Tensor:
    """``x_{t-1} + g v_{t-1} dt`` (eq. x_transition): x_prev, v [..., 2], g [...] -> [..., 2]."""
    return x_prev + g.unsqueeze(-1) * v * dt


def step_log_joint(x_prev: Tensor, x: Tensor, v: Tensor, y: Tensor, y_v: Tensor, mask: Tensor, params: OSPParams,
                   u: Tensor | None = None, beta: Tensor | None = None) -> Tensor:
    """``log p(r_t = i, q_t = j | xhat_{t-1}, v_{t-1}) + log N(xhat_t; xhat_{t-1} + g(i, j) v_{t-1} dt, sigma_x^2 I)``.

    ``x_prev`` = xhat_{t-1}, ``x`` = xhat_t, ``v`` = v_{t-1} [..., 2]; vehicles at t-1 ``y``, ``y_v`` [..., V, 2],
    ``mask`` [..., V]. Returns [..., V + 1, 2]: i = V is "none", j = 0 yield / 1 continue (the values of the
    model's ``q_t``). ``u``/``beta`` tensors override ``params``.
    """
    inter = interaction(x_prev, v, y, y_v, mask, params, u=u, beta=beta)
    cont = continue_logits(inter)                                              # [..., V+1]
    log_q = torch.stack([logsigmoid(-cont), logsigmoid(cont)], -1)             # [..., V+1, 2]
    g = torch.stack([velocity_factors(inter), torch.ones_like(cont)], -1)      # [..., V+1, 2]
    # log N(x; step_mean(x_prev, g, v), sigma_x^2 I) in closed form, as a quadratic in the factor g:
    # |d - g v dt|^2 = |d|^2 - 2 g dt d.v + g^2 dt^2 |v|^2 with d = x - x_prev (no [..., V+1, 2, xy] tensor).
    d, dt, sx = x - x_prev, params.dt, params.sigma_x
    dd, dv, vv = ((a * b).sum(-1)[..., None, None] for a, b in ((d, d), (d, v), (v, v)))    # [..., 1, 1]
    sq = dd - (2.0 * dt) * g * dv + (dt * dt) * g * g * vv                                    # [..., V+1, 2]
    log_obs = sq * (-0.5 / sx ** 2) - 2.0 * math.log(sx * math.sqrt(2.0 * math.pi))
    return attention_logits(inter).unsqueeze(-1) + log_q + log_obs


def step_log_likelihood(x_prev: Tensor, x: Tensor, v: Tensor, y: Tensor, y_v: Tensor, mask: Tensor,
                        params: OSPParams, u: Tensor | None = None, beta: Tensor | None = None) -> Tensor:
    """``log L_t = log sum_{r,q} p(r_t, q_t | xhat_{t-1}, v_{t-1}) N(xhat_t; xhat_{t-1} + g(r,q) v_{t-1} dt, sigma_x^2 I)``.

    The anchored observation's likelihood of one step with attention and yield summed out (eq. x_transition);
    arguments as ``step_log_joint``; returns [...].
    """
    return torch.logsumexp(step_log_joint(x_prev, x, v, y, y_v, mask, params, u, beta), (-2, -1))
