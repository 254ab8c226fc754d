"""osp-nuts: the potential is the model's posterior of v (exact without vehicles; against the Pyro model's log
joint with the decisions summed by brute force on a tiny window; against the lab's evidence pieces on a full one),
and on a single window osp's posterior mean and sd of v_29 agree with NUTS's within 3 Monte Carlo standard errors
(slow); the mode-hop moves keep the target exactly (a bimodal closed form; the tiny window's brute force)."""
import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from pyro import poutine

from inference.lab.draws import osp_draws
from inference.lab.evidence import gaussian_log_pdf, log_likelihood
from inference.lab.prior import prior_windows
from inference.nuts.kernel import (
    HopMaps,
    hop_log_ratio,
    hop_maps,
    mode_hop,
    nuts_window,
    potential,
    run_chain,
    vehicle_steps,
    whitenings,
)
from inference.nuts.whitening import GaussianProposal, gain_proposal
from inference.sampling.proposal import GAINS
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
            consts.append(float((a - b_).detach()))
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


def two_modes():
    """A closed-form bimodal target on z [2, 2] (T = 2, both axes): 0.3 N(0, I) + 0.7 N(mu, L L^T) per axis, and
    the whitenings of its two modes (the first is z itself), so a hop maps one mode exactly onto the other."""
    L = torch.tensor([[0.5, 0.0], [0.3, 0.5]], dtype=torch.float64)
    mu = torch.tensor([[8.0, 7.0], [8.5, 7.5]], dtype=torch.float64)
    qs = [GaussianProposal(torch.zeros(1, 2, 2, dtype=torch.float64), torch.eye(2, dtype=torch.float64),
                           torch.zeros((), dtype=torch.float64)),
          GaussianProposal(mu[None], L, 2 * torch.log(torch.diagonal(L)).sum())]
    Linv = torch.linalg.inv(L)

    def fn(p):
        z = p["z"]
        a = math.log(0.3) - 0.5 * z.square().sum()
        b = math.log(0.7) - 0.5 * (Linv @ (z - mu)).square().sum() - float(qs[1].log_det)   # both axes
        return -torch.logaddexp(a, b)
    return fn, qs, mu


def in_second_mode(z, mu):
    return float((z - mu).square().sum()) < float(z.square().sum())


def without_jacobian(maps: HopMaps) -> HopMaps:
    return maps._replace(log_det=torch.zeros_like(maps.log_det))


def test_a_mode_hop_keeps_a_bimodal_target_with_known_weights_and_fails_without_the_jacobian():
    """Exact draws of the two-mode target stay distributed as the target after one mode-hop move (the second
    mode's share stays 0.7); the same move without |det M| moves it to about 0.84."""
    fn, qs, mu = two_modes()
    g = torch.Generator().manual_seed(0)
    n = 2000
    second = torch.rand(n, generator=g) < 0.7
    e = torch.randn(n, 2, 2, generator=g, dtype=torch.float64)
    z = torch.where(second[:, None, None], mu + qs[1].tril @ e, e)
    maps = hop_maps(qs)
    torch.manual_seed(1)
    share = {}
    for name, m in (("exact", maps), ("no jacobian", without_jacobian(maps))):
        share[name] = np.mean([in_second_mode(mode_hop(fn, zi, fn({"z": zi}), m)[0], mu) for zi in z])
    se = math.sqrt(0.21 / n)
    assert abs(share["exact"] - 0.7) < 4 * se, share
    assert share["no jacobian"] - 0.7 > 0.1, share


@pytest.mark.slow
def test_nuts_with_mode_hops_finds_both_modes_in_their_weights_and_nuts_alone_does_not():
    """One chain of NUTS + mode hops on the two-mode target spends 0.7 of its draws in the second mode; without
    the Jacobian it would spend 0.97 (stationary for weights 0.3 : 0.7 x 16); NUTS alone never leaves its mode."""
    fn, qs, mu = two_modes()
    maps = hop_maps(qs)
    share = lambda zs: np.mean([in_second_mode(torch.as_tensor(x), mu) for x in zs])   # noqa: E731
    draws, rate = run_chain(fn, 2, 400, 100, seed=2, maps=maps, hops=4)
    assert 0.05 < rate < 0.95
    assert abs(share(draws) - 0.7) < 0.12, share(draws)
    wrong, _ = run_chain(fn, 2, 400, 100, seed=2, maps=without_jacobian(maps), hops=4)
    assert share(wrong) > 0.9, share(wrong)
    alone, _ = run_chain(fn, 2, 100, 50, seed=2)
    assert share(alone) in (0.0, 1.0)


def test_mode_hop_ratio_is_the_brute_force_posterior_ratio_times_the_maps_jacobian():
    """On the tiny crossing window, for every pair (a, b) of the q = 1 and gain-h whitenings: the hop's z' is
    v' = m_b + L_b L_a^{-1} (v - m_a) in z, and its log acceptance ratio is log p(v', xhat) - log p(v, xhat) (the
    decisions summed by brute force) + log |det dv'/dv| (autograd's Jacobian of that map)."""
    w = crossing_window()
    fn, to_v = potential(w, IND)
    qs = [gain_proposal(w.observed, IND, h) for h in (1.0, *GAINS)]
    assert [float(q.log_det) for q in whitenings(w, IND)] == [float(q.log_det) for q in qs]
    maps = hop_maps(qs)
    pairs = [(a, b) for a in range(5) for b in range(5) if a != b]
    assert len(maps.log_det) == len(pairs) and maps.log_det.abs().max() > 1.0       # the Jacobian matters
    z = 0.7 * torch.randn(4, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    v = to_v(z)
    log_joint = brute_force_log_joint(w, v)
    def affine(qa, qb):
        return lambda x: qb.mean[0] + qb.tril @ torch.linalg.solve_triangular(qa.tril, x - qa.mean[0], upper=False)

    for k, (a, b) in enumerate(pairs):
        hop = affine(qs[a], qs[b])
        z_new, _, log_ratio = hop_log_ratio(fn, z, fn({"z": z}), maps, k)
        torch.testing.assert_close(to_v(z_new), hop(v), rtol=0, atol=1e-10)
        J = torch.autograd.functional.jacobian(hop, v).reshape(8, 8)
        want = brute_force_log_joint(w, hop(v)) - log_joint + torch.linalg.slogdet(J)[1]
        torch.testing.assert_close(log_ratio, want, rtol=0, atol=1e-8)


def test_without_hops_the_hand_stepped_chain_is_pyros_mcmc():
    """``run_chain`` steps Pyro's NUTS kernel itself (to interleave the hops); with no hops its draws are Pyro
    ``MCMC``'s, draw for draw."""
    import pyro
    from pyro.infer import MCMC, NUTS

    from inference.nuts.kernel import MAX_TREE_DEPTH, TARGET_ACCEPT
    w, _ = prior_windows(IND, 1, seed=2, with_vehicles=False)
    fn, _ = potential(w, IND)
    pyro.set_rng_seed(7)
    start = {"z": torch.randn(30, 2, dtype=torch.float64)}
    kernel = NUTS(potential_fn=fn, adapt_mass_matrix=False, target_accept_prob=TARGET_ACCEPT,
                  max_tree_depth=MAX_TREE_DEPTH)
    mcmc = MCMC(kernel, num_samples=8, warmup_steps=8, initial_params=start, disable_progbar=True)
    mcmc.run()
    draws, _ = run_chain(fn, 30, 8, 8, seed=7)
    np.testing.assert_array_equal(draws, mcmc.get_samples()["z"].numpy())


def test_a_rerun_part_replaces_only_rows_that_miss_the_convergence_rule():
    """``benchmarks/nuts_agreement.py --merge`` with a part at F x the draws applies ``--rerun-unconverged F``'s rule:
    an unconverged row is replaced (marked as a rerun), a converged one is refused, as is a part of other settings."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from nuts_agreement import merge_rerun
    data = {"samples": 400, "warmup": 100, "windows_planned": 20, "version": "abc"}
    ok = {"nuts_rhat": [1.001, 1.002], "nuts_ess_bulk": [900.0, 900.0]}
    bad = {"nuts_rhat": [1.02, 1.002], "nuts_ess_bulk": [200.0, 900.0]}
    rows = {3: {"window": 3, **ok}, 7: {"window": 7, **bad}}
    part = {**data, "samples": 1600, "rows": [{"window": 7, "nuts_rhat": [1.004, 1.0], "nuts_ess_bulk": [800.0, 2e3]}]}
    entry = merge_rerun("p.json", part, data, rows)
    assert entry["factor"] == 4 and entry["windows"] == [7]
    assert rows[7]["rerun"] and rows[7]["samples"] == 1600 and rows[7]["nuts_rhat"] == [1.004, 1.0]
    with pytest.raises(ValueError, match="window 3"):
        merge_rerun("p.json", {**part, "rows": [{"window": 3, **ok}]}, data, rows)
    with pytest.raises(ValueError, match="not a rerun"):
        merge_rerun("p.json", {**part, "warmup": 50}, data, {7: {"window": 7, **bad}})
