"""Damped free steps (``OSPParams.free_rho`` < 1): the Pyro model's free-step law, the scale fit's closed form and its
recovery of rho, the place level's likelihood, and the sampler's predictive spread, each against an exact answer;
rho = 1 is the random walk exactly."""
import math

import pyro
import pytest
import torch
from pyro import poutine

import inference
from inference.fit.place import PlaceData, base_population
from inference.fit.scales import HORIZON_STEPS, fit_scales, predictive, window_data
from inference.kalman.classes import class_covariance
from inference.sampling.proposal import damped_sums, noise_bank
from inference.types import PredictConfig
from osp_pyro import dut_10hz_path, get_params, load
from osp_pyro.data import make_windows
from osp_pyro.model import free_step_covariance, free_step_variance, osp_model, velocity_data
from osp_pyro.params import OSPParams
from osp_pyro.place import class_logits
from tests.test_places import sim_params, simulated_windows
from tests.test_places_transient import place_args

pytestmark = pytest.mark.usefixtures("one_thread")

D = torch.float64


def test_the_damped_deviation_covariance_is_its_recursion_and_the_walk_at_rho_1():
    """Cov(w_j, w_k) of w_0 = 0, w_j = rho w_{j-1} + eps_j from the recursion's weights; rho = 1: min(j, k), and the
    horizons' variance the walk's dt^2 (h - 1) h (2h - 1) / 6."""
    n, rho = 7, 0.8
    W = torch.zeros(n, n - 1, dtype=D)                      # w_j = sum_i W[j, i] eps_{i+1}
    for j in range(1, n):
        W[j] = rho * W[j - 1]
        W[j, j - 1] = 1.0
    assert torch.allclose(free_step_covariance(n, rho), W @ W.T, rtol=1e-13, atol=1e-13)
    i = torch.arange(n, dtype=D)
    assert torch.equal(free_step_covariance(n, 1.0), torch.minimum(i[:, None], i[None, :]))
    h = torch.tensor(HORIZON_STEPS, dtype=D)
    assert torch.allclose(free_step_variance(HORIZON_STEPS, 1.0, 0.1), 0.01 * (h - 1) * h * (2 * h - 1) / 6,
                          rtol=1e-13)
    assert bool((free_step_variance(HORIZON_STEPS, 0.95, 0.1) < free_step_variance(HORIZON_STEPS, 1.0, 0.1)).all())


@pytest.mark.parametrize("rho", [0.9, 1.0])
def test_the_pyro_models_free_steps_have_the_damped_covariance(rho):
    """The log density of the model's free-step sites v_{T_obs}.. (conditioned on a velocity path) is the
    MultivariateNormal of their deviation from v_{T_obs-1} with covariance (f sigma_v)^2 free_step_covariance."""
    n_obs, n_free, B = 4, 7, 3
    p = OSPParams(sigma_v=0.05, sigma_x=0.03, free_rho=rho)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(B, n_obs, 2, generator=g, dtype=D).cumsum(1)
    veh, vmask = torch.zeros(B, 0, n_obs + n_free, 2, dtype=D), torch.zeros(B, 0, dtype=torch.bool)
    v = 0.3 * torch.randn(B, n_obs + n_free - 1, 2, generator=g, dtype=D)
    tr = poutine.trace(poutine.condition(osp_model, data=velocity_data(v))).get_trace(
        x0, veh, vmask, p, n_free=n_free)
    tr.compute_log_prob()
    got = sum(tr.nodes[f"v_{t}"]["log_prob"] for t in range(n_obs, n_obs + n_free - 1))        # [B]
    dev = v[:, n_obs - 1:] - v[:, n_obs - 1:n_obs]                                                # [B, n, 2] w_0 = 0..
    C = p.sigma_v ** 2 * free_step_covariance(n_free, rho)[1:, 1:]
    mvn = torch.distributions.MultivariateNormal(torch.zeros(n_free - 1, dtype=D), C)
    want = mvn.log_prob(dev[:, 1:, 0]) + mvn.log_prob(dev[:, 1:, 1])
    assert torch.allclose(got, want, rtol=1e-10, atol=1e-10)


def test_the_scale_fits_predictive_at_rho_1_is_the_walks():
    """The damped branch of the closed form (the free steps' variance added) at rho = 1 equals the walk's (the free
    steps inside the dense covariance)."""
    y, _ = window_data(simulated_windows([0.0, 0.3], n=10))
    s, f = torch.tensor([0.01, 0.03], dtype=D), torch.tensor([0.02, 0.05], dtype=D)
    pi = torch.log(torch.tensor([0.4, 0.6], dtype=D))
    walk = predictive(y, s, pi, 0.3, 0.1, free_sigmas=f)
    damped = predictive(y, s, pi, 0.3, 0.1, free_sigmas=f, free_rho=torch.tensor(1.0, dtype=D))
    for a, b in zip(walk, damped, strict=True):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-14)
    lower = predictive(y, s, pi, 0.3, 0.1, free_sigmas=f, free_rho=0.95)[2]
    assert bool((lower < walk[2]).all())


def simulate_damped(n: int, rho: float, sigma: float, obs_sd: float, dt: float = 0.1, m: int = 29, seed: int = 0):
    """(y [n, m, 2], z [n, H, 2]) of the q = 1 model with one class and damped free steps, from its covariance."""
    n_v = m + max(HORIZON_STEPS)
    C = class_covariance(n_v, torch.tensor(sigma, dtype=D), torch.zeros((), dtype=D), switch=m)
    C[m:, m:] += sigma ** 2 * free_step_covariance(n_v - m, rho)
    g = torch.Generator().manual_seed(seed)
    L = torch.linalg.cholesky(C + 1e-12 * torch.eye(n_v, dtype=D))
    v = torch.einsum("ij,njc->nic", L, torch.randn(n, n_v, 2, generator=g, dtype=D))             # [n, n_v, 2]
    y = v[:, :m] + obs_sd * torch.randn(n, m, 2, generator=g, dtype=D)
    cs = torch.cumsum(v[:, m:], 1) * dt
    return y, cs[:, torch.tensor(HORIZON_STEPS) - 1]


def test_the_scale_fit_recovers_rho_from_damped_data():
    """Parameter recovery: windows simulated with rho = 0.95, sigma_v = 0.03 m/s per step; the damped fit finds rho
    and sigma_v, and its likelihood beats the walk's."""
    y, z = simulate_damped(1500, 0.95, 0.03, 0.3)
    start = OSPParams(sigma_v=0.02, sigma_x=0.03)
    damped, rec = fit_scales(y, z, start, n_classes=1, past_classes=None, iters=200, damped=True)
    walk, rec_walk = fit_scales(y, z, start, n_classes=1, past_classes=None, iters=200)
    assert damped.free_rho == pytest.approx(0.95, abs=0.01)
    assert damped.sigma_v == pytest.approx(0.03, rel=0.05)
    assert walk.free_rho == 1.0 and "free_steps" not in rec_walk and rec["free_steps"] == "damped"
    assert rec["loss"] < rec_walk["loss"] - 0.05


def test_the_place_likelihood_with_damping_is_gaussian_conditioning_on_the_models_covariance():
    """Each window's -sum_h log sum_c p(c | y) N(z_h; E[z_h | y, c], Var[z_h | y, c] I), written out from the
    velocities' prior covariance with the damped free steps (the class's s, f at its place)."""
    w = simulated_windows([0.0, 0.3], n=4)
    place = torch.tensor([0] * 4 + [1] * 4)
    rho = 0.93
    p = sim_params().replace(velocity_scales=(1.0, 2.5), free_rho=rho)
    pop = base_population(p)
    logits, _, delta, eta, zeta, xi = args = place_args(pop, seed=2)
    got = PlaceData(w, p, pop, place).nll(*args)
    y, z = window_data(w)
    m = y.shape[1]
    n_v = m + max(HORIZON_STEPS)
    A = torch.zeros(len(HORIZON_STEPS), n_v, dtype=D)
    for i, h in enumerate(HORIZON_STEPS):
        A[i, m:m + h] = p.dt
    log_pi = torch.log_softmax(class_logits(pop, delta[place], logits=logits), -1)
    for b in range(len(place)):
        k = int(place[b])
        terms = []
        for c in range(2):
            s = torch.tensor(p.velocity_scales[c] * p.sigma_v * math.exp(float(zeta[k])), dtype=D)
            f = p.free_scales[c] * p.sigma_v * math.exp(float(eta[k]))
            C = class_covariance(n_v, s, torch.zeros((), dtype=D), switch=m)
            C[m:, m:] += f ** 2 * free_step_covariance(n_v - m, rho)
            Syy = C[:m, :m] + (p.sigma_x / p.dt) ** 2 * math.exp(2 * float(xi[k])) * torch.eye(m, dtype=D)
            Szy = A @ C[:, :m]
            gain = torch.linalg.solve(Syy, Szy.T).T
            var = torch.diagonal(A @ C @ A.T) - (gain * Szy).sum(-1)
            ev = sum(torch.distributions.MultivariateNormal(torch.zeros(m, dtype=D), Syy).log_prob(y[b, :, a])
                     for a in range(2))
            lg = -0.5 * (z[b] - gain @ y[b]).square().sum(-1) / var - torch.log(2 * math.pi * var)
            terms.append((ev + log_pi[b, c], lg))
        post = torch.log_softmax(torch.stack([t[0] for t in terms]), 0)
        want = -torch.logsumexp(post[:, None] + torch.stack([t[1] for t in terms]), 0).sum()
        assert float(got[b]) == pytest.approx(float(want), rel=1e-8, abs=1e-8)


def test_the_banks_damped_sums_are_the_walks_at_rho_1_and_the_recursion_below():
    zf = torch.randn(5, 9, 2, generator=torch.Generator().manual_seed(3), dtype=D)
    walk = torch.cat([torch.zeros_like(zf[:, :1]), zf[:, :-1].cumsum(1)], 1)
    assert torch.allclose(damped_sums(zf, 1.0), walk, rtol=1e-13, atol=1e-13)
    c = damped_sums(zf, 0.7)
    assert torch.allclose(c[:, 3], 0.49 * zf[:, 0] + 0.7 * zf[:, 1] + zf[:, 2], rtol=1e-13)
    walk_bank = noise_bank(0, 30, 50, 0.01, 0.5, 0.1, torch.float64)
    assert noise_bank(0, 30, 50, 0.01, 0.5, 0.1, torch.float64, 0, False, 1.0).cz_x.equal(walk_bank.cz_x)


def test_the_samplers_predictive_variance_is_the_closed_forms_with_damping():
    """osp-no-vehicles on real DUT windows (the preset with rho = 0.95): the per-horizon predictive variance of the
    weighted samples (mixture over classes included) against the scale fit's closed form at the same rho; the walk's
    closed form is far off at 5 s (the test tells the two apart). Per-window averages over 100 windows."""
    p = get_params("osp-pyro-dut").replace(free_rho=0.95)
    w = make_windows(load(dut_10hz_path(), "tt"), min_vehicle_speed=p.min_vehicle_speed)
    w = w.select(torch.arange(0, len(w), len(w) // 100))
    pyro.set_rng_seed(0)
    pred = inference.predict("osp-no-vehicles", w, p, PredictConfig())
    disp = pred.samples.double() - w.observed.double()[:, None, -1:, :]
    W = pred.weights.double()
    y, _ = window_data(w)
    sig = torch.tensor(p.velocity_scales, dtype=D) * p.sigma_v
    free = torch.tensor(p.future_scales, dtype=D) * p.sigma_v
    log_pi = torch.log(torch.tensor(p.scale_probs, dtype=D))
    ratios = {}
    for rho in (0.95, None):
        lpc, means, var = predictive(y, sig, log_pi, p.sigma_x / p.dt, p.dt, free_sigmas=free, free_rho=rho)
        pc = lpc.exp()
        for i, h in enumerate(HORIZON_STEPS):
            d = disp[:, :, h - 1]
            mu_s = (W[..., None] * d).sum(1)
            s_var = (W * (d - mu_s[:, None]).square().sum(-1)).sum(1) / 2
            mu = (pc[..., None] * means[:, :, i]).sum(1)
            c_var = (pc * (var[:, i] + (means[:, :, i] - mu[:, None]).square().sum(-1) / 2)).sum(1)
            ratios[rho, h] = float(s_var.mean() / c_var.mean())
    for h in HORIZON_STEPS:
        assert ratios[0.95, h] == pytest.approx(1.0, abs=0.04), (h, ratios)
    assert ratios[None, 50] < 0.8, ratios


DAMPED = OSPParams(sigma_v=0.01, sigma_x=0.02, velocity_scales=(1.0, 3.0), scale_probs=(0.4, 0.6), free_rho=0.97)


def test_methods_whose_free_steps_are_the_walk_refuse_damped_parameters():
    """osp-guide (its futures are the walk's), the original code's sampler and the lab refuse a damped file before any
    work; the sampler's routes (osp*, osp-smc, osp-nuts, osp-csis: one forward pass) take it."""
    from inference.evaluation.methods import METHODS, check_model_parts
    from inference.lab.table import inference_table
    from osp_pyro.simulate import simulate_scene
    able = {m for m, d in METHODS.items() if d.damped}
    assert able == {"osp", "osp-av", "osp-no-vehicles", "osp-smc", "osp-csis", "osp-nuts"}
    check_model_parts(sorted(able) + ["cv-gauss"], DAMPED.parts)
    for m in sorted(m for m, d in METHODS.items() if d.needs_params and not d.damped):
        with pytest.raises(ValueError, match=f"method\\(s\\) {m}: the model has no damped free steps"):
            check_model_parts(m, DAMPED.parts)
    with pytest.raises(ValueError, match=r"osp \(--paper-compat\): the model has no damped free steps"):
        check_model_parts("osp", DAMPED.parts, paper_compat=True)
    scene = simulate_scene(n_clips=1, pedestrians_per_clip=2, clip_seconds=12.0, track_seconds=(8.5, 10.0), seed=1)
    w = make_windows(scene.table)
    for m in ("osp-guide", "osp-compat"):
        with pytest.raises(ValueError, match=f"{m}: the model has no damped free steps"):
            inference.predict(m, w, DAMPED.replace(dt=w.dt))
    with pytest.raises(ValueError, match="inference table: .* the parameters have damped free steps"):
        inference_table({"w": w}, DAMPED.replace(dt=w.dt))
    # the compat sampler's own context, called directly past the registry, refuses every optional part too
    from inference.sampling.context import make_context
    from inference.types import PredictConfig
    for p in (DAMPED, DAMPED.replace(free_rho=1.0, transient_scale=0.05, transient_rho=0.9)):
        with pytest.raises(ValueError, match="original code's sampler .* but the parameters have (damped|transients)"):
            make_context(p.replace(dt=w.dt), PredictConfig(), 30, 50, compat=True)


def test_a_damped_file_round_trips_and_a_walk_file_is_written_as_before():
    assert "free_rho" not in OSPParams().to_json() and OSPParams.from_dict(
        __import__("json").loads(DAMPED.to_json())) == DAMPED
    with pytest.raises(ValueError, match="free_rho = 1.5 is out of range"):
        OSPParams(free_rho=1.5)


def test_osp_smc_takes_the_damped_free_steps_from_the_samplers_forward_pass():
    """osp-smc's futures come from the sampler's forward pass (the bank's damped sums): its spread at 5 s follows rho
    as osp's does."""
    from osp_pyro.simulate import simulate_scene
    scene = simulate_scene(n_clips=1, pedestrians_per_clip=3, clip_seconds=12.0, track_seconds=(8.5, 10.0), seed=1)
    w = make_windows(scene.table)
    p = OSPParams(sigma_v=0.05, sigma_x=0.02, velocity_scales=(1.0, 3.0), scale_probs=(0.4, 0.6), dt=w.dt)
    spread = {}
    for m in ("osp", "osp-smc"):
        for rho in (1.0, 0.9):
            pred = inference.predict(m, w, p.replace(free_rho=rho), PredictConfig())
            d, W = pred.samples[:, :, -1].double(), pred.weights.double()
            mu = (W[..., None] * d).sum(1)
            spread[m, rho] = float((W * (d - mu[:, None]).square().sum(-1)).sum(1).mean())
    for rho in (1.0, 0.9):
        assert spread["osp-smc", rho] == pytest.approx(spread["osp", rho], rel=0.05), spread
    assert spread["osp", 0.9] < 0.5 * spread["osp", 1.0], spread
