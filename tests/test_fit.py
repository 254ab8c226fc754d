"""Tests for inference.fit (the paper's pseudo-likelihood training) and inference.evaluation.crossval.

(a) parameter recovery on scenes simulated from known parameters (osp_pyro.simulate); (b) the objective never
increases across block updates; (c) the box-constrained ridge LS against scipy.optimize.lsq_linear; (d) the
logistic regression against a scipy.optimize.minimize reference; (e) exclusion counting on a hand-built
scene; plus the Kalman step against the position-velocity model, the l_c design against osp_pyro.interaction,
and the cross-validation folds.
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.optimize import lsq_linear, minimize

from inference import kalman
from inference.evaluation.crossval import evaluate_crossval, folds
from inference.fit.block_descent import block_descent, fit
from inference.fit.tracks import REASON_MULTI, REASON_NO_FREE, REASON_SINGLE, estimate_candidates, make_tracks, smooth
from inference.optim import box_qp, box_ridge_ls, logistic_objective, logistic_ridge
from osp_pyro.data.table import finish
from osp_pyro.interaction import interaction
from osp_pyro.params import OSPParams
from osp_pyro.simulate import SIMULATION_PARAMS, simulate_scene

pytestmark = pytest.mark.usefixtures("one_thread")

f64 = torch.float64


# --------------------------------------------------------------------------------------
# (a) parameter recovery
# --------------------------------------------------------------------------------------

# The simulator's ground truth, with the observation noise at 1 cm (the DUT tracks' own jitter is ~5 mm).
# At the paper's sigma_x = 5 cm a step's observed velocity has noise sd 0.7 m/s per axis, the per-step yield
# evidence is weak (SNR ~0.4) and for some seeds the best l_c found is a collapsed basin (u ~ 0), so that
# regime is not a consistency test of the implementation.
TRUTH = SIMULATION_PARAMS.replace(sigma_x=0.01)
START = TRUTH.replace(u=(1.0,) * 7, beta=(0.0,) * 26, sigma_v=0.0027)   # nothing of the truth but the settings
INNER = slice(0, 5)          # f_u nodes 0-4 m (truth <= 0.8: yielding visibly slows the pedestrian)


def true_q(scene, result) -> torch.Tensor:
    """The simulator's q for every row of the fit's design (step s -> s + 1 is the latent row of frame s + 1)."""
    d, idx = result.design, result.tracks.index
    rows = pd.DataFrame({"clip": idx["clip"].to_numpy()[d.ped.numpy()],
                         "agent_id": idx["agent_id"].to_numpy()[d.ped.numpy()],
                         "frame": idx["first_frame"].to_numpy()[d.ped.numpy()] + d.step.numpy() + 1})
    q = rows.merge(scene.latent[["clip", "agent_id", "frame", "q"]], on=["clip", "agent_id", "frame"],
                   how="left", validate="one_to_one")["q"].to_numpy()
    return torch.from_numpy(q == 1)


def recovery(n_peds: int, seed: int, truth: OSPParams = TRUTH) -> dict:
    """Simulate ``n_peds`` pedestrians from ``truth``, fit from ``START``, and measure the errors."""
    scene = simulate_scene(n_clips=max(1, n_peds // 20), pedestrians_per_clip=min(n_peds, 20), params=truth,
                           seed=seed)
    res = fit(scene.table, truth.replace(u=(1.0,) * 7, beta=(0.0,) * 26, sigma_v=0.0027), restarts=5, seed=seed,
              progress=False)
    u, beta = res.params.tensors()
    ut, bt = truth.tensors()
    d = res.design
    oracle_beta, _ = logistic_ridge(d.Z, true_q(scene, res), truth.alpha_beta)
    p_true = torch.sigmoid(d.Z @ bt)
    w = d.Z[:, 1:].sum(0) / len(d)                      # data mass at each grid node
    node_err = (beta[0] + beta[1:]) - (bt[0] + bt[1:])  # f_beta at the nodes (bias included)
    return {
        "res": res,
        "u_rms": float(((u - ut) ** 2).mean().sqrt()),
        "u_rms_inner": float(((u - ut)[INNER] ** 2).mean().sqrt()),
        "u_rms_weighted": float((d.A.sum(0) / len(d) * (u - ut) ** 2).sum().sqrt()),
        "u_max_err": float((u - ut).abs().max()),
        "sigma_v_rel": abs(res.params.sigma_v / truth.sigma_v - 1),
        "beta_logit_rms": float((w * node_err**2).sum().sqrt()),
        "p_rms": float(((torch.sigmoid(d.Z @ beta) - p_true) ** 2).mean().sqrt()),
        "p_rms_oracle_q": float(((torch.sigmoid(d.Z @ oracle_beta) - p_true) ** 2).mean().sqrt()),
    }


def _mean(runs, key):
    return sum(r[key] for r in runs) / len(runs)


@pytest.fixture(scope="module")
def small():
    return [recovery(40, seed=s) for s in (1, 3)]


@pytest.fixture(scope="module")
def large():
    return [recovery(320, seed=s) for s in (1, 3)]


def test_recovery_improves_with_more_pedestrians(small, large):
    # sigma_v: the error shrinks with the number of pedestrians (mean over two scenes per size).
    assert _mean(large, "sigma_v_rel") < _mean(small, "sigma_v_rel")
    assert all(r["sigma_v_rel"] < 0.03 for r in large), [r["res"].params.sigma_v for r in large]
    # f_u: where yielding visibly slows the pedestrian (nodes 0-4 m) the fit is close to the truth and does not
    # get worse with more data; every node within 0.2. (At 5-6 m, f_u ~ 1, yielding and continuing look alike
    # and the hard per-step choice of q biases f_u down by ~0.1: a floor that more data does not remove.)
    assert _mean(large, "u_rms_inner") < 0.02
    assert _mean(large, "u_rms_inner") < _mean(small, "u_rms_inner") + 0.005
    assert all(r["u_max_err"] < 0.2 for r in large)
    # f_beta: given the true q, the logistic step on these features recovers the truth, better with more data ...
    assert _mean(large, "p_rms_oracle_q") < _mean(small, "p_rms_oracle_q")
    assert all(r["p_rms_oracle_q"] < 0.03 for r in large)
    # ... but with q chosen by the hard per-step argmin (the paper's block descent) P(continue) is pulled toward
    # 0 / 1 where most steps yield: a bias that does not shrink with N (reported, not hidden). Bound it.
    assert all(r["p_rms"] < 0.15 for r in large)


def test_recovery_counts_and_result(large):
    res = large[0]["res"]
    c = res.counts
    assert c["pedestrians_used"] + c["pedestrians_excluded"] == c["pedestrians_total"] == 320
    assert sum(c["excluded_by_reason"].values()) == c["pedestrians_excluded"] == len(res.excluded)
    assert c["frames_in_Q"] + c["frames_not_in_Q"] == c["frames_total"]
    assert c["frames_not_in_Q"] == len(res.design) > 0
    assert res.converged and res.n_iter >= 2
    assert len(res.restarts) == 5 and res.objective_history[-1] == min(r["objective"] for r in res.restarts)
    p = res.params
    assert all(-1.0 <= x <= 1.0 for x in p.u)
    assert p.extra["counts"] == c and p.extra["objective"] == res.objective_history[-1]
    assert '"u"' in p.to_json()


# --------------------------------------------------------------------------------------
# (b) the objective never increases
# --------------------------------------------------------------------------------------

def test_objective_never_increases(small, large):
    for res in (small[0]["res"], large[0]["res"]):
        h = res.objective_history
        assert all(b <= a + 1e-10 * abs(a) for a, b in zip(h, h[1:])), h
        d = res.design
        g = torch.Generator().manual_seed(0)
        for p_yield in (0.2, 0.8):
            run = block_descent(d, torch.rand(len(d), generator=g, dtype=f64) >= p_yield, TRUTH.alpha_u,
                                TRUTH.alpha_beta)
            assert all(b <= a + 1e-10 * abs(a) for a, b in zip(run.history, run.history[1:]))
            assert run.converged


# --------------------------------------------------------------------------------------
# (c) box-constrained ridge least squares
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(40))
def test_box_ridge_ls_matches_lsq_linear(seed):
    g = torch.Generator().manual_seed(seed)
    n = 7
    m = int(torch.randint(2, 60, (1,), generator=g))
    A = torch.randn(m, n, generator=g, dtype=f64) * float(torch.rand(1, generator=g, dtype=f64) * 3 + 0.1)
    b = torch.randn(m, generator=g, dtype=f64) * [0.3, 3.0, 30.0][seed % 3]      # often outside the box
    alpha = 1 / 400
    x, info = box_ridge_ls(A, b, alpha)
    Aa = np.vstack([A.numpy(), math.sqrt(alpha) * np.eye(n)])
    ba = np.concatenate([b.numpy(), np.zeros(n)])
    ref = lsq_linear(Aa, ba, bounds=(-1.0, 1.0), method="bvls", tol=1e-14, lsmr_tol=None)
    np.testing.assert_allclose(x.numpy(), ref.x, atol=1e-8)
    assert info.kkt_residual < 1e-10
    # active bounds exactly +-1
    active = np.abs(ref.x) > 1 - 1e-7
    assert set(x.numpy()[active].tolist()) <= {-1.0, 1.0}
    assert info.n_lower + info.n_upper == int(active.sum())
    unconstrained = torch.linalg.solve(A.T @ A + alpha * torch.eye(n, dtype=f64), A.T @ b)
    if (unconstrained.abs() > 1).any():
        assert info.n_lower + info.n_upper > 0


def test_box_qp_kkt_from_any_start():
    g = torch.Generator().manual_seed(1)
    M = torch.randn(7, 7, generator=g, dtype=f64)
    H = M @ M.T + 0.01 * torch.eye(7, dtype=f64)
    q = torch.randn(7, generator=g, dtype=f64) * 20
    x_ref, _ = box_qp(H, q)
    for start in (torch.ones(7, dtype=f64), -torch.ones(7, dtype=f64), torch.randn(7, generator=g, dtype=f64)):
        x, info = box_qp(H, q, x0=start)
        assert torch.allclose(x, x_ref, atol=1e-12) and info.kkt_residual < 1e-10


# --------------------------------------------------------------------------------------
# (d) logistic regression
# --------------------------------------------------------------------------------------

def _numpy_logistic(Z, t, alpha):
    def f(b):
        m = Z @ b
        return float(np.sum(t * np.logaddexp(0, -m) + (1 - t) * np.logaddexp(0, m)) + alpha * b @ b)

    def grad(b):
        m = Z @ b
        return Z.T @ (1 / (1 + np.exp(-m)) - t) + 2 * alpha * b
    return f, grad


@pytest.mark.parametrize("seed", range(6))
def test_logistic_ridge_matches_scipy(seed):
    g = torch.Generator().manual_seed(seed)
    N = 400
    from osp_pyro.functions import risk_basis
    Z = risk_basis(torch.rand(N, generator=g, dtype=f64) * 2.0 - 0.2, torch.rand(N, generator=g, dtype=f64) * 2.0 - 0.2)
    truth = torch.randn(26, generator=g, dtype=f64) * 3
    if seed % 2:
        t = torch.rand(N, generator=g, dtype=f64) < torch.sigmoid(Z @ truth)            # hard labels
    else:
        t = torch.rand(N, generator=g, dtype=f64)                                       # soft labels
    alpha = 1 / 100
    beta, info = logistic_ridge(Z, t, alpha)
    f, grad = _numpy_logistic(Z.numpy(), t.double().numpy(), alpha)
    ref = minimize(f, np.zeros(26), jac=grad, method="BFGS", options={"gtol": 1e-11, "maxiter": 20000})
    np.testing.assert_allclose(beta.numpy(), ref.x, atol=1e-6)
    assert info.converged and info.grad_norm < 1e-9
    assert float(logistic_objective(Z, t, beta, alpha)) <= ref.fun + 1e-9


# --------------------------------------------------------------------------------------
# (e) exclusions on a hand-built scene
# --------------------------------------------------------------------------------------

def hand_scene(noise: float = 0.01) -> pd.DataFrame:
    """Vehicles on the line y = 0 heading +x at 5 m/s: #1 for frames 0-60, #2 (10 m behind) for frames 30-60.

    * ped 10 (frames 0-29): at (50, -3) walking +y at 0.2 m/s, always in front of #1 within 6 m and moving
      toward its line: a candidate at every step, no interaction-free step.
    * ped 11 (frames 30-59): at (10, -3) walking +y: in front of both vehicles: |R̂| = 2.
    * ped 12 (frames 0-40): far away, walking parallel: interaction-free throughout.
    * ped 13 (frames 0-29): from (10, -8) walking +y at 1.4 m/s: free steps, then one candidate.
    * ped 14: a single frame.
    """
    rng = np.random.default_rng(0)
    dt = 0.1
    rows = []

    def agent(aid, kind, frames, x0, v):
        f = np.asarray(frames)
        xy = np.asarray(x0)[None] + (f - f[0])[:, None] * dt * np.asarray(v)[None]
        if kind == "pedestrian":
            xy = xy + noise * rng.standard_normal(xy.shape)
        rows.append(pd.DataFrame({"clip": "hand", "frame": f, "t": f * dt, "agent_id": aid, "agent_type": kind,
                                  "x": xy[:, 0], "y": xy[:, 1]}))

    agent(1, "vehicle", range(0, 61), (-30.0, 0.0), (5.0, 0.0))
    agent(2, "vehicle", range(30, 61), (-25.0, 0.0), (5.0, 0.0))
    agent(10, "pedestrian", range(0, 30), (50.0, -3.0), (0.0, 0.2))
    agent(11, "pedestrian", range(30, 60), (10.0, -3.0), (0.0, 0.2))
    agent(12, "pedestrian", range(0, 41), (0.0, 50.0), (1.3, 0.0))
    agent(13, "pedestrian", range(0, 30), (10.0, -8.0), (0.0, 1.4))
    agent(14, "pedestrian", [5], (0.0, 30.0), (0.0, 0.0))
    return finish(rows, "hand scene")


def test_exclusions_counted_on_hand_scene():
    table = hand_scene()
    res = fit(table, restarts=2, progress=False)
    c = res.counts
    assert c["pedestrians_total"] == 5
    assert c["pedestrians_used"] == 2 and c["pedestrians_excluded"] == 3
    assert c["excluded_by_reason"] == {REASON_SINGLE: 1, REASON_MULTI: 1, REASON_NO_FREE: 1}
    ex = res.excluded.set_index("agent_id")["reason"].to_dict()
    assert ex == {10: REASON_NO_FREE, 11: REASON_MULTI, 14: REASON_SINGLE}
    assert c["excluded_no_free_step"] == ["hand:10"]
    assert sorted(res.tracks.index["agent_id"]) == [12, 13]
    assert c["pedestrians_with_interaction"] == 1 and c["frames_not_in_Q"] > 0 and c["frames_in_Q"] > 0
    assert c["frames_total"] == (41 - 1) + (30 - 1)
    assert math.isfinite(res.params.sigma_v) and res.converged


def test_tracks_pair_vehicles_at_the_same_frames():
    tracks = make_tracks(hand_scene(noise=0.0))
    pos, vel, present = tracks.dense_vehicles()
    row = int(np.flatnonzero(tracks.index["agent_id"].to_numpy() == 11)[0])        # frames 30-59
    assert tracks.index.loc[row, "first_frame"] == 30 and tracks.index.loc[row, "length"] == 30
    assert present[row, :, :30].all()                         # both vehicles present at every frame of ped 11
    torch.testing.assert_close(pos[row, 0, 0], torch.tensor([-30.0 + 30 * 0.5, 0.0], dtype=f64))
    torch.testing.assert_close(pos[row, 1, 0], torch.tensor([-25.0, 0.0], dtype=f64))
    torch.testing.assert_close(vel[row, 1, 0], torch.tensor([5.0, 0.0], dtype=f64))   # first frame: repeats the second
    row10 = int(np.flatnonzero(tracks.index["agent_id"].to_numpy() == 10)[0])
    assert present[row10, 0, :30].all() and not present[row10, 1].any()


def test_design_agrees_with_interaction_module():
    table = hand_scene()
    res = fit(table, restarts=1, progress=False)
    d, tracks, p = res.design, res.tracks, res.params
    u, beta = p.tensors()
    steps = estimate_candidates(tracks, p)
    k = steps.cand_pair[d.ped, d.step]
    inter = interaction(tracks.pos[d.ped, d.step], d.v, tracks.veh_pos[k][:, None], tracks.veh_vel[k][:, None],
                        torch.ones(len(d), 1, dtype=torch.bool), p)
    torch.testing.assert_close(inter.log_continue[:, 0], torch.nn.functional.logsigmoid(d.Z @ beta))
    torch.testing.assert_close(inter.influence[:, 0], d.A @ u)


# --------------------------------------------------------------------------------------
# The Kalman step
# --------------------------------------------------------------------------------------

def test_differenced_smoother_equals_position_velocity_model_without_interactions():
    """With every step in Q the differenced model is the position-velocity model: same ML sigma_v."""
    g = torch.Generator().manual_seed(0)
    B, T, sv, sx, dt = 60, 80, 0.02, 0.05, 0.1
    v = torch.cumsum(torch.randn(B, T, 2, generator=g, dtype=f64) * sv, 1) + torch.randn(B, 1, 2, generator=g, dtype=f64)
    x = torch.cumsum(v * dt, 1)
    xhat = x + sx * torch.randn(B, T, 2, generator=g, dtype=f64)
    table = pd.concat([pd.DataFrame({"clip": "rw", "frame": np.arange(T), "t": np.arange(T) * dt, "agent_id": b,
                                     "agent_type": "pedestrian", "x": xhat[b, :, 0].numpy(),
                                     "y": xhat[b, :, 1].numpy()}) for b in range(B)])
    tracks = make_tracks(finish([table], "random walks"))
    steps = estimate_candidates(tracks, OSPParams())
    q = steps.valid & (steps.n_cand == 0)
    assert q.all()
    ours = smooth(tracks, steps, q, sx)
    ref = kalman.fit_sigma_v(tracks.pos, tracks.mask, sx, dt, method="ml", tol=1e-7)
    assert abs(ours.sigma_v / ref.sigma_v - 1) < 1e-3, (ours.sigma_v, ref.sigma_v)
    sm = kalman.rts_smoother(kalman.position_velocity_model(sx, ours.sigma_v, dt), tracks.pos, tracks.mask)
    torch.testing.assert_close(ours.v, sm.mean[:, :-1, :, 1], atol=2e-3, rtol=0)


# --------------------------------------------------------------------------------------
# Cross-validation
# --------------------------------------------------------------------------------------

def test_folds_partition_and_balance():
    w = pd.Series({f"c{i:02d}": n for i, n in enumerate([500, 40, 300, 300, 120, 80, 60, 10, 0, 220])})
    for seed in (0, 1, 2):
        F = folds(w, k=3, seed=seed)
        flat = [c for f in F for c in f]
        assert sorted(flat) == sorted(w.index) and len(flat) == len(set(flat))
        loads = sorted(int(w[f].sum()) for f in F)
        assert loads[-1] - loads[0] <= 40
        assert F == folds(w, k=3, seed=seed)                     # deterministic
    with pytest.raises(ValueError):
        folds(w, k=11)


def test_evaluate_crossval_pools_folds():
    from inference.evaluation.evaluate import CSV_COLUMNS, evaluate
    from osp_pyro.data import make_windows
    scene = simulate_scene(n_clips=4, pedestrians_per_clip=8, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=5)
    windows = make_windows(scene.table)
    df = evaluate_crossval(scene.table, windows, ["cv"], k=2, fit_method="block-descent", restarts=1)
    assert list(df.columns) == CSV_COLUMNS
    ref = evaluate(windows, ["cv"], None, progress=False)
    np.testing.assert_allclose(df["ed"], ref["ed"], rtol=1e-12)            # a parameter-free method: identical
    assert (df["n"] == len(windows)).all()


# ---------------------------------------------------------------------------------------------- scale classes
def simulated_windows(params: OSPParams, n: int, seed: int, n_obs: int = 30, n_pred: int = 50):
    """(y, z) of ``n`` windows drawn from ``osp_model`` itself with no vehicle (q = 1 throughout): the window's
    scale class and random walk from the model, the anchored observations xhat_t = xhat_{t-1} + v_{t-1} dt +
    N(0, sigma_x^2 I) for t < n_obs, then the free positions."""
    import pyro

    from inference.fit.scales import HORIZON_STEPS
    from osp_pyro.model import sample_paths
    pyro.set_rng_seed(seed)
    T = n_obs + n_pred
    veh = torch.zeros(n, 0, T, 2, dtype=torch.float64)
    paths = sample_paths(None, veh, torch.zeros(n, 0, dtype=torch.bool), params, n_free=T - 1,
                         x0=torch.zeros(n, 2, dtype=torch.float64))
    v = paths.v                                                                       # [n, T - 1, 2]
    y = v[:, :n_obs - 1] + params.sigma_x / params.dt * torch.randn(n, n_obs - 1, 2, dtype=torch.float64)
    steps = torch.tensor(HORIZON_STEPS)
    z = params.dt * v[:, n_obs - 1:].cumsum(1)[:, steps - 1]
    return y, z, paths.c


def test_scale_classes_recovered_from_the_model():
    """(pi, s, sigma_v) of a J = 2 model, by the composite predictive fit on windows drawn from the model."""
    from inference.fit.scales import fit_scales
    truth = OSPParams(sigma_v=0.04, sigma_x=0.05, velocity_scales=(1.0, 3.0), scale_probs=(0.35, 0.65))
    y, z, c = simulated_windows(truth, 4000, seed=1)
    assert 0.6 < c.double().mean() < 0.7
    start = OSPParams(sigma_v=0.08, sigma_x=0.05)
    fitted, info = fit_scales(y, z, start, n_classes=2, iters=400, past_classes=None)
    assert info["loss"] < info["loss_start"]
    assert fitted.sigma_v == pytest.approx(0.04, rel=0.15)
    assert fitted.velocity_scales[0] == 1.0 and fitted.velocity_scales[1] == pytest.approx(3.0, rel=0.15)
    assert fitted.scale_probs[1] == pytest.approx(0.65, abs=0.08)
    assert fitted.sigma_x == pytest.approx(0.05, rel=0.1)          # fitted too (started at the truth's)
    wrong = fit_scales(y, z, start.replace(sigma_x=0.02), n_classes=2, iters=400, past_classes=None)[0]
    assert wrong.sigma_x == pytest.approx(0.05, rel=0.1)             # ... and found from a wrong start
    kept = fit_scales(y, z, start.replace(sigma_x=0.02), n_classes=2, iters=50, fit_sigma_x=False,
                      past_classes=None)[0]
    assert kept.sigma_x == 0.02
    # J = 1 on J = 1 data: sigma_v alone
    one, _ = fit_scales(*simulated_windows(truth.replace(velocity_scales=(1.0,), scale_probs=(1.0,)), 2000, 2)[:2],
                        start, n_classes=1, iters=300, past_classes=None)
    assert one.n_scales == 1 and one.sigma_v == pytest.approx(0.04, rel=0.1)


def test_paired_scale_classes_recovered():
    """Classes pairing an observed-window sd with a free-step sd (``past_classes``): windows drawn class by class
    from a known table, v moving with sd s_p sigma_v up to v_{T_obs - 1} and f_j sigma_v after; the fit finds the
    sds and the table (the free sd of a window is partly told by its observed steps, through the table)."""
    from inference.fit.scales import HORIZON_STEPS, fit_scales
    g = torch.Generator().manual_seed(3)
    n, n_obs, n_pred, dt, sx = 6000, 30, 50, 0.1, 0.02
    past, free = torch.tensor([0.02, 0.08], dtype=torch.float64), torch.tensor([0.01, 0.1], dtype=torch.float64)
    table = torch.tensor([[0.45, 0.15], [0.1, 0.3]], dtype=torch.float64)           # p(past class, free class)
    k = torch.multinomial(table.reshape(-1), n, replacement=True, generator=g)
    sd = torch.cat([past[k // 2, None].expand(n, n_obs - 1), free[k % 2, None].expand(n, n_pred - 1)], 1)
    v = torch.cat([2.0 * torch.randn(n, 1, 2, generator=g, dtype=torch.float64),
                   sd[..., None] * torch.randn(n, n_obs + n_pred - 2, 2, generator=g, dtype=torch.float64)], 1).cumsum(1)
    y = v[:, :n_obs - 1] + sx / dt * torch.randn(n, n_obs - 1, 2, generator=g, dtype=torch.float64)
    z = dt * v[:, n_obs - 1:].cumsum(1)[:, torch.tensor(HORIZON_STEPS) - 1]
    fitted, info = fit_scales(y, z, OSPParams(sigma_v=0.05, sigma_x=0.05), n_classes=2, past_classes=2, iters=600)
    assert info["loss"] < info["loss_start"] and fitted.sigma_x == pytest.approx(sx, rel=0.1)
    s = [fitted.sigma_v * x for x in fitted.velocity_scales]
    f = [fitted.sigma_v * x for x in fitted.free_scales]
    order_p, order_f = sorted(set(s)), sorted(set(f))
    assert order_p == pytest.approx(past.tolist(), rel=0.15) and order_f == pytest.approx(free.tolist(), rel=0.15)
    got = torch.zeros(2, 2, dtype=torch.float64)
    for si, fi, p in zip(s, f, fitted.scale_probs):
        got[order_p.index(si), order_f.index(fi)] += p
    assert torch.allclose(got, table, atol=0.08)          # 6000 windows: the table is the least determined part


def test_scale_prior_where_a_vehicle_is_ahead_recovered():
    """``ahead``: windows draw their class from one table where a vehicle is ahead and from another elsewhere (the
    sds shared); the fit finds both tables and the sds, and one table fitted to the same windows lies between."""
    from inference.fit.scales import HORIZON_STEPS, fit_scales
    g = torch.Generator().manual_seed(4)
    n, n_obs, n_pred, dt, sx = 6000, 30, 50, 0.1, 0.02
    sds = torch.tensor([0.02, 0.1], dtype=torch.float64)
    tables = torch.tensor([[0.8, 0.2], [0.3, 0.7]], dtype=torch.float64)          # rows: no vehicle ahead, ahead
    ahead = torch.rand(n, generator=g) < 0.3
    k = torch.multinomial(tables[ahead.long()], 1, generator=g).squeeze(-1)
    v = torch.cat([2.0 * torch.randn(n, 1, 2, generator=g, dtype=torch.float64),
                   sds[k, None, None] * torch.randn(n, n_obs + n_pred - 2, 2, generator=g, dtype=torch.float64)],
                  1).cumsum(1)
    y = v[:, :n_obs - 1] + sx / dt * torch.randn(n, n_obs - 1, 2, generator=g, dtype=torch.float64)
    z = dt * v[:, n_obs - 1:].cumsum(1)[:, torch.tensor(HORIZON_STEPS) - 1]
    start = OSPParams(sigma_v=0.05, sigma_x=sx)
    fitted, info = fit_scales(y, z, start, n_classes=2, past_classes=None, iters=400, fit_sigma_x=False, ahead=ahead)
    order = sorted(range(2), key=lambda c: fitted.velocity_scales[c])
    assert [fitted.sigma_v * fitted.velocity_scales[c] for c in order] == pytest.approx(sds.tolist(), rel=0.15)
    got = torch.tensor([[fitted.scale_probs[c] for c in order], [fitted.ahead_scale_probs[c] for c in order]])
    assert torch.allclose(got, tables.float(), atol=0.06), got
    assert info["windows_ahead"] == int(ahead.sum())
    one, _ = fit_scales(y, z, start, n_classes=2, past_classes=None, iters=400, fit_sigma_x=False)
    calm = min(one.scale_probs[c] for c in range(2) if one.velocity_scales[c] == min(one.velocity_scales))
    assert float(got[1, 0]) + 0.05 < calm < float(got[0, 0]) - 0.05


def test_class_evidence_is_the_dense_gaussian():
    """log N(y; 0, C_c + r^2 I) of ``class_log_evidence`` against torch's MultivariateNormal, both axes."""
    from inference.kalman import class_covariance, class_log_evidence
    g = torch.Generator().manual_seed(0)
    y = torch.randn(5, 7, 2, generator=g, dtype=torch.float64)
    sig = torch.tensor([0.05, 0.3], dtype=torch.float64)
    got = class_log_evidence(y, sig, 0.5)
    for j, s in enumerate(sig):
        mvn = torch.distributions.MultivariateNormal(torch.zeros(7, dtype=torch.float64),
                                                     class_covariance(7, s) + 0.25 * torch.eye(7, dtype=torch.float64))
        want = mvn.log_prob(y.transpose(1, 2)).sum(-1)
        assert torch.allclose(got[:, j], want, atol=1e-9)


def test_the_class_predictive_is_the_dense_gaussian_conditioning_with_shared_observed_sds():
    """``scales.predictive`` (evidence and means once per observed-window sd) against the prior times
    ``class_log_evidence`` and the dense Gaussian conditioning of z_h on y per class, tied and untied, and
    ``composite_nll`` against the mixture written out."""
    from inference.fit.scales import composite_nll, predictive
    from inference.kalman import class_covariance, class_log_evidence
    g = torch.Generator().manual_seed(1)
    B, m, dt, hs = 6, 9, 0.1, (2, 5)
    y = 0.3 * torch.randn(B, m, 2, generator=g, dtype=torch.float64)
    z = 0.2 * torch.randn(B, 2, 2, generator=g, dtype=torch.float64)
    past = torch.tensor([0.05, 0.05, 0.4, 0.4], dtype=torch.float64)       # two observed sds, each with two free
    free = torch.tensor([0.1, 0.7, 0.1, 0.7], dtype=torch.float64)
    log_pi = torch.log_softmax(torch.randn(4, generator=g, dtype=torch.float64), -1)
    lpc, mean, var = predictive(y, past, log_pi, 0.2, dt, hs, free_sigmas=free, shared=2)
    assert torch.allclose(lpc, torch.log_softmax(class_log_evidence(y, past, 0.2) + log_pi, -1), atol=1e-10)
    n_v = m + max(hs)
    A = torch.zeros(len(hs), n_v, dtype=torch.float64)
    for i, h in enumerate(hs):
        A[i, m:m + h] = dt
    for c in range(4):
        C = class_covariance(n_v, past[c], free[c], switch=m)
        K = C[:m, :m] + 0.04 * torch.eye(m, dtype=torch.float64)
        G = A @ C[:, :m] @ torch.linalg.inv(K)                                  # E[z | y] = G y, per axis
        assert torch.allclose(mean[:, c], torch.einsum("hm,bmc->bhc", G, y), atol=1e-10)
        assert torch.allclose(var[c], torch.diagonal(A @ C @ A.T - G @ C[:m] @ A.T), atol=1e-10)
    lg = -0.5 * (z[:, None] - mean).square().sum(-1) / var - torch.log(2 * math.pi * var)
    want = -torch.logsumexp(lpc[..., None] + lg, 1).sum(-1)
    assert torch.allclose(composite_nll(y, z, past, log_pi, 0.2, dt, hs, free_sigmas=free, shared=2), want, atol=1e-10)


def test_fit_route_fits_scale_classes_on_the_training_clips_only():
    from inference.fit import DEFAULT_CLASSES, DEFAULT_PAST_CLASSES
    from inference.fit.routes import fit_route
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=8, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=5)
    from osp_pyro.place import NODES, at_place, population_of
    res = fit_route(scene.table, "svi-map", clips=["sim_00"], epochs=2, scale_classes=3)    # the default: places on
    p, pop = res.params, population_of(res.params)
    # the classes fitted (the population's base table), and the file keeps them as its own table (no place)
    assert pop.n_classes == 3 * 2 and pop.velocity_scales[0] == 1.0 and p.n_scales == 3 * 2 and p.place == {}
    assert abs(sum(p.scale_probs) - 1) < 1e-6 and at_place(p).n_scales == 3 * 2 * NODES   # a new place's table
    assert len(set(pop.velocity_scales)) == 2 and len(set(pop.future_scales)) == 3   # (observed sd, free sd) pairs
    assert "population_fit" in p.extra
    off = fit_route(scene.table, "svi-map", clips=["sim_00"], epochs=2, scale_classes=3, places=False)
    assert off.params.n_scales == 3 * 2 and not off.params.population and "population_fit" not in off.params.extra
    assert off.params.replace(extra={}) == p.replace(population={}, extra={})       # the same table, u, beta
    # the default rule is "auto": both fitted, the lower training loss kept
    losses = p.extra["scale_classes"]["ahead_rule_loss"]
    assert set(losses) == {"toward", "near"} and p.ahead_rule == min(losses, key=losses.get)
    assert p.extra["scale_classes"]["windows"] > 0 and p.extra["data"]["clips"] == ["sim_00"]
    same = fit_route(scene.table, "svi-map", SIMULATION_PARAMS, clips=["sim_00"], epochs=2)   # J = 1 given: no step
    assert same.params.n_scales == 1 and "scale_classes" not in same.params.extra
    plain = fit_route(scene.table, "svi-map", clips=["sim_00"], epochs=2, scale_classes=1)   # the paper's one walk
    assert plain.params.n_scales == 1 and "scale_classes" not in plain.params.extra
    default = fit_route(scene.table, "svi-map", clips=["sim_00"], epochs=2)       # no params given: DEFAULT_CLASSES
    assert default.params.n_scales == DEFAULT_CLASSES * DEFAULT_PAST_CLASSES == 8 and population_of(default.params)
    assert "windows_ahead" in default.params.extra["scale_classes"]
    tied = fit_route(scene.table, "svi-map", clips=["sim_00"], epochs=2, past_classes=None)
    assert tied.params.n_scales == DEFAULT_CLASSES and tied.params.future_scales == ()


def test_svi_map_direct_engine_is_pyros_objective_and_steps():
    """svi-map with v fixed: the direct engine's objective is Pyro's ``TraceEnum_ELBO`` loss of the AutoDelta guide
    (full data and a scaled subsample), its gradient is the objective's (central differences), and one epoch of
    mini-batches from the default start takes Pyro's SVI steps (ClippedAdam, a ragged last batch) to rounding."""
    import pyro
    from pyro import poutine
    from pyro.infer import TraceEnum_ELBO
    from pyro.infer.autoguide import AutoDelta, init_to_value

    from inference.fit.steps import prepare_data, steps_model
    from inference.fit.svi import DTYPE, _map_objective, fit_svi
    from osp_pyro.model import default_priors
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=10, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=3)
    data = prepare_data(scene.table, START)
    sd, mp = data.steps, START.replace(sigma_v=data.sigma_v)
    priors = default_priors(mp, DTYPE)
    to_u = torch.distributions.biject_to(priors["u"].support)
    gen = torch.Generator().manual_seed(0)
    u = (torch.rand(7, generator=gen, dtype=f64) - 0.5) * 1.6
    beta = torch.randn(26, generator=gen, dtype=f64) * 2
    loss = _map_objective(sd, mp, priors)

    def model(subsample=None):
        steps_model(sd, mp, sample_params=("u", "beta"), v_mode="data", subsample=subsample)

    pyro.clear_param_store()
    guide = AutoDelta(poutine.block(model, expose=["u", "beta"]), init_loc_fn=init_to_value(values={"u": u, "beta": beta}),
                      create_plates=lambda subsample=None: pyro.plate("segments", len(sd), dim=-1, subsample=subsample))
    guide(subsample=None)
    for idx in (None, torch.tensor([1, 5, 9, 20, 33])):
        want = TraceEnum_ELBO(max_plate_nesting=2).loss(model, guide, subsample=idx)
        assert float(loss(u, beta, idx)) == pytest.approx(want, rel=1e-12)
    x = to_u.inv(u).requires_grad_(True)
    grad, = torch.autograd.grad(loss(to_u(x), beta), x)
    for i in range(7):
        e = torch.zeros(7, dtype=f64)
        e[i] = 1e-6
        fd = (float(loss(to_u(x.detach() + e), beta)) - float(loss(to_u(x.detach() - e), beta))) / 2e-6
        assert float(grad[i]) == pytest.approx(fd, rel=1e-5, abs=1e-3)
    kw = dict(epochs=1, batch_size=8, progress=False, seed=1)
    pyro_ = fit_svi(scene.table, START, data=data, engine="pyro", **kw)
    direct = fit_svi(scene.table, START, data=data, engine="direct", **kw)
    assert pyro_.record["engine"] == "pyro" and direct.record["engine"] == "direct"
    assert pyro_.record["n_batches_per_epoch"] > 1 and len(sd) % 8 != 0
    np.testing.assert_allclose(direct.params.u, pyro_.params.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(direct.params.beta, pyro_.params.beta, rtol=0, atol=1e-9)
    assert direct.record["final_elbo"] == pytest.approx(pyro_.record["final_elbo"], rel=1e-10)
    with pytest.raises(ValueError, match="engine"):
        fit_svi(scene.table, START, data=data, engine="jax", **kw)


def test_default_route_skips_only_the_first_fit_whose_result_is_replaced():
    """The default route (SVI, scale classes, refit at the new sigma_x) equals the sequence written out: fit, the
    scale step from its sigma_v, the fit again at the step's sigma_x (the first fit's u, beta unused)."""
    from inference.fit.routes import fit_route
    from inference.fit.scales import fit_scale_classes
    from inference.fit.svi import fit_svi
    scene = simulate_scene(n_clips=1, pedestrians_per_clip=10, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    got = fit_route(scene.table, "svi-map", epochs=2)
    first = fit_svi(scene.table, None, epochs=2, progress=False)
    sf = fit_scale_classes(scene.table, first.params, 4)
    assert sf.params.sigma_x != first.params.sigma_x                      # the refit happens
    again = fit_svi(scene.table, first.params.replace(sigma_x=sf.params.sigma_x), epochs=2, progress=False)
    assert got.params.u == again.params.u and got.params.beta == again.params.beta
    for name in ("sigma_v", "sigma_x", "velocity_scales", "future_scales", "scale_probs", "ahead_scale_probs"):
        assert getattr(got.params, name) == getattr(sf.params, name), name
    assert got.params.extra["scale_classes"]["route_refitted_at_sigma_x"] == sf.params.sigma_x


def test_osp_pyro_dut_preset_is_a_default_fit_with_its_provenance():
    """``--params osp-pyro-dut``: the committed default fit on all of DUT, with the command, version, commit and
    data that made it, and the default route's shape (svi-map, DEFAULT_CLASSES x DEFAULT_PAST_CLASSES classes)."""
    from inference.fit import DEFAULT_CLASSES, DEFAULT_PAST_CLASSES
    from osp_pyro.params import PRESET_DIR, PRESETS, get_params
    p = get_params("osp-pyro-dut")
    assert "osp-pyro-dut" in PRESETS and (PRESET_DIR / "osp-pyro-dut.json").is_file()
    prov = p.extra["provenance"]
    assert prov["command"].startswith("osp-pyro fit ") and prov["regenerate"] == "python benchmarks/make_preset.py"
    assert prov["package"].startswith("osp-pyro ") and len(prov["commit"].removesuffix("-dirty")) == 40
    assert prov["data"]["files"] == len(p.extra["data"]["clips"]) == 28 and len(prov["data"]["sha256"]) == 64
    assert p.extra["method"].startswith("svi-map") and p.n_scales == DEFAULT_CLASSES * DEFAULT_PAST_CLASSES
    assert p.ahead_scale_probs and p.extra["scale_classes"]["route_refitted_at_sigma_x"] == p.sigma_x


def test_a_degenerate_scale_class_is_a_warning(monkeypatch, caplog):
    """A class at 189 x sigma_v (the one-clip fit of the reliability review) is said, with the windows it had; an
    ordinary fit says nothing. The fit itself is kept (a warning, not an error)."""
    import logging

    from inference.fit import scales
    ordinary = OSPParams(velocity_scales=(1.0, 2.3), scale_probs=(0.5, 0.5), future_scales=(1.8, 5.1))
    assert scales.degenerate_classes(ordinary, 500) == []
    wild = ordinary.replace(future_scales=(1.8, 189.0))
    lines = scales.degenerate_classes(wild, 24)
    assert len(lines) == 1 and "scale class 2 of 2" in lines[0] and "189 x sigma_v" in lines[0] and "24 windows" in lines[0]

    scene = simulate_scene(n_clips=1, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=2)
    monkeypatch.setattr(scales, "fit_scales", lambda *a, **k: (wild, {"loss": 1.0, "loss_start": 2.0}))
    with caplog.at_level(logging.INFO, logger="inference"):
        sf = scales.fit_scale_classes(scene.table, OSPParams(), 2)
    assert sf.params is wild and sf.record["warnings"] == scales.degenerate_classes(wild, sf.windows)
    assert any(r.levelno == logging.WARNING and "189 x sigma_v" in r.getMessage() for r in caplog.records)
    assert any("fitting 2 scale classes on" in r.getMessage() for r in caplog.records)
