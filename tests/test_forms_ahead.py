"""The vehicle-ahead covariate of the scale classes' prior, ``OSPParams.ahead_rule``: "toward" (the candidate rule, the
default) and "near" (the candidate region entered whichever way the pedestrian walks), against brute force."""
from __future__ import annotations

import json
import math

import pandas as pd
import pytest
import torch

from osp_pyro.data import make_windows
from osp_pyro.geometry import meets_vehicles, vehicle_ahead
from osp_pyro.params import OSPParams

P = OSPParams()


def brute_meets(path, vehicles, mask, first, dt, l, u_max, min_speed, toward):
    """One step, one vehicle at a time in plain Python floats: the paper's vehicle frame and candidate test."""
    out = []
    for b in range(path.shape[0]):
        hit = False
        for t in range(path.shape[1] - 1):
            x = [float(c) for c in path[b, t]]
            v = [float(path[b, t + 1, i] - path[b, t, i]) / dt for i in range(2)]
            for j in range(vehicles.shape[1]):
                if not mask[b, j]:
                    continue
                k = first + t
                y = [float(c) for c in vehicles[b, j, k]]
                prev = vehicles[b, j, max(k - 1, 0)] if k > 0 else vehicles[b, j, 0]
                nxt = vehicles[b, j, k] if k > 0 else vehicles[b, j, 1]
                yv = [float(nxt[i] - prev[i]) / dt for i in range(2)]      # backward difference, frame 0 repeats 1
                speed = math.hypot(*yv)
                if speed <= min_speed:
                    continue
                h = [yv[0] / speed, yv[1] / speed]
                nrm = [-h[1], h[0]]
                p = [x[0] - y[0], x[1] - y[1]]
                par = p[0] * h[0] + p[1] * h[1]
                lat = p[0] * nrm[0] + p[1] * nrm[1]
                moving_toward = lat * (v[0] * nrm[0] + v[1] * nrm[1]) < 0 or lat == 0
                inside = par >= -l and abs(lat) <= u_max
                if inside and (moving_toward or not toward):
                    hit = True
        out.append(hit)
    return torch.tensor(out)


def random_scene(seed, B=300, V=2, n=12):
    g = torch.Generator().manual_seed(seed)
    start = 8 * torch.rand(B, 1, 2, generator=g, dtype=torch.float64) - 4
    vel = torch.randn(B, 1, 2, generator=g, dtype=torch.float64) + 0.3 * torch.randn(B, n + 1, 2, generator=g,
                                                                                       dtype=torch.float64)
    path = start + 0.1 * vel.cumsum(1)                                              # [B, 1 + n, 2]
    y0 = 10 * torch.rand(B, V, 1, 2, generator=g, dtype=torch.float64) - 5
    yv = 3 * torch.randn(B, V, 1, 2, generator=g, dtype=torch.float64)
    yv[:, 0] *= 0.1                                                                 # some slower than min speed
    vehicles = y0 + 0.1 * yv * torch.arange(n + 3, dtype=torch.float64)[None, None, :, None]
    mask = torch.rand(B, V, generator=g) < 0.85
    return path, vehicles, mask


@pytest.mark.parametrize("toward", [True, False], ids=["toward", "near"])
def test_meets_vehicles_equals_brute_force(toward):
    path, vehicles, mask = random_scene(1)
    got = meets_vehicles(path, vehicles, mask, 2, 0.1, P.l, P.u_max, P.min_vehicle_speed, toward=toward)
    want = brute_meets(path, vehicles, mask, 2, 0.1, P.l, P.u_max, P.min_vehicle_speed, toward)
    assert torch.equal(got, want)
    assert 0 < int(got.sum()) < len(got)                        # both outcomes exercised


def test_near_contains_toward_and_is_wider():
    path, vehicles, mask = random_scene(2)
    toward = meets_vehicles(path, vehicles, mask, 2, 0.1, P.l, P.u_max, P.min_vehicle_speed)
    near = meets_vehicles(path, vehicles, mask, 2, 0.1, P.l, P.u_max, P.min_vehicle_speed, toward=False)
    assert bool((near | ~toward).all()) and int(near.sum()) > int(toward.sum())


def test_vehicle_ahead_reads_the_rule():
    """A pedestrian walking beside a cart's line, drifting away from it, 3 m to its side and in front: no vehicle
    ahead under the candidate rule, one near it."""
    T, n = 30, 50
    t = torch.arange(T + n, dtype=torch.float64)
    obs = torch.stack([5.0 + 0.12 * t[:T], 3.0 + 0.002 * t[:T]], -1)[None]          # 1.2 m/s along x, drifting +y
    cart = torch.stack([-2.0 + 0.2 * t, torch.zeros_like(t)], -1)[None, None]        # 2 m/s along x on y = 0
    mask = torch.ones(1, 1, dtype=torch.bool)
    assert not bool(vehicle_ahead(obs, cart, mask, P)[0])
    assert bool(vehicle_ahead(obs, cart, mask, P.replace(ahead_rule="near"))[0])


def test_ahead_rule_round_trips_and_is_checked(tmp_path):
    p = P.replace(ahead_rule="near")
    path = tmp_path / "p.json"
    p.to_json(path)
    assert OSPParams.load(path).ahead_rule == "near"
    d = json.loads(path.read_text())
    del d["ahead_rule"]                                            # an older file: the candidate rule
    assert OSPParams.from_dict(d).ahead_rule == "toward"
    with pytest.raises(ValueError, match="ahead_rule must be one of"):
        OSPParams(ahead_rule="sideways")


def beside_cart_table(n_frames: int = 100):
    """Clip c: a cart driving at 2 m/s along y = 0; pedestrians 0, 1 walking beside its line 3 m and 4 m away,
    drifting away from it (near, not toward), pedestrian 2 walking 20 m away (neither), pedestrian 3 crossing the
    line in front of the cart at frame 60 (toward, so near too)."""
    rows = [("c", f, 9, "vehicle", -4.0 + 0.2 * f, 0.0) for f in range(n_frames)]
    for pid, y0 in ((0, 3.0), (1, 4.0), (2, 20.0)):
        rows += [("c", f, pid, "pedestrian", 1.0 + 0.12 * f, y0 + 0.002 * f) for f in range(n_frames)]
    rows += [("c", f, 3, "pedestrian", 25.0, 3.0 - 0.05 * f) for f in range(n_frames)]
    t = pd.DataFrame(rows, columns=["clip", "frame", "agent_id", "agent_type", "x", "y"])
    return t.sort_values(["frame", "agent_id"]).reset_index(drop=True)


def test_scale_fit_uses_the_rule():
    """The class fit's second table covers the windows the rule flags (the crossing pedestrian's under "toward", and
    those of both walking beside the cart under "near")."""
    from inference.fit.scales import fit_scale_classes
    table = beside_cart_table()
    windows = make_windows(table)
    agent = windows.index["agent_id"].to_numpy()
    start = OSPParams(sigma_v=0.05, sigma_x=0.02)
    near = fit_scale_classes(table, start.replace(ahead_rule="near"), 2, every=1, iters=2, past_classes=None)
    toward = fit_scale_classes(table, start, 2, every=1, iters=2, past_classes=None)
    assert near.record["windows_ahead"] == int((agent != 2).sum()) and near.params.ahead_scale_probs
    assert toward.record["windows_ahead"] == int((agent == 3).sum()) and toward.params.ahead_scale_probs


@pytest.mark.slow
def test_route_returns_the_rule():
    """``fit_route(ahead_rule=...)`` fits the classes under the rule and returns parameters carrying it."""
    from inference.fit.routes import fit_route
    fitted = fit_route(beside_cart_table(), "svi-map", ahead_rule="near", scale_classes=2, past_classes=None, epochs=2)
    assert fitted.params.ahead_rule == "near" and fitted.params.ahead_scale_probs


def test_block_descent_route_fits_the_classes_under_the_rule():
    """The route whose first fit is used (block descent) reaches the class step too (its name was once shadowed
    by the route's ``scale_classes`` argument)."""
    from inference.fit.routes import fit_route
    fitted = fit_route(beside_cart_table(), "block-descent", ahead_rule="near", scale_classes=2, past_classes=None,
                       restarts=1)
    assert fitted.params.n_scales == 2 and fitted.params.ahead_rule == "near"


def test_auto_keeps_the_rule_of_the_lower_training_loss():
    """``class_step(ahead_rule="auto")`` is the fit of whichever rule has the lower training loss, each loss that
    of the rule's own fit; an unknown rule is an error naming it."""
    from inference.fit.routes import class_step
    from inference.fit.scales import fit_scale_classes
    table, start = beside_cart_table(), OSPParams(sigma_v=0.05, sigma_x=0.02)
    kw = dict(every=1, iters=5, past_classes=None)
    auto = class_step(table, start, 2, "auto", **kw)
    each = {r: fit_scale_classes(table, start.replace(ahead_rule=r), 2, **kw) for r in ("toward", "near")}
    assert auto.record["ahead_rule_loss"] == {r: f.loss for r, f in each.items()}
    best = min(each, key=lambda r: each[r].loss)
    assert auto.params == each[best].params and auto.params.ahead_rule == best
    assert class_step(table, start.replace(ahead_rule="near"), 2, **kw).params.ahead_rule == "near"   # None: own
    with pytest.raises(ValueError, match="ahead_rule must be one of"):
        class_step(table, start, 2, "sideways", **kw)


def test_ahead_rule_choices_are_the_rules_and_the_two_choices():
    # the CLI's and class_step's list is written once, without importing the model (fast --help): it must name every
    # rule of the model and the two loss-based choices among them
    from inference.fit import AHEAD_RULE_CHOICES
    from osp_pyro.params import ALL_AHEAD_RULES
    assert AHEAD_RULE_CHOICES == (*ALL_AHEAD_RULES, "auto", "auto-scene")
