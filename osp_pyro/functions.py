"""The two learned functions, both linear in their parameters: each exposes its basis (design matrix).

* vehicle influence ``f_u``: symmetric piecewise-linear hat basis on the
  lateral distance |x_perp| with nodes 0, 1, ..., u_max m, clipped at u_max;
  a yielding pedestrian moves at ``f_u(|x_perp|) v`` (paper, Sec. III-B).
* risk ``f_beta``: bilinear interpolation on a regular n_b x n_b grid over
  (log10 d, log10 tau) in [b0, b1]^2, inputs clipped to the grid, plus a bias.
  Parameter layout (the original code's): ``[bias, grid row-major]`` with rows
  = log10 d and columns = log10 tau. ``beta . z`` is the logit of *continuing*
  (q = 1), so the paper's risk is ``-beta . z``.

All functions broadcast over any leading batch shape ``[...]``.
"""
from __future__ import annotations

import torch
from torch import Tensor


def hat_basis(s: Tensor, lo: float, hi: float, n: int) -> Tensor:
    """Piecewise-linear interpolation weights of ``s`` on ``n`` evenly spaced nodes in [lo, hi]: [..., n]."""
    step = (hi - lo) / (n - 1)
    pos = ((s - lo) / step).clamp(0.0, n - 1)               # clipped to the grid
    nodes = torch.arange(n, dtype=s.dtype, device=s.device)
    return (1.0 - (pos.unsqueeze(-1) - nodes).abs()).clamp_min(0.0)


def cell(s: Tensor, lo: float, hi: float, n: int) -> tuple[Tensor, Tensor]:
    """The grid cell of ``s`` on ``hat_basis``'s nodes: (lower node i [...] long, fraction f [...] in [0, 1]), so
    the interpolant of node values a is a_i (1 - f) + a_{i+1} f, the same as ``hat_basis(s) @ a`` without the
    dense basis (the models evaluate it on every sample, step and vehicle)."""
    pos = ((s - lo) / ((hi - lo) / (n - 1))).clamp(0.0, n - 1)
    i = pos.detach().nan_to_num(0.0).floor_().clamp_(max=n - 2)    # a NaN input stays NaN (in f), never an index
    return i.long(), pos - i


def influence_basis(x_perp: Tensor, u_max: float = 6.0, n_u: int = 7) -> Tensor:
    """Design matrix of ``f_u`` at lateral distances ``x_perp`` (any sign: f_u is symmetric): [..., n_u]."""
    return hat_basis(x_perp.abs(), 0.0, u_max, n_u)


def influence(x_perp: Tensor, u: Tensor, u_max: float = 6.0) -> Tensor:
    """``f_u(x_perp)``: the fraction of desired velocity kept while yielding. [...]"""
    i, f = cell(x_perp.abs(), 0.0, u_max, u.shape[-1])
    return torch.lerp(u[i], u[i + 1], f)                  # = influence_basis(x_perp) @ u


def risk_basis(log_tau: Tensor, log_d: Tensor, b0: float = 0.0, b1: float = 1.6, n_b: int = 5) -> Tensor:
    """Design matrix ``z`` of ``f_beta``: [..., 1 + n_b**2], bias first, then the bilinear grid weights."""
    wd = hat_basis(log_d, b0, b1, n_b)                      # rows
    wt = hat_basis(log_tau, b0, b1, n_b)                    # columns
    grid = (wd.unsqueeze(-1) * wt.unsqueeze(-2)).flatten(-2)
    return torch.cat([torch.ones_like(grid[..., :1]), grid], -1)


def continue_logit(log_tau: Tensor, log_d: Tensor, beta: Tensor, b0: float = 0.0, b1: float = 1.6) -> Tensor:
    """``beta . z``: logit of P(q = 1, continue); the paper's risk is its negative. [...]"""
    n_b = round((beta.shape[-1] - 1) ** 0.5)
    grid = beta[1:].reshape(n_b, n_b)                     # rows log10 d, columns log10 tau
    i, fd = cell(log_d, b0, b1, n_b)
    j, ft = cell(log_tau, b0, b1, n_b)
    low = torch.lerp(grid[i, j], grid[i, j + 1], ft)
    high = torch.lerp(grid[i + 1, j], grid[i + 1, j + 1], ft)
    return torch.lerp(low, high, fd) + beta[0]            # = risk_basis(log_tau, log_d) @ beta
