"""The transient's own decay on the free steps (``OSPParams.class_transient_free_rhos``, fit option
``transient_free_decay``): rho_f = rho is the model without it; the model's free steps, the closed form and the
sampler's predictive against each other; the fit's recovery of rho_f, and at a new place; the methods that must refuse
it (the place level's likelihood with it: tests/test_places_transient.py)."""
from __future__ import annotations

import json

import pyro
import pytest
import torch

from inference.evaluation.methods import check_model_parts
from inference.fit.routes import fit_route
from inference.fit.scales import HORIZON_STEPS, fit_scales
from osp_pyro.model import sample_paths, transient_covariance
from osp_pyro.params import OSPParams
from tests.test_transient import _walk, assert_sampler_is_the_closed_form

pytestmark = pytest.mark.usefixtures("one_thread")          # many small torch operations
D = torch.float64
FREE = OSPParams(sigma_v=0.03, sigma_x=0.02, velocity_scales=(1.0, 2.0), scale_probs=(0.5, 0.5),
                 class_transient_scales=(0.08, 0.05), class_transient_rhos=(0.9, 0.8),
                 class_transient_free_rhos=(0.6, 0.95))


def test_rho_f_equal_to_rho_is_the_model_without_it():
    same = FREE.replace(class_transient_free_rhos=FREE.class_transient_rhos)
    assert not same.free_transient_decay and "transient free decay" not in same.parts
    assert "class_transient_free_rhos" not in json.loads(FREE.replace(class_transient_free_rhos=()).to_json())
    torch.testing.assert_close(transient_covariance(40, 0.08, 0.9, 29, free_rho=0.9),
                               transient_covariance(40, 0.08, 0.9, 29), rtol=0, atol=1e-15)
    back = OSPParams.from_dict(json.loads(FREE.to_json()))
    assert back.class_transient_free_rhos == (0.6, 0.95) and "transient free decay" in back.parts
    with pytest.raises(ValueError, match="class_transient_free_rhos"):
        FREE.replace(class_transient_free_rhos=(0.6,))
    with pytest.raises(ValueError, match="class_transient_free_rhos"):
        FREE.replace(class_transient_free_rhos=(0.6, 1.0))


def test_models_free_transient_decays_at_rho_f():
    """``osp_model``'s e on the free steps is rho_f^j e_29 (each window's class's rho_f), its observed steps the
    AR(1) at rho."""
    pyro.set_rng_seed(0)
    n = 64
    paths = sample_paths(torch.zeros(n, 30, 2, dtype=D), torch.zeros(n, 0, 40, 2, dtype=D),
                         torch.zeros(n, 0, dtype=torch.bool), FREE, n_free=10)
    rf = torch.tensor(FREE.class_transient_free_rhos, dtype=D)[paths.c]                # [n]
    j = torch.arange(1, 10, dtype=D)
    torch.testing.assert_close(paths.e[:, 30:], rf[:, None, None] ** j[:, None] * paths.e[:, 29:30])


@pytest.mark.parametrize("classes", [1, 2])
def test_sampler_predictive_is_the_closed_form_with_the_free_decay(classes):
    """No vehicle: the sampler's free positions at 1..5 s have the closed form's mean and variance with the free
    steps' decay (``scales.predictive``'s transient (scale, rho, rho_f))."""
    params = FREE if classes == 2 else FREE.replace(velocity_scales=(1.0,), scale_probs=(1.0,),
                                                    class_transient_scales=(0.08,), class_transient_rhos=(0.9,),
                                                    class_transient_free_rhos=(0.5,))
    scales, rhos = (torch.tensor(a, dtype=D)[:, None, None] for a in params.transients)
    rho_f = torch.tensor(params.free_transient_rhos, dtype=D)[:, None, None]
    assert_sampler_is_the_closed_form(_walk(), params, (scales, rhos, rho_f))


def test_fit_recovers_the_free_decay():
    """Windows drawn from the model with rho = 0.9 observed and rho_f = 0.5 on the free steps: the composite fit
    finds rho_f back and fits better than the model without it."""
    p = OSPParams(sigma_v=0.01, sigma_x=0.02, class_transient_scales=(0.08,), class_transient_rhos=(0.9,),
                  class_transient_free_rhos=(0.5,))
    N = 1500
    pyro.set_rng_seed(1)
    paths = sample_paths(torch.zeros(N, 30, 2, dtype=D), torch.zeros(N, 0, 80, 2, dtype=D),
                         torch.zeros(N, 0, dtype=torch.bool), p, n_free=50)
    u = paths.v + paths.e
    y = u[:, :29] + p.sigma_x / p.dt * torch.randn(N, 29, 2, dtype=D)
    z = p.dt * u[:, 29:].cumsum(1)[:, torch.tensor(HORIZON_STEPS) - 1]
    start = OSPParams(sigma_v=0.02, sigma_x=0.05)
    fitted, info = fit_scales(y, z, start, n_classes=1, iters=250, past_classes=None, transient="class",
                              free_decay=True)
    _, base = fit_scales(y, z, start, n_classes=1, iters=250, past_classes=None, transient="class")
    assert info["transient_free_decay"] is True and fitted.free_transient_decay
    assert fitted.class_transient_free_rhos[0] == pytest.approx(0.5, abs=0.1)
    assert fitted.class_transient_rhos[0] == pytest.approx(0.9, abs=0.03)
    assert info["loss"] < base["loss"]


def test_adapt_refits_the_files_free_decay_at_the_place():
    """A file with the free steps' decay adapts to a place with rho_f refitted there, as the class table is."""
    from inference.fit.place import adapt
    from osp_pyro.place import at_place
    from osp_pyro.simulate import simulate_scene
    from tests.test_places import with_population
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    P = at_place(with_population()).replace(dt=0.1)
    n = P.n_scales
    P = P.replace(class_transient_scales=(0.05,) * n, class_transient_rhos=(0.9,) * n,
                  class_transient_free_rhos=(0.5,) * n)
    q = adapt(P, scene.table, site="new", refit=True).params
    assert q.free_transient_decay and q.class_transient_free_rhos != P.class_transient_free_rhos


def test_methods_without_it_refuse_it():
    check_model_parts(["osp", "osp-no-vehicles", "osp-av"], FREE.parts)
    for method in ("osp-smc", "osp-nuts", "osp-guide", "osp-compat", "osp-csis"):
        with pytest.raises(ValueError, match="transient_free_decay"):
            check_model_parts([method], FREE.parts)
    with pytest.raises(ValueError, match="class transients"):
        fit_route(None, transient=True, transient_free_decay=True)
