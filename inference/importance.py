"""One importance step, as blackjax's ``smc/base.py`` and ``smc/ess.py`` write it: propose -> log ratio ->
normalise -> functionals.

A proposal draws K particles per window; ``log_ratio`` gives log target / proposal of each, up to a constant per
window; ``normalise`` turns them into the self-normalised weights ``w_k = softmax_k(log_ratio)`` and the effective
sample size ``1 / sum_k w_k^2`` (``ess``, the one ESS of the package); the functionals are weighted averages
``sum_k w_k f(particle_k)`` of what the caller wants to know about the posterior. Every sampler of the package
runs this step (``inference.sampling.weights``: the q = 1 Kalman, gain-h and scale-class proposals;
``inference.sampling.compat``; ``inference.posterior.guide_proposal``), and the decisions are one of its
functionals: ``DecisionMarginals``, the Rao-Blackwellised posterior of the discrete sites at the observed steps,
``sum_k w_k P(r_t, q_t, c | v^k, data)`` (exact given each draw of v, so only v is Monte Carlo).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from torch import Tensor


class Weighted(NamedTuple):
    """Self-normalised importance weights of B windows' K particles."""
    log_ratio: Tensor    # [B, K] log target / proposal, up to a constant per window
    weights: Tensor      # [B, K] softmax_k(log_ratio)
    ess: Tensor          # [B] 1 / sum_k w_k^2


def ess_of(weights: Tensor) -> Tensor:
    """[...]: 1 / sum_k w_k^2 of normalised weights [..., K] (Kish's effective sample size)."""
    return 1.0 / (weights * weights).sum(-1)


def ess(log_ratio: Tensor) -> Tensor:
    """[...]: the ESS of the self-normalised weights of log ratios [..., K]."""
    return ess_of(torch.softmax(log_ratio, -1))


def normalise(log_ratio: Tensor) -> Weighted:
    """The weights and ESS of log ratios [B, K]."""
    w = torch.softmax(log_ratio, -1)
    return Weighted(log_ratio, w, ess_of(w))


class Step(NamedTuple):
    """One importance step's result: the particles, their weights, the by-products of the log ratio's evaluation
    and the functionals computed with them."""
    particles: Any
    weighted: Weighted
    aux: Any
    functionals: Any


def importance_step(propose: Callable[[], Any], log_ratio: Callable[[Any], tuple[Tensor, Any]],
                    functionals: Callable[[Any, Any, Tensor], Any] | None = None) -> Step:
    """propose() -> particles; log_ratio(particles) -> (log ratio [B, K], by-products of its evaluation);
    normalise; functionals(particles, by-products, weights [B, K]) (None: none)."""
    particles = propose()
    logr, aux = log_ratio(particles)
    weighted = normalise(logr)
    values = None if functionals is None else functionals(particles, aux, weighted.weights)
    return Step(particles, weighted, aux, values)


class DecisionMarginals(NamedTuple):
    """The posterior of the discrete sites at the observed steps t = 1 .. T-1 (index k is step t = k + 1), from
    one sampler's weighted draws of v: ``sum_k w_k P(. | v^k, data)``, exact given each draw."""
    p_attention: Tensor   # [B, T-1, V] P(r_t = vehicle i | data)
    p_none: Tensor        # [B, T-1]    P(r_t = none | data) (no candidate vehicle)
    p_yield: Tensor       # [B, T-1]    P(q_t = 0 | data)
    p_scale: Tensor       # [B, J]      P(c = class j | data), the scale class (J = 1: ones)
    ess: Tensor           # [B]         ESS of the weighted draws behind them

    @classmethod
    def of(cls, pred) -> DecisionMarginals:
        """The decisions an ``inference.types.Prediction`` carries (a ValueError if its method gives none)."""
        if pred.p_attention is None:
            raise ValueError("this prediction carries no decision posteriors (only the OSP samplers give them)")
        return cls(pred.p_attention, pred.p_none, pred.p_yield, pred.p_scale, pred.ess)

    def select(self, idx: Tensor) -> DecisionMarginals:
        return DecisionMarginals(*(a[idx] for a in self))

    def put(self, idx: Tensor, other: DecisionMarginals) -> None:
        """Write ``other``'s windows into rows ``idx`` in place."""
        for a, b in zip(self, other):
            a[idx] = b.to(a.dtype)

    @staticmethod
    def cat(parts) -> DecisionMarginals:
        return DecisionMarginals(*(torch.cat(f, 0) for f in zip(*parts)))
