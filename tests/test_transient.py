"""The desired velocity's transient (``OSPParams.transient_scale``, ``transient_rho``): the model's site, its closed
form, its fit and the importance sampler's use of it, each against an exact answer."""
from __future__ import annotations

import math

import pyro
import pytest
import torch
from pyro import poutine

from inference.fit.scales import HORIZON_STEPS, fit_scales, predictive
from inference.sampling import predict_osp
from inference.sampling.transient import prior_covariance, transient_proposal
from inference.types import PredictConfig
from inference.util.threads import torch_threads
from osp_pyro.model import osp_model, sample_paths, transient_covariance
from osp_pyro.params import OSPParams

pytestmark = pytest.mark.usefixtures("one_thread")          # many small torch operations
TRANSIENT = OSPParams(sigma_v=0.01, sigma_x=0.02, transient_scale=0.08, transient_rho=0.9)


def model_windows(params: OSPParams, n: int, seed: int, n_obs: int = 30, n_pred: int = 50):
    """(y, z, paths) of ``n`` windows drawn from ``osp_model`` with no vehicle: the random walk and the transient
    from the model (the transient innovating on the n_obs observed steps, decaying after), the anchored velocity
    observations y_t = u_t + N(0, (sigma_x / dt)^2 I) of u = v + e, the free displacements at 1..5 s."""
    pyro.set_rng_seed(seed)
    T = n_obs + n_pred
    veh = torch.zeros(n, 0, T, 2, dtype=torch.float64)
    # observed frames only place the steps (the latent draws are the prior's: nothing is conditioned on them)
    paths = sample_paths(torch.zeros(n, n_obs, 2, dtype=torch.float64), veh, torch.zeros(n, 0, dtype=torch.bool),
                         params, n_free=n_pred)
    u = paths.v + paths.e                                                            # [n, T - 1, 2]
    y = u[:, :n_obs - 1] + params.sigma_x / params.dt * torch.randn(n, n_obs - 1, 2, dtype=torch.float64)
    steps = torch.tensor([h for h in HORIZON_STEPS if h <= n_pred]) if n_pred < 50 else torch.tensor(HORIZON_STEPS)
    z = params.dt * u[:, n_obs - 1:].cumsum(1)[:, steps - 1] if len(steps) else None
    return y, z, paths


def test_paper_form_has_no_transient_site():
    obs = torch.zeros(2, 4, 2, dtype=torch.float64)
    veh, mask = torch.zeros(2, 0, 6, 2, dtype=torch.float64), torch.zeros(2, 0, dtype=torch.bool)
    nodes = poutine.trace(osp_model).get_trace(obs, veh, mask, OSPParams(), n_free=2).nodes
    assert not any(name.startswith("e_") for name in nodes)
    nodes = poutine.trace(osp_model).get_trace(obs, veh, mask, TRANSIENT, n_free=2).nodes
    assert [n for n in nodes if n.startswith("e_")] == ["e_0", "e_1", "e_2", "e_3", "e_4"]
    assert nodes["e_3"]["type"] == "sample" and not nodes["e_3"]["is_observed"]
    assert nodes["e_4"]["infer"].get("_deterministic")                              # decays on the free steps
    with pytest.raises(ValueError, match="transient_rho"):
        OSPParams(transient_rho=1.0)
    from osp_pyro.model import osp_steps_model
    a = torch.zeros(3, 2, 2, dtype=torch.float64)
    with pytest.raises(NotImplementedError, match="no transient"):          # a latent v there is the walk alone
        none = torch.zeros(3, 2, 0, 2, dtype=torch.float64)
        osp_steps_model(a, a, none, none, torch.zeros(3, 2, 0, dtype=torch.bool), TRANSIENT, v_mode="increments")


def test_the_models_transient_has_the_closed_form_covariance():
    """Moments of e_0..e_5 drawn by the model (3 observed steps, 3 free) against ``transient_covariance``."""
    n = 20000
    paths = model_windows(TRANSIENT, n, seed=3, n_obs=4, n_pred=3)[2]
    e = paths.e[..., 0]                                                               # [n, 6] one axis
    emp = e.T @ e / n
    exact = transient_covariance(6, TRANSIENT.transient_scale, TRANSIENT.transient_rho, switch=3)
    se = (exact.diagonal()[:, None] * exact.diagonal()[None] + exact ** 2).sqrt() / math.sqrt(n)
    assert ((emp - exact).abs() <= 4 * se).all(), (emp, exact)
    assert exact[5, 5] == pytest.approx(exact[3, 3] * 0.9 ** 4)                      # e_5 = rho^2 e_3


def test_transient_recovered_from_the_model():
    """(transient sd, rho, sigma_v, sigma_x) by the composite predictive fit on windows drawn from the model."""
    y, z, _ = model_windows(TRANSIENT, 2000, seed=1)
    start = OSPParams(sigma_v=0.02, sigma_x=0.05)
    with torch_threads(1):          # the fit's many small operations (as fit_route runs it)
        fitted, info = fit_scales(y, z, start, n_classes=1, iters=400, past_classes=None, transient=True)
        paper, info_paper = fit_scales(y, z, start, n_classes=1, iters=400, past_classes=None)
    assert info["loss"] < info["loss_start"] and info["transient"]
    assert fitted.transient_rho == pytest.approx(0.9, abs=0.03)
    assert fitted.transient_scale == pytest.approx(0.08, rel=0.2)
    assert fitted.sigma_v == pytest.approx(0.01, rel=0.3)
    assert paper.transient_scale == 0.0 and info["loss"] < info_paper["loss"]       # the paper's form fits worse


def test_proposal_is_the_exact_posterior_of_the_path_and_its_transient():
    """The bank's draws (u path, e_29) against dense Gaussian conditioning of the joint (u_0..u_29, e_29) on y."""
    n_obs, p = 6, TRANSIENT
    obs_sd = p.sigma_x / p.dt
    tp = transient_proposal(0, n_obs + 4, n_obs, p.sigma_v, obs_sd, 1.0, torch.float64, p.transient_scale,
                            p.transient_rho)
    Cu = prior_covariance(n_obs, p.sigma_v, p.transient_scale, p.transient_rho)
    Ce = transient_covariance(n_obs, p.transient_scale, p.transient_rho, n_obs - 1)
    J = torch.zeros(n_obs + 1, n_obs + 1, dtype=torch.float64)                       # joint (u, e_29)
    J[:n_obs, :n_obs], J[:n_obs, n_obs], J[n_obs, :n_obs], J[n_obs, n_obs] = Cu, Ce[-1], Ce[-1], Ce[-1, -1]
    o = torch.arange(n_obs - 1)
    gain = J[:, o] @ torch.linalg.inv(Cu[o][:, o] + obs_sd ** 2 * torch.eye(n_obs - 1, dtype=torch.float64))
    post = J - gain @ J[o]
    y = torch.tensor([[1.0, 0.2], [1.1, 0.1], [0.9, 0.3], [1.3, 0.0], [1.2, 0.1]], dtype=torch.float64)
    torch.testing.assert_close(tp.proposal.mean(y[None])[0], gain[:n_obs] @ y)          # E[u | y]
    e_mean = tp.e_gain @ (gain[:n_obs] @ y)
    torch.testing.assert_close(e_mean, gain[n_obs] @ y)                                 # E[e_29 | y]
    draws = torch.cat([tp.proposal.dev, tp.e_dev[:, None]], 1)[..., 0]                   # [M, n_obs + 1]
    emp = draws.T @ draws / len(draws)
    se = (post.diagonal()[:, None] * post.diagonal()[None] + post ** 2).sqrt() / math.sqrt(len(draws))
    assert ((emp - post).abs() <= 4 * se + 1e-12).all()


def _walk(n_obs: int = 30, n_pred: int = 50, seed: int = 0):
    """One window without vehicles, its observed frames drawn from the transient model."""
    y, _, _ = model_windows(TRANSIENT.replace(sigma_v=0.03), 1, seed=seed, n_obs=n_obs, n_pred=n_pred)
    obs = torch.cat([torch.zeros(1, 1, 2, dtype=torch.float64), TRANSIENT.dt * y.cumsum(1)], 1)
    obs = obs + torch.tensor([1.2, 0.0], dtype=torch.float64) * TRANSIENT.dt * torch.arange(n_obs)[None, :, None]
    return one_window(obs, n_pred)


def one_window(obs, n_pred: int = 50):
    """A Windows of one pedestrian observed at ``obs`` [1, n_obs, 2], no vehicle, an unknown (zero) future."""
    import numpy as np
    import pandas as pd

    from osp_pyro.data import Windows
    n_obs = obs.shape[1]
    index = pd.DataFrame({"clip": "synthetic", "start_frame": 0, "agent_id": np.arange(1), "scene": 0})
    scenes = pd.DataFrame({"clip": ["synthetic"], "start_frame": [0], "n_pedestrians": [1], "n_vehicles": [0],
                           "n_vehicles_stationary": [0]})
    return Windows(observed=obs, future=torch.zeros(1, n_pred, 2, dtype=torch.float64),
                   scene=torch.zeros(1, dtype=torch.long), vehicles=torch.zeros(1, 0, n_obs + n_pred, 2,
                                                                                 dtype=torch.float64),
                   vehicle_mask=torch.zeros(1, 0, dtype=torch.bool), index=index, scenes=scenes)


@pytest.mark.parametrize("classes", [1, 2])
def test_sampler_predictive_is_the_closed_form_without_vehicles(classes):
    """No vehicle: the sampler's free positions at 1..5 s have the closed-form predictive's mean and variance
    (``scales.predictive`` with the transient; a class mixture with J = 2)."""
    params = TRANSIENT.replace(sigma_v=0.03)
    if classes == 2:
        params = params.replace(velocity_scales=(1.0, 3.0), scale_probs=(0.4, 0.6), future_scales=(2.0, 0.5))
    assert_sampler_is_the_closed_form(_walk(), params, (params.transient_scale, params.transient_rho))


def assert_sampler_is_the_closed_form(w, params, transient, K: int = 16384) -> None:
    """The sampler's weighted free positions at 1..5 s of one window without vehicles against the closed-form class
    mixture (``scales.predictive`` with ``transient``): the mean within 4 Monte Carlo sd, the variance to 8 %."""
    pred = predict_osp(w, params, PredictConfig(n_samples=K, options={"dtype": "float64"}))
    x = pred.samples[0, :, torch.tensor(HORIZON_STEPS) - 1] - w.observed[0, -1]       # [K, H, 2]
    wt = pred.weights[0].double()
    assert float(pred.ess[0]) == pytest.approx(K)                                    # q = 1 everywhere: exact draws
    m, sd = closed_form_moments(w, params, transient)
    est = (wt[:, None, None] * x).sum(0)
    assert ((est - m).abs() <= 4 * sd[:, None] / math.sqrt(K) + 1e-9).all(), (est, m)
    emp_var = (wt[:, None, None] * (x - est).square()).sum(0).mean(-1)
    torch.testing.assert_close(emp_var, sd.square(), rtol=0.08, atol=1e-9)


def closed_form_moments(w, params, transient):
    """(mean [H, 2], sd per axis [H]) of one window's free positions at 1..5 s under the class mixture."""
    y = (w.observed[:, 1:] - w.observed[:, :-1]) / params.dt
    sig = torch.tensor(params.velocity_scales, dtype=torch.float64) * params.sigma_v
    free = torch.tensor(params.free_scales, dtype=torch.float64) * params.sigma_v
    lpc, mean, var = predictive(y, sig, torch.tensor(params.scale_probs, dtype=torch.float64).log(),
                                params.sigma_x / params.dt, params.dt, free_sigmas=free, transient=transient)
    pc = lpc[0].exp()                                                                 # [J]
    m = (pc[:, None, None] * mean[0]).sum(0)                                          # [H, 2]
    second = (pc[:, None] * (var + mean[0].square().sum(-1) / 2)).sum(0)              # E|x|^2 / 2 per axis
    return m, ((second - m.square().sum(-1) / 2).clamp_min(1e-12)).sqrt()


@pytest.mark.usefixtures("float64")                  # the scene's (test_model's) dtype conventions
def test_enumerated_model_with_the_transient_is_brute_force_over_decisions():
    """v and e conditioned, r and q enumerated: log p(xhat, v, e) = brute force over every (r, q) path of the
    paper's model moving at v + e (``test_model.brute_force``, which adds v's prior), plus e's AR(1) prior."""
    import sys
    from pathlib import Path

    from pyro.infer import TraceEnum_ELBO
    sys.path.insert(0, str(Path(__file__).parent))
    from test_model import brute_force, crossing_scene, empty_guide, log_prior_v

    from osp_pyro.model import velocity_data
    xhat, veh, vmask, v, params = crossing_scene(2, 5)
    p = params.replace(transient_scale=0.05, transient_rho=0.8)
    g = torch.Generator().manual_seed(4)
    e = 0.1 * torch.randn(v.shape, generator=g)                                    # float32, as v
    data = {**velocity_data(v), **{f"e_{t}": e[:, t] for t in range(e.shape[1])}}
    model = poutine.condition(osp_model, data=data)
    got = -TraceEnum_ELBO(max_plate_nesting=1).loss(model, empty_guide, xhat, veh, vmask, p)
    exact = brute_force(xhat, veh, vmask, v + e, params)[0] - log_prior_v(v + e, params) + log_prior_v(v, params)
    sd0 = p.transient_scale / math.sqrt(1 - p.transient_rho ** 2)
    e_prior = torch.distributions.Normal(0.0, sd0).log_prob(e[:, 0]).sum(-1) + torch.distributions.Normal(
        p.transient_rho * e[:, :-1], p.transient_scale).log_prob(e[:, 1:]).sum((-1, -2))
    assert got == pytest.approx(float((exact + e_prior).sum()), abs=1e-8, rel=1e-10)
