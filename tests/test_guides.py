"""inference.posterior and inference.fit.svi: exact discrete posteriors, infer_discrete, the time-plated model, SVI
recovery, osp-guide.

1. ``decisions_given_draws`` given v (the softmax of ``step_log_joint``) == ``TraceEnum_ELBO.compute_marginals`` on
   osp_model == brute-force enumeration of every (r, q) path, each path's joint density from an ordinary trace
   of osp_model (T = 5, 2-3 vehicles, candidates present and the posteriors non-trivial: both asserted);
2. ``sample_discrete`` (infer_discrete): temperature 1 frequencies match those marginals (binomial tolerance);
   temperature 0 is the brute-force argmax path;
3. the time-plated model (``osp_steps_model``) == osp_model's enumerated likelihood == the sum of
   ``step_log_likelihood``;
4. the SVI data are the block descent's (same pedestrians, sigma_v, smoothed v); SVI-MAP on simulated scenes
   recovers the truth, better with more data, u inside [-1, 1]; svi-normal quantiles;
5. the vectorised Pareto-k equals pyro's psis recipe; ``osp-guide`` honours the predictor interface.
"""
from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace

import pytest
import torch
from pyro import poutine
from pyro.infer import TraceEnum_ELBO
from pyro.ops.stats import fit_generalized_pareto

from inference.evaluation.methods import get_predictor
from inference.fit.steps import prepare_data, step_data_from_windows, steps_model
from inference.fit.svi import fit_svi
from inference.fit.tracks import estimate_candidates, exclusions, make_tracks, smooth
from inference.posterior.discrete import decisions_given_draws, kalman_velocity_posterior, sample_discrete
from inference.posterior.guide_proposal import pareto_k, predict_guide
from inference.types import PredictConfig
from osp_pyro.data import make_windows
from osp_pyro.geometry import vehicle_velocities
from osp_pyro.interaction import interaction, step_log_likelihood
from osp_pyro.model import osp_model, random_walk_covariance, sample_paths, velocity_data
from osp_pyro.simulate import SIMULATION_PARAMS, simulate_scene

F64 = torch.float64
DT = 0.1
PARAMS = SIMULATION_PARAMS.replace(sigma_x=0.1, sigma_v=0.02)   # noisy enough for non-trivial posteriors


pytestmark = pytest.mark.usefixtures("one_thread")


def crossing_scene(n_vehicles: int, n_frames: int, seed: int = 0, vehicle_frames: int | None = None,
                   noise: float = 0.02):
    """4 pedestrians near up to three vehicle lines: toward two lines, toward all three, between two lines, far
    away (R_t empty); positions over ``n_frames`` from the model's own forward run, observed with sd ``noise``;
    vehicles over ``vehicle_frames`` (default ``n_frames``; more give the vehicle-ahead covariate its future)."""
    g = torch.Generator().manual_seed(seed)
    start = torch.tensor([[-8.0, 0.0], [10.0, 1.5], [1.0, -10.0]], dtype=F64)[:n_vehicles]
    vel = torch.tensor([[5.0, 0.0], [-4.0, 0.0], [0.0, 6.0]], dtype=F64)[:n_vehicles]
    steps = torch.arange(vehicle_frames or n_frames, dtype=F64)
    veh = (start[:, None] + steps[None, :, None] * DT * vel[:, None]).expand(4, -1, -1, -1).clone()
    vmask = torch.ones(4, n_vehicles, dtype=torch.bool)
    x0 = torch.tensor([[0.0, -2.0], [-1.0, -1.0], [0.2, 0.6], [30.0, 30.0]], dtype=F64)
    v0 = torch.tensor([[0.1, 1.2], [0.5, 1.0], [-0.2, 1.4], [1.0, 0.5]], dtype=F64)
    v = v0[:, None] + PARAMS.sigma_v * torch.randn(4, n_frames - 1, 2, generator=g, dtype=F64).cumsum(1)
    v[:, 0] = v0
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        sim = sample_paths(None, veh, vmask, PARAMS, n_free=n_frames - 1, x0=x0, data=velocity_data(v))
    x = torch.cat([x0[:, None], sim.x], 1)
    return x + noise * torch.randn(x.shape, generator=g, dtype=F64), veh, vmask, v


def brute_force(xhat, veh, vmask, v, params):
    """Posterior over every joint path (r_1, q_1, ..., r_n, q_n), n = T - 1: ([B, P] probabilities, paths [P, n, 2]).

    Each path's log joint is the sum of the log densities of an ordinary (non-enumerated) trace of osp_model
    conditioned on the path and on v, all paths at once as a batch of B x P copies of the pedestrians."""
    B, T, _ = xhat.shape
    V, n = veh.shape[1], T - 1
    paths = torch.tensor(list(itertools.product(range(V + 1), range(2), repeat=n))).view(-1, n, 2)   # [P, n, 2]
    P = len(paths)
    rep = lambda a: a.repeat_interleave(P, 0)                                                     # noqa: E731
    data = dict(velocity_data(rep(v[:, :n])))
    for t in range(1, T):
        data[f"r_{t}"] = paths[:, t - 1, 0].repeat(B)
        data[f"q_{t}"] = paths[:, t - 1, 1].repeat(B).to(F64)
    tr = poutine.trace(poutine.condition(osp_model, data=data)).get_trace(rep(xhat), rep(veh), rep(vmask), params)
    tr.compute_log_prob()
    logp = sum(site["log_prob"] for site in tr.nodes.values() if site["type"] == "sample")          # [B P]
    return torch.softmax(logp.view(B, P), -1), paths


@pytest.fixture(scope="module", params=[2, 3], ids=["2 vehicles", "3 vehicles"])
def exact(request):
    xhat, veh, vmask, v = crossing_scene(request.param, 5)
    post, paths = brute_force(xhat, veh, vmask, v, PARAMS)
    V = request.param
    r_bf = torch.stack([torch.stack([(post * (paths[:, k, 0] == i)).sum(-1) for i in range(V + 1)], -1)
                        for k in range(4)], 1)                                                   # [B, 4, V+1]
    q0_bf = torch.stack([(post * (paths[:, k, 1] == 0)).sum(-1) for k in range(4)], 1)             # [B, 4]
    return {"data": (xhat, veh, vmask), "v": v, "post": post, "paths": paths, "r": r_bf, "q0": q0_bf, "V": V}


def test_the_test_scene_has_candidates_and_uncertain_posteriors(exact):
    xhat, veh, vmask = exact["data"]
    yv = vehicle_velocities(veh, DT)[:, :, :4].transpose(1, 2)
    inter = interaction(xhat[:, :-1], exact["v"][:, :4], veh[:, :, :4].transpose(1, 2), yv, vmask[:, None], PARAMS)
    n_cand = inter.candidate.sum(-1)                                                             # [B, 4]
    assert (n_cand >= 2).any() and (n_cand == 0).any() and (n_cand == 1).any()
    assert int(((exact["r"] > 0.05) & (exact["r"] < 0.95)).sum()) >= 8
    assert int(((exact["q0"] > 0.05) & (exact["q0"] < 0.95)).sum()) >= 3


def test_exact_marginals_match_brute_force(exact):
    xhat, veh, vmask = exact["data"]
    T = xhat.shape[1]
    present = vmask[..., None].expand(-1, -1, T)
    m = decisions_given_draws(xhat, veh, vehicle_velocities(veh, DT), present, PARAMS, v=exact["v"])
    V = exact["V"]
    assert m.p_attention.shape == (4, 4, V) and m.p_none.shape == m.p_yield.shape == (4, 4)
    torch.testing.assert_close(m.p_attention, exact["r"][..., :V], atol=1e-10, rtol=0)
    torch.testing.assert_close(m.p_none, exact["r"][..., V], atol=1e-10, rtol=0)
    torch.testing.assert_close(m.p_yield, exact["q0"], atol=1e-10, rtol=0)
    torch.testing.assert_close(m.p_attention.sum(-1) + m.p_none, torch.ones(4, 4, dtype=F64))
    torch.testing.assert_close(m.ess, torch.ones(4, dtype=F64))
    # Pyro's own enumeration on osp_model (compute_marginals) gives the same posterior
    model = poutine.condition(osp_model, data=velocity_data(exact["v"][:, :T - 1]))
    marg = TraceEnum_ELBO(max_plate_nesting=1).compute_marginals(model, lambda *a: None, xhat, veh, vmask, PARAMS)
    r = torch.stack([marg[f"r_{t}"].probs for t in range(1, T)], 1)
    torch.testing.assert_close(r, exact["r"], atol=1e-10, rtol=0)


def test_infer_discrete_samples_match_marginals(exact):
    n = 4000
    r, q = sample_discrete(exact["data"], PARAMS, exact["v"], temperature=1, num_samples=n, seed=1)
    assert r.shape == q.shape == (n, 4, 4)
    for freq, p in [(torch.stack([(r == i).double().mean(0) for i in range(exact["V"] + 1)], -1), exact["r"]),
                    ((q == 0).double().mean(0), exact["q0"])]:
        tol = 5 * (p * (1 - p) / n).sqrt() + 1e-9
        assert ((freq - p).abs() <= tol).all(), (freq - p).abs().max()
    # joint (r_t, q_t) of one step matches too (infer_discrete samples jointly, not from the marginals)
    k = 2
    joint = exact["post"].new_zeros(4, exact["V"] + 1, 2)
    for i in range(exact["V"] + 1):
        for j in range(2):
            sel = (exact["paths"][:, k, 0] == i) & (exact["paths"][:, k, 1] == j)
            joint[:, i, j] = exact["post"][:, sel].sum(-1)
            f = ((r[:, :, k] == i) & (q[:, :, k] == j)).double().mean(0)
            assert ((f - joint[:, i, j]).abs() <= 5 * (joint[:, i, j] * (1 - joint[:, i, j]) / n).sqrt() + 1e-9).all()


def test_temperature_zero_is_the_map_path(exact):
    r, q = sample_discrete(exact["data"], PARAMS, exact["v"], temperature=0)
    best = exact["paths"][exact["post"].argmax(-1)]                                               # [B, 4, 2]
    assert torch.equal(r, best[..., 0]) and torch.equal(q, best[..., 1])


def log_prior_v(v, params):
    def normal(x, mu, s):
        return (-0.5 * ((x - mu) / s) ** 2 - math.log(s * math.sqrt(2 * math.pi))).sum(-1)
    return normal(v[:, 0], 0.0, 2.0) + normal(v[:, 1:], v[:, :-1], params.sigma_v).sum(-1)


def test_time_plated_model_equals_osp_model():
    xhat, veh, vmask, v = crossing_scene(3, 6, seed=2)
    T = xhat.shape[1]
    ref = -TraceEnum_ELBO(max_plate_nesting=1).loss(poutine.condition(osp_model, data=velocity_data(v[:, :T - 1])),
                                                    lambda *a, **k: None, xhat, veh, vmask, PARAMS)
    ref_lik = ref - float(log_prior_v(v[:, :T - 1], PARAMS).sum())
    sd = step_data_from_windows(xhat, veh, vmask, PARAMS, v)
    ours = -TraceEnum_ELBO(max_plate_nesting=2).loss(lambda: steps_model(sd, PARAMS), lambda: None)
    assert ours == pytest.approx(ref_lik, rel=1e-12, abs=1e-9)
    ll = step_log_likelihood(sd.anchor, sd.obs, sd.v, sd.veh_pos, sd.veh_vel, sd.veh_mask, PARAMS)      # [T-1, B]
    assert float(ll.sum()) == pytest.approx(ref_lik, rel=1e-12, abs=1e-9)
    # the "joint" latent-v form: one site v [B, 2, T] with the random-walk prior (one more velocity than osp_model)
    vj = torch.cat([v[:, :T - 1], v[:, T - 2:T - 1] + 0.01], 1).transpose(1, 2)                   # [B, 2, T]
    joint = -TraceEnum_ELBO(max_plate_nesting=2).loss(
        poutine.condition(lambda: steps_model(sd, PARAMS, v_mode="joint"), data={"v": vj}), lambda: None)
    extra = float(log_prior_v(vj.transpose(1, 2), PARAMS).sum())
    assert joint == pytest.approx(ref_lik + extra, rel=1e-12, abs=1e-9)
    assert torch.allclose(random_walk_covariance(T, PARAMS.sigma_v), 4.0 + PARAMS.sigma_v**2 * torch.minimum(
        *torch.meshgrid(torch.arange(T, dtype=F64), torch.arange(T, dtype=F64), indexing="ij")))



def test_guide_fit_model_is_the_enumerated_time_plated_model():
    """The guide's fit runs Trace_ELBO on ``collapsed_model`` (r, q summed out by ``step_log_likelihood``): for the
    same guide draws its ELBO and its gradient are TraceEnum_ELBO's on ``osp_steps_model`` with r, q enumerated."""
    import pyro
    import pyro.distributions as dist
    from pyro.infer import Trace_ELBO

    from inference.posterior.guide_proposal import collapsed_model
    xhat, veh, vmask, v = crossing_scene(3, 6, seed=2)
    T = xhat.shape[1]
    sd = step_data_from_windows(xhat, veh, vmask, PARAMS)
    tril = torch.linalg.cholesky(random_walk_covariance(T, PARAMS.sigma_v))
    loc = torch.cat([v, v[:, -1:]], 1).transpose(1, 2).clone().requires_grad_()               # [B, 2, T]
    z = torch.randn(3, *loc.shape, generator=torch.Generator().manual_seed(0), dtype=F64)      # 3 particles
    values = []
    for elbo, model in ((TraceEnum_ELBO(max_plate_nesting=2), lambda: steps_model(sd, PARAMS, v_mode="joint",
                                                                                   prior_scale_tril=tril)),
                        (Trace_ELBO(max_plate_nesting=1), lambda: collapsed_model(sd, PARAMS, tril))):
        def guide(k=0):
            value = loc + 0.01 * z[k]
            with pyro.plate("segments", len(sd), dim=-1):
                pyro.sample("v", dist.Delta(value, event_dim=2))
        loss = sum(elbo.differentiable_loss(model, lambda k=k: guide(k)) for k in range(3))
        values.append((loss, torch.autograd.grad(loss, loc)[0]))
    (a, ga), (b, gb) = values
    assert float(a.detach()) == pytest.approx(float(b.detach()), rel=1e-12, abs=1e-9)
    assert ga.abs().max() > 1.0                                                 # the likelihood pulls on v
    torch.testing.assert_close(ga, gb, rtol=1e-9, atol=1e-9)

# ---------------------------------------------------------------------------------------------------- SVI
TRUTH = SIMULATION_PARAMS.replace(sigma_x=0.01)
START = TRUTH.replace(u=(1.0,) * 7, beta=(0.0,) * 26, sigma_v=0.0027)


def p_continue_rms(params, data) -> float:
    """RMS of P(continue | candidate) fitted vs true, over every candidate of the SVI steps (their features)."""
    sd = data.steps
    out = []
    for p in (params, TRUTH):
        u, beta = p.tensors()
        inter = interaction(sd.anchor, sd.v, sd.veh_pos, sd.veh_vel, sd.veh_mask, TRUTH, u=u, beta=beta)
        out.append(inter.log_continue.exp()[inter.candidate])
    return float(((out[0] - out[1]) ** 2).mean().sqrt())


@pytest.fixture(scope="module")
def svi_runs():
    runs = {}
    for n in (40, 160):
        scene = simulate_scene(n_clips=max(1, n // 20), pedestrians_per_clip=min(n, 20), params=TRUTH, seed=1)
        data = prepare_data(scene.table, START)
        res = fit_svi(scene.table, START, data=data, progress=False, seed=0)
        runs[n] = (scene, data, res)
    return runs


def test_svi_data_are_the_block_descents(svi_runs):
    scene, data, _ = svi_runs[40]
    tracks = make_tracks(scene.table, START.dt)
    steps = estimate_candidates(tracks, START)
    used, _ = exclusions(tracks, steps)
    c = data.counts
    assert c["pedestrians_used"] == int(used.sum()) and c["pedestrians_total"] == len(tracks)
    sub = tracks.select(used)
    st = estimate_candidates(sub, START)
    sm = smooth(sub, st, st.valid & (st.n_cand == 0), START.sigma_x)
    assert data.sigma_v == pytest.approx(sm.sigma_v, rel=1e-12)
    sd, m = data.steps, data.steps.step_mask
    ped, t = sd.ped[None].expand_as(m)[m], sd.t_index[m]
    torch.testing.assert_close(sd.anchor[m], sub.pos[ped, t])
    torch.testing.assert_close(sd.obs[m], sub.pos[ped, t + 1])
    torch.testing.assert_close(sd.v[m], sm.v[ped, t])
    # every step in the segments has a candidate (model rule at the smoothed v); their number is reported
    inter = interaction(sd.anchor, sd.v, sd.veh_pos, sd.veh_vel, sd.veh_mask, START)
    assert inter.any_candidate[m].all() and not inter.any_candidate[~m].any()
    assert c["frames_in_segments"] == c["frames_model_candidates"] == int(m.sum())
    # use_all keeps the pedestrians with several candidates, which the pseudo-likelihood drops
    more = prepare_data(scene.table, START, use_all=True)
    n_multi = c["excluded_by_reason"].get(next(r for r in c["excluded_by_reason"] if r.startswith("more")), 0) \
        if c["excluded_by_reason"] else 0
    assert more.counts["pedestrians_used"] == c["pedestrians_used"] + n_multi
    assert n_multi > 0 and more.counts["max_vehicles_per_step"] >= 2


def test_svi_map_recovers_the_truth_better_with_more_data(svi_runs):
    ut, _ = TRUTH.tensors()
    err = {}
    for n, (_, data, res) in svi_runs.items():
        u = torch.tensor(res.params.u, dtype=F64)
        assert all(-1.0 < x < 1.0 for x in res.params.u)
        err[n] = {"u_inner": float(((u - ut)[:5] ** 2).mean().sqrt()), "u_max": float((u - ut).abs().max()),
                  "p": p_continue_rms(res.params, data)}
        rec = res.record
        assert rec["epochs"] == len(rec["elbo"]) == len(rec["seconds_per_epoch"]) > 0
        assert rec["counts"]["pedestrians_used"] > 0 and rec["counts"]["frames_in_segments"] > 0
        assert math.isfinite(rec["final_elbo"]) and rec["final_elbo"] > rec["elbo"][0]
        json.loads(res.params.to_json())                                  # JSON-savable, provenance included
        assert res.params.extra["counts"] == rec["counts"]
    big, small = err[160], err[40]
    assert big["u_inner"] < 0.02 and big["u_max"] < 0.1 and big["p"] < 0.1, err
    assert big["u_inner"] < small["u_inner"] and big["p"] < small["p"], err


def test_differenced_observation_noise_recovers_better(svi_runs):
    """sqrt(2) sigma_x (the sd of a difference of two noisy positions) in the anchored likelihood: closer to the
    truth than the model's sigma_x on the same data (see the module docstring)."""
    scene, data, default = svi_runs[160]
    res = fit_svi(scene.table, START, data=data, progress=False, seed=0, obs_noise="differenced")
    assert res.params.sigma_x == START.sigma_x and res.record["obs_noise"] == "differenced"
    ut, _ = TRUTH.tensors()
    u, u0 = torch.tensor(res.params.u, dtype=F64), torch.tensor(default.params.u, dtype=F64)
    assert p_continue_rms(res.params, data) < p_continue_rms(default.params, data)
    assert (u - ut).abs().max() < (u0 - ut).abs().max()


def test_svi_normal_gives_ordered_quantiles_inside_the_box(svi_runs):
    scene, data, _ = svi_runs[40]
    res = fit_svi(scene.table, START, data=data, method="svi-normal", epochs=20, progress=False)
    lo, mid, hi = res.posterior["u"]
    assert all(-1.0 < a <= b <= c < 1.0 for a, b, c in zip(lo, mid, hi))
    assert res.params.u == pytest.approx(tuple(mid), abs=1e-12)
    assert "posterior_quantiles_5_50_95" in res.params.extra


def test_latent_v_option_runs(svi_runs):
    scene, _, _ = svi_runs[40]
    res = fit_svi(scene.table, START, latent_v=True, epochs=3, batch_size=16, progress=False)
    assert res.record["latent_v"] and res.record["counts"]["segment_length"] > 16
    assert all(-1.0 < x < 1.0 for x in res.params.u)


# ---------------------------------------------------------------------------------------------------- osp-guide
def test_vectorised_pareto_k_matches_pyro():
    g = torch.Generator().manual_seed(0)
    lw = torch.randn(6, 200, generator=g, dtype=F64) * torch.tensor([0.3, 1.0, 2.0, 3.0, 0.1, 5.0], dtype=F64)[:, None]
    ours = pareto_k(lw)
    for b in range(len(lw)):
        s = torch.sort(lw[b] - lw[b].max()).values
        cut = max(math.log(1e-15), float(s[-int(math.ceil(min(0.2 * 200, 3 * math.sqrt(200)))) - 1]))
        tail = s[s > cut]
        k, _ = fit_generalized_pareto(tail.exp() - math.exp(cut))
        assert float(ours[b]) == pytest.approx(k, abs=1e-9)
    assert torch.isnan(pareto_k(torch.zeros(2, 100, dtype=F64))).all()      # equal weights: no tail


def test_kalman_velocity_posterior_mean_is_the_smoother():
    scene = simulate_scene(n_clips=1, pedestrians_per_clip=4, clip_seconds=12.0, track_seconds=(9.0, 10.0), seed=3)
    w = make_windows(scene.table)
    mean, cov = kalman_velocity_posterior(w.observed, SIMULATION_PARAMS)
    i = torch.arange(w.n_obs, dtype=F64)
    C = 4.0 + SIMULATION_PARAMS.sigma_v**2 * torch.minimum(i[:, None], i[None, :])
    H = torch.eye(w.n_obs, dtype=F64)[:-1]
    R = (SIMULATION_PARAMS.sigma_x / SIMULATION_PARAMS.dt) ** 2
    y = (w.observed[:, 1:] - w.observed[:, :-1]).to(F64) / SIMULATION_PARAMS.dt             # [B, T-1, 2]
    gain = C @ H.T @ torch.linalg.inv(H @ C @ H.T + R * torch.eye(w.n_obs - 1, dtype=F64))     # [T, T-1]
    torch.testing.assert_close(mean, torch.einsum("ij,bjc->bic", gain, y), atol=1e-8, rtol=0)
    torch.testing.assert_close(cov, C - gain @ H @ C)


def test_osp_guide_predictor_interface():
    scene = simulate_scene(n_clips=1, pedestrians_per_clip=12, clip_seconds=14.0, track_seconds=(9.0, 11.0), seed=4)
    w = make_windows(scene.table)
    w = w.select(torch.arange(0, len(w), max(1, len(w) // 12)))
    K = 60                                                                # PSIS needs >= 10 tail draws: K >= 50
    fn, cfg, p = get_predictor("osp-guide", PredictConfig(n_samples=K, options={"guide_steps": 20}),
                           SIMULATION_PARAMS)
    assert fn is predict_guide and p is SIMULATION_PARAMS
    pred = fn(w, p, cfg)
    B = len(w)
    assert pred.samples.shape == (B, K, w.n_pred, 2) and pred.weights.shape == (B, K)
    torch.testing.assert_close(pred.weights.sum(-1), torch.ones(B, dtype=pred.weights.dtype))
    assert torch.isfinite(pred.samples).all() and (pred.ess >= 1 - 1e-9).all() and (pred.ess <= K + 1e-9).all()
    info = pred.info
    assert info["n_windows"] == B and 0 < info["guide_windows"] <= B
    k = info["pareto_k"]
    assert int(torch.isfinite(k).sum()) == info["pareto_k_n"] > 0
    # windows with no possible candidate: the proposal is the exact posterior, so the weights are equal
    exact = ~torch.isfinite(k)
    if exact.any():
        torch.testing.assert_close(pred.weights[exact], torch.full_like(pred.weights[exact], 1 / K))
    # deterministic given the seed
    again = fn(w, SIMULATION_PARAMS, cfg)
    assert torch.equal(again.samples, pred.samples) and torch.equal(again.weights, pred.weights)
    classes = SIMULATION_PARAMS.replace(velocity_scales=(1.0, 2.0), scale_probs=(0.5, 0.5))   # no scale class there
    with pytest.raises(ValueError, match="osp-guide: the per-window guide .* 2 scale classes; use osp"):
        fn(w, classes, cfg)


@pytest.mark.parametrize("forward", ["posterior-mean", "sample"])
def test_osp_guide_is_keyed_per_window(forward):
    """A window's samples and weights are the same predicted alone, within a batch or in another order: all its
    random numbers (proposal, guide-fit particles, forward innovations and decisions) come from its keyed bank
    rows, and its guide fit does not interact with the other windows'."""
    scene = simulate_scene(n_clips=1, pedestrians_per_clip=12, clip_seconds=14.0, track_seconds=(9.0, 11.0), seed=4)
    w = make_windows(scene.table)
    w = w.select(torch.arange(0, len(w), max(1, len(w) // 10)))
    cfg = PredictConfig(n_samples=50, options={"guide_steps": 15, "forward": forward})
    batch = predict_guide(w, SIMULATION_PARAMS, cfg)
    perm = torch.randperm(len(w), generator=torch.Generator().manual_seed(0))
    assert not torch.equal(perm, torch.arange(len(w)))
    shuffled = predict_guide(w.select(perm), SIMULATION_PARAMS, cfg)
    torch.testing.assert_close(shuffled.samples, batch.samples[perm], atol=1e-9, rtol=0)
    torch.testing.assert_close(shuffled.weights, batch.weights[perm], atol=1e-9, rtol=0)
    fitted = torch.isfinite(batch.info["pareto_k"]).nonzero().squeeze(-1)
    assert len(fitted) >= 2                               # the windows below went through the guide fit
    for i in fitted[:2].tolist():
        alone = predict_guide(w.select(torch.tensor([i])), SIMULATION_PARAMS, cfg)
        assert alone.info["guide_windows"] == 1
        torch.testing.assert_close(alone.samples[0], batch.samples[i], atol=1e-9, rtol=0)
        torch.testing.assert_close(alone.weights[0], batch.weights[i], atol=1e-9, rtol=0)
    # the noise does depend on the seed and differs between windows
    other = predict_guide(w.select(fitted[:1]), SIMULATION_PARAMS, replace(cfg, seed=1))
    assert (other.samples[0] - batch.samples[fitted[0]]).abs().max() > 1e-3
    assert not torch.allclose(batch.samples[fitted[0]], batch.samples[fitted[1]])
    if forward == "posterior-mean":       # one velocity per window, equal weights; the ESS is the weights' own
        torch.testing.assert_close(batch.weights, torch.full_like(batch.weights, 1 / 50))
        assert (batch.ess[fitted] < 50 - 1e-6).all()
        # a sample that never yields moves at the shared velocity: its first step is the same for all of them
        step = batch.samples[:, :, 0] - w.observed[:, -1, None].to(batch.samples.dtype)        # [B, K, 2]
        assert (step - step.median(1, keepdim=True).values).abs().amax((1, 2)).min() < 1e-12


@pytest.mark.parametrize("forward", ["sample", "posterior-mean"])
def test_osp_guide_futures_are_the_kalman_predictive_without_vehicles(forward):
    """Without vehicles the model is linear-Gaussian: osp-guide's futures must be the closed-form Kalman
    predictive of ``x_{29+s} = xhat_29 + dt (s v_29 + sigma_v sum_{m<s} (s - m) eps_m)``, i.e. mean
    ``xhat_29 + dt s m_29`` and per-axis variance ``dt^2 (s^2 P_29 + sigma_v^2 sum_{m=1}^{s-1} m^2)`` for
    ``"sample"``, and every sample at that mean for ``"posterior-mean"`` (the estimate is exact with equal
    weights). Guards the route's forward (time origin, start, v at the last observed step, the walk's sd)."""
    from inference.lab.prior import prior_windows
    params = SIMULATION_PARAMS.replace(sigma_v=0.05)        # the walk's spread comparable to v_29's posterior's
    w, _ = prior_windows(params, 3, seed=1, with_vehicles=False)
    K = 4000
    pred = predict_guide(w, params, PredictConfig(n_samples=K, options={"forward": forward}))
    torch.testing.assert_close(pred.weights, torch.full_like(pred.weights, 1 / K))
    mean, cov = kalman_velocity_posterior(w.observed, params)                      # [B, T, 2], [T, T]
    dt, sv = params.dt, params.sigma_v
    s = torch.arange(1, w.n_pred + 1, dtype=F64)                                    # [n_pred]
    exact_mean = w.observed[:, -1, None].to(F64) + dt * s[:, None] * mean[:, None, -1]   # [B, n_pred, 2]
    walk = torch.cat([torch.zeros(1, dtype=F64), (torch.arange(1, w.n_pred, dtype=F64) ** 2).cumsum(0)])
    exact_var = dt**2 * (s**2 * cov[-1, -1] + sv**2 * walk)                          # [n_pred]
    x = pred.samples.to(F64)                                                        # [B, K, n_pred, 2]
    if forward == "posterior-mean":
        torch.testing.assert_close(x, exact_mean[:, None].expand_as(x), atol=1e-9, rtol=0)
        return
    se = (exact_var / K).sqrt()[None, :, None]
    z = (x.mean(1) - exact_mean) / se
    assert z.abs().max() < 4.5, z.abs().max()                # 3 windows x 50 steps x 2 axes, correlated in s
    ratio = x.var(1) / exact_var[None, :, None]                                     # sd of the ratio ~ sqrt(2 / K)
    assert (ratio - 1).abs().max() < 5 * math.sqrt(2 / K), ratio


def test_osp_guide_without_fit_is_osp_without_refinement():
    """With ``guide_steps: 0`` osp-guide is osp's q = 1 Kalman proposal without osp's gain-h refinement
    (``refine_fraction: 0``): on prior-predictive windows with vehicles, where both keep a good ESS, their
    weighted predictive means at 5 s agree within the Monte Carlo error (mean z^2 ~ 1), and so do their spreads:
    the two forwards (``osp_model`` run forward, ``sampling.forward``) are one model's."""
    from inference.lab.prior import prior_windows
    from osp_pyro.params import get_params
    params = get_params("anderson2020-ind")
    w, _ = prior_windows(params, 20, seed=0)
    cfg = PredictConfig(n_samples=1000)
    moments = []
    for route, opts in (("osp", {"refine_fraction": 0.0}), ("osp-guide", {"forward": "sample", "guide_steps": 0})):
        fn, c, p = get_predictor(route, cfg, params)
        pred = fn(w, p, c.with_options(**opts))
        x, wt = pred.samples[:, :, -1].to(F64), pred.weights.to(F64)[..., None]      # [B, K, 2], [B, K, 1]
        m = (wt * x).sum(1)
        moments.append((m, (wt * (x - m[:, None]) ** 2).sum(1), pred.ess.to(F64)))
    (m0, v0, e0), (m1, v1, e1) = moments
    ok = (e0 > 300) & (e1 > 300) & w.vehicle_mask[w.scene].any(-1)
    assert int(ok.sum()) >= 10
    z = (m0 - m1)[ok] / (v0 / e0[:, None] + v1 / e1[:, None])[ok].sqrt()
    assert float((z**2).mean()) < 2.0 and z.abs().max() < 4.5, z
    sd_ratio = (v1[ok] / v0[ok]).sqrt()
    assert (sd_ratio - 1).abs().max() < 0.25 and abs(float(sd_ratio.mean()) - 1) < 0.05, sd_ratio


# ---------------------------------------------------------------------------------------------------- routes / CV
def test_crossval_fits_each_fold_by_the_chosen_route():
    """``crossval_params(fit_method=...)``: every fold fitted on the other folds' clips only, by the chosen route,
    on the block descent's pedestrians (use_all: more), with seconds and counts recorded per fold."""
    from inference.evaluation.crossval import crossval_params, fold_summary, folds
    from inference.fit.routes import fit_route
    scene = simulate_scene(n_clips=4, pedestrians_per_clip=8, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=5)
    w = make_windows(scene.table)
    fl = folds(w, k=2, seed=0)
    out = {}
    for method, use_all in (("block-descent", False), ("svi-map", False), ("svi-map", True)):
        kw = {"restarts": 1} if method == "block-descent" else {"epochs": 3}
        out[method, use_all] = crossval_params(scene.table, 2, fold_list=fl, fit_method=method, use_all=use_all, **kw)
    for (method, _use_all), by_clip in out.items():
        s = fold_summary(by_clip)
        assert s["fold"].tolist() == [0, 1] and (s["fit_method"] == method).all() and (s["fit_seconds"] > 0).all()
        for f, test in enumerate(fl):
            p = by_clip[test[0]]
            # one fit per fold (each clip then at its own site's table: simulated clips are their own sites)
            assert all(by_clip[c].u == p.u and by_clip[c].beta == p.beta for c in test)
            assert set(p.extra["data"]["clips"]).isdisjoint(test)           # the fit never saw a test clip
            assert p.extra["crossval"]["fold"] == f
    bd, svi, svi_all = (fold_summary(out[m]) for m in out)
    # same data preparation: SVI uses exactly the block descent's pedestrians, use_all at least as many
    assert svi["pedestrians_used"].tolist() == bd["pedestrians_used"].tolist()
    assert (svi_all["pedestrians_used"] >= svi["pedestrians_used"]).all()
    assert (svi_all["pedestrians_used"] > svi["pedestrians_used"]).any()
    assert (svi["pedestrians_total"] == bd["pedestrians_total"]).all()
    # one fold by hand gives the same parameters (the route is deterministic given the seed)
    fold0 = out["svi-map", False][fl[0][0]]
    again = fit_route(scene.table, "svi-map", clips=fold0.extra["crossval"]["train_clips"], epochs=3)
    assert again.params.u == fold0.u and again.params.beta == fold0.beta
    with pytest.raises(ValueError, match="use_all needs an SVI route"):
        fit_route(scene.table, "block-descent", use_all=True)
