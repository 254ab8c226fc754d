"""Tests for inference.kalman: exactness against dense Gaussian conditioning, backward
sampling, sigma_v estimation, and batch-order independence."""

from __future__ import annotations

import math
from statistics import NormalDist

import pytest
import torch

from inference.kalman import (
    LinearGaussianModel,
    finite_difference_velocities,
    fit_sigma_v,
    kalman_filter,
    marginal_log_likelihood,
    position_velocity_model,
    rts_smoother,
    sample_posterior,
    velocity_model,
)

pytestmark = pytest.mark.usefixtures("one_thread")

f64 = torch.float64
DT = 0.1


# --------------------------------------------------------------------------------------
# Dense reference: build the joint Gaussian of all states and observations, condition.
# --------------------------------------------------------------------------------------


def _per_chain(x: torch.Tensor, B: int, tail: tuple[int, ...]) -> torch.Tensor:
    """Broadcast a model tensor to [B, 2, *tail]."""
    return torch.broadcast_to(x, (B, 2) + tail)


def dense_reference(model: LinearGaussianModel, obs: torch.Tensor, mask: torch.Tensor, y_first=None):
    """Exact log p(observed y), E[s | y], Cov[s | y] by brute-force linear algebra.

    ``y_first`` [B, 2] overrides the value the prior is anchored on (default: the first
    observed value in ``obs``).

    Writes s_t = F^(t-1) s_1 + sum_{k<=t} F^(t-k) w_k as one linear map G of
    z = (s_1, w_2, ..., w_T) ~ N(mu_z, blockdiag(P0, Q, ..., Q)), then conditions the
    joint Gaussian of (s, y_observed) on y_observed.  Independent of any recursion.
    """
    B, T, _ = obs.shape
    n = model.state_dim
    F, h = model.F, model.H[0]
    Q = _per_chain(model.Q, B, (n, n))
    P0 = _per_chain(model.prior_cov, B, (n, n))
    R = torch.broadcast_to(model.R, (B, T, 2))
    G = torch.zeros(T * n, T * n, dtype=f64)
    for t in range(T):
        for k in range(t + 1):
            G[t * n:(t + 1) * n, k * n:(k + 1) * n] = torch.linalg.matrix_power(F, t - k)

    log_lik = torch.zeros(B, dtype=f64)
    mean = torch.zeros(B, T, 2, n, dtype=f64)
    cov = torch.zeros(B, T, 2, n, n, dtype=f64)
    cross = torch.zeros(B, T - 1, 2, n, n, dtype=f64)
    for b in range(B):
        idx = torch.nonzero(mask[b]).flatten()
        for a in range(2):
            if y_first is not None:
                anchor = y_first[b, a]
            else:
                anchor = obs[b, idx[0], a] if len(idx) else torch.tensor(0.0, dtype=f64)
            mu_z = torch.zeros(T * n, dtype=f64)
            mu_z[:n] = model.prior_mean + model.prior_obs_gain * anchor
            cov_z = torch.block_diag(P0[b, a], *([Q[b, a]] * (T - 1)))
            mu_s, cov_s = G @ mu_z, G @ cov_z @ G.T
            if len(idx):
                Hobs = torch.zeros(len(idx), T * n, dtype=f64)
                for i, t in enumerate(idx):
                    Hobs[i, t * n:(t + 1) * n] = h
                y = obs[b, idx, a]
                mu_y = Hobs @ mu_s
                cov_y = Hobs @ cov_s @ Hobs.T + torch.diag(R[b, idx, a])
                cov_sy = cov_s @ Hobs.T
                r = y - mu_y
                log_lik[b] += -0.5 * (
                    len(idx) * math.log(2 * math.pi)
                    + torch.logdet(cov_y)
                    + r @ torch.linalg.solve(cov_y, r)
                )
                mu_s = mu_s + cov_sy @ torch.linalg.solve(cov_y, r)
                cov_s = cov_s - cov_sy @ torch.linalg.solve(cov_y, cov_sy.T)
            for t in range(T):
                sl = slice(t * n, (t + 1) * n)
                mean[b, t, a] = mu_s[sl]
                cov[b, t, a] = cov_s[sl, sl]
                if t + 1 < T:
                    cross[b, t, a] = cov_s[(t + 1) * n:(t + 2) * n, sl]
    return log_lik, mean, cov, cross


def small_batch(T: int = 6, seed: int = 0):
    """Six pedestrians that between them hit every masking case, NaN where masked."""
    g = torch.Generator().manual_seed(seed)
    B = 6
    obs = torch.randn(B, T, 2, generator=g, dtype=f64).cumsum(1) * 0.3 + 2.0
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1, 3:] = False  # shorter pedestrian: masked tail
    mask[2, [1, 3]] = False  # gaps (e.g. frames with a candidate vehicle)
    mask[3, :2] = False  # first frames masked: prior anchored on frame 2
    mask[4, :] = False
    mask[4, 4] = True  # a single observation
    mask[5, :] = False  # never observed
    obs = torch.where(mask[..., None], obs, float("nan"))
    return obs, mask


MODELS = {
    "pos_vel_shared": lambda B, T: position_velocity_model(0.2, 0.3, DT),
    # per-pedestrian, per-axis noise: the covariance recursion can no longer be shared
    "pos_vel_per_axis": lambda B, T: position_velocity_model(
        0.1 + 0.05 * torch.arange(2 * B, dtype=f64).reshape(B, 2),
        0.2 + 0.1 * torch.arange(B, dtype=f64)[:, None],
        DT,
    ),
    # a generic 3-state model (position, velocity, acceleration): the n > 2 code paths
    "generic_n3": lambda B, T: LinearGaussianModel(
        F=torch.tensor([[1.0, DT, 0.0], [0.0, 1.0, DT], [0.0, 0.0, 1.0]], dtype=f64),
        Q=torch.diag(torch.tensor([0.0, 0.01, 0.04], dtype=f64)),
        H=torch.tensor([[1.0, 0.0, 0.0]], dtype=f64),
        R=torch.tensor(0.05, dtype=f64),
        prior_mean=torch.zeros(3, dtype=f64),
        prior_cov=torch.diag(torch.tensor([4.0, 1.0, 0.25], dtype=f64)),
        prior_obs_gain=torch.tensor([1.0, 0.0, 0.0], dtype=f64),
    ),
    # anchored design with time-varying observation noise
    "velocity": lambda B, T: velocity_model(
        0.3 + 0.1 * torch.rand(B, T, 2, generator=torch.Generator().manual_seed(1), dtype=f64),
        0.4,
    ),
}


@pytest.mark.parametrize("name", MODELS)
def test_filter_and_smoother_match_dense_conditioning(name):
    obs, mask = small_batch()
    model = MODELS[name](*mask.shape)
    ref_ll, ref_mean, ref_cov, ref_cross = dense_reference(model, obs, mask)

    filt = kalman_filter(model, obs, mask)
    smooth = rts_smoother(model, obs, mask)
    assert filt.mean.shape == filt.pred_mean.shape == (6, 6, 2, model.state_dim)
    assert smooth.cross_cov.shape == (6, 5, 2, model.state_dim, model.state_dim)
    torch.testing.assert_close(filt.log_likelihood, ref_ll, atol=1e-9, rtol=0)
    torch.testing.assert_close(smooth.log_likelihood, ref_ll, atol=1e-9, rtol=0)
    torch.testing.assert_close(marginal_log_likelihood(model, obs, mask), ref_ll, atol=1e-9, rtol=0)
    torch.testing.assert_close(smooth.mean, ref_mean, atol=1e-9, rtol=0)
    torch.testing.assert_close(smooth.cov, ref_cov, atol=1e-9, rtol=0)
    torch.testing.assert_close(smooth.cross_cov, ref_cross, atol=1e-9, rtol=0)
    # The filter at the last frame conditions on everything, so it must equal the smoother.
    torch.testing.assert_close(filt.mean[:, -1], ref_mean[:, -1], atol=1e-9, rtol=0)
    # Never-observed pedestrian: no evidence at all.
    assert ref_ll[5] == 0 and filt.log_likelihood[5] == 0


def test_filter_marginals_match_dense_conditioning_on_the_past():
    """Filtered moments at t are the dense posterior given frames up to t only.

    The prior is anchored on the first observed position even when that frame comes
    later, so the reference gets the same anchor rather than re-deriving it from the
    truncated data."""
    obs, mask = small_batch()
    model = position_velocity_model(0.2, 0.3, DT)
    filt = kalman_filter(model, obs, mask)
    first = mask.to(torch.int8).argmax(1)
    y_first = torch.where(mask.any(1)[:, None], obs[torch.arange(len(obs)), first], 0.0)
    for t in range(obs.shape[1]):
        _, ref_mean, ref_cov, _ = dense_reference(model, obs[:, : t + 1], mask[:, : t + 1], y_first)
        torch.testing.assert_close(filt.mean[:, t], ref_mean[:, t], atol=1e-9, rtol=0)
        torch.testing.assert_close(filt.cov[:, t], ref_cov[:, t], atol=1e-9, rtol=0)
        # The one-step prediction is the same posterior with frame t hidden.
        hidden = mask[:, : t + 1].clone()
        hidden[:, t] = False
        _, pred_mean, pred_cov, _ = dense_reference(model, obs[:, : t + 1], hidden, y_first)
        torch.testing.assert_close(filt.pred_mean[:, t], pred_mean[:, t], atol=1e-9, rtol=0)
        torch.testing.assert_close(filt.pred_cov[:, t], pred_cov[:, t], atol=1e-9, rtol=0)


def test_first_frame_term_is_the_diffuse_prior_predictive():
    """With one observation the evidence is N(0; 0, (1 + 100) sigma_x^2) per axis."""
    sigma_x = 0.05
    obs = torch.tensor([[[3.0, -1.0]]], dtype=f64)
    ll = marginal_log_likelihood(position_velocity_model(sigma_x, 0.03), obs, torch.ones(1, 1, dtype=torch.bool))
    expected = 2 * -0.5 * math.log(2 * math.pi * 101 * sigma_x**2)
    assert abs(ll.item() - expected) < 1e-12


def test_velocity_model_on_finite_differences():
    positions = torch.tensor([[[0.0, 0.0], [0.1, 0.2], [0.3, 0.3], [0.4, 0.5]]], dtype=f64)
    mask = torch.tensor([[True, True, False, True]])
    y, y_mask = finite_difference_velocities(positions, mask, DT)
    assert y_mask.tolist() == [[True, False, False, False]]
    torch.testing.assert_close(y[0, 0], torch.tensor([1.0, 2.0], dtype=f64))
    model = velocity_model(0.5, 0.2)
    ref_ll, ref_mean, *_ = dense_reference(model, y, y_mask)
    smooth = rts_smoother(model, y, y_mask)
    torch.testing.assert_close(smooth.log_likelihood, ref_ll, atol=1e-12, rtol=0)
    torch.testing.assert_close(smooth.mean, ref_mean, atol=1e-12, rtol=0)


# --------------------------------------------------------------------------------------
# Backward sampling
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["pos_vel_shared", "pos_vel_per_axis", "generic_n3", "velocity"])
def test_backward_samples_match_smoother_moments(name):
    obs, mask = small_batch(T=5, seed=3)
    B, T = mask.shape
    model = MODELS[name](B, T)
    n = model.state_dim
    S = 20_000
    samples = sample_posterior(model, obs, mask, S, generator=torch.Generator().manual_seed(7))
    assert samples.shape == (S, B, T, 2, n)
    smooth = rts_smoother(model, obs, mask)

    mean, cov, cross = smooth.mean, smooth.cov, smooth.cross_cov
    var = torch.diagonal(cov, dim1=-2, dim2=-1)  # [B, T, 2, n]
    centred = samples - mean
    emp_mean = samples.mean(0)
    emp_cov = torch.einsum("sbtai,sbtaj->btaij", centred, centred) / S
    emp_cross = torch.einsum("sbtai,sbtaj->btaij", centred[:, :, 1:], centred[:, :, :-1]) / S

    # Standard errors for Gaussian samples: sd(mean_i) = sqrt(C_ii / S) and
    # sd(cov_ij) = sqrt((C_ii C_jj + C_ij^2) / S) (centred at the true mean).
    se_mean = (var / S).sqrt()
    se_cov = ((var[..., :, None] * var[..., None, :] + cov**2) / S).sqrt()
    var_next, var_prev = var[:, 1:], var[:, :-1]
    se_cross = ((var_next[..., :, None] * var_prev[..., None, :] + cross**2) / S).sqrt()

    # Bonferroni over every compared number: family-wise false-alarm rate 1e-3.
    n_tests = emp_mean.numel() + emp_cov.numel() + emp_cross.numel()
    z_crit = NormalDist().inv_cdf(1 - 1e-3 / (2 * n_tests))
    assert ((emp_mean - mean).abs() / se_mean).max() < z_crit
    assert ((emp_cov - cov).abs() / se_cov).max() < z_crit
    assert ((emp_cross - cross).abs() / se_cross).max() < z_crit

    if name.startswith("pos_vel"):
        # Samples are whole paths: position integrates velocity exactly in every sample
        # (up to rounding; positions are O(1) m).
        x, v = samples[..., 0], samples[..., 1]
        assert (x[:, :, 1:] - x[:, :, :-1] - DT * v[:, :, :-1]).abs().max() < 1e-11


def test_sampler_is_reproducible_with_a_generator():
    obs, mask = small_batch()
    model = position_velocity_model(0.2, 0.3)
    a = sample_posterior(model, obs, mask, 3, generator=torch.Generator().manual_seed(5))
    b = sample_posterior(model, obs, mask, 3, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and torch.isfinite(a).all()


# --------------------------------------------------------------------------------------
# sigma_v estimation
# --------------------------------------------------------------------------------------

TRUE_SIGMA_V, SIGMA_X = 0.03, 0.05


def simulate_walkers(B: int, T: int, sigma_v: float, sigma_x: float, seed: int):
    """Random-walk desired velocity, integrated position, noisy detections; lengths vary
    and 10% of frames are dropped."""
    g = torch.Generator().manual_seed(seed)
    v0 = 1.3 * torch.randn(B, 1, 2, generator=g, dtype=f64)
    w = sigma_v * torch.randn(B, T, 2, generator=g, dtype=f64)
    w[:, 0] = 0.0  # v_1 = v0, then v_t = v_{t-1} + w_t
    v = v0 + w.cumsum(1)
    x0 = 20 * torch.rand(B, 1, 2, generator=g, dtype=f64)
    x = x0 + DT * torch.cat([torch.zeros(B, 1, 2, dtype=f64), v[:, :-1].cumsum(1)], 1)
    obs = x + sigma_x * torch.randn(B, T, 2, generator=g, dtype=f64)
    lengths = torch.randint(T // 2, T + 1, (B,), generator=g)
    mask = (torch.arange(T)[None] < lengths[:, None]) & (torch.rand(B, T, generator=g) > 0.1)
    return torch.where(mask[..., None], obs, float("nan")), mask


@pytest.fixture(scope="module")
def walkers():
    return simulate_walkers(300, 80, TRUE_SIGMA_V, SIGMA_X, seed=11)


@pytest.fixture(scope="module")
def ml_fit(walkers):
    return fit_sigma_v(*walkers, sigma_x=SIGMA_X, method="ml", init=0.1)


def test_ml_recovers_sigma_v(walkers, ml_fit):
    assert ml_fit.converged
    assert ml_fit.n_iter < 100
    # Observed-information standard error; the estimate is within 4 of them.
    assert 0 < ml_fit.std_error < 0.2 * TRUE_SIGMA_V
    assert abs(ml_fit.sigma_v - TRUE_SIGMA_V) < 4 * ml_fit.std_error
    # It is a maximum: nudging sigma_v either way lowers the likelihood.
    obs, mask = walkers
    for factor in (0.99, 1.01):
        model = position_velocity_model(SIGMA_X, ml_fit.sigma_v * factor)
        assert marginal_log_likelihood(model, obs, mask).sum().item() < ml_fit.log_likelihood


@pytest.mark.parametrize("accelerate, max_iter", [(True, 200), (False, 20)])
def test_em_increases_the_likelihood_and_converges_to_the_ml_estimate(walkers, ml_fit, accelerate, max_iter):
    em = fit_sigma_v(*walkers, sigma_x=SIGMA_X, method="em", init=0.1, accelerate=accelerate, max_iter=max_iter)
    log_liks = [ll for _, ll in em.history]
    steps = torch.diff(torch.tensor(log_liks, dtype=f64))
    assert (steps >= -1e-10 * abs(log_liks[-1])).all(), "EM must never decrease the likelihood"
    if accelerate:
        assert em.converged and em.n_iter < max_iter
        assert abs(em.sigma_v - ml_fit.sigma_v) < 1e-3 * ml_fit.sigma_v
        assert abs(em.sigma_v - TRUE_SIGMA_V) < 4 * em.std_error
    else:
        # Textbook EM is far too slow to finish here (rate ~0.95), but every step moves
        # sigma_v monotonically from 0.1 towards the ML estimate without overshooting.
        sigmas = [sv for sv, _ in em.history]
        assert all(a > b > ml_fit.sigma_v for a, b in zip(sigmas, sigmas[1:]))
        assert not em.converged and em.n_iter == max_iter


def test_em_fixed_point_needs_the_posterior_covariance(walkers, ml_fit):
    """At the ML estimate the EM update stays put, while the update from squared
    differences of the smoothed path alone (the original authors' alternation) shrinks
    sigma_v -- which is why their estimate kept decreasing."""
    obs, mask = walkers
    smooth = rts_smoother(position_velocity_model(SIGMA_X, ml_fit.sigma_v), obs, mask)
    v_mean, v_var = smooth.mean[..., 1], smooth.cov[..., 1, 1]
    v_cross = smooth.cross_cov[..., 1, 1]
    last = torch.where(mask, torch.arange(mask.shape[1]), -1).amax(1)
    counted = (torch.arange(1, mask.shape[1])[None] <= last[:, None])[..., None]  # [B, T-1, 1]
    dm2 = (v_mean[:, 1:] - v_mean[:, :-1]) ** 2
    full = dm2 + v_var[:, 1:] + v_var[:, :-1] - 2 * v_cross
    n_terms = 2 * counted.sum()
    em_update = ((full * counted).sum() / n_terms).sqrt().item()
    plug_in_update = ((dm2 * counted).sum() / n_terms).sqrt().item()
    assert abs(em_update / ml_fit.sigma_v - 1) < 1e-3
    assert plug_in_update < 0.5 * ml_fit.sigma_v


# --------------------------------------------------------------------------------------
# Batch independence
# --------------------------------------------------------------------------------------


def test_results_do_not_depend_on_batch_order():
    obs, mask = simulate_walkers(50, 40, TRUE_SIGMA_V, SIGMA_X, seed=5)
    model = position_velocity_model(SIGMA_X, TRUE_SIGMA_V)
    perm = torch.randperm(50, generator=torch.Generator().manual_seed(0))
    base = rts_smoother(model, obs, mask)
    permuted = rts_smoother(model, obs[perm], mask[perm])
    torch.testing.assert_close(permuted.log_likelihood, base.log_likelihood[perm], atol=1e-10, rtol=0)
    torch.testing.assert_close(permuted.mean, base.mean[perm], atol=1e-10, rtol=0)
    torch.testing.assert_close(permuted.cov, base.cov[perm], atol=1e-12, rtol=0)
    # ... and one pedestrian alone gives the same answer as inside the batch.
    alone = rts_smoother(model, obs[7:8], mask[7:8])
    torch.testing.assert_close(alone.log_likelihood, base.log_likelihood[7:8], atol=1e-10, rtol=0)
    torch.testing.assert_close(alone.mean, base.mean[7:8], atol=1e-10, rtol=0)
