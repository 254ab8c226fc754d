"""The OSP samplers (``inference.sampling``: the importance sampler and the original code's, ``compat``).

(a) against exact answers: tiny scenes (T_obs = 4, 1-2 vehicles, sigma_v ~ 0 so v is constant) where
    the posterior over the 2-D v is computed on a dense grid with every (r, q) path enumerated through
    ``interaction()`` / ``mixture()``; the sampler's weighted predictive means and P(yield) must agree
    within a Monte Carlo tolerance derived from its own weights (delta-method SNIS variance);
(b) weights finite, summing to 1, ESS in [1, K]; (c) determinism, batch-size and order independence;
(d) ``osp-no-vehicles`` == the sampler on the same windows with no vehicle; (e) the compat sampler's
    CV fallback and ``single_sample`` flags; (f) paper-compat OSP on DUT near the reference (loose here;
    the full-data figure is a ``slow`` test); (g) the same numbers 1e9 m from the origin, and an error
    naming the windows instead of non-finite output; plus both kernels against ``interaction()`` and the
    shared-covariance FFBS against dense Gaussian conditioning.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from inference.evaluation.metrics import summarize, window_metrics
from inference.kalman import backward_deviations, backward_gains, rts_smoother, velocity_model
from inference.sampling import GAINS, INTERACTIONS, make_context, predict_osp, predict_osp_compat
from inference.sampling.kernel import Kernel
from inference.sampling.sampler import relative_observations
from inference.sampling.vehicles import Vehicles
from inference.sampling.weights import BankDraws, gain_log_ratio, observed_log_ratio
from inference.types import PredictConfig
from inference.util.noise import window_keys
from osp_pyro.data import Windows
from osp_pyro.geometry import candidates, constant_velocity, vehicle_frame, vehicle_velocities
from osp_pyro.interaction import interaction, mixture
from osp_pyro.params import OSPParams, get_params

DT = 0.1


# --------------------------------------------------------------------------- small synthetic scenes

def _beta(bias: float) -> tuple[float, ...]:
    nodes = np.linspace(0.0, 1.6, 5)
    grid = 5.0 * nodes[:, None] + 4.0 * nodes[None, :]          # rows log10 d, columns log10 tau
    return tuple([bias] + [float(g) for g in grid.ravel()])


def make_scene(observed, vehicles, n_pred=3, copies=1, vehicle_mask=None):
    """Windows of one pedestrian track ``observed`` [T, 2] and constant-velocity vehicles [(pos0, vel)]."""
    observed = torch.as_tensor(observed, dtype=torch.float64)
    T = observed.shape[0]
    L = T + n_pred
    steps = torch.arange(L, dtype=torch.float64)[:, None]
    if vehicles:
        veh = torch.stack([torch.tensor(p0, dtype=torch.float64) + steps * DT * torch.tensor(v, dtype=torch.float64)
                           for p0, v in vehicles])[None]                       # [1, V, L, 2]
        mask = torch.ones(1, len(vehicles), dtype=torch.bool) if vehicle_mask is None else vehicle_mask
    else:
        veh = torch.zeros(1, 0, L, 2, dtype=torch.float64)
        mask = torch.zeros(1, 0, dtype=torch.bool)
    last = observed[-1]
    future = last + DT * torch.arange(1, n_pred + 1, dtype=torch.float64)[:, None] * (observed[-1] - observed[-2]) / DT
    index = pd.DataFrame({"clip": "synthetic", "start_frame": 0, "agent_id": np.arange(copies), "scene": 0})
    scenes = pd.DataFrame({"clip": ["synthetic"], "start_frame": [0], "n_pedestrians": [copies],
                           "n_vehicles": [int(mask.sum())], "n_vehicles_stationary": [0]})
    return Windows(observed=observed[None].expand(copies, -1, -1).clone(), future=future[None].expand(copies, -1, -1).clone(),
                   scene=torch.zeros(copies, dtype=torch.long), vehicles=veh, vehicle_mask=mask, index=index,
                   scenes=scenes)


def velocity_posterior(w: Windows, params: OSPParams, half_width=2.5, n_grid=301):
    """The exact posterior of a constant v given the observed window, on a grid: (grid [G, 2], probabilities [G, 1])."""
    obs = w.observed[0]
    vel = vehicle_velocities(w.vehicles[0], DT)
    center = (obs[-1] - obs[0]) / ((obs.shape[0] - 1) * DT)
    g1 = torch.linspace(-half_width, half_width, n_grid, dtype=torch.float64)
    vg = torch.stack(torch.meshgrid(center[0] + g1, center[1] + g1, indexing="ij"), -1).reshape(-1, 2)
    logp = -0.5 * (vg**2).sum(-1) / 2.0**2
    for t in range(1, obs.shape[0]):
        G = len(vg)
        log_w, fac = mixture(interaction(obs[t - 1].expand(G, 2), vg, w.vehicles[0][:, t - 1].expand(G, -1, -1),
                                         vel[:, t - 1].expand(G, -1, -1), w.vehicle_mask[0].expand(G, -1), params))
        ll = -((obs[t] - obs[t - 1] - fac[..., None] * vg[:, None] * DT) ** 2).sum(-1) / (2 * params.sigma_x**2)
        logp = logp + torch.logsumexp(log_w + ll, -1)
    return vg, torch.softmax(logp, 0)[:, None]


def brute_force(w: Windows, params: OSPParams, n_free: int, half_width=2.5, n_grid=301):
    """Exact posterior over a constant v on a grid, every (r, q) path enumerated: E[x_{T-1+s}], P(yield at s=1)."""
    obs = w.observed[0]
    T = obs.shape[0]
    veh, mask = w.vehicles[0], w.vehicle_mask[0]                             # [V, L, 2], [V]
    vel = vehicle_velocities(veh, DT)
    vg, post = velocity_posterior(w, params, half_width, n_grid)
    post, G = post[:, 0], len(vg)
    # Enumerate the free steps' branches.
    x = obs[-1].expand(G, 1, 2)
    prob = torch.ones(G, 1, dtype=torch.float64)
    means, p_yield = [], None
    for s in range(1, n_free + 1):
        f = T - 1 + s - 1
        nb = x.shape[1]
        vv = vg[:, None].expand(G, nb, 2)
        y, yv = veh[:, f].expand(G, nb, -1, -1), vel[:, f].expand(G, nb, -1, -1)
        log_w, fac = mixture(interaction(x, vv, y, yv, mask.expand(G, nb, -1), params))
        if s == 1:
            p_yield = (post * log_w[:, 0, :-1].exp().sum(-1)).sum()
        x = (x[:, :, None] + fac[..., None] * vv[:, :, None] * DT).reshape(G, -1, 2)
        prob = (prob[:, :, None] * log_w.exp()).reshape(G, -1)
        means.append((post[:, None] * (prob[..., None] * x).sum(1)).sum(0))
    assert post.reshape(n_grid, n_grid)[[0, -1]].max() < 1e-6 and post.reshape(n_grid, n_grid)[:, [0, -1]].max() < 1e-6
    return torch.stack(means), p_yield


def snis(weights, values):
    """Self-normalised estimate and its delta-method standard error (``values`` [K, ...])."""
    w = weights.to(torch.float64)
    est = (w.reshape(-1, *[1] * (values.dim() - 1)) * values).sum(0)
    var = (w.reshape(-1, *[1] * (values.dim() - 1)) ** 2 * (values - est) ** 2).sum(0)
    return est, var.sqrt()


SCENE_OBS = [[0.0, -3.3], [0.0, -3.2], [0.02, -3.15], [0.01, -3.14]]      # walking toward y = 0, slowing down
WALK_OBS = [[0.0, -3.4], [0.01, -3.27], [0.0, -3.14], [0.01, -3.02]]      # walking toward y = 0 at 1.3 m/s
VEH_LEFT = ((-8.0, 0.0), (5.0, 0.0))                                      # along y = 0, +x, 5 m/s
VEH_RIGHT = ((9.0, 1.0), (-4.0, 0.0))                                     # along y = 1, -x, 4 m/s


@pytest.mark.parametrize("case", ["one-vehicle", "two-vehicles"])
def test_sampler_matches_exact_posterior(case):
    K = 16384                                                             # every bank row once
    if case == "one-vehicle":
        params = OSPParams(u=(0.0, 0.2, 0.4, 0.5, 0.8, 0.95, 1.0), beta=_beta(-2.0), sigma_v=1e-7)
        w = make_scene(SCENE_OBS, [VEH_LEFT])
        n_free = 3
    else:                       # f_u = 0 (a yield is a full stop); walking, so "yield at every step" is negligible
        params = OSPParams(u=(0.0,) * 7, beta=_beta(-1.0), sigma_v=1e-7)
        w = make_scene(WALK_OBS, [VEH_LEFT, VEH_RIGHT])
        n_free = 2
    exact_means, exact_py = brute_force(w, params, n_free=n_free)
    pred = predict_osp(w, params, PredictConfig(n_samples=K, options={"dtype": "float64", "forward": "sample"}))
    assert torch.isfinite(pred.weights).all() and abs(float(pred.weights.sum()) - 1) < 1e-9
    ess = float(pred.ess[0])
    assert 50 < ess < K                                                   # the mixture moves the weights
    est, se = snis(pred.weights[0], pred.samples[0, :, :n_free])          # [n_free, 2] each
    tol = 4 * se + 1e-6
    assert ((est - exact_means).abs() <= tol).all(), (est, exact_means, se)
    if case == "two-vehicles":                                            # f_u = 0: a yield is a full stop
        first = (pred.samples[0, :, 0] - w.observed[0, -1]).norm(dim=-1)
        stopped = (first < 1e-9).to(torch.float64)
        p_est, p_se = snis(pred.weights[0], stopped)
        assert 0.05 < float(exact_py) < 0.95
        assert abs(float(p_est - exact_py)) <= 4 * float(p_se) + 1e-6, (p_est, exact_py, p_se)


@pytest.mark.parametrize("gain", (1.0,) + GAINS)
def test_every_gain_proposal_weighs_to_the_exact_velocity_posterior(gain):
    """Each proposal of the family (``make_proposal``: the model with every step scaled by ``gain``), weighted by
    ``observed_log_ratio`` + ``gain_log_ratio``, estimates E[v | data] of the brute-force grid posterior; and
    ``gain_log_ratio`` equals its definition up to a constant per window."""
    K = 16384
    params = OSPParams(u=(0.0, 0.2, 0.4, 0.5, 0.8, 0.95, 1.0), beta=_beta(-2.0), sigma_v=1e-7)
    w = make_scene(SCENE_OBS, [VEH_LEFT])
    ctx = make_context(params, PredictConfig(n_samples=K, options={"dtype": "float64"}), w.n_obs, w.n_pred)
    prop = ctx.proposal(gain)
    origin, obs = relative_observations(w)
    rows = ctx.bank.bank.rows(window_keys(w.index), K)
    vmean = prop.mean((obs[:, 1:] - obs[:, :-1]) / DT)
    v = vmean[:, None] + prop.dev[rows]                                   # [1, K, T, 2] the proposal's paths
    veh = Vehicles.of(w, "cv", params.min_vehicle_speed, origin)
    logr = observed_log_ratio(ctx, BankDraws(prop, rows), obs, veh, vmean).log_ratio
    logr = logr + gain_log_ratio(ctx, prop, obs, vmean, rows)
    direct = (((obs[:, 1:] - obs[:, :-1])[:, None] - gain * DT * v[:, :, :-1]).square().sum(-1)
              - ((obs[:, 1:] - obs[:, :-1])[:, None] - DT * v[:, :, :-1]).square().sum(-1)).sum(-1) / (2 * params.sigma_x**2)
    gap = gain_log_ratio(ctx, prop, obs, vmean, rows) - direct
    assert float(gap.max() - gap.min()) < 1e-8
    weights = torch.softmax(logr[0], -1)
    est, se = snis(weights, v[0, :, -1])
    vg, post = velocity_posterior(w, params)
    exact = (post * vg).sum(0)
    assert 1.0 / float((weights**2).sum()) > 20                           # a usable proposal at every gain
    assert ((est - exact).abs() <= 4 * se + 1e-6).all(), (gain, est, exact, se)


def test_refinement_rescues_collapsed_windows():
    """On the embedded scene (strong yielding, f_u down to 0) the q = 1 proposal alone collapses on many windows;
    the refinements (the default: the step-gain mixture where a yield was likely, the gain proposals for the other
    weak windows) leave far fewer and raise the mean ESS. The mixture weighs every draw against all its components
    (consistent, not a pick by ESS), so a single window's ESS may fall slightly."""
    from osp_pyro.data import make_windows
    from osp_pyro.simulate import embedded_scene
    scene = embedded_scene()
    w = make_windows(scene.table)
    w = w.select(torch.arange(0, len(w), 4))
    alone = predict_osp(w, scene.params, PredictConfig(options={"refine_fraction": 0.0}))
    refined = predict_osp(w, scene.params, PredictConfig())
    assert alone.info["refined"] == 0 and alone.info.get("step_gain", 0) == 0
    assert refined.info["refined"] + refined.info.get("step_gain", 0) > 0
    assert refined.ess.mean() > alone.ess.mean()
    assert refined.info["collapsed"] < alone.info["collapsed"] / 4, (refined.info, alone.info)


def test_posterior_mean_forward_uses_the_exact_velocity_mean():
    """forward="posterior-mean": every sample starts from E[v | data] (brute force on the grid, within the
    Monte Carlo error of the difference estimator) and the samples are equally weighted."""
    K = 16384
    params = OSPParams(u=(0.0, 0.2, 0.4, 0.5, 0.8, 0.95, 1.0), beta=_beta(-2.0), sigma_v=1e-7)
    w = make_scene(SCENE_OBS, [VEH_LEFT])
    opts = {"dtype": "float64"}
    full = predict_osp(w, params, PredictConfig(n_samples=K, options={**opts, "forward": "sample"}))
    pm = predict_osp(w, params, PredictConfig(n_samples=K, options={**opts, "forward": "posterior-mean"}))
    assert torch.equal(pm.weights, torch.full_like(pm.weights, 1 / K))
    assert torch.allclose(pm.ess, full.ess)                                # the same observed-window weights
    # A sample that continues at the first free step moves by v dt exactly; yielding (0 <= f_u < 1) moves less.
    step = pm.samples[0, :, 0] - w.observed[0, -1]
    v_est = step[step.norm(dim=-1).argmax()] / DT
    vg, post = velocity_posterior(w, params)
    exact = (post * vg).sum(0)
    # Monte Carlo error of the importance estimate: posterior sd / sqrt(ESS) (the control variate only lowers it).
    se = ((post * (vg - exact) ** 2).sum(0) / pm.ess[0]).sqrt()
    assert ((v_est - exact).abs() <= 4 * se + 1e-6).all(), (v_est, exact, se)


def test_no_candidate_is_the_kalman_posterior():
    """Far from any vehicle every ratio is 1: uniform weights, samples = Kalman predictive."""
    params = OSPParams(sigma_v=1e-7)
    w = make_scene(SCENE_OBS, [((50.0, 40.0), (5.0, 0.0))])
    pred = predict_osp(w, params, PredictConfig(n_samples=4096, options={"dtype": "float64", "forward": "sample"}))
    assert torch.allclose(pred.weights, torch.full_like(pred.weights, 1 / 4096))
    assert float(pred.ess[0]) == pytest.approx(4096)


# --------------------------------------------------------------------------- shared-covariance FFBS

@pytest.mark.parametrize("per_window_mask", [False, True])
def test_backward_deviations_are_the_dense_posterior(per_window_mask):
    """smoothed mean + ``backward_deviations`` is an exact posterior draw: the deviations are A z with
    A A^T = the posterior covariance of dense Gaussian conditioning, for a shared or a per-window mask."""
    T, sd, sv, v0 = 7, 0.3, 0.2, 2.0
    masks = torch.tensor([[0, 1, 1, 1, 1, 1, 0], [1, 0, 0, 1, 1, 0, 1]], dtype=torch.bool)
    mask = masks if per_window_mask else masks[:1].expand(2, T)
    model = velocity_model(sd, sv, prior_vel_sd=v0)
    gains = backward_gains(model, mask)
    z = torch.eye(T, dtype=torch.float64)[:, None].expand(T, 2, T).transpose(1, 2)       # [T (unit), T, 2]
    y = torch.randn(2, T, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    mean = rts_smoother(model, y, mask).mean[..., 0]                                      # [2, T, 2]
    t = torch.arange(T, dtype=torch.float64)
    prior = v0**2 + sv**2 * torch.minimum(t[:, None], t[None])                            # random-walk covariance
    for b in range(2):
        A = backward_deviations(type(gains)(gains.gain[b], gains.cond_sd[b]), z)[..., 0].T   # [T, T] column = unit z
        m = mask[b]
        H = torch.eye(T, dtype=torch.float64)[m]
        post = torch.linalg.inv(torch.linalg.inv(prior) + H.T @ H / sd**2)
        assert torch.allclose(A @ A.T, post, atol=1e-12)
        assert torch.allclose(mean[b, :, 0], post @ H.T @ y[b, m, 0] / sd**2, atol=1e-12)


# --------------------------------------------------------------------------- far from the origin

def _shifted(w: Windows, offset: float) -> Windows:
    from dataclasses import replace
    return replace(w, observed=w.observed + offset, future=w.future + offset, vehicles=w.vehicles + offset)


def test_same_prediction_1e9_m_from_the_origin():
    """float32 hot loops: the embedded scene shifted by 1e9 m in x and y gives the same ESS, weights and samples
    relative to the shift (within float32 rounding of the relative quantities), for both samplers."""
    from osp_pyro.data import make_windows
    from osp_pyro.simulate import embedded_scene
    scene = embedded_scene()
    w = make_windows(scene.table)
    w = w.select(torch.arange(0, len(w), 4))
    far = _shifted(w, 1e9)
    for predictor, opts in ((predict_osp, {}), (predict_osp, {"forward": "sample"}), (predict_osp_compat, {})):
        a = predictor(w, scene.params, PredictConfig(options=opts))
        b = predictor(far, scene.params, PredictConfig(options=opts))
        assert b.samples.dtype == torch.float64
        assert torch.allclose(a.ess, b.ess, rtol=1e-3, atol=1e-3), (predictor, opts)
        assert torch.allclose(a.weights, b.weights, atol=1e-4), (predictor, opts)
        # The shift's float64 rounding (about 1e-7 m at 1e9 m) may flip a forward yield decision that sits at its
        # float32 threshold: allow one sample in 10,000 to take the other branch; every other one agrees to 1 mm.
        off = ((b.samples - 1e9) - a.samples).abs().amax((-2, -1))                  # [B, K]
        assert (off >= 1e-3).sum() <= max(1, off.numel() // 10_000), (predictor, opts, off.max())


def test_non_finite_output_is_an_error_naming_the_windows():
    """Coordinates of 1e300 overflow the arithmetic: a ValueError naming the windows, never NaN samples."""
    params = get_params("anderson2020-ind")
    w = make_scene(SCENE_OBS, [VEH_LEFT], n_pred=5, copies=7)
    from dataclasses import replace
    huge = replace(w, observed=w.observed * 1e300, vehicles=w.vehicles * 1e300)
    with pytest.raises(ValueError, match=r"7 pedestrian-window\(s\) \(clip synthetic, start_frame 0, agent_id 0;.*; \.\.\.\)"):
        predict_osp(huge, params, PredictConfig(n_samples=20))
    with pytest.raises(ValueError, match="finite"):
        predict_osp(replace(w, observed=w.observed * float("inf")), params, PredictConfig(n_samples=20))


# --------------------------------------------------------------------------- the kernels == interaction()

def test_both_kernels_equal_interaction():
    """``fast_interaction`` and ``reference_interaction`` (same signature) give ``mixture(interaction())``."""
    torch.manual_seed(0)
    params = get_params("anderson2020-ind")
    n, V = 20000, 2
    x = torch.randn(n, 2, dtype=torch.float64) * 3
    v = torch.randn(n, 2, dtype=torch.float64)
    y = torch.randn(n, V, 2, dtype=torch.float64) * 3
    yv = torch.randn(n, V, 2, dtype=torch.float64) * 5
    yv[::7, 0] = 0.0                                                      # stopped vehicles: no frame
    x[::11] = y[::11, 1]                                                  # on a vehicle: d = 0
    fr = vehicle_frame(x[:, None], v[:, None], y, yv, min_speed=params.min_vehicle_speed)
    cand = candidates(fr, None, l=params.l, u_max=params.u_max)
    assert cand.any(-1).float().mean() > 0.1
    ref_w, ref_f = mixture(interaction(x, v, y, yv, torch.ones(n, V, dtype=torch.bool), params))
    rel = x[:, None] - y
    speed = yv.norm(dim=-1, keepdim=True).clamp_min(params.min_vehicle_speed)
    nrm = torch.stack([-yv[..., 1], yv[..., 0]], -1) / speed
    lat = (rel * nrm).sum(-1)
    kernel = Kernel.of(params, params.l, torch.float64)
    yielding = torch.cat([cand, torch.ones(n, 1, dtype=torch.bool)], -1)
    fin = torch.isfinite(ref_w)
    for name, interact in INTERACTIONS.items():
        log_w, fac = mixture(interact(kernel, cand, rel[..., 0], rel[..., 1], v[:, :1], v[:, 1:], yv[..., 0],
                                      yv[..., 1], lat))
        assert torch.equal(fin, torch.isfinite(log_w)), name
        assert torch.allclose(log_w[fin], ref_w[fin], atol=1e-9), name
        assert torch.allclose(fac[yielding], ref_f[yielding], atol=1e-12), name


# --------------------------------------------------------------------------- DUT windows

@pytest.fixture(scope="module")
def dut(data_root):
    from osp_pyro.data import dut_10hz_path, load, make_windows
    return make_windows(load(dut_10hz_path(), "tt"))


@pytest.fixture(scope="module")
def dut_small(dut):
    return dut.select(torch.arange(0, len(dut), 233))                    # 301 windows, mixed scenes


@pytest.fixture(scope="module")
def ind():
    return get_params("anderson2020-ind")


def test_weights_valid(dut_small, ind):
    for predictor, opts in ((predict_osp, {}), (predict_osp, {"forward": "sample"}), (predict_osp_compat, {})):
        pred = predictor(dut_small, ind, PredictConfig(options=opts))
        K = pred.weights.shape[1]
        assert pred.samples.shape == (len(dut_small), K, dut_small.n_pred, 2)
        assert torch.isfinite(pred.weights).all() and torch.isfinite(pred.samples).all()
        assert (pred.weights >= 0).all()
        assert torch.allclose(pred.weights.sum(-1), torch.ones(len(dut_small), dtype=pred.weights.dtype), atol=1e-9)
        assert ((pred.ess >= 1 - 1e-9) & (pred.ess <= K + 1e-9)).all()
    assert "collapsed" in pred.info


@pytest.mark.parametrize("forward", ["posterior-mean", "sample"])
def test_reference_kernel_agrees(dut_small, ind, forward):
    """The fast path and the interaction()-based path give the same samples and weights."""
    sub = dut_small.select(torch.arange(0, len(dut_small), 3))
    fast = predict_osp(sub, ind, PredictConfig(options={"dtype": "float64", "forward": forward}))
    ref = predict_osp(sub, ind, PredictConfig(options={"dtype": "float64", "kernel": "reference", "forward": forward}))
    assert torch.allclose(fast.weights, ref.weights, atol=1e-9)
    assert torch.allclose(fast.samples, ref.samples, atol=1e-5)
    assert fast.info["fwd_yields"] == ref.info["fwd_yields"] > 0


def test_deterministic_and_batch_independent(dut_small, ind):
    cfg = PredictConfig(seed=3)
    a = predict_osp(dut_small, ind, cfg)
    b = predict_osp(dut_small, ind, cfg)
    assert torch.equal(a.samples, b.samples) and torch.equal(a.weights, b.weights)
    perm = torch.randperm(len(dut_small), generator=torch.Generator().manual_seed(1))
    c = predict_osp(dut_small.select(perm), ind, cfg.with_options(chunk_size=101))
    assert torch.allclose(c.samples, a.samples[perm], atol=1e-5, rtol=0)
    assert torch.allclose(c.weights, a.weights[perm], atol=1e-6, rtol=0)
    d = predict_osp(dut_small, ind, PredictConfig(seed=4))
    assert not torch.allclose(d.samples, a.samples)
    e = predict_osp(dut_small, ind, cfg.with_options(chunk_size=64, workers=2))      # forked workers
    assert torch.allclose(e.samples, a.samples, atol=1e-5, rtol=0)
    assert torch.allclose(e.weights, a.weights, atol=1e-6, rtol=0) and torch.allclose(e.ess, a.ess)


def test_a_chunks_vehicles_are_those_of_the_whole_run(dut_small):
    """``Vehicles.of`` computes only the scenes of its windows (a chunk shares the whole run's scene arrays):
    exactly the values it gives for those windows among all of them, in every scenario."""
    idx = torch.arange(len(dut_small) - 1, 0, -7)                      # a chunk, out of order
    part = dut_small.select(idx)
    assert part.scene.unique().numel() < len(dut_small.scenes)
    for scenario in ("cv", "true", "none"):
        whole = Vehicles.of(dut_small, scenario, 0.5, relative_observations(dut_small)[0]).select(idx)
        chunk = Vehicles.of(part, scenario, 0.5, relative_observations(part)[0])
        for name in ("pos", "vel", "heading", "normal", "ok", "mask"):
            assert torch.equal(getattr(chunk, name), getattr(whole, name)), (scenario, name)


def test_no_vehicles_is_empty_vehicle_set(dut_small, ind):
    from dataclasses import replace
    none = predict_osp(dut_small, ind, PredictConfig(vehicles="none"))
    empty = replace(dut_small, vehicle_mask=torch.zeros_like(dut_small.vehicle_mask))
    other = predict_osp(empty, ind, PredictConfig())
    assert torch.equal(none.samples, other.samples) and torch.equal(none.weights, other.weights)
    assert torch.allclose(none.weights, torch.full_like(none.weights, 1 / none.weights.shape[1]))


def test_compat_fallback_flags(ind):
    K = 50
    alone = make_scene(SCENE_OBS, [], n_pred=5)
    with_veh = make_scene(SCENE_OBS, [VEH_LEFT], n_pred=5)
    for w, expect in ((alone, True), (with_veh, False)):
        pred = predict_osp_compat(w, ind, PredictConfig(n_samples=K, paper_compat=True))
        assert pred.single_sample.tolist() == [expect]
        if expect:
            cv = constant_velocity(w.observed, w.n_pred)
            assert torch.allclose(pred.samples[0].to(torch.float64), cv.expand(K, -1, -1), atol=1e-5)
            assert torch.allclose(pred.weights, torch.full_like(pred.weights, 1 / K))
            m = window_metrics(pred.samples.double(), pred.weights, w.future, horizons=(1, 3, 5), paper_compat=True,
                               single_sample=pred.single_sample)
            m0 = window_metrics(pred.samples.double(), pred.weights, w.future, horizons=(1, 3, 5))
            assert torch.allclose(m.ed, 2 * m0.ed)
    # --paper-compat runs the compat twin of osp (registry), not predict_osp itself
    from inference.evaluation.methods import get_predictor
    predictor, cfg, _ = get_predictor("osp", PredictConfig(n_samples=K, paper_compat=True), ind)
    assert predictor is predict_osp_compat
    a = predictor(with_veh, ind, cfg)
    b = predict_osp_compat(with_veh, ind, PredictConfig(n_samples=K))
    assert torch.equal(a.samples, b.samples)
    assert get_predictor("osp-av", cfg, ind)[1].vehicles == "true"


TABLE1_OSP = {"ed": [0.22, 0.49, 0.78, 1.09, 1.41], "rmse": [0.30, 0.64, 1.01, 1.37, 1.74]}


def _compat_summary(windows, params):
    pred = predict_osp_compat(windows, params, PredictConfig(paper_compat=True))
    m = window_metrics(pred.samples.double(), pred.weights, windows.future, paper_compat=True,
                       single_sample=pred.single_sample)
    return summarize(m)


def test_paper_compat_near_reference(dut, ind):
    sub = dut.select(torch.arange(0, len(dut), 100))                     # 700 pedestrian-windows
    rows = _compat_summary(sub, ind)
    for j, r in enumerate(rows):
        assert abs(r["ed"] - TABLE1_OSP["ed"][j]) < 0.12, rows
        assert abs(r["rmse"] - TABLE1_OSP["rmse"][j]) < 0.15, rows


@pytest.mark.slow
def test_paper_compat_reproduces_table1(dut, ind):
    """``osp-pyro evaluate --method osp --params anderson2020-ind --paper-compat`` vs Table I (chunked)."""
    from inference.evaluation.evaluate import evaluate
    df = evaluate(dut, ["osp"], ind, PredictConfig(paper_compat=True), progress=False)
    for j, r in enumerate(df.itertuples()):
        assert abs(r.ed - TABLE1_OSP["ed"][j]) <= 0.03, df
        assert abs(r.rmse - TABLE1_OSP["rmse"][j]) <= 0.03, df


# Table II (DUT): scenes with a single moving vehicle; OSP extrapolates it, OSP-AV is given its true future.
TABLE2 = {"osp": {"ed": [0.23, 0.48, 0.74, 1.02, 1.29], "rmse": [0.30, 0.63, 0.99, 1.34, 1.69]},
          "osp-av": {"ed": [0.22, 0.47, 0.72, 0.98, 1.25], "rmse": [0.29, 0.61, 0.95, 1.30, 1.64]}}


def test_paper_compat_table2_near_reference(dut, ind):
    """Table II's rows on every 10th pedestrian-window (CI's representative of the slow full run below): within the
    loose tolerance of ``test_paper_compat_near_reference``."""
    from inference.evaluation.evaluate import evaluate
    sub = dut.select(torch.arange(0, len(dut), 10))
    df = evaluate(sub, ["osp", "osp-av"], ind, PredictConfig(paper_compat=True), subsets=["single-vehicle"],
                  progress=False)
    for method, ref in TABLE2.items():
        rows = df[df.method == method].sort_values("horizon_s")
        assert (abs(rows["ed"].to_numpy() - ref["ed"]) < 0.12).all(), rows
        assert (abs(rows["rmse"].to_numpy() - ref["rmse"]) < 0.15).all(), rows


@pytest.mark.slow
def test_paper_compat_reproduces_table2(dut, ind):
    """``osp-pyro evaluate --method osp,osp-av --params anderson2020-ind --paper-compat --subset single-vehicle``:
    both rows of Table II within 0.03 m, and its finding (OSP-AV better than OSP at every horizon)."""
    from inference.evaluation.evaluate import evaluate
    df = evaluate(dut, ["osp", "osp-av"], ind, PredictConfig(paper_compat=True), subsets=["single-vehicle"],
                  progress=False)
    for method, ref in TABLE2.items():
        rows = df[df.method == method].sort_values("horizon_s")
        assert (abs(rows["ed"].to_numpy() - ref["ed"]) <= 0.03).all(), rows
        assert (abs(rows["rmse"].to_numpy() - ref["rmse"]) <= 0.03).all(), rows
    osp, av = (df[df.method == m].sort_values("horizon_s") for m in ("osp", "osp-av"))
    assert (av["ed"].to_numpy() < osp["ed"].to_numpy()).all() and (av["rmse"].to_numpy() < osp["rmse"].to_numpy()).all()
