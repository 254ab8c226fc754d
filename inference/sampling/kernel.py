"""The step's attention and yield distributions for a given candidate set: two interchangeable kernels.

``fast_interaction`` is the arithmetic of ``osp_pyro.interaction.interaction`` specialised to the sampler's
inputs: per-pair geometry computed once by the caller, ``f_beta`` by ``grid_sample`` (bilinear, border
padding = the clipping) instead of a dense (1 + n_b^2)-column basis, and boolean masks replaced by float
indicators (boolean tensors are slow on this CPU build). ``reference_interaction`` calls ``interaction()``
itself. Both have the same signature and return an ``osp_pyro.interaction.Interaction``, so
``mixture(kernel(...))`` is the step's mixture either way (``INTERACTIONS``; the tests check they agree).

Inputs, all broadcasting to [..., g] over the g vehicle slots: ``cand`` R_t, p = x_ped - y (``px, py``),
the pedestrian's desired velocity (``vx, vy``, [..., 1]), the vehicle's velocity (``yvx, yvy``) and the
signed lateral coordinate ``lat`` (|x_perp|; the reference kernel recomputes it from the geometry).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.nn.functional import grid_sample, logsigmoid

from osp_pyro.functions import influence
from osp_pyro.geometry import EPS_V, FAR, FLOOR
from osp_pyro.interaction import Interaction, interaction
from osp_pyro.params import OSPParams

LOG10_FAR = math.log10(FAR)


@dataclass(frozen=True)
class Risk:
    """f_beta = bias + bilinear interpolation of the n_b x n_b grid (rows log10 d, columns log10 tau),
    inputs clipped to the grid: exactly ``functions.continue_logit``, evaluated by ``grid_sample``."""
    grid: Tensor         # [1, 1, n_b, n_b]
    bias: float
    scale: float         # log10 -> normalised grid coordinate in [-1, 1]: c = scale log10(.) + shift
    shift: float
    far: float           # normalised coordinate of log10(FAR) (moving apart: tau = d = FAR)

    @classmethod
    def of(cls, params: OSPParams, dtype) -> Risk:
        nb = params.n_b
        grid = torch.tensor(params.beta[1:], dtype=dtype).reshape(1, 1, nb, nb)
        scale = 2.0 / (params.grid_hi - params.grid_lo)
        shift = -1.0 - params.grid_lo * scale
        return cls(grid, float(params.beta[0]), scale, shift, LOG10_FAR * scale + shift)

    def constants(self) -> list:
        """What the fused kernels' ``Risk`` is built from (``inference/util/kernels/numerics.h``'s ``risk_at``)."""
        return [self.bias, self.scale, self.shift, self.far, EPS_V, FLOOR, self.grid.shape[-1]]

    def logit(self, px, py, pp, wx, wy) -> Tensor:
        """beta . z at relative position p = x_ped - x_veh (|p|^2 = pp) and relative velocity w = v_ped - v_veh.

        ``wx``, ``wy`` must be full-size tensors that may be overwritten. The "moving apart" case is handled
        arithmetically (boolean tensors are slow here).
        """
        w2 = torch.addcmul(wx * wx, wy, wy).clamp_min_(EPS_V)
        pw = torch.addcmul(px * wx, py, wy)
        nt = pw / w2                                                   # -tau
        d2 = torch.addcmul(pp, pw, nt, value=-1.0).clamp_min_(FLOOR * FLOOR)
        apart = nt.sign().clamp_min_(0.0)                              # 1 where tau < 0: moving apart
        shape = nt.shape
        xy = torch.empty(*shape, 2, dtype=nt.dtype)                   # grid_sample's (x = tau, y = d) pairs
        ct = nt.neg_().clamp_min_(FLOOR).log10_().mul_(self.scale).add_(self.shift)
        cd = d2.log10_().mul_(0.5 * self.scale).add_(self.shift)       # log10 sqrt(d2)
        if self.far >= 1.0:                                            # FAR is past the grid: any c >= 1 clips
            apart.mul_(4.0 * self.far + 4.0)
            ct.add_(apart)
            cd.add_(apart)
        else:
            ct.addcmul_(apart, self.far - ct)
            cd.addcmul_(apart, self.far - cd)
        xy[..., 0] = ct
        xy[..., 1] = cd
        z = grid_sample(self.grid, xy.view(1, 1, -1, 2), mode="bilinear", padding_mode="border", align_corners=True)
        return z.view(shape).add_(self.bias)


@dataclass(frozen=True)
class Kernel:
    """What both kernels read: the parameters, R_t's half-length ``l`` and the hot-dtype tables."""
    params: OSPParams
    l: float
    risk: Risk
    u: Tensor            # [7] the influence nodes, hot dtype

    @classmethod
    def of(cls, params: OSPParams, l: float, dtype) -> Kernel:
        return cls(params, l, Risk.of(params, dtype), torch.tensor(params.u, dtype=dtype))


def fast_interaction(k: Kernel, cand: Tensor, px, py, vx, vy, yvx, yvy, lat) -> Interaction:
    """``interaction()`` restricted to the candidates ``cand``: log p(r = i) = log softmax_{i in R_t} (-beta . z^i),
    log P(q = 1 | i) = log sigmoid(beta . z^i), f_u(|x_perp^i|)."""
    shape = np.broadcast_shapes(px.shape, vx.shape, yvx.shape, cand.shape)     # torch's imports sympy (0.6 s)
    z = k.risk.logit(px, py, px * px + py * py, (vx - yvx).expand(shape).clone(), (vy - yvy).expand(shape).clone())
    cand = cand.expand(shape)
    neg_inf = torch.tensor(float("-inf"), dtype=z.dtype)
    att = torch.where(cand, -z, neg_inf)
    if att.shape[-1] == 1:                                             # one slot: attention is certain
        log_att = torch.where(cand, 0.0, neg_inf)
    else:
        any_c = cand.any(-1, keepdim=True)
        log_att = torch.where(any_c, att - torch.logsumexp(torch.where(any_c, att, 0.0), -1, keepdim=True), att)
    return Interaction(cand, log_att, logsigmoid(z), logsigmoid(-z), influence(lat, k.u, k.params.u_max).expand(shape))


def reference_interaction(k: Kernel, cand: Tensor, px, py, vx, vy, yvx, yvy, lat) -> Interaction:
    """The same through ``interaction()``, the pedestrian at the origin and the vehicles at -p (``lat`` unused)."""
    v = torch.cat([vx, vy], -1)                                        # [..., 2]
    y = -torch.stack(torch.broadcast_tensors(px, py), -1)              # [..., g, 2]
    y_v = torch.stack(torch.broadcast_tensors(yvx, yvy), -1)
    return interaction(torch.zeros_like(v), v, y, y_v, cand, k.params, l=k.l)


INTERACTIONS = {"fast": fast_interaction, "reference": reference_interaction}


def softplus(x: Tensor) -> Tensor:
    """log(1 + e^x), stable: max(x, 0) + log(1 + e^-|x|)."""
    return x.abs().neg_().exp_().add_(1.0).log_().add_(x.clamp_min(0.0))
