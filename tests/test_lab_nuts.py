"""osp-nuts: the potential is the model's posterior of v (exact without vehicles; against the Pyro model's log
joint with the decisions summed by brute force on a tiny window; against the lab's evidence pieces on a full one),
and on a single window osp's posterior mean and sd of v_29 agree with NUTS's within 3 Monte Carlo standard errors
(slow)."""
import itertools
from dataclasses import replace

import numpy as np
import pytest
import torch
from pyro import poutine

from inference.lab.draws import osp_draws
from inference.lab.evidence import gaussian_log_pdf, log_likelihood
from inference.lab.nuts import nuts_window, potential, vehicle_steps
from inference.lab.prior import prior_windows
from osp_pyro.model import osp_model, random_walk_covariance
from osp_pyro.params import get_params

IND = get_params("anderson2020-ind")


def crossing_window():
    """4 observed frames: a pedestrian 3 m from a lane walking toward it at 1.25 m/s, a car 15 m away at 5 m/s
    coming toward the crossing point (a candidate at every step, so the decisions matter)."""
    w, _ = prior_windows(IND, 1, seed=3, n_obs=4, n_pred=1)
    t = torch.arange(5, dtype=torch.float64) * IND.dt
    obs = torch.stack([0.02 * torch.tensor([0.3, -0.5, 0.2, 0.1]), -3 + 1.25 * t[:4]], -1)[None]
    car = torch.stack([-15 + 5 * t, 0 * t], -1)[None, None]
    return replace(w, observed=obs, future=obs[:, :1], vehicles=car, vehicle_mask=torch.ones(1, 1, dtype=torch.bool))


def brute_force_log_joint(w, v):
    """log p(v_0..v_3, xhat_1..xhat_3 | xhat_0) of ``osp_model`` (one free step, so v_3 exists) with the decisions
    (r_t, q_t) of the 3 observed steps conditioned on each of the 4^3 paths at once, summed by logsumexp. The free
    step's r_4, q_4 are left out: nothing downstream is observed, so they sum to 1."""
    paths = torch.tensor(list(itertools.product(range(2), repeat=6)))              # [64, (r_1, q_1, .., r_3, q_3)]
    cond = {**{f"v_{t}": v[t][None] for t in range(4)},
            **{f"r_{t}": paths[:, 2 * t - 2, None] for t in (1, 2, 3)},
            **{f"q_{t}": paths[:, 2 * t - 1, None].double() for t in (1, 2, 3)}}
    veh, mask = w.vehicle_tracks()
    tr = poutine.trace(poutine.condition(osp_model, cond)).get_trace(w.observed, veh, mask, IND, n_free=1)
    lp = sum(s["fn"].log_prob(s["value"]) for n, s in tr.nodes.items()
             if s["type"] == "sample" and n not in ("r_4", "q_4"))                  # [64, 1]
    return torch.logsumexp(lp.reshape(-1), 0)


def test_potential_is_the_models_log_joint_with_the_decisions_summed_by_brute_force():
    """U(z1) - U(z0) = -(log p(v1, xhat) - log p(v0, xhat)), v = m + L z; and the decisions do change it (the
    differences are not those of the q = 1 model, |z|^2 / 2)."""
    w = crossing_window()
    assert len(vehicle_steps(w, IND).t) == 3
    fn, to_v = potential(w, IND)
    g = torch.Generator().manual_seed(0)
    z = [0.8 * torch.randn(4, 2, generator=g, dtype=torch.float64) for _ in range(3)]
    lj = [brute_force_log_joint(w, to_v(zi)) for zi in z]
    for i in (1, 2):
        du = fn({"z": z[i]}) - fn({"z": z[0]})
        torch.testing.assert_close(du, -(lj[i] - lj[0]), rtol=0, atol=1e-8)
        assert abs(du - 0.5 * (z[i].square().sum() - z[0].square().sum())) > 0.1


def test_potential_is_prior_plus_the_evidence_likelihood_on_a_full_window():
    """30 observed frames with vehicles: U(z) + log p(v) + sum_t log L_t(v) (``lab.evidence``, every step) is the
    same constant for every z, and the gradient is the same as autograd's through that formula."""
    w, _ = prior_windows(IND, 2, seed=4)
    assert all(len(vehicle_steps(w.select([b]), IND).t) for b in range(2))        # the decisions matter
    C = torch.linalg.cholesky(random_walk_covariance(30, IND.sigma_v, torch.float64))
    log_prior = lambda v: gaussian_log_pdf(v, v.new_zeros(30, 2), C, 2 * torch.log(torch.diagonal(C)).sum())
    g = torch.Generator().manual_seed(1)
    for b in range(2):
        wb = w.select([b])
        fn, to_v = potential(wb, IND)
        consts = []
        for _ in range(2):
            z = torch.randn(30, 2, generator=g, dtype=torch.float64, requires_grad=True)
            v = to_v(z)[None, None]
            a, b_ = fn({"z": z}), -(log_prior(v) + log_likelihood(wb, v, IND)).sum()
            consts.append(float(a - b_))
            ga, = torch.autograd.grad(a, z)
            gb, = torch.autograd.grad(b_, z)
            torch.testing.assert_close(ga, gb, rtol=1e-8, atol=1e-8)
        assert max(consts) - min(consts) < 1e-8, consts


def test_potential_without_vehicles_is_the_whitened_kalman_posterior():
    """No vehicle: the posterior of v is the q = 1 Kalman posterior, so with v = m + L z the potential is
    |z|^2 / 2 plus a constant: prior, likelihood and change of variables checked at once."""
    w, _ = prior_windows(IND, 1, seed=2, with_vehicles=False)
    fn, _ = potential(w, IND)
    g = torch.Generator().manual_seed(0)
    base = fn({"z": torch.zeros(30, 2, dtype=torch.float64)})
    for _ in range(3):
        z = torch.randn(30, 2, generator=g, dtype=torch.float64)
        torch.testing.assert_close(fn({"z": z}) - base, 0.5 * z.square().sum(), rtol=1e-9, atol=1e-8)


@pytest.mark.slow
def test_osp_agrees_with_nuts_on_an_interacting_window():
    """A prior-predictive window with a vehicle where osp's proposal is good (ESS > 50): 4 chains, R-hat < 1.01;
    |osp - NUTS| of the mean and the sd of v_29 within 3 combined MC standard errors (osp's: sd / sqrt(ESS) and
    sd / sqrt(2 ESS), NUTS's: ArviZ's mcse)."""
    w, _ = prior_windows(IND, 12, seed=4)
    d = osp_draws(w, IND)
    i = int(((d.ess > 50) & w.vehicle_mask.any(-1)).nonzero()[0])
    r = nuts_window(w.select([i]), IND, num_samples=300, warmup=200, chains=4, seed=0)
    assert (r.rhat < 1.01).all(), r.rhat
    wt, v = d.weights[i], d.v[i, :, -1]
    mean = (wt[:, None] * v).sum(0)
    sd = (wt[:, None] * (v - mean).square()).sum(0).sqrt()
    ess = float(d.ess[i])
    se_mean = np.hypot(sd.numpy() / np.sqrt(ess), r.mcse_mean)
    se_sd = np.hypot(sd.numpy() / np.sqrt(2 * ess), r.mcse_sd)
    assert (np.abs(mean.numpy() - r.mean) < 3 * se_mean).all(), (mean, r.mean, se_mean)
    assert (np.abs(sd.numpy() - r.sd) < 3 * se_sd).all(), (sd, r.sd, se_sd)


def test_chains_in_forked_workers_are_the_chains_run_here():
    """Chain c is seeded by ``seed * 1000 + c`` wherever it runs (a window without vehicles: a short test)."""
    w, _ = prior_windows(IND, 1, seed=2, with_vehicles=False)
    here = nuts_window(w, IND, num_samples=6, warmup=6, chains=2, seed=3)
    forked = nuts_window(w, IND, num_samples=6, warmup=6, chains=2, seed=3, workers=2)
    assert here.v.shape == (2, 6, 30, 2)
    np.testing.assert_array_equal(here.v, forked.v)
    np.testing.assert_array_equal(here.v[:, :, -1], here.v_last)


def test_convergence_rule_needs_every_rhat_below_1_01_and_every_bulk_ess_at_least_400():
    """``agreement.converged`` (the rule ``benchmarks/nuts_agreement.py --rerun-unconverged`` applies) reads NUTS's
    own diagnostics only, on both axes of v_29."""
    from inference.lab.agreement import converged
    ok = {"nuts_rhat": [1.004, 1.0099], "nuts_ess_bulk": [400.0, 3000.0]}
    assert converged(ok)
    assert not converged({**ok, "nuts_rhat": [1.004, 1.01]})
    assert not converged({**ok, "nuts_ess_bulk": [3000.0, 399.9]})
