"""``osp-nuts``: Pyro NUTS on one window's desired velocities with the decisions summed out, a slow reference.

The target is the observed window's posterior of the anchored model (``docs/design.md``) over v_0 .. v_29:
``p(v) prod_t L_t(v_{t-1})``, ``L_t`` the step likelihood with (r_t, q_t) summed out by enumeration
(``osp_pyro.interaction.step_log_likelihood``: the sum ``TraceEnum_ELBO`` and NUTS-with-enumeration compute on
``osp_model``, written as one torch expression so that a gradient is one small autograd graph instead of a Pyro
trace). NUTS runs on ``z`` with ``v = m + L z`` per axis, ``m, L`` the q = 1 Kalman posterior's mean and
Cholesky factor (``lab.evidence.gain_proposal``): a linear change of variables (constant Jacobian, the target is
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
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pyro
import torch
from pyro.infer import MCMC, NUTS
from torch import Tensor

from inference.lab.evidence import gain_proposal
from inference.util.forked import forked_map
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.geometry import possible_candidate, vehicle_velocities
from osp_pyro.interaction import step_log_likelihood
from osp_pyro.params import OSPParams

DTYPE = torch.float64
TARGET_ACCEPT = 0.8      # Pyro's default (0.9, tried, takes a smaller step and deeper trees)
MAX_TREE_DEPTH = 8       # at most 255 leapfrog steps per draw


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
                seed: int = 0, workers: int = 1) -> NutsResult:
    """NUTS on the single window ``window`` (module docstring); chain c from seed ``seed * 1000 + c``, so the draws
    are the same whether the chains run here or in ``workers`` forked processes."""
    import arviz as az
    if len(window) != 1:
        raise ValueError(f"nuts_window takes one window, got {len(window)}")
    if params.n_scales != 1:
        raise NotImplementedError("osp-nuts: J > 1 scale classes are not handled yet")
    fn, to_v = potential(window, params)
    # numpy through the workers' pipes: a tensor would travel as shared memory that dies with its worker
    chain = lambda c: run_chain(fn, window.n_obs, num_samples, warmup, int(seed) * 1000 + c).numpy()   # noqa: E731
    with torch_threads(1):
        z = torch.as_tensor(np.stack(list(forked_map(chain, range(chains), workers))))  # [chains, S, T, 2]
    paths = to_v(z).numpy()                                                         # [chains, S, T, 2]
    v = paths[:, :, -1]                                                          # [chains, S, 2]
    ds = az.convert_to_dataset({"v": v})
    pick = lambda f, **kw: np.asarray(f(ds, **kw)["v"].values)
    return NutsResult(v, pick(az.rhat), pick(az.ess, method="bulk"), v.reshape(-1, 2).mean(0),
                      v.reshape(-1, 2).std(0, ddof=1), pick(az.mcse, method="mean"), pick(az.mcse, method="sd"),
                      paths)


def run_chain(fn, T: int, num_samples: int, warmup: int, seed: int) -> Tensor:
    """[num_samples, T, 2] draws of z of one NUTS chain on the potential ``fn`` (module docstring), started from
    a draw of the q = 1 posterior (dispersed)."""
    pyro.set_rng_seed(seed)
    start = {"z": torch.randn(T, 2, dtype=DTYPE)}
    kernel = NUTS(potential_fn=fn, adapt_mass_matrix=False, target_accept_prob=TARGET_ACCEPT,
                  max_tree_depth=MAX_TREE_DEPTH)
    mcmc = MCMC(kernel, num_samples=num_samples, warmup_steps=warmup, initial_params=start, disable_progbar=True)
    mcmc.run()
    return mcmc.get_samples()["z"].detach()


__all__ = ["NutsResult", "VehicleSteps", "nuts_window", "potential", "run_chain", "vehicle_steps"]
