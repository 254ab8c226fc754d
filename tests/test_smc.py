"""osp-smc (``inference.smc``): the particle filter against exact answers.

1. Without vehicles the model is linear-Gaussian: the filter's log-evidence is the Kalman closed form (to rounding,
   every class; the filter is then each class's Kalman filter) and its weighted draws of v_29 have the Kalman
   posterior's mean and sd within Monte Carlo error.
2. On tiny scenes (3 observed steps, 2-3 vehicles near the pedestrians) its decision marginals, its posterior mean
   of v and its evidence agree with a 40,000-draw importance-sampling reference whose weights are the model's
   exact step likelihoods (``interaction.step_log_likelihood``), within Monte Carlo error; and its decisions are
   sum_k w_k P(. | v^k) by brute-force enumeration of every decision path (``test_decisions.brute_force``).
3. Keyed noise: a window's draws do not depend on the batch it is in or its place in it.
"""
from __future__ import annotations

import math

import pytest
import torch
from test_decisions import CLASSES, PARAMS, brute_force, crossing_tracks

from inference.kalman import class_log_evidence, velocity_posterior
from inference.lab.prior import prior_windows
from inference.posterior.discrete import decisions_given_draws
from inference.smc.filter import Particles, allocate, class_systematic, step_inputs
from inference.smc.route import filter_windows
from inference.types import PredictConfig
from osp_pyro.geometry import vehicle_ahead, vehicle_velocities
from osp_pyro.interaction import step_log_likelihood
from osp_pyro.model import V0_SCALE
from osp_pyro.params import get_params

F64 = torch.float64
pytestmark = pytest.mark.usefixtures("one_thread")


def kalman_log_evidence(obs: torch.Tensor, params) -> torch.Tensor:
    """[B] log p(xhat_1.. | xhat_0) of the q = 1 model, summed over the classes: the velocity model's closed form
    on y = dxhat / dt, less the Jacobian 2 n log dt of dxhat -> y."""
    y = (obs[:, 1:] - obs[:, :-1]) / params.dt
    sds = torch.tensor(params.velocity_scales, dtype=F64) * params.sigma_v
    per_class = class_log_evidence(y, sds, params.sigma_x / params.dt) + torch.tensor(params.scale_probs, dtype=F64).log()
    return per_class.logsumexp(-1) - 2 * y.shape[1] * math.log(params.dt)


@pytest.mark.parametrize("preset", ["anderson2020-ind", "osp-pyro-dut"])
def test_without_vehicles_the_filter_is_the_kalman_filter(preset):
    params = get_params(preset).replace(ahead_scale_probs=())
    windows, _ = prior_windows(params, 12, seed=4, with_vehicles=False)
    d = filter_windows(windows, params, PredictConfig(n_samples=100, vehicles="none")).draws
    obs = windows.observed.to(F64)
    torch.testing.assert_close(d.log_evidence, kalman_log_evidence(obs, params), atol=1e-6, rtol=0)
    if params.n_scales == 1:
        assert torch.allclose(d.ess, torch.full_like(d.ess, 100.0))           # one Kalman filter: equal weights
        post = velocity_posterior(obs.shape[1], params.sigma_v, params.sigma_x / params.dt)
        mean, sd = post.mean((obs[:, 1:] - obs[:, :-1]) / params.dt)[:, -1], post.covariance[-1, -1].sqrt()
        w = d.weights[..., None]
        est = (w * d.v[:, :, -1]).sum(1)
        assert ((est - mean).abs() / (sd / math.sqrt(100))).max() < 4.5      # 24 means: 4.5 MC standard errors
        pooled = ((d.v[:, :, -1] - mean[:, None]) / sd).square().mean()         # 2400 draws: 1 +- 0.03
        assert abs(float(pooled) - 1) < 0.12


def log_prior(xhat, veh, vmask, params):
    """[B, J] log p(c | vehicle ahead), the model's class prior of each track."""
    return params.scale_prior(vehicle_ahead(xhat, veh, vmask, params)).log().expand(len(xhat), params.n_scales)


def tiny_filter(xhat, veh, vmask, params, K: int, seed: int):
    """The filter over the observed steps of tracks ``xhat`` [B, T, 2] (vehicles [B, V, >= T, 2]), origin-free."""
    B, T = xhat.shape[:2]
    state = Particles.new(params, seed, torch.arange(B), torch.arange(B) * 7919, K, log_prior(xhat, veh, vmask, params))
    for t in range(1, T):
        state.step(step_inputs(xhat[:, t - 1], xhat[:, t], veh[:, :, t - 1], veh[:, :, t], vmask, params))
    return state.finish()


def reference(xhat, veh, vmask, params, n: int = 40_000, seed: int = 0):
    """(v draws [B, n, T-1, 2], log weights [B, n], log evidence [B]): importance sampling of p(v | data) with
    v_0 ~ N(first observed velocity, 1) and the prior's random walk after it, weighted by the exact model."""
    g = torch.Generator().manual_seed(seed)
    B, T = xhat.shape[:2]
    n_v = T - 1
    v0_mean = (xhat[:, 1] - xhat[:, 0]) / params.dt
    v0 = v0_mean[:, None] + torch.randn(B, n, 2, generator=g, dtype=F64)
    sd = params.sigma_v * params.velocity_scales[0]
    v = torch.cat([v0[:, :, None], v0[:, :, None] + sd * torch.randn(B, n, n_v - 1, 2, generator=g, dtype=F64)
                   .cumsum(2)], 2)
    log_w = (-0.5 * (v0 / V0_SCALE).square().sum(-1) - 2 * math.log(V0_SCALE)) - \
        (-0.5 * (v0 - v0_mean[:, None]).square().sum(-1))                          # N(0, V0^2) / N(mean, 1)
    vel = vehicle_velocities(veh, params.dt)
    for t in range(1, T):
        log_w = log_w + step_log_likelihood(xhat[:, None, t - 1], xhat[:, None, t], v[:, :, t - 1],
                                            veh[:, None, :, t - 1], vel[:, None, :, t - 1], vmask[:, None], params)
    return v, log_w, log_w.logsumexp(-1) - math.log(n)


@pytest.mark.parametrize("n_vehicles", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_tiny_scene_agrees_with_exact_importance_reference(n_vehicles):
    xhat, veh, vmask = crossing_tracks(n_vehicles)
    T = xhat.shape[1]
    vel = vehicle_velocities(veh, PARAMS.dt)
    present = vmask[..., None].expand(-1, -1, veh.shape[2])
    v_ref, lw_ref, lz_ref = reference(xhat, veh, vmask, PARAMS)
    ref = decisions_given_draws(xhat, veh, vel, present, PARAMS, v_ref, lw_ref)
    runs = [tiny_filter(xhat, veh, vmask, PARAMS, 300, seed) for seed in range(4)]
    dec = [decisions_given_draws(xhat, veh, vel, present, PARAMS, d.v[:, :, :T], d.log_weights) for d in runs]
    ess = sum(float(d.ess.min()) for d in runs)
    tol = 4 * 0.5 / math.sqrt(ess)                                                 # 4 sd of a proportion at p = 1/2
    for name in ("p_attention", "p_none", "p_yield"):
        est = torch.stack([getattr(x, name) for x in dec]).mean(0)
        assert (est - getattr(ref, name)).abs().max() < tol, name
    assert ((ref.p_yield > 0.05) & (ref.p_yield < 0.95)).any()                    # the test bites: uncertain yields
    # the evidence: unbiased in p, so the log of the runs' mean p
    lz = torch.stack([d.log_evidence for d in runs]).logsumexp(0) - math.log(len(runs))
    assert (lz - lz_ref).abs().max() < 0.05
    # the posterior mean of v_{T-2} (the last v the data see)
    w_ref = torch.softmax(lw_ref, -1)[..., None]
    m_ref = (w_ref * v_ref[:, :, -1]).sum(1)
    sd_ref = ((w_ref * (v_ref[:, :, -1] - m_ref[:, None]) ** 2).sum(1)).sqrt()
    m = torch.stack([(d.weights[..., None] * d.v[:, :, T - 2]).sum(1) for d in runs]).mean(0)
    assert ((m - m_ref).abs() / sd_ref).max() < 4 / math.sqrt(ess)


@pytest.mark.parametrize("params", [PARAMS, CLASSES], ids=["J=1", "J=3"])
def test_decisions_are_brute_force_given_the_draws(params):
    xhat, veh, vmask = crossing_tracks(2)
    T = xhat.shape[1]
    vel = vehicle_velocities(veh, params.dt)
    present = vmask[..., None].expand(-1, -1, veh.shape[2])
    d = tiny_filter(xhat, veh, vmask, params, 8, 0)
    got = decisions_given_draws(xhat, veh, vel, present, params, d.v[:, :, :T], d.log_weights,
                                log_prior(xhat, veh, vmask, params))
    att, none, q0, pc = brute_force(xhat, veh, vmask, d.v[:, :, :T], params)
    mean = lambda a: torch.einsum("bk,bk...->b...", d.weights, a)                 # noqa: E731
    torch.testing.assert_close(got.p_attention, mean(att), atol=1e-9, rtol=0)
    torch.testing.assert_close(got.p_yield, mean(q0), atol=1e-9, rtol=0)
    torch.testing.assert_close(got.p_none, mean(none), atol=1e-9, rtol=0)
    torch.testing.assert_close(got.p_scale, mean(pc), atol=1e-9, rtol=0)


def test_draws_do_not_depend_on_the_batch():
    params = get_params("anderson2020-ind")
    windows, _ = prior_windows(params, 10, seed=2)
    cfg = PredictConfig(n_samples=50)
    whole = filter_windows(windows, params, cfg).draws
    order = torch.tensor([7, 3, 9, 0])
    part = filter_windows(windows.select(order), params, cfg).draws
    torch.testing.assert_close(part.v, whole.v[order], atol=1e-12, rtol=0)
    torch.testing.assert_close(part.log_weights, whole.log_weights[order], atol=1e-12, rtol=0)


def test_classes_keep_their_blocks():
    log_prior = torch.tensor([[0.9, 0.05, 0.05], [0.2, 0.3, 0.5]], dtype=F64).log()
    cls, counts = allocate(log_prior, 20)
    assert (counts >= 1).all() and (counts.sum(1) == 20).all()
    assert (cls.diff(dim=1) >= 0).all()
    log_w = torch.randn(2, 20, dtype=F64)
    anc = class_systematic(log_w, cls, counts, torch.tensor([0.3, 0.7], dtype=F64))
    assert (cls.gather(1, anc) == cls).all()                                         # within the class
    # systematic: each particle kept floor or ceil of n_c times its within-class weight
    w = log_w.exp()
    for b in range(2):
        for c in range(3):
            idx = (cls[b] == c).nonzero().squeeze(-1)
            expect = counts[b, c] * w[b, idx] / w[b, idx].sum()
            kept = torch.bincount(anc[b], minlength=20)[idx].to(F64)
            assert ((kept - expect).abs() < 1 + 1e-9).all()


def test_the_route_is_registered_and_calibrated_on_a_small_budget():
    from inference import predict
    from inference.lab.sbc import run_sbc
    params = get_params("anderson2020-ind")
    windows, _ = prior_windows(params, 6, seed=8)
    pred = predict("osp-smc", windows, params, PredictConfig(n_samples=40))
    assert pred.samples.shape == (6, 40, 50, 2) and torch.isfinite(pred.samples).all()
    torch.testing.assert_close(pred.weights.sum(-1), torch.ones(6, dtype=pred.weights.dtype))
    assert pred.p_yield.shape == (6, 29) and pred.p_scale.shape == (6, 1) and pred.log_weights is not None
    # SBC through the lab (inference.lab.sbc routes osp-smc): 50 windows, every p-value >= 0.001 (a smoke test)
    result = run_sbc(params, 50, seed=3, method="osp-smc", config=PredictConfig(n_samples=40, seed=3))
    assert len(result.p_values) >= 5 and min(result.p_values.values()) >= 1e-3, result.p_values


def test_any_seed_and_one_sample():
    from inference.smc.keyed import uniforms
    keys = torch.arange(4)
    for seed in (0, 2 ** 63 - 1):
        u = uniforms(seed, keys, 5, "anchor_b", 3)
        assert ((u > 0) & (u < 1)).all()
    params = get_params("anderson2020-ind")
    windows, _ = prior_windows(params, 2, seed=1)
    d = filter_windows(windows, params, PredictConfig(n_samples=1, seed=2 ** 63 - 1)).draws
    assert torch.isfinite(d.v).all() and torch.allclose(d.ess, torch.ones(2, dtype=F64))
