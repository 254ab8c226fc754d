"""The decisions of a prediction are the posterior of the model that made its samples (issue 25).

1. On tiny simulated tracks (4 frames, 2-3 vehicles) every importance step of the sampler (q = 1 and gain-h
   Kalman proposals, the scale-class mixture with J = 3 and the vehicle-ahead prior, fast and reference kernels)
   returns decisions equal to ``sum_k w_k P(. | v^k, data)`` with P given each of its draws by brute-force
   enumeration of every (r_1, q_1, ..., r_n, q_n, c) path, each path's density from an ordinary trace of
   ``osp_model``; and ``track_decisions`` is those steps' result.
2. On DUT windows with vehicles, under fitted-like 8-class parameters with the vehicle-ahead prior, the
   forecast's decisions (K = 100) agree with an independent reference: 20,000 weighted draws from the classes'
   exact q = 1 Kalman posteriors (``kalman.sample_posterior``, fresh RNG), weighted by the model's
   ``step_log_likelihood`` and read by ``posterior.discrete.decisions_given_draws``, within 4 Monte Carlo
   standard errors (the sampler's from its spread over independent banks, plus its class allocation's rounding
   for the class posterior; the reference's from two independent halves).
"""
from __future__ import annotations

import itertools

import pytest
import torch
from pyro import poutine

from inference import kalman
from inference.posterior.discrete import decisions_given_draws
from inference.sampling.sampler import predict_osp, track_context, track_decisions
from inference.sampling.weights import class_step, kalman_step
from inference.types import PredictConfig
from osp_pyro.geometry import vehicle_ahead, vehicle_velocities
from osp_pyro.interaction import step_log_likelihood
from osp_pyro.model import V0_SCALE, osp_model, velocity_data
from osp_pyro.params import get_params
from osp_pyro.simulate import SIMULATION_PARAMS
from tests.test_guides import crossing_scene

F64 = torch.float64
DT = 0.1
PARAMS = SIMULATION_PARAMS.replace(sigma_x=0.1, sigma_v=0.02)      # noisy enough for non-trivial posteriors
CLASSES = PARAMS.replace(velocity_scales=(0.5, 1.0, 3.0), scale_probs=(0.3, 0.5, 0.2),
                         future_scales=(0.7, 1.0, 2.0), ahead_scale_probs=(0.1, 0.4, 0.5))
T = 4                     # observed frames: 3 steps, (V + 1)^3 2^3 J paths

pytestmark = pytest.mark.usefixtures("one_thread")


def crossing_tracks(n_vehicles: int, seed: int = 0):
    """``test_guides.crossing_scene`` over T frames, vehicles over T + 10 frames (the ahead covariate), 3 cm noise."""
    x, veh, vmask, _ = crossing_scene(n_vehicles, T, seed, vehicle_frames=T + 10, noise=0.03)
    return x, veh, vmask


def brute_force(xhat, veh, vmask, v, params):
    """P(r_t = i), P(none), P(q_t = 0) [B, K, n(, V)] and P(c) [B, K, J] given each draw v [B, K, T, 2], by
    enumerating every joint path (r, q over the n = T - 1 observed steps, and the class c) in one ordinary trace of
    ``osp_model`` (n_free = 1, so that v_{T-1} ~ N(v_{T-2}, (s_c sigma_v)^2) is a site, as when predicting; the
    free step's own sites are left out of the density)."""
    B, K = v.shape[:2]
    V, n, J = veh.shape[1], T - 1, params.n_scales
    steps = torch.tensor(list(itertools.product(range(V + 1), range(2), repeat=n))).view(-1, n, 2)   # [P, n, 2]
    paths = [(s, c) for c in range(J) for s in steps]
    P = len(paths)
    rq = torch.stack([s for s, _ in paths])                                                   # [P, n, 2]
    cls = torch.tensor([c for _, c in paths])
    N = B * K * P
    rep = lambda a: a.repeat_interleave(K * P, 0)                                             # noqa: E731
    data = dict(velocity_data(v.reshape(B * K, T, 2).repeat_interleave(P, 0)))
    for t in range(1, T):
        data[f"r_{t}"] = rq[:, t - 1, 0].repeat(B * K)
        data[f"q_{t}"] = rq[:, t - 1, 1].repeat(B * K).to(F64)
    if J > 1:
        data["scale"] = cls.repeat(B * K)
    model = poutine.condition(osp_model, data=data)
    tr = poutine.trace(model).get_trace(rep(xhat), rep(veh), rep(vmask), params, n_free=1)
    tr.compute_log_prob()
    free = {f"r_{T}", f"q_{T}"}
    logp = sum(s["log_prob"] for name, s in tr.nodes.items() if s["type"] == "sample" and name not in free)
    post = torch.softmax(logp.view(B, K, P), -1)                                             # [B, K, P]
    att = torch.stack([torch.stack([(post * (rq[:, k, 0] == i)).sum(-1) for i in range(V + 1)], -1)
                       for k in range(n)], 2)                                                  # [B, K, n, V+1]
    q0 = torch.stack([(post * (rq[:, k, 1] == 0)).sum(-1) for k in range(n)], 2)              # [B, K, n]
    pc = torch.stack([(post * (cls == c)).sum(-1) for c in range(J)], -1)                      # [B, K, J]
    assert N == len(logp)
    return att[..., :V], att[..., V], q0, pc


def draws_of(step, ctx, rows, gain, J):
    """The step's draws of v_0..v_{T-1}, [B, K, T, 2] float64."""
    B, K = rows.shape
    if J == 1:
        return step.particles[:, None] + ctx.proposal(gain).dev[rows]
    vx, vy = step.particles.dense()
    return torch.stack([vx, vy], -1).to(F64).view(B, K, -1, 2) + step.particles.centre[:, None]


@pytest.mark.parametrize("n_vehicles", [2, 3])
@pytest.mark.parametrize("params", [PARAMS, CLASSES], ids=["J=1", "J=3 ahead prior"])
@pytest.mark.parametrize("kernel", ["fast", "reference"])
def test_steps_decisions_equal_brute_force_given_their_draws(n_vehicles, params, kernel):
    xhat, veh, vmask = crossing_tracks(n_vehicles)
    vel = vehicle_velocities(veh, DT)
    present = vmask[..., None].expand(-1, -1, veh.shape[2])
    K = 6
    cfg = PredictConfig(n_samples=K, options={"dtype": "float64", "kernel": kernel, "refine_fraction": 0.0})
    ctx, obs, vh, rows = track_context(xhat, veh, vel, present, params, cfg)
    y = (obs[:, 1:] - obs[:, :-1]) / DT
    J = params.n_scales
    ahead = vehicle_ahead(obs, vh.pos, vh.mask, params)
    log_prior = params.scale_prior(ahead).log().expand(len(obs), J)
    checked = 0
    for gain in (1.0, 0.6):
        step = kalman_step(ctx, ctx.proposal(gain), obs, y, vh, rows) if J == 1 else \
            class_step(ctx, obs, y, vh, rows, gain, log_prior)
        v = draws_of(step, ctx, rows, gain, J)
        att, none, q0, pc = brute_force(xhat, veh, vmask, v, params)
        w = step.weighted.weights
        d = step.functionals
        mean = lambda a: torch.einsum("bk,bk...->b...", w, a)                 # noqa: E731, B023
        torch.testing.assert_close(d.p_attention, mean(att), atol=1e-9, rtol=0)
        torch.testing.assert_close(d.p_none, mean(none), atol=1e-9, rtol=0)
        torch.testing.assert_close(d.p_yield, mean(q0), atol=1e-9, rtol=0)
        torch.testing.assert_close(d.p_scale, mean(pc), atol=1e-9, rtol=0)
        # the test bites: uncertain attention and yield, an informative class posterior, both vehicle counts
        assert ((d.p_yield > 0.02) & (d.p_yield < 0.98)).any()
        assert ((d.p_attention > 0.02) & (d.p_attention < 0.98)).any()
        checked += 1
        if gain == 1.0:
            # the sampler's own route (q = 1 only: refine_fraction 0) is this step
            got = track_decisions(xhat, veh, vel, present, params, config=cfg)
            for a, b in zip(got, d):
                torch.testing.assert_close(a, b, atol=0, rtol=0)
    assert checked == 2
    if J > 1:
        assert ahead.any() and not ahead.all()                   # both priors used


def test_float32_decisions_are_the_float64_ones():
    xhat, veh, vmask = crossing_tracks(3)
    vel = vehicle_velocities(veh, DT)
    present = vmask[..., None].expand(-1, -1, veh.shape[2])
    a = track_decisions(xhat, veh, vel, present, CLASSES, config=PredictConfig(n_samples=64))
    b = track_decisions(xhat, veh, vel, present, CLASSES,
                        config=PredictConfig(n_samples=64, options={"dtype": "float64"}))
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, atol=2e-4, rtol=0)
    torch.testing.assert_close(a.p_attention.sum(-1) + a.p_none, torch.ones_like(a.p_none), atol=1e-12, rtol=0)


# --------------------------------------------------------------------------------------------------
# DUT windows against a 20,000-draw reference
# --------------------------------------------------------------------------------------------------
def fitted_like(base):
    """8 scale classes as the default fit makes them (2 observed-window sds x 4 free-step sds, a joint prior and a
    second prior where a vehicle is ahead) on the given u, beta; sigma_v at the fits' order (0.02 m/s)."""
    past, free = (0.6, 2.0), (0.5, 1.0, 2.0, 4.0)
    probs = (0.25, 0.2, 0.1, 0.05, 0.1, 0.1, 0.1, 0.1)
    ahead = (0.1, 0.15, 0.15, 0.1, 0.1, 0.15, 0.15, 0.1)
    return base.replace(sigma_v=0.02, sigma_x=0.03, velocity_scales=tuple(s for s in past for _ in free),
                        future_scales=tuple(f for _ in past for f in free), scale_probs=probs, ahead_scale_probs=ahead)


def reference_decisions(windows, params, n_draws: int, seed: int = 0):
    """sum_k w_k P(. | v^k) over ``n_draws`` draws per window: class c stratified by the closed-form p(c | y)
    (``kalman.class_log_evidence``), v from class c's exact q = 1 posterior by FFBS (``kalman.sample_posterior``),
    w ∝ (prod_t L_t / N_t) p(c | y) / (n_c / N) with L_t the model's ``step_log_likelihood``. Returns the
    decisions and the Monte Carlo standard error of each of their entries."""
    p = params
    obs = windows.observed.to(F64)
    B, Tn, _ = obs.shape
    veh_all, vmask = windows.vehicle_tracks()
    veh_all = veh_all.to(F64)
    ahead = vehicle_ahead(obs, windows.scenario_vehicles("cv")[0][windows.scene].to(F64), vmask, p)
    veh = veh_all[:, :, :Tn]
    vel = vehicle_velocities(veh, p.dt)
    present = vmask[..., None].expand(-1, -1, Tn)
    y = torch.zeros(B, Tn, 2, dtype=F64)
    y[:, :-1] = (obs[:, 1:] - obs[:, :-1]) / p.dt
    mask = torch.zeros(B, Tn, dtype=torch.bool)
    mask[:, :-1] = True
    sig = torch.tensor(p.velocity_scales, dtype=F64) * p.sigma_v
    log_prior = p.scale_prior(ahead).log()
    lpc = kalman.class_log_evidence(y[:, :-1], sig, p.sigma_x / p.dt) + log_prior
    pc = torch.softmax(lpc, -1)                                                               # [B, J]
    n_c = torch.floor(pc * n_draws).long()
    n_c[torch.arange(B), pc.argmax(-1)] += n_draws - n_c.sum(-1)                             # counts sum to N
    gen = torch.Generator().manual_seed(seed)
    v = torch.empty(B, n_draws, Tn, 2, dtype=F64)
    corr = torch.empty(B, n_draws, dtype=F64)
    for c in range(p.n_scales):
        model = kalman.velocity_model(p.sigma_x / p.dt, float(sig[c]), prior_vel_sd=V0_SCALE)
        m = int(n_c[:, c].max())
        if m == 0:
            continue
        draws = kalman.sample_posterior(model, y, mask, m, generator=gen)[..., 0].transpose(0, 1)   # [B, m, T, 2]
        start = torch.cat([torch.zeros(B, 1, dtype=torch.long), n_c.cumsum(-1)], -1)[:, c]
        for b in range(B):
            k = int(n_c[b, c])
            v[b, start[b]:start[b] + k] = draws[b, :k]
            corr[b, start[b]:start[b] + k] = torch.log(pc[b, c] * n_draws / k)
    x_prev, x = obs[:, :-1], obs[:, 1:]
    yv, yvv = veh.transpose(1, 2)[:, :-1], vel.transpose(1, 2)[:, :-1]
    m_ = present.transpose(1, 2)[:, :-1]
    logw = corr.clone()
    block = max(1, 500_000 // (B * (Tn - 1) * (veh.shape[1] + 1)))           # draws per pass (memory)
    for k0 in range(0, n_draws, block):
        vp = v[:, k0:k0 + block, :-1].transpose(0, 1)                                          # [k, B, S, 2]
        ll = step_log_likelihood(x_prev, x, vp, yv, yvv, m_, p)
        ln = -((x - x_prev - vp * p.dt).square().sum(-1)) / (2 * p.sigma_x ** 2) - torch.log(
            torch.tensor(2 * torch.pi * p.sigma_x ** 2, dtype=F64))
        logw[:, k0:k0 + block] += (ll - ln).sum(-1).T
    d = decisions_given_draws(obs, veh, vel, present, p, v, logw, log_prior)
    return d, logw, v


@pytest.fixture(scope="module")
def dut_vehicle_windows(data_root):
    from osp_pyro.data import dut_10hz_path, load, make_windows
    w = make_windows(load(dut_10hz_path(), "tt"))
    has = w.vehicle_mask[w.scene].any(-1)
    idx = has.nonzero().squeeze(-1)
    return w.select(idx[torch.linspace(0, len(idx) - 1, 50).long()])


def agreement(windows, params, n_ref: int, seeds: int):
    """(largest |sampler - reference| in standard errors, number of compared entries, the entries' table) for
    per-window summaries: expected yielding steps, attended steps per vehicle, none steps, the class posterior."""
    def summary(d):
        return torch.cat([d.p_yield.sum(1, keepdim=True), d.p_none.sum(1, keepdim=True), d.p_attention.sum(1),
                          d.p_scale], -1)                                                      # [B, 2 + V + J]
    runs = []
    for s in range(seeds):
        pred = predict_osp(windows, params, PredictConfig(seed=s))
        runs.append(summary(pred))
    runs = torch.stack(runs)                                                                   # [R, B, m]
    se_s = runs.std(0)                                                                         # one K = 100 run
    # the reference: two independent halves of n_ref draws, their mean and its standard error
    h1 = summary(reference_decisions(windows, params, n_ref // 2, seed=1)[0])
    h2 = summary(reference_decisions(windows, params, n_ref // 2, seed=2)[0])
    se_r = (h1 - h2).abs() / 2.0
    diff = (runs[0] - (h1 + h2) / 2.0).abs()
    # The K samples are allocated to the classes by a stratified inverse CDF of p(c | y) (deterministic given
    # the window): the allocation's rounding, |n_c / K - p(c | y)| <= 1 / K, is the same for every bank, so it is
    # not in their spread; it enters p_scale as a standard error of 1 / (2 K).
    J = params.n_scales
    se_alloc = torch.zeros_like(se_s)
    se_alloc[..., -J:] = 0.5 / 100
    se = (se_s ** 2 + se_r ** 2 + se_alloc ** 2).sqrt()
    active = (runs.amax(0) - runs.amin(0) > 1e-9) | (diff > 1e-9)
    z = torch.where(active, diff / se.clamp_min(1e-12), 0.0)
    return z, active, diff


def test_forecast_decisions_agree_with_a_reference_on_dut_windows(dut_vehicle_windows):
    """10 of the 50 windows, 4,000 reference draws, 8 sampler banks (the 50-window, 20,000-draw run: the slow
    test below)."""
    params = fitted_like(get_params("anderson2020-dut"))
    w = dut_vehicle_windows.select(torch.arange(0, 50, 5))
    z, active, diff = agreement(w, params, 4000, 8)
    assert int(active.sum()) > 30
    assert float(z.max()) < 4.0, (float(z.max()), float(diff.max()))
    print(f"decisions vs a 4,000-draw reference on 10 DUT windows: max {float(z.max()):.2f} standard errors")


@pytest.mark.slow
def test_forecast_decisions_agree_with_a_20000_draw_reference(dut_vehicle_windows):
    params = fitted_like(get_params("anderson2020-dut"))
    z, active, diff = agreement(dut_vehicle_windows, params, 20000, 16)
    assert int(active.sum()) > 100
    assert float(z.max()) < 4.0, (float(z.max()), float(diff.max()))
    print(f"decisions vs a 20,000-draw reference on 50 DUT windows: max {float(z.max()):.2f} standard errors over "
          f"{int(active.sum())} entries, largest difference {float(diff.max()):.3f}")
