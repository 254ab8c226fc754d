"""``osp-nuts``: Pyro NUTS on one window's desired velocities with the decisions summed out, a slow reference.

The target is the observed window's posterior of the anchored model (``docs/design.md``) over v_0 .. v_29:
``p(v) prod_t L_t(v_{t-1})``, ``L_t`` the step likelihood with (r_t, q_t) summed out by enumeration
(``osp_pyro.interaction.step_log_likelihood``: the sum ``TraceEnum_ELBO`` and NUTS-with-enumeration compute on
``osp_model``, written as one torch expression so that a gradient is one small autograd graph instead of a Pyro
trace). NUTS runs on ``z`` with ``v = m + L z`` per axis, ``m, L`` the q = 1 Kalman posterior's mean and
Cholesky factor (``nuts.whitening.gain_proposal``): a linear change of variables (constant Jacobian, the target is
unchanged). Since that posterior is ``p(v) prod_t N_t(v_{t-1}) / Z_1`` with ``N_t = N(dxhat_t; v_{t-1} dt,
sigma_x^2 I)``, the potential is, up to a constant,

    U(z) = |z|^2 / 2 - sum_{t in S} [log L_t(v_{t-1}) - log N_t(v_{t-1})]

with S the steps where some vehicle passes R_t's v-free test (``geometry.possible_candidate``); on every other
step L_t = N_t exactly (r_t = none, q_t = 1). So a gradient touches only those few steps, and the posterior is
standard normal where the q = 1 model holds. The mass matrix therefore stays the identity (in z; in v it is the
q = 1 posterior's covariance, correlations along time included) and warm-up adapts the step size only: Pyro's
diagonal or dense adaptation, estimated from a few hundred warm-up draws, gives no larger step and deeper trees
than the identity, even on an exactly standard normal target. The target acceptance is Pyro's default 0.8 and the
trees are capped at depth 8 (both change the cost per draw, not the target). Chains run one after another, or in
forked worker processes (``workers``), each from its own seed and a start drawn from the q = 1 posterior
(dispersed); ArviZ gives R-hat (rank-normalised split R-hat, the larger of bulk and folded), bulk ESS and the
Monte Carlo standard errors. J = 1 only (one random walk).

NUTS alone does not cross between the posterior's modes: on a window where the pedestrian may be yielding while
observed, a second, high-speed mode (v ~ observed velocity / f_u) sits far out in z, and chains that find it stay
there. So each NUTS transition is followed by ``HOPS`` mode-hop Metropolis moves (a reversible deterministic
proposal, Green 1995; Tjelmeland and Hegstad 2001): pick an ordered pair (a, b) of the whitenings of the q = 1 and
gain-h Kalman posteriors (``nuts.whitening.gain_proposal``, h in ``sampling.proposal.GAINS``: the posterior if the
pedestrian yielded with influence h at every observed step), each of the 20 pairs with equal probability, map

    v -> v' = m_b + L_b L_a^{-1} (v - m_a)     (per axis; in z an affine map z' = c_ab + M_ab z)

and accept with probability min(1, exp(U(z) - U(z')) |det M_ab|), |det M_ab| = det(L_b)^2 / det(L_a)^2 for the two
axes. The pair (b, a) is the inverse map, proposed with the same probability, so each move keeps the target
exactly (detailed balance); so does NUTS, and so does their composition. A move costs one potential evaluation
(no gradient), so ``HOPS`` moves cost less than a typical transition's gradients; an accepted move invalidates the NUTS kernel's cached
potential and gradient (``clear_cache``), which it recomputes at the new point.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pyro
import torch
from pyro.infer import NUTS
from torch import Tensor

from inference.nuts.whitening import GaussianProposal, gain_proposal
from inference.sampling.proposal import GAINS
from inference.util.forked import forked_map
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.geometry import possible_candidate, vehicle_velocities
from osp_pyro.interaction import step_log_likelihood
from osp_pyro.params import OSPParams

DTYPE = torch.float64
TARGET_ACCEPT = 0.8      # Pyro's default (0.9, tried, takes a smaller step and deeper trees)
MAX_TREE_DEPTH = 8       # at most 255 leapfrog steps per draw
HOPS = 16                # mode-hop moves after each NUTS transition (module docstring)


class NutsResult(NamedTuple):
    """NUTS draws of v_29 of one window and their diagnostics (ArviZ)."""
    v_last: np.ndarray     # [chains, draws, 2] v_29, m/s
    rhat: np.ndarray       # [2]
    ess_bulk: np.ndarray   # [2]
    mean: np.ndarray       # [2] posterior mean of v_29
    sd: np.ndarray         # [2]
    mcse_mean: np.ndarray  # [2]
    mcse_sd: np.ndarray    # [2]
    v: np.ndarray | None = None   # [chains, draws, T, 2] the whole paths v_0 .. v_29
    hop_rate: np.ndarray | None = None   # [chains] share of mode-hop moves accepted (warm-up included)


class VehicleSteps(NamedTuple):
    """The observed steps of one window where some vehicle may be in R_t (``geometry.possible_candidate``)."""
    t: Tensor         # [P] long, step t uses v_{t-1}: this holds t - 1
    x_prev: Tensor    # [P, 2] xhat_{t-1}, relative to xhat_29
    x: Tensor         # [P, 2] xhat_t
    y: Tensor         # [P, V, 2] vehicles at t-1
    y_v: Tensor       # [P, V, 2] their velocities
    mask: Tensor      # [P, V] bool


def vehicle_steps(window: Windows, params: OSPParams) -> VehicleSteps:
    """``VehicleSteps`` of the single window ``window`` (positions relative to its last observation)."""
    n = window.n_obs - 1
    origin = window.observed[0, -1].to(DTYPE)
    obs = window.observed[0].to(DTYPE) - origin                                        # [T, 2]
    veh, mask = window.vehicle_tracks()
    veh = veh[0, :, :window.n_obs].to(DTYPE)                                           # [V, T, 2]
    vel = vehicle_velocities(veh, params.dt)[:, :n].transpose(0, 1)                    # [n, V, 2] frames t-1
    rel = (veh - origin)[:, :n].transpose(0, 1)
    speed = vel.norm(dim=-1)
    head = vel / speed.clamp_min(params.min_vehicle_speed)[..., None]
    off = obs[:-1, None] - rel                                                         # [n, V, 2]
    par = (off * head).sum(-1)
    lat = off[..., 0] * head[..., 1] - off[..., 1] * head[..., 0]
    m = mask[0].expand(n, -1)
    t = possible_candidate(m & (speed > params.min_vehicle_speed), par, lat, params.l, params.u_max).any(-1)
    t = t.nonzero().squeeze(-1)
    return VehicleSteps(t, obs[t], obs[t + 1], rel[t], vel[t], m[t])


def potential(window: Windows, params: OSPParams):
    """(potential_fn of {"z": [T, 2]}, the map z -> v [T, 2]) of the window's v posterior (module docstring)."""
    q = gain_proposal(window.observed, params, 1.0)
    s = vehicle_steps(window, params)
    m, A = q.mean[0][s.t], q.tril[s.t]                                                  # [P, 2], [P, T]
    d = s.x - s.x_prev
    dt, sx = params.dt, params.sigma_x
    to_v = lambda z: q.mean[0] + q.tril @ z                                             # z [T, 2] -> v [T, 2]

    def energy(z: Tensor) -> Tensor:
        v = m + A @ z                                                                   # [P, 2] v_{t-1}, t in S
        log_n = (d - v * dt).square().sum(-1) * (-0.5 / sx ** 2) - 2 * math.log(sx * math.sqrt(2 * math.pi))
        log_l = step_log_likelihood(s.x_prev, s.x, v, s.y, s.y_v, s.mask, params)      # [P]
        return 0.5 * z.square().sum() - (log_l - log_n).sum()

    if not len(s.t):                     # no vehicle can be a candidate: the q = 1 posterior exactly
        energy = lambda z: 0.5 * z.square().sum()                                       # noqa: E731
    return (lambda p: energy(p["z"])), to_v


def nuts_window(window: Windows, params: OSPParams, num_samples: int = 500, warmup: int = 500, chains: int = 4,
                seed: int = 0, workers: int = 1, hops: int = HOPS) -> NutsResult:
    """NUTS with ``hops`` mode-hop moves per transition on the single window ``window`` (module docstring); chain c
    from seed ``seed * 1000 + c``, so the draws are the same whether the chains run here or in ``workers`` forked
    processes."""
    import arviz as az
    if len(window) != 1:
        raise ValueError(f"nuts_window takes one window, got {len(window)}")
    if params.n_scales != 1:
        raise NotImplementedError("osp-nuts: J > 1 scale classes are not handled yet")
    fn, to_v = potential(window, params)
    maps = hop_maps(whitenings(window, params))
    # numpy through the workers' pipes: a tensor would travel as shared memory that dies with its worker
    chain = lambda c: run_chain(fn, window.n_obs, num_samples, warmup, int(seed) * 1000 + c, maps, hops)  # noqa: E731
    with torch_threads(1):
        out = list(forked_map(chain, range(chains), workers))
    z = torch.as_tensor(np.stack([o[0] for o in out]))                              # [chains, S, T, 2]
    paths = to_v(z).numpy()                                                         # [chains, S, T, 2]
    v = paths[:, :, -1]                                                          # [chains, S, 2]
    ds = az.convert_to_dataset({"v": v})
    pick = lambda f, **kw: np.asarray(f(ds, **kw)["v"].values)
    return NutsResult(v, pick(az.rhat), pick(az.ess, method="bulk"), v.reshape(-1, 2).mean(0),
                      v.reshape(-1, 2).std(0, ddof=1), pick(az.mcse, method="mean"), pick(az.mcse, method="sd"),
                      paths, np.array([o[1] for o in out]))


def whitenings(window: Windows, params: OSPParams) -> list[GaussianProposal]:
    """The q = 1 and gain-h Kalman posteriors of the single window ``window`` (h in ``GAINS``), q = 1 first."""
    return [gain_proposal(window.observed, params, h) for h in (1.0, *GAINS)]


class HopMaps(NamedTuple):
    """The mode-hop maps z -> offset[k] + matrix[k] @ z, one per ordered pair of whitenings (module docstring)."""
    offset: Tensor    # [H, T, 2]
    matrix: Tensor    # [H, T, T] (both axes)
    log_det: Tensor   # [H] log |det| of the map on both axes


def hop_maps(qs: list[GaussianProposal]) -> HopMaps:
    """``HopMaps`` for every ordered pair (a, b), a != b, of the whitenings ``qs`` (``qs[0]`` defines z: v = m_0 +
    L_0 z): v' = m_b + L_b L_a^{-1} (v - m_a), so M_ab = L_0^{-1} L_b L_a^{-1} L_0; pair (b, a) is its inverse."""
    base = qs[0]
    inv = [torch.linalg.inv(q.tril) for q in qs]
    offs, mats, dets = [], [], []
    for a, qa in enumerate(qs):
        for b, qb in enumerate(qs):
            if a == b:
                continue
            M = inv[0] @ qb.tril @ inv[a] @ base.tril                                  # [T, T]
            offs.append(inv[0] @ (qb.mean[0] - base.mean[0] + qb.tril @ inv[a] @ (base.mean[0] - qa.mean[0])))
            mats.append(M)
            dets.append(qb.log_det - qa.log_det)          # per-axis log det of cov = 2 log det L; both axes
    return HopMaps(torch.stack(offs), torch.stack(mats), torch.stack(dets))


def hop_log_ratio(fn, z: Tensor, u: Tensor, maps: HopMaps, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """(z' [T, 2], U(z'), the log acceptance ratio U(z) - U(z') + log |det M_k|) of mode-hop map ``k`` from ``z``,
    ``u`` = U(z)."""
    z_new = maps.offset[k] + maps.matrix[k] @ z
    with torch.no_grad():
        u_new = fn({"z": z_new})
    return z_new, u_new, u - u_new + maps.log_det[k]


def mode_hop(fn, z: Tensor, u: Tensor, maps: HopMaps) -> tuple[Tensor, Tensor, bool]:
    """One mode-hop Metropolis move from ``z`` [T, 2] (``u`` = U(z)) on the potential ``fn``, its map drawn
    uniformly (module docstring): (the new z, its U, whether the move was accepted)."""
    z_new, u_new, log_ratio = hop_log_ratio(fn, z, u, maps, int(torch.randint(len(maps.log_det), ())))
    if torch.rand((), dtype=DTYPE).log() < log_ratio:
        return z_new, u_new, True
    return z, u, False


def run_chain(fn, T: int, num_samples: int, warmup: int, seed: int, maps: HopMaps | None = None,
              hops: int = HOPS) -> tuple[np.ndarray, float]:
    """([num_samples, T, 2] draws of z of one chain on the potential ``fn``, the share of hops accepted): Pyro's
    NUTS kernel stepped here, each transition followed by ``hops`` mode-hop moves by ``maps`` (none without
    ``maps``: Pyro's ``MCMC`` run, draw for draw), started from a draw of the q = 1 posterior (dispersed)."""
    pyro.set_rng_seed(seed)
    z = torch.randn(T, 2, dtype=DTYPE)
    kernel = NUTS(potential_fn=fn, adapt_mass_matrix=False, target_accept_prob=TARGET_ACCEPT,
                  max_tree_depth=MAX_TREE_DEPTH)
    kernel.initial_params = {"z": z}
    kernel.setup(warmup)
    draws, accepted, tried = [], 0, 0
    for i in range(warmup + num_samples):
        z = kernel.sample({"z": z})["z"].detach()
        moved = False
        if maps is not None and hops:
            with torch.no_grad():
                u = fn({"z": z})
        for _ in range(hops if maps is not None else 0):
            z, u, ok = mode_hop(fn, z, u, maps)
            moved, accepted, tried = moved or ok, accepted + ok, tried + 1
        if moved:                        # the kernel's cached potential and gradient are at the old point
            kernel.clear_cache()
        if i >= warmup:
            draws.append(z)
    kernel.cleanup()
    return torch.stack(draws).numpy(), accepted / max(tried, 1)


__all__ = ["HOPS", "HopMaps", "NutsResult", "VehicleSteps", "hop_log_ratio", "hop_maps", "mode_hop", "nuts_window", "potential",
           "run_chain", "vehicle_steps", "whitenings"]
