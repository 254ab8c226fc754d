"""The free steps' drift toward a preferred speed (``OSPParams.preferred_speed``, ``osp_pyro.drift``): the drift of
a window in closed form, the default files unchanged, the sampler's and the model's free positions shifted by
exactly the drift's displacement, the fit's recovery of v* and its rate, and the methods that must refuse it."""
from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch
from pyro import poutine

from inference.evaluation.methods import check_model_parts
from inference.fit.scales import HORIZON_STEPS, fit_scales
from inference.sampling import predict_osp
from inference.types import PredictConfig
from osp_pyro.data import Windows
from osp_pyro.drift import decay_tables, observed_heading, preferred_drift
from osp_pyro.model import osp_model
from osp_pyro.params import OSPParams

pytestmark = pytest.mark.usefixtures("one_thread")          # many small torch operations
D = torch.float64
DRIFT = OSPParams(sigma_v=0.03, sigma_x=0.02, preferred_speed=1.3, preferred_rho=0.95)


def straight(speed: float, heading=(0.6, 0.8), n_obs: int = 30) -> torch.Tensor:
    """[1, n_obs, 2] a pedestrian walking straight at ``speed`` m/s along ``heading``, from (2, -1)."""
    t = torch.arange(n_obs, dtype=D) * 0.1
    return (torch.tensor([2.0, -1.0], dtype=D) + speed * t[:, None] * torch.tensor(heading, dtype=D))[None]


def test_the_drift_of_a_window_in_closed_form():
    """d = (v* - |vbar|) vbar / |vbar|: 0.8 m/s along the heading for a walker at 0.5 m/s, -0.4 m/s at 1.7 m/s;
    none for a pedestrian standing still or for parameters without the drift."""
    torch.testing.assert_close(preferred_drift(straight(0.5), DRIFT), torch.tensor([[0.48, 0.64]], dtype=D))
    torch.testing.assert_close(preferred_drift(straight(1.7), DRIFT), torch.tensor([[-0.24, -0.32]], dtype=D))
    assert preferred_drift(straight(0.0), DRIFT).abs().max() == 0
    assert preferred_drift(straight(0.5), OSPParams()).abs().max() == 0
    speed, unit = observed_heading(straight(0.5), 0.1)
    torch.testing.assert_close(speed, torch.tensor([0.5], dtype=D))
    torch.testing.assert_close(unit, torch.tensor([[0.6, 0.8]], dtype=D))


def test_default_files_do_not_change_and_the_drift_round_trips():
    assert "preferred_speed" not in json.loads(OSPParams().to_json())
    assert "preferred speed" not in OSPParams().parts
    back = OSPParams.from_dict(json.loads(DRIFT.to_json()))
    assert (back.preferred_speed, back.preferred_rho) == (1.3, 0.95)
    assert "preferred speed" in back.parts
    with pytest.raises(ValueError, match="preferred_rho"):
        OSPParams(preferred_rho=1.5)


def test_methods_without_the_drift_refuse_it():
    check_model_parts(["osp", "osp-no-vehicles", "osp-av"], DRIFT.parts)
    with pytest.raises(ValueError, match="preferred_speed"):
        check_model_parts(["osp-smc"], DRIFT.parts)


def window(obs: torch.Tensor, vehicle: torch.Tensor | None = None, n_pred: int = 50) -> Windows:
    """A Windows of one pedestrian observed at ``obs`` [1, n_obs, 2], with one vehicle track [L, 2] or none."""
    n_obs = obs.shape[1]
    V = 0 if vehicle is None else 1
    vehicles = torch.zeros(1, V, n_obs + n_pred, 2, dtype=D) if vehicle is None else vehicle[None, None]
    index = pd.DataFrame({"clip": "synthetic", "start_frame": 0, "agent_id": np.arange(1), "scene": 0})
    scenes = pd.DataFrame({"clip": ["synthetic"], "start_frame": [0], "n_pedestrians": [1], "n_vehicles": [V],
                           "n_vehicles_stationary": [0]})
    return Windows(observed=obs, future=torch.zeros(1, n_pred, 2, dtype=D), scene=torch.zeros(1, dtype=torch.long),
                   vehicles=vehicles, vehicle_mask=torch.ones(1, V, dtype=torch.bool), index=index, scenes=scenes)


def crossing_vehicle(n: int = 80) -> torch.Tensor:
    """[n, 2] a vehicle at 4 m/s along +x, passing 3 m ahead of ``straight``'s walker during the forecast."""
    t = torch.arange(n, dtype=D) * 0.1
    return torch.stack([-8.0 + 4.0 * t, torch.full_like(t, 2.5)], -1)


@pytest.mark.parametrize("with_vehicle", [False, True])
def test_sampler_positions_shift_by_exactly_the_drift(with_vehicle):
    """The same samples with and without the drift, apart from x_{29+s} gaining dt sum_{i<s} (1 - rho^i) d: without
    a vehicle, and with one the forward steps through (f_u = 1, so a yield changes nothing and the difference is the
    drift alone); the importance weights are untouched (the drift enters the free steps only)."""
    obs = straight(0.6)
    w = window(obs, crossing_vehicle() if with_vehicle else None)
    base = DRIFT.replace(preferred_speed=0.0, preferred_rho=1.0, u=(1.0,) * 7)
    cfg = PredictConfig(n_samples=64, options={"dtype": "float64"})
    a = predict_osp(w, base, cfg)
    b = predict_osp(w, base.replace(preferred_speed=1.3, preferred_rho=0.95), cfg)
    if with_vehicle:
        assert a.info["fwd_window_steps"] > 0                        # the forward stepped this window
    xgain = decay_tables(0.95, 50, 0.1)[1][1:]                      # [n_pred]
    d = preferred_drift(obs, DRIFT)                                  # [1, 2]
    torch.testing.assert_close(b.weights, a.weights)
    torch.testing.assert_close(b.samples - a.samples, (xgain[:, None] * d).expand_as(a.samples[0])[None].expand_as(
        a.samples), rtol=0, atol=1e-9)


def test_models_free_positions_shift_by_the_same_drift():
    """``osp_model``'s free positions x_t, replayed with the same velocity draws, gain the sampler's
    dt sum_{i<s} (1 - rho^i) d at x_{29+s} (the model and the sampler index the free steps alike)."""
    obs = straight(0.6)
    veh, mask = torch.zeros(1, 0, 80, 2, dtype=D), torch.zeros(1, 0, dtype=torch.bool)
    base = DRIFT.replace(preferred_speed=0.0, preferred_rho=1.0)
    tr = poutine.trace(osp_model).get_trace(obs, veh, mask, base, n_free=50)
    tr2 = poutine.trace(poutine.replay(osp_model, trace=tr)).get_trace(obs, veh, mask, DRIFT, n_free=50)
    x = lambda t: torch.stack([t.nodes[f"x_{k}"]["value"] for k in range(30, 80)], -2)   # noqa: E731 [1, 50, 2]
    xgain = decay_tables(0.95, 50, 0.1)[1][1:]
    torch.testing.assert_close(x(tr2) - x(tr), xgain[None, :, None] * preferred_drift(obs, DRIFT)[:, None])


def test_fit_recovers_the_preferred_speed_and_its_rate():
    """Windows whose future follows the drift's mean (v* = 1.25 m/s, rho = 0.96) with Gaussian spread: the
    composite fit of one class finds v* and rho back."""
    g = torch.Generator().manual_seed(0)
    B, dt = 1000, 0.1
    speed = 0.3 + 1.5 * torch.rand(B, generator=g, dtype=D)
    ang = 2 * math.pi * torch.rand(B, generator=g, dtype=D)
    unit = torch.stack([ang.cos(), ang.sin()], -1)
    y = (speed[:, None] * unit)[:, None].expand(B, 29, 2) + 0.02 * torch.randn(B, 29, 2, generator=g, dtype=D)
    obs = torch.cat([torch.zeros(B, 1, 2, dtype=D), dt * y.cumsum(1)], 1)
    sp, un = observed_heading(obs, dt)
    h = torch.tensor(HORIZON_STEPS)
    xgain = decay_tables(0.96, 50, dt)[1][h]
    z = (dt * h[None, :, None] * (sp[:, None] * un)[:, None] + (1.25 - sp)[:, None, None] * xgain[None, :, None]
         * un[:, None] + 0.05 * (h[None, :, None] / 10.0).sqrt() * torch.randn(B, 5, 2, generator=g, dtype=D))
    fitted, record = fit_scales(y, z, OSPParams(sigma_v=0.02, sigma_x=0.02), n_classes=2, past_classes=None,
                                iters=200, heading=(sp, un))
    assert record["preferred_speed"] is True
    assert fitted.preferred_speed == pytest.approx(1.25, abs=0.03)
    assert fitted.preferred_rho == pytest.approx(0.96, abs=0.005)


def test_without_yield_the_vehicle_changes_no_sample():
    """``yield_form="none"`` (``routes.without_yield``: f_u = 1): a window with a vehicle crossing its path has the
    samples and weights of the same window without the vehicle (one prior table, so the classes cannot tell), with
    and without the drift; the fitted u is kept in ``extra``."""
    from inference.fit.routes import fit_route, without_yield
    obs = straight(0.6)
    for params in (DRIFT, DRIFT.replace(preferred_speed=0.0, preferred_rho=1.0)):
        p = without_yield(params.replace(u=(0.2,) * 7))
        assert p.u == (1.0,) * 7 and p.extra["fitted_u"] == [0.2] * 7
        cfg = PredictConfig(n_samples=64, options={"dtype": "float64"})
        a, b = predict_osp(window(obs, crossing_vehicle()), p, cfg), predict_osp(window(obs), p, cfg)
        assert a.info["fwd_window_steps"] > 0
        torch.testing.assert_close(a.samples, b.samples, rtol=0, atol=1e-9)
        torch.testing.assert_close(a.weights, b.weights)
        paper = predict_osp(window(obs, crossing_vehicle()), params.replace(u=(0.2,) * 7), cfg)
        assert (paper.samples - b.samples).abs().max() > 0.1           # with the paper's yield the vehicle matters
    with pytest.raises(ValueError, match="yield_form"):
        fit_route(pd.DataFrame(), yield_form="stop")


def test_refit_place_refits_the_files_drift_at_the_place():
    """A file with the drift adapts to a place with v* and its rate refitted there, as the class table is: the same
    numbers as inference.fit.scales' fit with the drift on the place's tracks."""
    from inference.fit.place import adapt
    from inference.fit.scales import fit_scale_classes
    from osp_pyro.place import at_place
    from osp_pyro.simulate import simulate_scene
    from tests.test_places import with_population
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    P = at_place(with_population()).replace(dt=0.1, preferred_speed=1.3, preferred_rho=0.95)
    q = adapt(P, scene.table, site="new", refit=True).params
    ref = fit_scale_classes(scene.table, P.single_walk(), 2, every=8, past_classes=1, ahead_prior=False,
                            preferred=True).params
    assert q.drifting and (q.preferred_speed, q.preferred_rho) == (ref.preferred_speed, ref.preferred_rho)
    assert (q.preferred_speed, q.preferred_rho) != (1.3, 0.95)


# --- the third prior table: a vehicle ahead along the walking line (OSPParams.inline_scale_probs) ---------------------
def head_on_vehicle(n: int = 80) -> torch.Tensor:
    """[n, 2] a vehicle at 4 m/s along -y on ``straight``'s walking line (heading (0, 1)), coming head-on."""
    t = torch.arange(n, dtype=D) * 0.1
    return torch.stack([torch.full_like(t, 2.0), 14.0 - 4.0 * t], -1)


def test_vehicle_context_levels():
    """0 no vehicle ahead, 1 one crossing the walking line, 2 one along it (head-on); bool ``vehicle_ahead`` as
    before without the third table, the levels with it."""
    from osp_pyro.geometry import vehicle_ahead, vehicle_context
    p = OSPParams(ahead_rule="near")
    obs = straight(0.6, heading=(0.0, 1.0))
    veh = torch.stack([crossing_vehicle(), head_on_vehicle()])[None]                          # [1, 2, 80, 2]
    levels = [int(vehicle_context(obs, veh[:, i:i + 1], torch.ones(1, 1, dtype=torch.bool), p)) for i in (0, 1)]
    assert levels == [1, 2]
    assert int(vehicle_context(obs, veh, torch.zeros(1, 2, dtype=torch.bool), p)) == 0
    assert vehicle_ahead(obs, veh, torch.ones(1, 2, dtype=torch.bool), p).dtype == torch.bool
    p3 = p.replace(velocity_scales=(1.0, 3.0), scale_probs=(0.5, 0.5), ahead_scale_probs=(0.2, 0.8),
                   inline_scale_probs=(0.9, 0.1))
    lev = vehicle_ahead(obs.expand(3, -1, -1), veh.expand(3, -1, -1, -1),
                        torch.tensor([[False, False], [True, False], [False, True]]), p3)
    assert lev.tolist() == [0, 1, 2]
    torch.testing.assert_close(p3.scale_prior(lev), torch.tensor([[0.5, 0.5], [0.2, 0.8], [0.9, 0.1]], dtype=D))
    assert "inline_scale_probs" not in json.loads(p.to_json())
    with pytest.raises(ValueError, match="needs ahead_scale_probs"):
        OSPParams(velocity_scales=(1.0, 3.0), scale_probs=(0.5, 0.5), inline_scale_probs=(0.9, 0.1))


def test_sampler_uses_the_in_line_table_for_an_in_line_window():
    """A window with a head-on vehicle is predicted with the in-line table: the same samples as parameters whose
    crossing table is that table and that have no third one, whatever the crossing table is."""
    base = OSPParams(sigma_v=0.03, sigma_x=0.02, ahead_rule="near", velocity_scales=(1.0, 3.0), scale_probs=(0.5, 0.5))
    w = window(straight(0.6, heading=(0.0, 1.0)), head_on_vehicle())
    cfg = PredictConfig(n_samples=64, options={"dtype": "float64"})
    a = predict_osp(w, base.replace(ahead_scale_probs=(0.2, 0.8), inline_scale_probs=(0.9, 0.1)), cfg)
    b = predict_osp(w, base.replace(ahead_scale_probs=(0.9, 0.1)), cfg)
    c = predict_osp(w, base.replace(ahead_scale_probs=(0.2, 0.8)), cfg)
    torch.testing.assert_close(a.samples, b.samples, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.weights, b.weights)
    assert (a.samples - c.samples).abs().max() > 1e-6                # the crossing table would predict otherwise


def test_fit_gives_the_in_line_windows_their_own_table():
    """Windows of three levels, the in-line ones (level 2) four times as spread at 1..5 s: the composite fit's third
    table puts most mass on the wider class, far more than the other two tables."""
    g = torch.Generator().manual_seed(1)
    B, dt = 1200, 0.1
    level = torch.arange(B) % 3
    y = torch.tensor([0.0, 1.2], dtype=D) + 0.02 * torch.randn(B, 29, 2, generator=g, dtype=D)
    h = torch.tensor(HORIZON_STEPS, dtype=D)
    sd = torch.where(level == 2, 0.4, 0.1).to(D)[:, None, None] * (h / 10.0).sqrt()[None, :, None]
    z = dt * h[None, :, None] * torch.tensor([0.0, 1.2], dtype=D) + sd * torch.randn(B, 5, 2, generator=g, dtype=D)
    fitted, _ = fit_scales(y, z, OSPParams(sigma_v=0.02, sigma_x=0.02), n_classes=2, past_classes=None, ahead=level)
    wide = int(torch.tensor(fitted.free_scales).argmax())
    assert fitted.inline_scale_probs[wide] > 0.8
    assert fitted.inline_scale_probs[wide] - max(fitted.scale_probs[wide], fitted.ahead_scale_probs[wide]) > 0.3


def test_the_place_level_refuses_the_third_table():
    from inference.fit.place import PlaceFitError, fit_population
    p = OSPParams(velocity_scales=(1.0, 3.0), scale_probs=(0.5, 0.5), ahead_scale_probs=(0.2, 0.8),
                  inline_scale_probs=(0.9, 0.1))
    with pytest.raises(PlaceFitError, match="walking line"):
        fit_population(pd.DataFrame(), p)
