"""The per-window scale class of the desired-velocity random walk in the importance sampler (J > 1).

Class posterior p(c | y) against the dense Gaussian marginal likelihood; the sampler's weighted E[v_29 | data]
against the brute-force grid posterior (one vehicle, J = 2) and against the closed-form mixture of Kalman
posteriors (no candidate); J = 2 with equal classes is J = 1; the forward spread follows the class scale."""
from __future__ import annotations

import math

import pytest
import torch

from inference.sampling import make_context, predict_osp
from inference.sampling.weights import allocate, class_log_posterior
from inference.types import PredictConfig
from osp_pyro.model import random_walk_covariance
from osp_pyro.params import OSPParams
from tests.test_importance import SCENE_OBS, VEH_LEFT, _beta, brute_force, dut, dut_small, ind, make_scene, snis  # noqa: F401

pytestmark = pytest.mark.usefixtures("one_thread")
F64 = torch.float64


def test_class_posterior_is_the_dense_gaussian_evidence():
    g = torch.Generator().manual_seed(0)
    params = OSPParams(sigma_v=0.05, velocity_scales=(1.0, 0.1, 3.0), scale_probs=(0.2, 0.3, 0.5))
    n_obs = 8
    ctx = make_context(params, PredictConfig(n_samples=16), n_obs, 3)
    y = torch.randn(6, n_obs - 1, 2, generator=g, dtype=F64) + 1.0
    for gain in (1.0, 0.4):
        got = class_log_posterior(ctx, y, gain, params.scale_prior().log().expand(6, 3))
        dense = []
        for s, p in zip(params.velocity_scales, params.scale_probs):
            C = random_walk_covariance(n_obs - 1, s * params.sigma_v) + (ctx.obs_sd / gain) ** 2 * torch.eye(n_obs - 1)
            mvn = torch.distributions.MultivariateNormal(torch.zeros(n_obs - 1, dtype=F64), C)
            dense.append(mvn.log_prob((y / gain).transpose(1, 2)).sum(-1) + math.log(p))
        dense = torch.stack(dense, -1)
        assert torch.allclose(got, dense - dense.logsumexp(-1, keepdim=True), atol=1e-9)
    cls = allocate(got, 16)                                                  # stratified: counts within 1 of K p
    counts = torch.stack([(cls == c).sum(1) for c in range(3)], 1).double()
    assert ((counts - 16 * got.exp()).abs() <= 1.0 + 1e-9).all()
    assert (cls[:, 1:] >= cls[:, :-1]).all()


def test_weighted_v29_matches_the_grid_posterior_with_two_classes():
    """One vehicle, J = 2 (v near-constant over the few frames in both classes): E[x_{T-1+s} | data] of the grid
    posterior (every (r, q) path enumerated), as in test_importance."""
    K = 16384
    params = OSPParams(u=(0.0, 0.2, 0.4, 0.5, 0.8, 0.95, 1.0), beta=_beta(-2.0), sigma_v=1e-7,
                       velocity_scales=(1.0, 4.0), scale_probs=(0.4, 0.6))
    w = make_scene(SCENE_OBS, [VEH_LEFT])
    exact_means, _ = brute_force(w, params.replace(velocity_scales=(1.0,), scale_probs=(1.0,)), n_free=3)
    pred = predict_osp(w, params, PredictConfig(n_samples=K, options={"dtype": "float64", "forward": "sample"}))
    assert 50 < float(pred.ess[0]) < K
    est, se = snis(pred.weights[0], pred.samples[0])
    assert ((est - exact_means).abs() <= 4 * se + 1e-6).all(), (est, exact_means, se)


def test_no_candidate_is_the_mixture_of_kalman_posteriors():
    """No vehicle: uniform weights and E[v_29 | y] = sum_c p(c | y) E[v_29 | y, c], checked through the forward
    (posterior-mean: x_{T+s} = xhat_{T-1} + dt s E[v_29]) against dense Gaussian conditioning per class."""
    g = torch.Generator().manual_seed(2)
    obs = torch.cumsum(torch.randn(12, 2, generator=g, dtype=F64) * 0.05 + torch.tensor([0.12, 0.03]), 0)
    params = OSPParams(sigma_v=0.08, velocity_scales=(1.0, 0.2, 3.0), scale_probs=(0.3, 0.3, 0.4))
    w = make_scene(obs.tolist(), [], n_pred=2)
    pred = predict_osp(w, params, PredictConfig(n_samples=4096, options={"dtype": "float64",
                                                                          "forward": "posterior-mean"}))
    v29 = (pred.samples[0, :, 0] - obs[-1]).mean(0) / params.dt
    y = (obs[1:] - obs[:-1]) / params.dt
    m, r2 = len(y), (params.sigma_x / params.dt) ** 2
    ll, means = [], []
    for s, p in zip(params.velocity_scales, params.scale_probs):
        C = random_walk_covariance(m + 1, s * params.sigma_v)
        Kc = C[:m, :m] + r2 * torch.eye(m, dtype=F64)
        means.append(C[m, :m] @ torch.linalg.solve(Kc, y))
        mvn = torch.distributions.MultivariateNormal(torch.zeros(m, dtype=F64), Kc)
        ll.append(mvn.log_prob(y.T).sum() + math.log(p))
    post = torch.softmax(torch.stack(ll), 0)
    exact = (post[:, None] * torch.stack(means)).sum(0)
    assert torch.allclose(v29, exact, atol=2e-3 * (1 + exact.norm())), (v29, exact)


def test_equal_classes_are_one_class_and_spread_follows_the_scale(dut_small, ind):
    cfg = PredictConfig(n_samples=64, options={"dtype": "float64"})
    w = dut_small.select(torch.arange(40))
    one = predict_osp(w, ind, cfg)
    two = predict_osp(w, ind.replace(velocity_scales=(1.0, 1.0), scale_probs=(0.5, 0.5)), cfg)
    assert torch.allclose(one.samples, two.samples, atol=1e-6) and torch.allclose(one.weights, two.weights, atol=1e-6)
    wide = predict_osp(w, ind.replace(sigma_v=0.05, velocity_scales=(1.0, 3.0), scale_probs=(0.5, 0.5)), cfg)
    narrow = predict_osp(w, ind.replace(sigma_v=0.05), cfg)
    spread = lambda p: (p.samples[:, :, -1] - p.samples[:, :, -1].mean(1, keepdim=True)).norm(dim=-1).mean()  # noqa
    assert spread(wide) > 1.05 * spread(narrow)          # the s = 3 class widens the 5 s cloud


def sampler_moments(w, params, steps, K=16384):
    """The sampler's weighted mean and variance of x_{T_obs-1+h} - xhat_{T_obs-1} [H, 2] at ``steps``, and its ESS."""
    pred = predict_osp(w, params, PredictConfig(n_samples=K, options={"dtype": "float64", "forward": "sample"}))
    z = pred.samples[0][:, torch.tensor(steps) - 1] - w.observed[0, -1]               # [K, H, 2]
    wts = pred.weights[0].double()
    mean = (wts[:, None, None] * z).sum(0)
    return mean, (wts[:, None, None] * (z - mean) ** 2).sum(0), 1 / (wts ** 2).sum()


def closed_form_moments(params, obs, steps, probs):
    """The same moments from the fit's closed-form q = 1 mixture (``inference.fit.scales.predictive``), prior ``probs``."""
    from inference.fit.scales import predictive
    y = ((obs[1:] - obs[:-1]) / params.dt)[None]
    sig = torch.tensor(params.velocity_scales, dtype=F64) * params.sigma_v
    free = torch.tensor(params.free_scales, dtype=F64) * params.sigma_v
    lpc, m_c, v_c = predictive(y, sig, torch.tensor(probs, dtype=F64).log(), params.sigma_x / params.dt,
                               params.dt, steps, free_sigmas=free)
    p = lpc[0].exp()
    mean = (p[:, None, None] * m_c[0]).sum(0)                                         # [H, 2]
    return mean, (p[:, None, None] * (v_c[:, :, None] + m_c[0] ** 2)).sum(0) - mean ** 2


def assert_moments_match(got, exact):
    (mean, var, ess), (exact_mean, exact_var) = got, exact
    assert torch.allclose(mean, exact_mean, atol=float(4 * (exact_var.max() / ess).sqrt())), (mean, exact_mean)
    assert torch.allclose(var, exact_var, rtol=0.08), (var, exact_var)


def test_free_step_scales_give_the_fits_closed_form_predictive():
    """Classes pairing an observed-window sd s_c with a free-step sd f_c (``future_scales``), no vehicle: the
    sampler's weighted mean and variance of x at 1, 2, 3 s are the mixture that ``inference.fit.scales.predictive``
    (the fit's objective) gives in closed form -- the fit and the sampler are one model."""
    g = torch.Generator().manual_seed(5)
    obs = torch.cumsum(torch.randn(30, 2, generator=g, dtype=F64) * 0.03 + torch.tensor([0.12, 0.03]), 0)
    params = OSPParams(sigma_v=0.03, sigma_x=0.03, velocity_scales=(1.0, 1.0, 4.0, 4.0),
                       future_scales=(0.3, 3.0, 0.3, 3.0), scale_probs=(0.4, 0.2, 0.1, 0.3))
    w = make_scene(obs.tolist(), [], n_pred=30)
    steps = (10, 20, 30)
    assert_moments_match(sampler_moments(w, params, steps), closed_form_moments(params, obs, steps, params.scale_probs))
    same = params.replace(future_scales=())                                          # f = s: the tied classes
    tied = predict_osp(w, same, PredictConfig(n_samples=256, options={"dtype": "float64", "forward": "sample"}))
    again = predict_osp(w, same.replace(future_scales=same.velocity_scales),
                        PredictConfig(n_samples=256, options={"dtype": "float64", "forward": "sample"}))
    assert torch.equal(tied.samples, again.samples) and torch.equal(tied.weights, again.weights)


def test_vehicle_ahead_prior_gives_the_fits_closed_form_predictive():
    """A car crossing the pedestrian's path ahead (``vehicle_ahead`` True) with f_u = 1 (yielding keeps the whole
    velocity, so the vehicle moves nothing): the sampler's predictive is the closed-form mixture of
    ``inference.fit.scales.predictive`` under the ``ahead_scale_probs`` prior, and visibly not under ``scale_probs``."""
    from osp_pyro.geometry import vehicle_ahead
    g = torch.Generator().manual_seed(7)
    obs = torch.cumsum(torch.randn(30, 2, generator=g, dtype=F64) * 0.03 + torch.tensor([0.12, 0.0]), 0)
    params = OSPParams(u=(1.0,) * 7, sigma_v=0.03, sigma_x=0.03, velocity_scales=(1.0, 4.0),
                       future_scales=(0.3, 3.0), scale_probs=(0.9, 0.1), ahead_scale_probs=(0.2, 0.8))
    car = ((float(obs[-1, 0]) + 4.0, -20.0), (0.0, 5.0))                            # crossing 4 m ahead, +y
    w = make_scene(obs.tolist(), [car], n_pred=30)
    assert bool(vehicle_ahead(w.observed, w.vehicles, w.vehicle_mask, params)[0])
    steps = (10, 20, 30)
    got = sampler_moments(w, params, steps)
    assert_moments_match(got, closed_form_moments(params, obs, steps, params.ahead_scale_probs))
    other_var = closed_form_moments(params, obs, steps, params.scale_probs)[1]
    assert not torch.allclose(got[1], other_var, rtol=0.3)                           # the prior made the difference
