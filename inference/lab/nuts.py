"""``osp-nuts``: Pyro NUTS on one window's desired velocities with the decisions summed out, a slow reference.

The target is the observed window's posterior of the anchored model (``docs/design.md``) over v_0 .. v_29:
``p(v) prod_t L_t(v_{t-1})``, ``L_t`` the step likelihood with (r_t, q_t) summed out by enumeration
(``osp_pyro.interaction.step_log_likelihood``, through ``inference.lab.evidence.log_likelihood``: the same sum
``TraceEnum_ELBO`` and NUTS-with-enumeration compute on ``osp_model``, written as one torch expression so that a
gradient costs a millisecond instead of a Pyro trace). NUTS runs on ``z`` with ``v = m + L z`` per axis, ``m, L``
the q = 1 Kalman posterior's mean and Cholesky factor: a linear change of variables (constant Jacobian, the target
is unchanged) that makes the posterior roughly standard where the q = 1 model is close, whatever the random
walk's scale. Chains run one after another (no worker processes), each from its own seed and a dispersed start;
ArviZ gives R-hat, bulk ESS and the Monte Carlo standard errors. J = 1 only (one random walk).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pyro
import torch
from pyro.infer import MCMC, NUTS

from inference.lab.evidence import gain_proposal, gaussian_log_pdf, log_likelihood
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.model import random_walk_covariance
from osp_pyro.params import OSPParams

DTYPE = torch.float64


class NutsResult(NamedTuple):
    """NUTS draws of v_29 of one window and their diagnostics (ArviZ)."""
    v_last: np.ndarray     # [chains, draws, 2] v_29, m/s
    rhat: np.ndarray       # [2]
    ess_bulk: np.ndarray   # [2]
    mean: np.ndarray       # [2] posterior mean of v_29
    sd: np.ndarray         # [2]
    mcse_mean: np.ndarray  # [2]
    mcse_sd: np.ndarray    # [2]


def potential(window: Windows, params: OSPParams):
    """(potential_fn of {"z": [T, 2]}, the map z -> v [T, 2]) of the window's v posterior (module docstring)."""
    T = window.n_obs
    q = gain_proposal(window.observed, params, 1.0)
    C = torch.linalg.cholesky(random_walk_covariance(T, params.sigma_v, DTYPE))
    log_det_c = 2 * torch.log(torch.diagonal(C)).sum()
    to_v = lambda z: q.mean[0] + q.tril @ z                                      # z [T, 2] -> v [T, 2]

    def fn(p: dict) -> torch.Tensor:
        v = to_v(p["z"])[None, None]                                            # [1, 1, T, 2]
        lp = gaussian_log_pdf(v, v.new_zeros(T, 2), C, log_det_c) + log_likelihood(window, v, params)
        return -lp.sum()
    return fn, to_v


def nuts_window(window: Windows, params: OSPParams, num_samples: int = 500, warmup: int = 500, chains: int = 4,
                seed: int = 0) -> NutsResult:
    """NUTS on the single window ``window`` (module docstring)."""
    import arviz as az
    if len(window) != 1:
        raise ValueError(f"nuts_window takes one window, got {len(window)}")
    if params.n_scales != 1:
        raise NotImplementedError("osp-nuts: J > 1 scale classes are not handled yet")
    fn, to_v = potential(window, params)
    T = window.n_obs
    draws = []
    with torch_threads(1):
        for c in range(chains):
            pyro.set_rng_seed(int(seed) * 1000 + c)
            start = {"z": torch.randn(T, 2, dtype=DTYPE)}                      # dispersed: the q = 1 posterior
            kernel = NUTS(potential_fn=fn, target_accept_prob=0.9)
            mcmc = MCMC(kernel, num_samples=num_samples, warmup_steps=warmup, initial_params=start,
                        disable_progbar=True)
            mcmc.run()
            z = mcmc.get_samples()["z"]                                          # [S, T, 2]
            draws.append(torch.stack([to_v(zi)[-1] for zi in z]))
    v = torch.stack(draws).detach().numpy()                                     # [chains, S, 2]
    ds = az.convert_to_dataset({"v": v})
    pick = lambda f, **kw: np.asarray(f(ds, **kw)["v"].values)
    return NutsResult(v, pick(az.rhat), pick(az.ess, method="bulk"), v.reshape(-1, 2).mean(0),
                      v.reshape(-1, 2).std(0, ddof=1), pick(az.mcse, method="mean"), pick(az.mcse, method="sd"))


__all__ = ["NutsResult", "nuts_window", "potential"]
