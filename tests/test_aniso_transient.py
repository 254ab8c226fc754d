"""The transient anisotropic in the observed heading's frame (``OSPParams.transient_along``, fit option
``transient_axes="heading"``): b = 1 is the isotropic model exactly; the model's law, the class fit's closed form, the
sampler's per-axis evidence and proposal against dense Gaussians over the whole window; the sampler's predictive
against the closed form per axis; the fit's recovery of b; the methods and levels that must refuse it."""
from __future__ import annotations

import json
import math

import pyro
import pytest
import torch

from inference.evaluation.methods import check_model_parts
from inference.fit.routes import fit_route
from inference.fit.scales import HORIZON_STEPS, composite_nll, fit_scales, heading_nll, predictive
from inference.sampling import predict_osp
from inference.sampling.heading import from_frame, to_frame
from inference.sampling.transient import prior_covariance, transient_log_evidence, transient_proposal
from inference.types import PredictConfig
from osp_pyro.model import sample_paths, transient_covariance, transient_frame, transient_tril
from osp_pyro.params import OSPParams
from tests.test_transient import one_window

pytestmark = pytest.mark.usefixtures("one_thread")          # many small torch operations
D = torch.float64
Tensor = torch.Tensor
HEADING = OSPParams(sigma_v=0.03, sigma_x=0.02, transient_scale=0.08, transient_rho=0.9, transient_along=(0.5,))
U = torch.tensor([0.6, 0.8], dtype=D)                     # the walkers' heading below


def straight(n: int, n_obs: int = 30, speed: float = 1.2) -> torch.Tensor:
    """[n, n_obs, 2] pedestrians walking straight along ``U`` at ``speed`` m/s."""
    t = torch.arange(n_obs, dtype=D) * 0.1
    return (speed * t[:, None] * U).expand(n, n_obs, 2).clone()


def dense_covariance(C_along: Tensor, C_across: Tensor, u: Tensor) -> Tensor:
    """[2m, 2m] the covariance of (a_0, a_1, .. a_{m-1}) in x / y (interleaved x, y) of a path with per-axis covariance
    ``C_along`` / ``C_across`` [m, m] along ``u`` and its normal."""
    n = torch.stack([-u[1], u[0]])
    return torch.kron(C_along, torch.outer(u, u)) + torch.kron(C_across, torch.outer(n, n))


def test_b1_is_the_isotropic_model_and_default_files_do_not_change():
    """b = 1: the heading closed form is ``composite_nll`` (to rounding), the parameters are isotropic (no part, no
    rotation in the sampler: bit-identical samples), and a file without it is written as before."""
    g = torch.Generator().manual_seed(0)
    B, m = 6, 29
    y, z = torch.randn(B, m, 2, generator=g, dtype=D), torch.randn(B, 5, 2, generator=g, dtype=D)
    frame = torch.nn.functional.normalize(torch.randn(B, 2, generator=g, dtype=D), dim=-1)
    sig, fut = torch.tensor([0.05, 0.05, 0.1, 0.1], dtype=D), torch.tensor([0.02, 0.2, 0.02, 0.2], dtype=D)
    log_pi = torch.log_softmax(torch.randn(B, 4, generator=g, dtype=D), -1)
    tr = (torch.tensor([0.1, 0.1, 0.2, 0.2], dtype=D)[:, None, None], torch.tensor([0.8, 0.8, 0.95, 0.95], dtype=D)[
        :, None, None])
    rho = torch.tensor(0.97, dtype=D)
    iso = composite_nll(y, z, sig, log_pi, 0.1, 0.1, free_sigmas=fut, shared=2, transient=tr, free_rho=rho)
    one = heading_nll(y, z, frame, sig, log_pi, 0.1, 0.1, free_sigmas=fut, shared=2, transient=tr,
                      along=torch.ones(4, dtype=D), free_rho=rho)
    torch.testing.assert_close(one, iso, rtol=0, atol=1e-12)
    flat = HEADING.replace(transient_along=(1.0,))
    assert not flat.heading_transient and "heading transients" not in flat.parts
    assert "transient_along" not in json.loads(OSPParams().to_json())
    w = one_window(straight(1))
    cfg = PredictConfig(n_samples=32, options={"dtype": "float64"})
    a, b = predict_osp(w, HEADING.replace(transient_along=()), cfg), predict_osp(w, flat, cfg)
    assert torch.equal(a.samples, b.samples) and torch.equal(a.weights, b.weights)


def test_the_file_round_trips_and_checks_its_values():
    back = OSPParams.from_dict(json.loads(HEADING.to_json()))
    assert back.transient_along == (0.5,) and back.heading_transient and "heading transients" in back.parts
    with pytest.raises(ValueError, match="transient_along"):
        HEADING.replace(transient_along=(0.5, 0.5))                      # one per class
    with pytest.raises(ValueError, match="transient_along"):
        HEADING.replace(transient_along=(-1.0,))
    with pytest.raises(ValueError, match="transient_along"):
        OSPParams(transient_along=(0.5,))                                # no transient to shape


def test_the_models_transient_has_the_anisotropic_covariance():
    """``transient_tril`` is the factor of scale^2 (b^2 u u' + b^-2 n n'); the model's innovations e_2 - rho e_1 of
    walkers heading along U have that covariance in x / y (Monte Carlo, 4 standard errors)."""
    u, n = U, torch.stack([-U[1], U[0]])
    tril = transient_tril(U[None], torch.tensor(0.08, dtype=D), torch.tensor(0.5, dtype=D))[0]
    exact = 0.08 ** 2 * (0.25 * torch.outer(u, u) + 4.0 * torch.outer(n, n))
    torch.testing.assert_close(tril @ tril.T, exact)
    N = 20000
    pyro.set_rng_seed(0)
    paths = sample_paths(straight(N, n_obs=4), torch.zeros(N, 0, 6, 2, dtype=D), torch.zeros(N, 0, dtype=torch.bool),
                         HEADING, n_free=2)
    inn = paths.e[:, 2] - 0.9 * paths.e[:, 1]                                        # [N, 2]
    emp = inn.T @ inn / N
    se = (exact.diagonal()[:, None] * exact.diagonal()[None] + exact ** 2).sqrt() / math.sqrt(N)
    assert ((emp - exact).abs() <= 4 * se).all(), (emp, exact)
    e0 = paths.e[:, 0]                                                                # stationary: / (1 - rho^2)
    assert ((e0.T @ e0 / N - exact / 0.19).abs() <= 4 * se / 0.19).all()


def test_the_evidence_is_the_dense_gaussian_of_the_whole_window():
    """The sampler's per-axis class evidence of y in the heading frame equals log N(y; 0, Sigma) of the whole window's
    2m-vector in x / y, Sigma the dense covariance of the anisotropic transient plus the walk and the noise."""
    g = torch.Generator().manual_seed(1)
    m, obs_sd = 5, 0.2
    sigmas, scales, rhos, along = torch.tensor([0.03, 0.09], dtype=D), (0.08, 0.05), (0.9, 0.6), (0.5, 1.7)
    frames = torch.nn.functional.normalize(torch.randn(3, 2, generator=g, dtype=D), dim=-1)
    y = 0.3 * torch.randn(3, m, 2, generator=g, dtype=D)
    got = transient_log_evidence(to_frame(y, frames), sigmas, obs_sd, scales, rhos, along)
    for b in range(3):
        for c in range(2):
            Ca, Cc = (prior_covariance(m, float(sigmas[c]), scales[c] * f, rhos[c]) for f in (along[c], 1 / along[c]))
            S = dense_covariance(Ca, Cc, frames[b]) + obs_sd ** 2 * torch.eye(2 * m, dtype=D)
            ref = torch.distributions.MultivariateNormal(torch.zeros(2 * m, dtype=D), S).log_prob(y[b].reshape(-1))
            torch.testing.assert_close(got[b, c], ref, rtol=0, atol=1e-10)


def test_the_proposal_is_the_dense_posterior_of_the_path_in_x_y():
    """The anisotropic proposal's mean (rotated back) is the dense conditioning of the whole (u_0..u_{n-1}) in x / y
    on y, and its bank draws (rotated back) have that posterior's covariance (Monte Carlo, 4 standard errors)."""
    n_obs, p, b = 6, HEADING, 0.5
    obs_sd = p.sigma_x / p.dt
    tp = transient_proposal(0, n_obs + 4, n_obs, p.sigma_v, obs_sd, 1.0, D, p.transient_scale, p.transient_rho,
                            along=b)
    Ca, Cc = (prior_covariance(n_obs, p.sigma_v, p.transient_scale * f, p.transient_rho) for f in (b, 1 / b))
    S = dense_covariance(Ca, Cc, U)                                                   # [2 n_obs, 2 n_obs]
    o = torch.arange(2 * (n_obs - 1))                                                 # y observes u_0..u_{n-2}
    gain = S[:, o] @ torch.linalg.inv(S[o][:, o] + obs_sd ** 2 * torch.eye(len(o), dtype=D))
    post = S - gain @ S[o]
    y = torch.tensor([[1.0, 0.2], [1.1, 0.1], [0.9, 0.3], [1.3, 0.0], [1.2, 0.1]], dtype=D)
    mean = from_frame(tp.proposal.mean(to_frame(y[None], U[None])), U[None])[0]       # [n_obs, 2]
    torch.testing.assert_close(mean.reshape(-1), gain @ y.reshape(-1))
    draws = from_frame(tp.proposal.dev, U[None].expand(len(tp.proposal.dev), 2)).reshape(len(tp.proposal.dev), -1)
    emp = draws.T @ draws / len(draws)
    se = (post.diagonal()[:, None] * post.diagonal()[None] + post ** 2).sqrt() / math.sqrt(len(draws))
    assert ((emp - post).abs() <= 4 * se + 1e-12).all()
    Ce = [transient_covariance(n_obs, p.transient_scale * f, p.transient_rho, n_obs - 1)[-1] for f in (b, 1 / b)]
    for a, C in enumerate((Ca, Cc)):                                                  # E[e_29 | u] per axis
        torch.testing.assert_close(tp.e_gain[:, a], torch.linalg.solve(C, Ce[a]))


@pytest.mark.parametrize("classes", [1, 2])
def test_sampler_predictive_is_the_closed_form_per_axis(classes):
    """No vehicle: the sampler's free positions at 1..5 s, in the window's heading frame, have the closed form's mean
    and per-axis variance (along and across differ: the test sees the anisotropy, not only the total)."""
    params = HEADING.replace(transient_along=(0.4,), transient_scale=0.12)
    if classes == 2:
        params = params.replace(velocity_scales=(1.0, 1.5), scale_probs=(0.4, 0.6), class_transient_scales=(0.12, 0.08),
                                class_transient_rhos=(0.9, 0.7), transient_scale=0.0, transient_rho=0.0,
                                transient_along=(0.4, 0.6))
    g = torch.Generator().manual_seed(2)
    obs = straight(1) + 0.01 * torch.randn(1, 30, 2, generator=g, dtype=D)
    w = one_window(obs)
    m, sd = frame_moments(w, params)
    K = 16384
    pred = predict_osp(w, params, PredictConfig(n_samples=K, options={"dtype": "float64"}))
    frame = transient_frame(w.observed, params)
    x = to_frame((pred.samples[0, :, torch.tensor(HORIZON_STEPS) - 1] - w.observed[0, -1])[None], frame)[0]
    wt = pred.weights[0].double()
    assert float(pred.ess[0]) == pytest.approx(K)                                    # q = 1 everywhere: exact draws
    est = (wt[:, None, None] * x).sum(0)                                              # [H, 2]
    assert ((est - m).abs() <= 4 * sd / math.sqrt(K) + 1e-9).all(), (est, m)
    emp_sd = (wt[:, None, None] * (x - est).square()).sum(0).sqrt()
    torch.testing.assert_close(emp_sd, sd, rtol=0.04, atol=1e-9)
    assert (sd[:2, 1] > 1.1 * sd[:2, 0]).all()                                        # across wider at 1-2 s


def frame_moments(w, params) -> tuple[Tensor, Tensor]:
    """(mean [H, 2], sd [H, 2]) of one window's free displacement at 1..5 s in its heading frame: the class mixture of
    the closed form per axis (``scales.predictive`` on each axis, each class's transient sd x b_c along, / b_c
    across)."""
    frame = transient_frame(w.observed, params)
    y = to_frame((w.observed[:, 1:] - w.observed[:, :-1]) / params.dt, frame)
    sig = torch.tensor(params.velocity_scales, dtype=D) * params.sigma_v
    scales, rhos = (torch.tensor(a, dtype=D)[:, None, None] for a in params.transients)
    b = torch.tensor(params.transient_along, dtype=D)[:, None, None]
    out = [predictive(y[..., a:a + 1], sig, torch.zeros(len(sig), dtype=D), params.sigma_x / params.dt, params.dt,
                      transient=(scales * f, rhos)) for a, f in ((0, b), (1, 1 / b))]
    pc = torch.softmax(out[0][0][0] + out[1][0][0] + torch.tensor(params.scale_probs, dtype=D).log(), -1)
    mean = torch.cat([out[0][1][0], out[1][1][0]], -1)
    var = torch.stack([out[0][2], out[1][2]], -1)
    m = (pc[:, None, None] * mean).sum(0)
    return m, ((pc[:, None, None] * (var + mean.square())).sum(0) - m.square()).sqrt()


def test_fit_recovers_the_along_factor():
    """Windows drawn from the model (walkers along U, transient sd 0.08 x 0.5 along and / 0.5 across): the composite
    fit in the heading frame finds b back, and fits better than the isotropic transient."""
    N, n_obs, p = 800, 30, HEADING.replace(sigma_v=0.01)
    pyro.set_rng_seed(3)
    paths = sample_paths(straight(N), torch.zeros(N, 0, 80, 2, dtype=D), torch.zeros(N, 0, dtype=torch.bool), p,
                         n_free=50)
    u = paths.v + paths.e
    y = u[:, :n_obs - 1] + p.sigma_x / p.dt * torch.randn(N, n_obs - 1, 2, dtype=D)
    z = p.dt * u[:, n_obs - 1:].cumsum(1)[:, torch.tensor(HORIZON_STEPS) - 1]
    start = OSPParams(sigma_v=0.02, sigma_x=0.05)
    frame = transient_frame(straight(N), p)
    fitted, info = fit_scales(y, z, start, n_classes=1, iters=250, past_classes=None, transient=True, frame=frame)
    _, iso = fit_scales(y, z, start, n_classes=1, iters=250, past_classes=None, transient=True)
    assert info["transient_axes"] == "heading" and fitted.heading_transient
    assert fitted.transient_along[0] == pytest.approx(0.5, rel=0.15)
    assert fitted.transient_scale == pytest.approx(0.08, rel=0.2)
    assert info["loss"] < iso["loss"]


def test_methods_and_levels_without_it_refuse_it():
    check_model_parts(["osp", "osp-no-vehicles", "osp-av"], HEADING.parts)
    for method in ("osp-smc", "osp-nuts", "osp-guide", "osp-compat", "osp-csis"):
        with pytest.raises(ValueError, match="transient_axes"):
            check_model_parts([method], HEADING.parts)
    with pytest.raises(ValueError, match="needs a transient"):
        fit_route(None, transient_axes="heading")
    with pytest.raises(ValueError, match="transient_axes"):
        fit_route(None, transient_axes="sideways")


@pytest.mark.usefixtures("float64")                  # the scene's (test_model's) dtype conventions
def test_enumerated_model_with_the_heading_transient_is_brute_force_over_decisions():
    """v and e conditioned, r and q enumerated: log p(xhat, v, e) = brute force over every (r, q) path of the paper's
    model moving at v + e, plus e's AR(1) prior written per axis of the heading frame (sd x b along, / b across)."""
    import sys
    from pathlib import Path

    from pyro import poutine
    from pyro.infer import TraceEnum_ELBO
    sys.path.insert(0, str(Path(__file__).parent))
    from test_model import brute_force, crossing_scene, empty_guide, log_prior_v

    from osp_pyro.model import osp_model, velocity_data
    xhat, veh, vmask, v, params = crossing_scene(2, 5)
    p = params.replace(transient_scale=0.05, transient_rho=0.8, transient_along=(0.6,))
    g = torch.Generator().manual_seed(4)
    e = 0.1 * torch.randn(v.shape, generator=g)
    data = {**velocity_data(v), **{f"e_{t}": e[:, t] for t in range(e.shape[1])}}
    got = -TraceEnum_ELBO(max_plate_nesting=1).loss(poutine.condition(osp_model, data=data), empty_guide, xhat, veh,
                                                    vmask, p)
    exact = brute_force(xhat, veh, vmask, v + e, params)[0] - log_prior_v(v + e, params) + log_prior_v(v, params)
    frame = transient_frame(xhat.double(), p)
    ef = to_frame(e.double(), frame)                                                   # [B, T, 2] along, across
    sd = torch.tensor([0.05 * 0.6, 0.05 / 0.6], dtype=D)
    N = torch.distributions.Normal
    e_prior = N(0.0, sd / math.sqrt(1 - 0.64)).log_prob(ef[:, 0]).sum(-1) + N(0.8 * ef[:, :-1], sd).log_prob(
        ef[:, 1:]).sum((-1, -2))
    assert got == pytest.approx(float((exact + e_prior).sum()), abs=1e-8, rel=1e-10)
