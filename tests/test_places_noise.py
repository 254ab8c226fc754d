"""A place's observation noise integrated over its spread (``inference.sampling.noise``), against exact answers: one
node is the sampler itself, the nodes' evidence is the dense Gaussian's, and with several nodes and no vehicle the
mixture's predictive has the closed-form Kalman mixture's mean and variance."""
import math

import numpy as np
import pytest
import torch
from scipy import stats

from inference.fit.scales import HORIZON_STEPS, predictive
from inference.sampling import predict_osp
from inference.sampling.context import make_context, read_options
from inference.sampling.noise import NoiseMixture, log_evidence, mixture_chunk, node_slots
from inference.sampling.sampler import predict_chunk, relative_observations
from inference.sampling.vehicles import Vehicles
from inference.types import PredictConfig
from inference.util.noise import window_keys
from osp_pyro.model import V0_SCALE
from osp_pyro.params import OSPParams
from osp_pyro.place import at_noise_node, at_place, noise_nodes
from tests.test_importance import make_scene
from tests.test_places import with_population

pytestmark = pytest.mark.usefixtures("one_thread")
F64 = torch.float64
TWO = OSPParams(sigma_v=0.03, sigma_x=0.02, velocity_scales=(1.0, 3.0), scale_probs=(0.4, 0.6),
                future_scales=(2.0, 0.5))


def walk(seed: int = 0, n_obs: int = 30, n_pred: int = 50, vehicles=(), jitter: float = 0.05):
    """One window: a walk at 1.2 m/s with position noise of sd ``jitter`` (m)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n_obs, dtype=F64)[:, None]
    obs = torch.cat([0.12 * t, 0.0 * t], 1) + jitter * torch.randn(n_obs, 2, generator=g, dtype=F64)
    return make_scene(obs, list(vehicles), n_pred=n_pred)


def spread(params: OSPParams, n: int, sd: float, evidence: bool = True) -> OSPParams:
    return params.replace(place={"site": None, "seen": False, "noise_nodes": n, "noise_sd": sd,
                                 "noise_evidence": evidence})


def test_nodes_are_gauss_hermite_over_the_log_noise_and_one_node_is_the_table():
    p = spread(TWO, 5, 0.4)
    sx, w = noise_nodes(p)
    x, wh = np.polynomial.hermite.hermgauss(5)
    assert np.allclose(np.log(np.array(sx) / p.sigma_x), math.sqrt(2) * 0.4 * x)
    assert np.allclose(w, wh / wh.sum()) and sum(w) == pytest.approx(1.0)
    # E[sigma_x^2] = sigma_x^2 exp(2 s^2): the nodes integrate the log-normal's moments
    assert float(np.dot(w, np.square(sx))) == pytest.approx(p.sigma_x ** 2 * math.exp(2 * 0.16), rel=1e-4)
    assert noise_nodes(TWO) == ((TWO.sigma_x,), (1.0,))
    assert noise_nodes(spread(TWO, 1, 0.4)) == ((TWO.sigma_x,), (1.0,))
    assert at_noise_node(p, 0.03).sigma_x == 0.03 and noise_nodes(at_noise_node(p, 0.03)) == ((0.03,), (1.0,))


def test_at_place_records_the_noise_spread_of_an_unseen_place():
    from osp_pyro.place import NOISE_EVIDENCE, NOISE_NODES, PlaceEffect, Population, population_of
    base = with_population()
    pop = population_of(base)
    pop = Population(**{**pop.__dict__, "noise_sd": 0.35, "clip_noise_sd": 0.2})
    p = at_place(base.replace(population=pop.to_dict()))
    assert p.place["noise_nodes"] == NOISE_NODES and p.place["noise_sd"] == pytest.approx(0.35)
    seen = at_place(base.replace(population=pop.to_dict()), effect=PlaceEffect((0.0, 0.0), (0.0, 0.0), 0.0, 0.0,
                                                                               log_noise_sd=0.15))
    assert seen.place["noise_sd"] == pytest.approx(math.hypot(0.15, 0.2))     # a new clip at a seen site
    assert len(noise_nodes(p)[0]) == NOISE_NODES and p.place["noise_evidence"] is NOISE_EVIDENCE


def test_node_slots_are_stratified_and_spread_over_each_nodes_draws():
    lp = torch.tensor([[0.5, 0.25, 0.25], [1.0, 0.0, 0.0]], dtype=F64).clamp_min(1e-300).log()
    node, draw = node_slots(lp, 8)
    assert node.tolist() == [[0, 0, 0, 0, 1, 1, 2, 2], [0] * 8]
    assert draw.tolist() == [[1, 3, 5, 7, 2, 6, 2, 6], list(range(8))]


def test_one_node_is_the_sampler_bit_for_bit():
    """The mixture machinery with a single node returns the sampler's own samples, weights to 1e-12."""
    w = walk(1, vehicles=[((3.5, -6.0), (0.0, 4.0))])
    config = PredictConfig(n_samples=64, seed=3)
    ctx = make_context(TWO, config, w.n_obs, w.n_pred, options=read_options(config))
    ref = predict_chunk(w, TWO, config, ctx)
    got = mixture_chunk(w, config, NoiseMixture([ctx], torch.zeros(1, dtype=F64), predict_chunk))
    assert torch.equal(got.samples, ref.samples)
    torch.testing.assert_close(got.weights.double(), ref.weights.double(), rtol=0, atol=1e-12)
    # and predict_osp with one node (or none recorded) is today's sampler
    a = predict_osp(w, spread(TWO, 1, 0.5), config)
    b = predict_osp(w, TWO, config)
    assert torch.equal(a.samples, b.samples) and torch.equal(a.weights, b.weights)


def dense_log_evidence(w, params: OSPParams) -> float:
    """log sum_c pi_c N(y; 0, V0^2 11' + s_c^2 min(i, j) + r^2 I), both axes, by scipy (y = dxhat / dt)."""
    y = ((w.observed[0, 1:] - w.observed[0, :-1]) / params.dt).numpy()
    m = len(y)
    i = np.arange(m)
    terms = []
    for s, pi in zip(params.velocity_scales, params.scale_probs):
        C = V0_SCALE ** 2 + (s * params.sigma_v) ** 2 * np.minimum(i[:, None], i[None]) + (params.sigma_x / params.dt) ** 2 * np.eye(m)
        terms.append(math.log(pi) + sum(stats.multivariate_normal(np.zeros(m), C).logpdf(y[:, a]) for a in range(2)))
    return float(np.logaddexp.reduce(terms))


def test_node_evidence_is_the_dense_gaussians_without_vehicles():
    w = walk(2)
    config = PredictConfig(n_samples=32, seed=0)
    origin, obs = relative_observations(w)
    got, exact = [], []
    for sx in (0.01, 0.02, 0.05):
        p = TWO.replace(sigma_x=sx)
        ctx = make_context(p, config, w.n_obs, w.n_pred, options=read_options(config))
        veh = Vehicles.of(w, "cv", p.min_vehicle_speed, origin)
        got.append(float(log_evidence(ctx, obs, veh, ctx.bank.bank.rows(window_keys(w.index), 32))[0]))
        exact.append(dense_log_evidence(w, p))
    # one constant (the Jacobian of y = dxhat / dt) in every node; the differences are exact
    assert np.allclose(np.diff(got), np.diff(exact), atol=1e-8)


@pytest.mark.parametrize("evidence", [True, False])
def test_mixture_predictive_is_the_closed_form_kalman_mixture_without_vehicles(evidence):
    """No vehicle, 3 nodes x 2 classes: the weighted samples' mean and variance at 1..5 s are those of the mixture of
    the nodes' closed-form predictives (``scales.predictive``) under p(n | y) from the dense evidence (or the
    population's weights: the evidence cut) and each node's p(c | y, n)."""
    params = spread(TWO, 3, 0.6, evidence)
    w = walk(0, jitter=0.02)                     # between the nodes at 0.020 and 0.057 m (p(n | y) .85, .15)
    K = 16384
    pred = predict_osp(w, params, PredictConfig(n_samples=K, options={"dtype": "float64"}))
    x = pred.samples[0, :, torch.tensor(HORIZON_STEPS) - 1] - w.observed[0, -1]       # [K, H, 2]
    wt = pred.weights[0].double()
    y = (w.observed[:, 1:] - w.observed[:, :-1]) / params.dt
    sig = torch.tensor(params.velocity_scales, dtype=F64) * params.sigma_v
    free = torch.tensor(params.free_scales, dtype=F64) * params.sigma_v
    sigmas, prior = noise_nodes(params)
    logz = torch.tensor([math.log(pw) + dense_log_evidence(w, params.replace(sigma_x=s)) for s, pw in zip(sigmas, prior)])
    pn = torch.softmax(logz, 0) if evidence else torch.tensor(prior, dtype=F64)
    assert int((pn > 0.05).sum()) >= 2                                # the case mixes two nodes or more
    m, second = 0.0, 0.0
    for s, p_n in zip(sigmas, pn):
        lpc, mean, var = predictive(y, sig, torch.tensor(params.scale_probs, dtype=F64).log(), s / params.dt,
                                    params.dt, free_sigmas=free)
        pc = lpc[0].exp()
        m = m + p_n * (pc[:, None, None] * mean[0]).sum(0)                           # [H, 2]
        second = second + p_n * (pc[:, None] * (var + mean[0].square().sum(-1) / 2)).sum(0)
    est = (wt[:, None, None] * x).sum(0)
    sd = (second - m.square().sum(-1) / 2).clamp_min(1e-12).sqrt()                    # [H] per axis
    assert ((est - m).abs() <= 4 * sd[:, None] / math.sqrt(K) + 1e-9).all(), (est, m)
    emp_var = (wt[:, None, None] * (x - est).square()).sum(0).mean(-1)
    torch.testing.assert_close(emp_var, sd.square(), rtol=0.08, atol=1e-9)


def test_mixture_does_not_depend_on_chunking():
    """Two windows (one near a vehicle) predicted together or one per chunk: the same samples and weights, with the
    nodes weighed by each window's evidence (keyed noise; the evidence is per window)."""
    import pandas as pd

    from osp_pyro.data import Windows
    a, b = walk(5, vehicles=[((3.5, -6.0), (0.0, 4.0))]), walk(6, vehicles=[((3.5, -6.0), (0.0, 4.0))])
    index = pd.concat([a.index, b.index.assign(agent_id=1)], ignore_index=True)
    scenes = a.scenes.assign(n_pedestrians=2)
    both = Windows(observed=torch.cat([a.observed, b.observed]), future=torch.cat([a.future, b.future]),
                   scene=torch.zeros(2, dtype=torch.long), vehicles=a.vehicles, vehicle_mask=a.vehicle_mask,
                   index=index, scenes=scenes)
    params = spread(TWO, 3, 0.5)
    opts = {"dtype": "float64"}
    whole = predict_osp(both, params, PredictConfig(n_samples=48, seed=2, options=opts))
    split = predict_osp(both, params, PredictConfig(n_samples=48, seed=2, options={**opts, "chunk_size": 1}))
    torch.testing.assert_close(whole.samples, split.samples, rtol=0, atol=1e-12)
    torch.testing.assert_close(whole.weights.double(), split.weights.double(), rtol=0, atol=1e-12)


def test_mixture_decisions_are_the_nodes_own_mixed_by_their_weights():
    """Near a vehicle, nodes weighed by the population's weights (the default): the mixture's p_attention, p_none, p_yield
    and p_scale are sum_n p(n | y) times node n's own decisions (the sampler at sigma_x^n, keyed noise, so the same
    whichever windows share its call), and the forecast's zarr variables carry them."""
    from inference.prediction.forecast import to_dataset
    w = walk(7, vehicles=[((3.5, -6.0), (0.0, 4.0))])
    params = spread(TWO, 3, 0.5, evidence=False)
    cfg = PredictConfig(n_samples=64, seed=3, options={"dtype": "float64"})
    mixed = predict_osp(w, params, cfg)
    sigmas, prior = noise_nodes(params)
    log_post = torch.tensor(prior, dtype=F64).log()[None]                       # [1, 3]: the population's
    node, _ = node_slots(log_post - log_post.logsumexp(1, keepdim=True), 64)
    post = torch.where(torch.nn.functional.one_hot(node, 3).sum(1) > 0, log_post.exp(), 0.0)
    post = post / post.sum(1, keepdim=True)                                       # [1, 3]
    nodes = [predict_osp(w, at_noise_node(params, s), cfg) for s in sigmas]
    assert mixed.p_attention is not None and (post > 0).sum() == 3
    assert (nodes[0].p_scale - nodes[2].p_scale).abs().max() > 1e-3         # the nodes' posteriors differ
    for name in ("p_attention", "p_none", "p_yield", "p_scale"):
        ref = sum(post[0, n] * getattr(p, name).double() for n, p in enumerate(nodes))
        torch.testing.assert_close(getattr(mixed, name).double(), ref, rtol=0, atol=1e-10)
    ds = to_dataset(w, mixed, method="osp")
    assert {"p_attention", "p_none", "p_yield", "p_scale"} <= set(ds.data_vars)


def test_nodes_draw_from_their_own_noise_streams():
    """Nodes at (numerically) one sigma_x: the mixture's K samples are K distinct draws, not the same draw taken by two
    nodes (which share draw indices: ``node_slots``); on one noise stream nodes 0 and 2 of 3 gave exact copies."""
    from inference.sampling.noise import node_seed
    params = spread(TWO, 3, 1e-12, evidence=False)
    pred = predict_osp(walk(3), params, PredictConfig(n_samples=48, seed=7, options={"dtype": "float64"}))
    x = pred.samples[0, :, -1].double()                                            # [K, 2]
    d = torch.cdist(x, x) + torch.eye(len(x), dtype=F64)
    assert float(d.min()) > 1e-6
    assert len({node_seed(7, n) for n in range(9)}) == 9 and node_seed(0, 0) == 0
