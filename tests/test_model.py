"""The Pyro model against independent computations (float64 throughout).

1. enumerated likelihood (TraceEnum_ELBO, v conditioned or a point-mass guide) == brute force over every
   (r, q) path, each path's density computed directly from ``interaction``;
2. with no candidate ever, the marginal likelihood == an independent Kalman filter's, through the exact
   importance-sampling identity log p(xhat, v) - log q(v) = log p(xhat) for the exact Gaussian posterior q;
3. forward simulation: shapes, determinism, vectorised == sequential;
4. simulated data has the statistics the parameters imply (yield frequency vs risk, speed vs |x_perp|).
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch
from pyro import poutine
from pyro.infer import TraceEnum_ELBO

from osp_pyro.data import make_windows, validate
from osp_pyro.functions import influence
from osp_pyro.geometry import vehicle_frame, vehicle_velocities
from osp_pyro.interaction import interaction, mixture, step_log_likelihood
from osp_pyro.model import osp_model, sample_paths, velocity_data
from osp_pyro.params import get_params
from osp_pyro.simulate import SIMULATION_PARAMS, embedded_scene, simulate_scene

pytestmark = pytest.mark.usefixtures("float64", "one_thread")

F64 = torch.float64
DT = 0.1


def empty_guide(*args, **kwargs):
    pass


def elbo_loglik(*args, **kwargs) -> float:
    """TraceEnum_ELBO of the model with r, q enumerated and v conditioned (data in kwargs["v"])."""
    v = kwargs.pop("v")
    model = poutine.condition(osp_model, data=velocity_data(v))
    return -TraceEnum_ELBO(max_plate_nesting=1).loss(model, empty_guide, *args, **kwargs)


# ------------------------------------------------------------------------------------------ a test scene
def crossing_scene(n_vehicles: int, n_frames: int, seed: int = 0):
    """4 pedestrians near three vehicle lines (y = 0 heading +x, y = 1.5 heading -x, x = 1 heading +y): one
    toward the first two lines, one toward all three, one between y = 0 and y = 1.5 (only the second), one far
    away (R_t empty). Observations from the model's own forward run (so yield steps are in the data)."""
    g = torch.Generator().manual_seed(seed)
    start = torch.tensor([[-8.0, 0.0], [10.0, 1.5], [1.0, -10.0]])[:n_vehicles]
    vel = torch.tensor([[5.0, 0.0], [-4.0, 0.0], [0.0, 6.0]])[:n_vehicles]
    steps = torch.arange(n_frames, dtype=F64)
    veh = (start[:, None] + steps[None, :, None] * DT * vel[:, None]).expand(4, -1, -1, -1).clone()
    vmask = torch.ones(4, n_vehicles, dtype=torch.bool)
    x0 = torch.tensor([[0.0, -2.0], [-1.0, -1.0], [0.2, 0.6], [30.0, 30.0]])
    v0 = torch.tensor([[0.1, 1.2], [0.5, 1.0], [-0.2, 1.4], [1.0, 0.5]])
    params = get_params("anderson2020-ind").replace(sigma_v=0.02)
    v = v0[:, None] + params.sigma_v * torch.randn(4, n_frames - 1, 2, generator=g).cumsum(1)
    v[:, 0] = v0
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        sim = sample_paths(None, veh, vmask, params, n_free=n_frames - 1, x0=x0, data=velocity_data(v))
    x = torch.cat([x0[:, None], sim.x], 1)
    xhat = x + 0.02 * torch.randn(x.shape, generator=g)
    return xhat, veh, vmask, v, params


def step_tables(xhat, veh, vmask, v, params, obs_mask=None):
    """Direct per-step log densities: [B, n_steps, V + 1, 2] over (r in vehicles + none, q in {yield, continue})."""
    n_steps = xhat.shape[1] - 1
    y_v = vehicle_velocities(veh, params.dt)
    tables, n_cand = [], []
    for t in range(1, n_steps + 1):
        inter = interaction(xhat[:, t - 1], v[:, t - 1], veh[:, :, t - 1], y_v[:, :, t - 1], vmask, params)
        empty = ~inter.any_candidate                                                     # [B]
        log_r = torch.cat([inter.log_attention, torch.where(empty, 0.0, -math.inf)[:, None]], -1)  # [B, V+1]
        log_q = torch.stack([torch.cat([inter.log_yield, torch.full_like(empty[:, None], -math.inf, dtype=F64)], -1),
                             torch.cat([inter.log_continue, torch.zeros_like(empty[:, None], dtype=F64)], -1)], -1)
        g = torch.stack([torch.cat([inter.influence, torch.ones_like(empty[:, None], dtype=F64)], -1),
                         torch.ones(len(xhat), log_r.shape[-1])], -1)                   # [B, V+1, 2]
        mean = xhat[:, t - 1, None, None] + g[..., None] * v[:, t - 1, None, None] * params.dt
        err2 = ((xhat[:, t, None, None] - mean) ** 2).sum(-1)
        log_obs = -0.5 * err2 / params.sigma_x ** 2 - 2 * math.log(params.sigma_x * math.sqrt(2 * math.pi))
        if obs_mask is not None:
            log_obs = torch.where((obs_mask[:, t] & obs_mask[:, t - 1])[:, None, None], log_obs, 0.0)
        tables.append(log_r[..., None] + log_q + log_obs)
        n_cand.append(inter.candidate.sum(-1))
    return torch.stack(tables, 1), torch.stack(n_cand, 1)


def log_prior_v(v, params):
    def normal(x, mu, s):
        return (-0.5 * ((x - mu) / s) ** 2 - math.log(s * math.sqrt(2 * math.pi))).sum(-1)
    return normal(v[:, 0], 0.0, 2.0) + normal(v[:, 1:], v[:, :-1], params.sigma_v).sum(-1)


def brute_force(xhat, veh, vmask, v, params, obs_mask=None):
    """Per-pedestrian log p(xhat, v): logsumexp over every (r, q) path (itertools.product over all steps)."""
    table, n_cand = step_tables(xhat, veh, vmask, v, params, obs_mask)
    B, n_steps, R, _ = table.shape
    flat = table.reshape(B, n_steps, 2 * R)
    paths = torch.tensor(list(itertools.product(range(2 * R), repeat=n_steps)))          # [P, n_steps]
    per_path = flat[:, torch.arange(n_steps), paths].sum(-1)                              # [B, P]
    return torch.logsumexp(per_path, -1) + log_prior_v(v, params), n_cand, paths.shape[0]


# ------------------------------------------------------------------------------------------ 1. enumeration
@pytest.mark.parametrize("n_vehicles, n_frames", [(2, 5), (3, 6)])
def test_enumerated_likelihood_equals_brute_force(n_vehicles, n_frames):
    xhat, veh, vmask, v, params = crossing_scene(n_vehicles, n_frames)
    exact, n_cand, n_paths = brute_force(xhat, veh, vmask, v, params)
    assert n_paths == (2 * (n_vehicles + 1)) ** (n_frames - 1)
    # the scene exercises every branch: empty R_t, a single candidate, several candidates
    assert (n_cand == 0).any() and (n_cand == 1).any() and (n_cand >= 2).any()
    assert torch.isfinite(exact).all()
    # ... and both decisions carry mass: per-step posterior P(q = 0) is ~1 for some, ambiguous for others
    table, _ = step_tables(xhat, veh, vmask, v, params)
    p_yield = (table - table.flatten(-2).logsumexp(-1)[..., None, None]).exp()[..., 0].sum(-1)
    assert (p_yield > 0.99).any() and ((p_yield > 0.005) & (p_yield < 0.5)).any()

    total = elbo_loglik(xhat, veh, vmask, params, v=v)
    assert total == pytest.approx(exact.sum().item(), abs=1e-8, rel=0)
    for b in range(4):                                                   # each pedestrian on its own
        one = elbo_loglik(xhat[b:b + 1], veh[b:b + 1], vmask[b:b + 1], params, v=v[b:b + 1])
        assert one == pytest.approx(exact[b].item(), abs=1e-8, rel=0)

    # a point-mass guide on v gives the same ELBO (log Delta = 0)
    def delta_guide(*args, **kwargs):
        with pyro.plate("pedestrians", 4, dim=-1):
            for t in range(v.shape[1]):
                pyro.sample(f"v_{t}", dist.Delta(v[:, t]).to_event(1))
    loss = TraceEnum_ELBO(max_plate_nesting=1).loss(osp_model, delta_guide, xhat, veh, vmask, params)
    assert -loss == pytest.approx(exact.sum().item(), abs=1e-8, rel=0)


@pytest.mark.parametrize("n_vehicles, n_frames", [(2, 5), (3, 6)])
def test_step_log_likelihood_is_the_enumerated_model(n_vehicles, n_frames):
    """The one L_t: each step's ``step_log_likelihood`` is the sum over (r_t, q_t) of the direct tables, the
    enumerated model's log-likelihood given v (TraceEnum_ELBO less the prior of v) is their sum over t, and with
    the prior it is the brute-force sum over every (r, q) path."""
    xhat, veh, vmask, v, params = crossing_scene(n_vehicles, n_frames)
    at_steps = lambda a: a[:, :, :n_frames - 1].transpose(1, 2)                   # noqa: E731  [B, T-1, V, 2]
    ll = step_log_likelihood(xhat[:, :-1], xhat[:, 1:], v, at_steps(veh), at_steps(vehicle_velocities(veh, DT)),
                             vmask[:, None], params)                                 # [B, T-1]
    table, _ = step_tables(xhat, veh, vmask, v, params)
    torch.testing.assert_close(ll, table.flatten(-2).logsumexp(-1), atol=1e-10, rtol=0)
    prior = log_prior_v(v, params)
    assert float(ll.sum()) == pytest.approx(elbo_loglik(xhat, veh, vmask, params, v=v) - float(prior.sum()),
                                            abs=1e-8, rel=0)
    exact, _, _ = brute_force(xhat, veh, vmask, v, params)
    torch.testing.assert_close(ll.sum(-1) + prior, exact, atol=1e-8, rtol=0)


def test_enumerated_likelihood_with_masks_and_subsampling():
    xhat, veh, vmask, v, params = crossing_scene(3, 5, seed=1)
    # pedestrian mask: pedestrian 1 keeps only its velocity prior
    mask = torch.tensor([True, False, True, True])
    frame_mask = mask[:, None].expand(4, 5)
    exact, _, _ = brute_force(xhat, veh, vmask, v, params, obs_mask=frame_mask)
    assert exact[1].item() == pytest.approx(log_prior_v(v, params)[1].item(), abs=1e-9)
    assert elbo_loglik(xhat, veh, vmask, params, v=v, mask=mask) == pytest.approx(exact.sum().item(), abs=1e-8)
    # frame mask: a missing frame removes both increments that touch it
    frame_mask = torch.ones(4, 5, dtype=torch.bool)
    frame_mask[0, 2] = frame_mask[2, 4] = False
    exact, _, _ = brute_force(xhat, veh, vmask, v, params, obs_mask=frame_mask)
    assert elbo_loglik(xhat, veh, vmask, params, v=v, mask=frame_mask) == pytest.approx(exact.sum().item(), abs=1e-8)
    # mini-batch: the subsample's log-likelihood scaled by B / b
    exact, _, _ = brute_force(xhat, veh, vmask, v, params)
    idx = torch.tensor([0, 2])
    got = elbo_loglik(xhat, veh, vmask, params, v=v[idx], subsample=idx)
    assert got == pytest.approx(2.0 * exact[idx].sum().item(), abs=1e-8)


# ------------------------------------------------------------------------------------------ 2. Kalman
def kalman_loglik(y, sigma_v, r_var, v0_var=4.0):
    """Scalar random-walk Kalman filter, per axis: log p(y_0 .. y_{n-1}), y: [B, n, 2]."""
    m = torch.zeros(y.shape[0], 2)
    P = torch.full((y.shape[0], 2), v0_var)
    ll = torch.zeros(y.shape[0])
    for t in range(y.shape[1]):
        if t > 0:
            P = P + sigma_v ** 2
        S = P + r_var
        ll = ll + (-0.5 * (y[:, t] - m) ** 2 / S - 0.5 * torch.log(2 * math.pi * S)).sum(-1)
        K = P / S
        m, P = m + K * (y[:, t] - m), (1 - K) * P
    return ll


def exact_posterior(y, sigma_v, r_var, v0_var=4.0):
    """Dense Gaussian conditioning: v ~ N(0, C), C_ij = v0_var + sigma_v^2 min(i, j); y = v + N(0, r_var I)."""
    n = y.shape[1]
    i = torch.arange(n)
    C = v0_var + sigma_v ** 2 * torch.minimum(i[:, None], i[None, :]).double()
    S = torch.linalg.inv(torch.linalg.inv(C) + torch.eye(n) / r_var)
    mean = torch.einsum("ts,bsk->btk", S, y / r_var)                                   # [B, n, 2]
    return mean, torch.linalg.cholesky(S)


@pytest.mark.parametrize("with_vehicles", [True, False])
def test_no_candidates_marginal_likelihood_equals_kalman(with_vehicles):
    g = torch.Generator().manual_seed(3)
    B, n_frames = 5, 12
    params = get_params("anderson2020-dut").replace(sigma_v=0.03)
    v_true = torch.randn(B, 1, 2, generator=g) + 0.03 * torch.randn(B, n_frames - 1, 2, generator=g).cumsum(1)
    xhat = torch.cat([torch.zeros(B, 1, 2), (v_true * DT).cumsum(1)], 1) + 0.05 * torch.randn(B, n_frames, 2, generator=g)
    if with_vehicles:   # moving vehicles whose lines pass 20+ m away: never a candidate, whatever v is
        start = torch.tensor([[-30.0, 25.0], [40.0, -30.0]])
        vel = torch.tensor([[6.0, 0.0], [-4.0, 0.0]])
        veh = (start[:, None] + torch.arange(n_frames)[None, :, None] * DT * vel[:, None]).expand(B, -1, -1, -1)
    else:
        veh = torch.zeros(B, 0, n_frames, 2)
    vmask = torch.ones(veh.shape[:2], dtype=torch.bool)

    y = (xhat[:, 1:] - xhat[:, :-1]) / DT                                                 # [B, n, 2]
    r_var = (params.sigma_x / DT) ** 2
    n = y.shape[1]
    log_p_xhat = kalman_loglik(y, params.sigma_v, r_var) - 2 * n * math.log(DT)          # Jacobian xhat -> y
    mean, L = exact_posterior(y, params.sigma_v, r_var)

    def posterior_guide(*args, **kwargs):
        with pyro.plate("pedestrians", B, dim=-1):
            z = []
            for t in range(n):
                loc = mean[:, t] + sum(L[t, s] * z[s] for s in range(t))
                v_t = pyro.sample(f"v_{t}", dist.Normal(loc, L[t, t]).to_event(1))
                z.append((v_t - loc) / L[t, t])

    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    for seed in range(5):                                # every draw gives exactly log p(xhat)
        pyro.set_rng_seed(seed)
        loss = elbo.loss(osp_model, posterior_guide, xhat, veh, vmask, params)
        assert -loss == pytest.approx(log_p_xhat.sum().item(), abs=1e-8, rel=0)
    # the premise: no candidate at any step, for the posterior draws of v too
    v_draw = torch.stack([pyro.poutine.trace(posterior_guide).get_trace().nodes[f"v_{t}"]["value"]
                          for t in range(n)], 1)
    y_v = vehicle_velocities(veh, DT)
    for t in range(n):
        inter = interaction(xhat[:, t], v_draw[:, t], veh[:, :, t], y_v[:, :, t], vmask, params)
        assert not inter.any_candidate.any()


# ------------------------------------------------------------------------------------------ 3. forward simulation
def test_forward_simulation_shapes_and_determinism():
    xhat, veh, vmask, v, params = crossing_scene(3, 15)
    obs, K, n_free = xhat[:, :4], 7, 11
    pyro.set_rng_seed(11)
    a = sample_paths(obs, veh, vmask, params, n_free=n_free, num_samples=K)
    assert a.x.shape == (K, 4, n_free, 2) and a.v.shape == (K, 4, 14, 2)
    assert a.r.shape == a.q.shape == (K, 4, 14) and a.r.dtype == torch.long
    assert ((a.r >= 0) & (a.r <= 3)).all() and ((a.q == 0) | (a.q == 1)).all()
    assert (a.q == 0).any() and (a.r < 3).any()                         # yields and attention did happen
    assert not torch.equal(a.x[0], a.x[1])                              # the K futures are distinct draws
    pyro.set_rng_seed(11)
    b = sample_paths(obs, veh, vmask, params, n_free=n_free, num_samples=K)
    assert all(torch.equal(p, q) for p, q in zip(a, b))
    pyro.set_rng_seed(12)
    c = sample_paths(obs, veh, vmask, params, n_free=n_free, num_samples=K)
    assert not torch.equal(a.x, c.x)
    # an outer plate instead of num_samples: the same sites, shapes and (same seed) values
    pyro.set_rng_seed(11)
    with poutine.trace() as tr, pyro.plate("samples", K, dim=-2):
        osp_model(obs, veh, vmask, params, n_free=n_free)
    assert torch.equal(tr.trace.nodes[f"x_{4 + n_free - 1}"]["value"], a.x[:, :, -1])
    assert tr.trace.nodes["r_3"]["value"].shape == (K, 4)
    # pure forward simulation from a start position (T_obs = 1)
    pyro.set_rng_seed(0)
    d = sample_paths(None, veh, vmask, params, n_free=14, x0=xhat[:, 0], num_samples=3)
    assert d.x.shape == (3, 4, 14, 2) and d.v.shape == (3, 4, 14, 2)


def test_vectorised_equals_sequential():
    """Sample k of pedestrian b in a vectorised run == a non-vectorised single-pedestrian run conditioned
    on its (v, r, q), == the paper's recursion x_t = x_{t-1} + g_t v_{t-1} dt computed by hand."""
    xhat, veh, vmask, v, params = crossing_scene(3, 15)
    obs, K, n_free = xhat[:, :4], 6, 11
    pyro.set_rng_seed(5)
    vec = sample_paths(obs, veh, vmask, params, n_free=n_free, num_samples=K)
    y_v = vehicle_velocities(veh, DT)
    u, _ = params.tensors()
    for b, k in [(0, 0), (1, 3), (2, 5), (3, 2)]:
        data = {**velocity_data(vec.v[k, b:b + 1]),
                **{f"r_{t}": vec.r[k, b:b + 1, t - 1] for t in range(1, 15)},
                **{f"q_{t}": vec.q[k, b:b + 1, t - 1].double() for t in range(1, 15)}}
        seq = sample_paths(obs[b:b + 1], veh[b:b + 1], vmask[b:b + 1], params, n_free=n_free, data=data)
        assert torch.equal(seq.x[0], vec.x[k, b])
        # by hand, free steps t = 4 .. 14 from x_3 = xhat_3
        x = obs[b, -1]
        for t in range(4, 15):
            vt, r, q = vec.v[k, b, t - 1], int(vec.r[k, b, t - 1]), int(vec.q[k, b, t - 1])
            if q == 0:
                f = vehicle_frame(x, vt, veh[b, r, t - 1], y_v[b, r, t - 1])
                g = influence(f.x_perp, u)
            else:
                g = 1.0
            x = x + g * vt * DT
            assert torch.allclose(vec.x[k, b, t - 4], x, atol=1e-12)
    # every sampled (r, q) had positive probability under the model
    data = {**velocity_data(vec.v), **{f"r_{t}": vec.r[..., t - 1] for t in range(1, 15)},
            **{f"q_{t}": vec.q[..., t - 1].double() for t in range(1, 15)}}
    tr = poutine.trace(poutine.condition(osp_model, data)).get_trace(obs, veh, vmask, params, n_free=n_free,
                                                                     num_samples=K)
    assert tr.log_prob_sum() > -1e3


# ------------------------------------------------------------------------------------------ 4. statistics
@pytest.fixture(scope="module")
def big_scene():
    """120 pedestrians' transitions (about 12,000) from a seeded scene, with the model's own predictions."""
    return transitions(simulate_scene(n_clips=3, pedestrians_per_clip=40, clip_seconds=30.0, seed=1))


def transitions(scene):
    """Per transition t-1 -> t of every pedestrian: interaction at the true state, decisions, observations."""
    table, lat = scene.table, scene.latent
    peds = table[table["agent_type"] == "pedestrian"].reset_index(drop=True)
    tracks = {}                                                          # clip -> [V, n_frames, 2], frames from 0
    for clip, vt in table[table["agent_type"] == "vehicle"].groupby("clip"):
        vt = vt.sort_values(["agent_id", "frame"])
        tracks[clip] = torch.tensor(vt[["x", "y"]].to_numpy()).reshape(vt["agent_id"].nunique(), -1, 2)
        assert (vt.groupby("agent_id")["frame"].min() == 0).all()
    out = []
    for (clip, _aid), g in lat.groupby(["clip", "agent_id"], sort=False):
        rows = g.index.to_numpy()
        frames = g["frame"].to_numpy()
        y = tracks[clip][:, torch.from_numpy(frames.copy())]              # [V, n, 2]
        ids = range(y.shape[0])
        y_v = vehicle_velocities(y, DT)
        x = torch.tensor(g[["x_true", "y_true"]].to_numpy())
        v = torch.tensor(g[["v_x", "v_y"]].to_numpy())
        xhat = torch.tensor(peds.loc[rows, ["x", "y"]].to_numpy())
        inter = interaction(x[:-1], v[:-1], y[:, :-1].transpose(0, 1), y_v[:, :-1].transpose(0, 1),
                            torch.ones(len(frames) - 1, len(ids), dtype=torch.bool), scene.params)
        r_id = torch.tensor(g["r"].to_numpy()[1:])
        r_idx = torch.where(r_id > 0, r_id - 1, len(ids))
        frame = vehicle_frame(x[:-1, None], v[:-1, None], y[:, :-1].transpose(0, 1), y_v[:, :-1].transpose(0, 1))
        x_perp = torch.cat([frame.x_perp, torch.zeros(len(frames) - 1, 1)], -1).gather(1, r_idx[:, None])[:, 0]
        out.append({"p_yield": 1 - mixture(inter)[0][:, -1].exp(), "q": torch.tensor(g["q"].to_numpy()[1:]),
                    "r": r_idx, "x": x, "v": v[:-1], "xhat": xhat, "x_perp": x_perp,
                    "n_cand": inter.candidate.sum(-1),
                    "log_att": torch.cat([inter.log_attention, torch.full((len(frames) - 1, 3 - len(ids)), -math.inf)], -1)})
    cat = {k: torch.cat([o[k] for o in out]) for k in ("p_yield", "q", "r", "v", "x_perp", "n_cand", "log_att")}
    cat["step"] = torch.cat([o["x"][1:] - o["x"][:-1] for o in out])
    cat["step_obs"] = torch.cat([o["xhat"][1:] - o["xhat"][:-1] for o in out])
    return cat


def test_simulated_scene_is_canonical_and_deterministic():
    a, b = embedded_scene(0), embedded_scene(0)
    validate(a.table)
    assert a.table.equals(b.table) and a.latent.equals(b.latent)
    small = [simulate_scene(n_clips=1, pedestrians_per_clip=3, seed=seed).table for seed in (0, 1)]
    assert not small[0].equals(small[1])
    peds = a.table[a.table["agent_type"] == "pedestrian"]
    assert len(a.latent) == len(peds)
    assert (a.latent[["clip", "frame", "agent_id"]].to_numpy() == peds[["clip", "frame", "agent_id"]].to_numpy()).all()
    assert a.table["clip"].nunique() == 2 and peds.groupby("clip")["agent_id"].nunique().tolist() == [20, 20]
    n_veh = a.table[a.table["agent_type"] == "vehicle"].groupby("clip")["agent_id"].nunique()
    assert n_veh.between(2, 3).all()
    speeds = a.table.loc[a.table["agent_type"] == "vehicle", "speed"]
    assert speeds.between(3, 8).all()
    assert (peds.groupby(["clip", "agent_id"]).size() >= 80).all()      # tracks >= 8 s
    w = make_windows(a.table)
    assert len(w) > 500 and bool(w.vehicle_mask.any())
    assert (a.latent["q"] == 0).sum() > 100 and (a.latent["r"] > 0).sum() > 1000
    noise = np.hypot(peds["x"].to_numpy() - a.latent["x_true"].to_numpy(), peds["y"].to_numpy() - a.latent["y_true"].to_numpy())
    assert noise.mean() == pytest.approx(a.params.sigma_x * math.sqrt(math.pi / 2), rel=0.1)  # Rayleigh mean


def test_yield_frequency_matches_predicted_risk(big_scene):
    s = big_scene
    p, yielded = s["p_yield"], (s["q"] == 0).double()
    assert torch.equal(yielded[s["n_cand"] == 0], torch.zeros(int((s["n_cand"] == 0).sum())))  # R_t empty: continue
    edges = [0.0, 0.02, 0.2, 0.4, 0.6, 0.8, 0.98, 1.0]
    tested = 0
    for lo, hi in zip(edges[:-1], edges[1:]):
        inbin = (p > lo) & (p <= hi)
        n = int(inbin.sum())
        if n < 30:
            continue
        tested += 1
        expected, observed = p[inbin].sum().item(), yielded[inbin].sum().item()
        sd = math.sqrt((p[inbin] * (1 - p[inbin])).sum().item())
        assert abs(observed - expected) <= 4 * sd + 1.0, (lo, hi, n, observed, expected, sd)
    assert tested >= 5
    # attention among several candidates follows the softmax of risk
    multi = s["n_cand"] >= 2
    assert int(multi.sum()) > 100
    p_top, top = s["log_att"][multi].exp().max(-1)
    hits = (s["r"][multi] == top).sum().item()
    sd = math.sqrt((p_top * (1 - p_top)).sum().item())
    assert abs(hits - p_top.sum().item()) <= 4 * sd + 1.0
    assert (p_top < 0.9).sum() >= 10                                    # and attention is not always certain


def test_speed_reduction_matches_f_u(big_scene):
    s = big_scene
    u = torch.tensor(SIMULATION_PARAMS.u)
    y = s["q"] == 0
    v, dist_perp = s["v"][y], s["x_perp"][y].abs()
    # exact on the true positions: |x_t - x_{t-1}| / |v_{t-1} dt| == |f_u(x_perp^{r_t})|
    ratio = s["step"][y].norm(dim=-1) / (v.norm(dim=-1) * DT)
    assert torch.allclose(ratio, influence(dist_perp, u).abs(), atol=1e-9)
    # statistically on the observations: the signed ratio (xhat_t - xhat_{t-1}) . v / (|v|^2 dt), an unbiased
    # version of |step| / |v dt| under observation noise, averaged per 1 m bin of |x_perp| == f_u there
    # (f_u is linear within each bin, so the bin mean of f_u is f_u at the bin mean of |x_perp|).
    g_hat = (s["step_obs"][y] * v).sum(-1) / (v.norm(dim=-1) ** 2 * DT)
    tested = 0
    for k in range(6):
        inbin = (dist_perp >= k) & (dist_perp < k + 1)
        n = int(inbin.sum())
        if n < 40:
            continue
        tested += 1
        se = g_hat[inbin].std().item() / math.sqrt(n)
        target = influence(dist_perp[inbin].mean(), u).item()
        assert abs(g_hat[inbin].mean().item() - target) <= 4 * se, (k, n, g_hat[inbin].mean().item(), target, se)
    assert tested >= 4


# ------------------------------------------------------------------------------------------ globals for SVI
def test_gradients_reach_u_and_beta_through_enumeration():
    xhat, veh, vmask, v, params = crossing_scene(3, 8)
    u0, beta0 = params.tensors()
    u, beta = u0.clone().requires_grad_(), beta0.clone().requires_grad_()
    model = poutine.condition(osp_model, data=velocity_data(v))
    loss = TraceEnum_ELBO(max_plate_nesting=1).differentiable_loss(model, empty_guide, xhat, veh, vmask, params,
                                                                  u=u, beta=beta)
    loss.backward()
    assert torch.isfinite(loss)
    for g in (u.grad, beta.grad):
        assert torch.isfinite(g).all() and (g != 0).any()
    # the same value with u, beta as sample sites conditioned on the same numbers, minus their prior terms
    from osp_pyro.model import default_priors
    pri = default_priors(params)
    cond = poutine.condition(osp_model, data={**velocity_data(v), "u": u0, "beta": beta0})
    with_sites = -TraceEnum_ELBO(max_plate_nesting=1).loss(cond, empty_guide, xhat, veh, vmask, params,
                                                           sample_params=("u", "beta"))
    prior = (pri["u"].log_prob(u0) + pri["beta"].log_prob(beta0)).item()
    assert with_sites - prior == pytest.approx(-loss.item(), abs=1e-8)


def test_truncated_normal_prior_of_u():
    from osp_pyro.model import TruncatedNormal
    params = get_params("anderson2020-ind")
    d = TruncatedNormal(torch.tensor(0.0), 1 / math.sqrt(2 * params.alpha_u), -1.0, 1.0)
    s = torch.linspace(-1, 1, 20001)
    density = d.log_prob(s).exp()
    assert torch.trapezoid(density, s).item() == pytest.approx(1.0, abs=1e-8)       # normalised on [-1, 1]
    # -log p(u) = alpha_u u^2 + const (the paper's eq. 5)
    assert (d.log_prob(torch.tensor(0.5)) - d.log_prob(torch.tensor(0.0))).item() == pytest.approx(-params.alpha_u * 0.25)
    with pytest.raises(ValueError):                                           # outside [-1, 1]: validated ...
        d.log_prob(torch.tensor(1.5))
    unchecked = TruncatedNormal(torch.tensor(0.0), 14.0, -1.0, 1.0, validate_args=False)
    assert torch.isneginf(unchecked.log_prob(torch.tensor(1.5)))              # ... or probability 0
    torch.manual_seed(0)
    x = d.sample((20000,))
    assert ((x >= -1) & (x <= 1)).all() and abs(x.mean().item()) < 0.03 and x.std().item() == pytest.approx(
        2 / math.sqrt(12), rel=0.03)                                          # nearly uniform at this width


# ------------------------------------------------------------------------------------------ the scale class
def test_scale_class_is_a_mixture_of_random_walks_summed_exactly():
    """J = 2: the enumerated model (scale and r, q summed out, v conditioned) is
    log sum_c pi_c p(xhat, v | c), p(. | c) the J = 1 model with sigma_v -> s_c sigma_v (brute force per class)."""
    xhat, veh, vmask, v, params = crossing_scene(2, 5)
    mixed = params.replace(velocity_scales=(1.0, 3.0), scale_probs=(0.3, 0.7))
    per_class = torch.stack([brute_force(xhat, veh, vmask, v, params.replace(sigma_v=s * params.sigma_v))[0]
                             + math.log(p) for s, p in zip(mixed.velocity_scales, mixed.scale_probs)], -1)
    exact = per_class.logsumexp(-1)
    assert elbo_loglik(xhat, veh, vmask, mixed, v=v) == pytest.approx(exact.sum().item(), abs=1e-8, rel=0)
    tr = poutine.trace(osp_model).get_trace(xhat, veh, vmask, mixed)
    assert tr.nodes["scale"]["value"].shape == (4,)
    # J = 1 has no scale site: the paper's model, trace for trace
    assert "scale" not in poutine.trace(osp_model).get_trace(xhat, veh, vmask, params).nodes


def test_scale_class_forward_draws_and_default_is_todays_model():
    xhat, veh, vmask, v, params = crossing_scene(1, 30)
    obs = xhat[:, :3]
    pyro.set_rng_seed(5)
    a = sample_paths(obs, veh, vmask, params, n_free=20, num_samples=6)
    pyro.set_rng_seed(5)
    b = sample_paths(obs, veh, vmask, params.replace(velocity_scales=(1.0,), scale_probs=(1.0,)), n_free=20,
                     num_samples=6)
    assert all(torch.equal(p, q) for p, q in zip(a, b)) and (a.c == 0).all()
    mixed = params.replace(sigma_v=0.05, velocity_scales=(0.01, 10.0), scale_probs=(0.5, 0.5))
    pyro.set_rng_seed(6)
    d = sample_paths(obs, veh, vmask, mixed, n_free=20, num_samples=400)
    assert d.c.shape == (400, 4) and 0.4 < d.c.float().mean() < 0.6
    step = (d.v[..., 3:, :] - d.v[..., 2:-1, :]).std(dim=(-1, -2))                   # [400, 4] per-sample sd
    assert (step[d.c == 0] < 0.01).all() and (step[d.c == 1] > 0.3).all()


def test_free_steps_move_with_the_classes_future_scales():
    """``future_scales``: v_t of the observed steps (t < T_obs) moves with s_c sigma_v, of the free steps with f_c."""
    xhat, veh, vmask, v, params = crossing_scene(1, 30)
    obs = xhat[:, :3]
    swapped = params.replace(sigma_v=0.05, velocity_scales=(0.01, 10.0), future_scales=(10.0, 0.01),
                             scale_probs=(0.5, 0.5))
    pyro.set_rng_seed(6)
    d = sample_paths(obs, veh, vmask, swapped, n_free=20, num_samples=400)
    past = (d.v[..., 1:3, :] - d.v[..., 0:2, :]).abs().amax(dim=(-1, -2))             # v_1, v_2: observed steps
    free = (d.v[..., 3:, :] - d.v[..., 2:-1, :]).std(dim=(-1, -2))                    # v_3 ..: free steps
    assert (past[d.c == 0] < 0.01).all() and (free[d.c == 0] > 0.3).all()
    assert (past[d.c == 1] > 0.05).all() and (free[d.c == 1] < 0.01).all()


def test_scale_prior_follows_the_vehicle_ahead():
    """``ahead_scale_probs``: the ``scale`` site's prior is that table for the windows ``vehicle_ahead`` flags and
    ``scale_probs`` for the others; the same windows with every vehicle masked all take ``scale_probs``."""
    from osp_pyro.geometry import vehicle_ahead
    xhat, veh, vmask, v, params = crossing_scene(3, 30)
    ctx = params.replace(velocity_scales=(1.0, 3.0), scale_probs=(0.9, 0.1), ahead_scale_probs=(0.2, 0.8))
    obs = xhat[:, :20]
    ahead = vehicle_ahead(obs, veh, vmask, ctx)
    assert ahead.any() and not ahead.all()
    for mask, flags in ((vmask, ahead), (torch.zeros_like(vmask), torch.zeros_like(ahead))):
        tr = poutine.trace(osp_model).get_trace(obs, veh, mask, ctx, n_free=10)
        probs = tr.nodes["scale"]["fn"].probs
        want = torch.where(flags[:, None], torch.tensor([0.2, 0.8]), torch.tensor([0.9, 0.1])).to(probs.dtype)
        assert torch.allclose(probs, want)


def test_simulated_scene_records_the_scale_class():
    mixed = SIMULATION_PARAMS.replace(velocity_scales=(0.5, 2.0), scale_probs=(0.5, 0.5))
    scene = simulate_scene(n_clips=1, pedestrians_per_clip=12, params=mixed, seed=3)
    per_track = scene.latent.groupby("agent_id")["scale"].agg(["min", "max"])
    assert (per_track["min"] == per_track["max"]).all() and set(per_track["min"]) == {0, 1}
