"""adapt's options: the clips' spread (``adapt_clip_spread``: a new clip at a place integrated over how the place's
clips differ around its refitted table) and the refit's vehicle context (``adapt_ahead_rule``, the ``"scene"`` rule).
The table against closed forms, the spread learned on simulated clips, the scene rule on hand-made vehicles, the
options off by default (the file and adapt unchanged) and refused without the place level."""
import math

import numpy as np
import pytest
import torch

from osp_pyro.params import OSPParams
from osp_pyro.place import NODES, Population, around_table
from tests.test_places import simulated_windows

pytestmark = pytest.mark.usefixtures("one_thread")

BASE = dict(u=[1.0] * 7, beta=[0.0] * 26, sigma_v=0.01, sigma_x=0.02, dt=0.1)


def table(**kw):
    return OSPParams(**BASE, velocity_scales=(1.0, 1.0), future_scales=(1.0, 3.0), scale_probs=(0.6, 0.4), **kw)


def test_around_table_without_spread_is_the_table_at_each_node():
    p = table(class_transient_scales=(0.05, 0.07), class_transient_rhos=(0.9, 0.8))
    q = around_table(p, 0.0, 0.0)
    assert q.n_scales == 2 * NODES and sum(q.scale_probs) == pytest.approx(1.0, abs=1e-12)
    assert q.future_scales == tuple(f for f in p.future_scales for _ in range(NODES))
    assert q.class_transient_scales == tuple(s for s in p.class_transient_scales for _ in range(NODES))
    # each class's prior weight split over its nodes
    assert [sum(q.scale_probs[c * NODES:(c + 1) * NODES]) for c in range(2)] == pytest.approx(p.scale_probs)
    assert q.place["clip_nodes"] == NODES and q.place["clip_scale_sd"] == 0.0


def test_around_table_integrates_the_log_scale_in_closed_form():
    """The nodes of a class are Gauss-Hermite over eta ~ N(0, s^2): exact moments of log f up to the fifth."""
    s = 0.3
    q = around_table(table(ahead_scale_probs=(0.2, 0.8)), 0.0, s)
    w = np.asarray(q.scale_probs[:NODES]) / 0.6
    eta = np.log(np.asarray(q.future_scales[:NODES]))      # class 1's f = 1
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-12) and float(w @ eta) == pytest.approx(0.0, abs=1e-12)
    assert float(w @ eta ** 2) == pytest.approx(s ** 2, rel=1e-10)
    assert float(w @ eta ** 4) == pytest.approx(3 * s ** 4, rel=1e-10)
    assert [sum(q.ahead_scale_probs[c * NODES:(c + 1) * NODES]) for c in range(2)] == pytest.approx((0.2, 0.8))


def test_around_table_logit_spread_is_the_mean_of_the_softmax():
    from osp_pyro.place import _mean_softmax
    q = around_table(table(), 0.5, 0.0)
    want = _mean_softmax((math.log(0.6), math.log(0.4)), (0.5, 0.5))
    assert [sum(q.scale_probs[c * NODES:(c + 1) * NODES]) for c in range(2)] == pytest.approx(want, abs=1e-12)
    assert want[0] < 0.6                                   # the spread pulls the prior toward uniform


def test_place_clip_spread_learns_how_the_clips_differ():
    """Clips with log scale effects of sd 0.4 around the table: their spread learned (type-II ML) near 0.4, times
    the new clip's factor; clips that do not differ: a small spread."""
    from inference.fit.place import place_clip_spread
    pop = Population((1.0, 1.0), (1.0, 3.0), (math.log(0.6), math.log(0.4)), (), 0.0, 0.0, 0.05, 0.07)
    etas = np.random.default_rng(1).normal(0.0, 0.4, 10)
    etas = etas - etas.mean()                              # the table is their mean
    grow = math.sqrt(1 + 1 / 10)                           # ten clips of equal size
    lsd, ssd = place_clip_spread(simulated_windows(etas), table(), pop, iters=300)
    assert ssd / grow == pytest.approx(float(np.std(etas)), abs=0.15)
    _, same = place_clip_spread(simulated_windows([0.0] * 10), table(), pop, iters=300)
    assert same < 0.5 * ssd
    # one clip: no spread to learn there, the population's
    assert place_clip_spread(simulated_windows([0.0]), table(), pop) == (0.05, 0.07)


def test_adapt_takes_the_clips_spread_only_when_the_file_asks():
    from inference.fit.place import ADAPT_OPTIONS, adapt
    from osp_pyro.place import at_place
    from osp_pyro.simulate import simulate_scene
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    pop = Population((1.0, 1.0), (1.0, 3.0), (math.log(0.6), math.log(0.4)), (), 0.0, 0.0, 0.1, 0.2)
    P = at_place(table(population=pop.to_dict()))
    plain = adapt(P, scene.table, site="new", refit=True)
    assert "clip_nodes" not in plain.params.place and "clip_scale_sd" not in plain.record
    asked = adapt(P.replace(extra={ADAPT_OPTIONS: {"clip_spread": True}}), scene.table, site="new", refit=True)
    q = asked.params
    assert q.n_scales == NODES * plain.params.n_scales and q.place["clip_nodes"] == NODES
    assert q.place["clip_scale_sd"] == asked.record["clip_scale_sd"] >= 0
    assert q.sigma_v == plain.params.sigma_v and q.place["noise_sd"] == plain.params.place["noise_sd"]
    # the argument overrides the file's option: the same table
    r = adapt(P, scene.table, site="new", refit=True, clip_spread=True).params
    assert (r.future_scales, r.scale_probs, r.place) == (q.future_scales, q.scale_probs, q.place)


def test_fit_route_records_the_option_only_when_on_and_refuses_it_without_places():
    from inference.fit.place import ADAPT_OPTIONS
    from inference.fit.routes import fit_route
    from osp_pyro.simulate import simulate_scene
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    with pytest.raises(ValueError, match="place level"):
        fit_route(scene.table, "svi-map", scale_classes=2, places=False, adapt_clip_spread=True, epochs=2)
    with pytest.raises(ValueError, match="place level"):
        fit_route(scene.table, "svi-map", scale_classes=2, places=False, adapt_ahead_rule="auto-scene", epochs=2)
    p = fit_route(scene.table, "svi-map", scale_classes=2, places=False, epochs=2).params
    assert ADAPT_OPTIONS not in p.extra


def test_the_scene_rule_is_any_moving_vehicle_and_auto_scene_adds_it_to_auto():
    from inference.fit.routes import class_step_rules
    from osp_pyro.geometry import vehicle_ahead
    obs = torch.zeros(3, 30, 2, dtype=torch.float64)
    obs[..., 0] = torch.arange(30, dtype=torch.float64) * 0.13             # walking along +x at 1.3 m/s
    t = torch.arange(80, dtype=torch.float64) * 0.1
    far = torch.stack([100 + 0 * t, 50 + 5.0 * t], -1)                      # far away, driving away at 5 m/s
    slow = torch.stack([100 + 0 * t, 50 + 0.1 * t], -1)                     # far and slower than min_vehicle_speed
    veh = torch.stack([torch.stack([far]), torch.stack([slow]), torch.stack([far])])   # [3, 1, 80, 2]
    mask = torch.tensor([[True], [True], [False]])
    p = OSPParams(**BASE, ahead_rule="scene")
    assert vehicle_ahead(obs, veh, mask, p).tolist() == [True, False, False]
    assert vehicle_ahead(obs, veh, mask, p.replace(ahead_rule="toward")).tolist() == [False, False, False]
    assert class_step_rules("auto") == ("toward", "near")
    assert class_step_rules("auto-scene") == ("toward", "near", "scene")
    assert class_step_rules(None) == () and class_step_rules("scene") == ("scene",)
    with pytest.raises(ValueError, match="ahead_rule"):
        class_step_rules("everywhere")
    assert OSPParams(**BASE, ahead_rule="scene").ahead_rule == "scene"     # a valid file


def test_adapt_refits_under_the_rule_of_the_lower_training_loss_when_asked():
    from inference.fit.place import ADAPT_OPTIONS, adapt
    from osp_pyro.place import at_place
    from osp_pyro.simulate import simulate_scene
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    pop = Population((1.0, 1.0), (1.0, 3.0), (math.log(0.6), math.log(0.4)), (math.log(0.3), math.log(0.7)), 0.0, 0.0)
    P = at_place(table(ahead_scale_probs=(0.3, 0.7), population=pop.to_dict()))
    plain = adapt(P, scene.table, site="new", refit=True)
    assert "ahead_rule" not in plain.record and plain.params.ahead_rule == "toward"
    res = adapt(P.replace(extra={ADAPT_OPTIONS: {"ahead_rule": "auto-scene"}}), scene.table, site="new", refit=True)
    losses = res.record["ahead_rule_loss"]
    if losses is None:         # every window or none with a vehicle under each rule: one table, one fit
        return
    assert set(losses) == {"toward", "near", "scene"}
    assert res.params.ahead_rule == min(losses, key=losses.get) == res.record["ahead_rule"]


def test_a_fit_choosing_its_rule_with_the_scene_rule_has_its_adaptation_choose_the_same_way():
    from inference.fit.place import ADAPT_OPTIONS
    from inference.fit.routes import fit_route
    from osp_pyro.simulate import simulate_scene
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    p = fit_route(scene.table, "svi-map", scale_classes=2, ahead_rule="auto-scene", places=True, epochs=2).params
    assert p.extra[ADAPT_OPTIONS] == {"ahead_rule": "auto-scene"}
    q = fit_route(scene.table, "svi-map", scale_classes=2, ahead_rule="auto-scene", places=False, epochs=2).params
    assert ADAPT_OPTIONS not in q.extra            # cv:K's fits: no place level, nothing for adapt
