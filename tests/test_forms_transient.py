"""One transient per scale class (``OSPParams.class_transient_scales``, ``class_transient_rhos``): the parameters,
the model's sites, the importance sampler's predictive and the fit, each against an exact answer."""
from __future__ import annotations

import json
import math

import pytest
import torch
from pyro import poutine

from inference.fit.scales import HORIZON_STEPS, fit_scales
from inference.util.threads import torch_threads
from osp_pyro.drift import decay_tables
from osp_pyro.model import osp_model
from osp_pyro.params import OSPParams
from tests.test_transient import assert_sampler_is_the_closed_form, closed_form_moments, one_window

pytestmark = pytest.mark.usefixtures("one_thread")          # many small torch operations
# two classes: a calm one whose sway fades in a few steps, a manoeuvring one whose deviation fades over seconds
CLASSES = OSPParams(sigma_v=0.01, sigma_x=0.02, velocity_scales=(1.0, 3.0), scale_probs=(0.4, 0.6),
                    class_transient_scales=(0.03, 0.12), class_transient_rhos=(0.6, 0.95))


def test_class_transients_are_validated_and_round_trip():
    assert CLASSES.has_transient and CLASSES.class_transient(1) == (0.12, 0.95)
    assert CLASSES.transients == ((0.03, 0.12), (0.6, 0.95))
    assert OSPParams.from_dict(json.loads(CLASSES.to_json())) == CLASSES
    assert "class_transient" not in OSPParams().to_json()              # files without them are written as before
    assert not OSPParams().has_transient and OSPParams(transient_scale=0.1, transient_rho=0.5).class_transient(3) \
        == (0.1, 0.5)
    with pytest.raises(ValueError, match="one entry per scale class"):
        CLASSES.replace(class_transient_rhos=(0.5,))
    with pytest.raises(ValueError, match=r"class_transient_rhos\[1\] = 1.0"):
        CLASSES.replace(class_transient_rhos=(0.5, 1.0))
    with pytest.raises(ValueError, match=r"class_transient_scales\[0\] = 0.0"):
        CLASSES.replace(class_transient_scales=(0.0, 0.1))
    assert not CLASSES.single_walk().class_transient_scales


def test_the_models_transient_is_each_windows_class_ar1():
    """Class and every e_t conditioned: the e sites' log density is the AR(1) of each window's own class
    (stationary e_0, rho_c e_{t-1} + N(0, scale_c^2) while observed, e_t = rho_c e_{t-1} deterministic after)."""
    n_obs, n_free = 4, 3
    obs = torch.zeros(2, n_obs, 2, dtype=torch.float64)
    veh, mask = torch.zeros(2, 0, n_obs + n_free, 2, dtype=torch.float64), torch.zeros(2, 0, dtype=torch.bool)
    g = torch.Generator().manual_seed(0)
    e = 0.1 * torch.randn(2, n_obs, 2, generator=g, dtype=torch.float64)      # e_0 .. e_{n_obs - 1}
    c = torch.tensor([1, 0])
    data = {"scale": c, **{f"e_{t}": e[:, t] for t in range(n_obs)}}
    tr = poutine.trace(poutine.condition(osp_model, data=data)).get_trace(obs, veh, mask, CLASSES, n_free=n_free)
    tr.compute_log_prob()
    got = sum(tr.nodes[f"e_{t}"]["log_prob"] for t in range(n_obs))                  # [2]
    for b in range(2):
        scale, rho = CLASSES.class_transient(int(c[b]))
        normal = lambda loc, sd: torch.distributions.Normal(loc, torch.tensor(sd, dtype=torch.float64))  # noqa: E731
        exact = normal(0.0, scale / math.sqrt(1 - rho ** 2)).log_prob(e[b, 0]).sum() + normal(
            rho * e[b, :-1], scale).log_prob(e[b, 1:]).sum()
        assert float(got[b]) == pytest.approx(float(exact), rel=1e-12)
        # the free steps decay at the window's own rate
        rho = CLASSES.class_transient(int(c[b]))[1]
        torch.testing.assert_close(tr.nodes[f"e_{n_obs + 1}"]["value"][b], rho ** 2 * e[b, -1])


def _walk(params: OSPParams, n_obs: int = 30, n_pred: int = 50):
    """One window without vehicles: a walk at 1.2 m/s along x with a slowdown in its last second."""
    speed = torch.full((n_obs,), 1.2, dtype=torch.float64)
    speed[-10:] = torch.linspace(1.1, 0.4, 10, dtype=torch.float64)
    obs = torch.zeros(1, n_obs, 2, dtype=torch.float64)
    obs[0, 1:, 0] = params.dt * speed[1:].cumsum(0)
    obs[0, :, 1] = 0.02 * torch.sin(torch.arange(n_obs, dtype=torch.float64))
    return one_window(obs, n_pred)


def test_sampler_predictive_is_the_closed_form_with_class_transients():
    """No vehicle: the sampler's weighted free positions at 1..5 s have the mean and variance of the closed-form
    class mixture in which each class has its own transient (``scales.predictive``)."""
    params = CLASSES.replace(sigma_v=0.03, future_scales=(2.0, 0.5))
    tr = tuple(torch.tensor(v, dtype=torch.float64)[:, None, None]
               for v in (params.class_transient_scales, params.class_transient_rhos))
    w = _walk(params)
    assert_sampler_is_the_closed_form(w, params, tr, K=16384)
    # and the classes' transients matter: one shared transient predicts another mean
    m, sd = closed_form_moments(w, params, tr)
    shared, _ = closed_form_moments(w, params, (0.12, 0.95))
    assert (shared - m).abs().max() > 20 * sd.max() / math.sqrt(16384)


def test_decay_tables_per_sample_are_the_scalar_ones():
    rho = torch.tensor([[0.6, 0.95]], dtype=torch.float64)
    lost, xlost = decay_tables(rho, 50, 0.1)                                        # [1, 2, 51]
    for k, r in enumerate((0.6, 0.95)):
        one = decay_tables(r, 50, 0.1)
        torch.testing.assert_close(lost[0, k], one[0])
        torch.testing.assert_close(xlost[0, k], one[1])


@pytest.mark.slow
def test_class_transients_recovered_from_the_model():
    """Two tied classes with their own transients, windows drawn from the model: the composite predictive fit with
    ``transient="class"`` recovers each class's rho and scale, and fits better than one shared transient."""
    import pyro

    from osp_pyro.model import sample_paths
    # the calm class's sway big enough to be seen in 1..5 s displacements (0.03 m/s per step at rho 0.6 is not)
    truth = CLASSES.replace(sigma_v=0.005, velocity_scales=(1.0, 2.0), scale_probs=(0.5, 0.5),
                            class_transient_scales=(0.08, 0.12))
    n, n_obs, n_pred = 2000, 30, 50
    pyro.set_rng_seed(2)
    veh = torch.zeros(n, 0, n_obs + n_pred, 2, dtype=torch.float64)
    paths = sample_paths(torch.zeros(n, n_obs, 2, dtype=torch.float64), veh, torch.zeros(n, 0, dtype=torch.bool),
                         truth, n_free=n_pred)
    u = paths.v + paths.e
    y = u[:, :n_obs - 1] + truth.sigma_x / truth.dt * torch.randn(n, n_obs - 1, 2, dtype=torch.float64)
    z = truth.dt * u[:, n_obs - 1:].cumsum(1)[:, torch.tensor(HORIZON_STEPS) - 1]
    start = OSPParams(sigma_v=0.02, sigma_x=0.05)
    with torch_threads(1):
        fitted, info = fit_scales(y, z, start, n_classes=2, iters=400, past_classes=None, transient="class")
        _, shared = fit_scales(y, z, start, n_classes=2, iters=400, past_classes=None, transient=True)
    order = sorted(range(2), key=lambda c: fitted.class_transient_rhos[c])          # calm class first
    rhos = [fitted.class_transient_rhos[c] for c in order]
    scales = [fitted.class_transient_scales[c] for c in order]
    assert rhos[0] == pytest.approx(0.6, abs=0.1) and rhos[1] == pytest.approx(0.95, abs=0.02), rhos
    assert scales[0] == pytest.approx(0.08, rel=0.2) and scales[1] == pytest.approx(0.12, rel=0.2), scales
    assert info["transient"] == "class" and info["loss"] < shared["loss"]
