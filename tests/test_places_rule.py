"""adapt's refit chooses the place's vehicle-ahead rule as the file's fit chose its own (``fitted_rule_choice``,
``ADAPT_RULE_AS_FITTED``): the choice read from the fit's record, the adapted table the exact class step under the
rule of the lower training loss on the place's tracks, and a file fitted under one given rule kept at that rule."""
import math

import pytest

from osp_pyro.params import OSPParams
from osp_pyro.place import Population, at_place

pytestmark = pytest.mark.usefixtures("one_thread")

BASE = dict(u=[1.0] * 7, beta=[0.0] * 26, sigma_v=0.01, sigma_x=0.02, dt=0.1)


def _file(losses=None):
    """A file at the population's table (J = 2, two prior tables), its fit's class-step record holding ``losses``."""
    p = OSPParams(**BASE, velocity_scales=(1.0, 1.0), future_scales=(1.0, 3.0), scale_probs=(0.6, 0.4),
                  ahead_scale_probs=(0.3, 0.7))
    pop = Population((1.0, 1.0), (1.0, 3.0), (math.log(0.6), math.log(0.4)), (math.log(0.3), math.log(0.7)), 0.0, 0.0)
    extra = {} if losses is None else {"scale_classes": {"ahead_rule_loss": losses}}
    return at_place(p.replace(population=pop.to_dict(), extra=extra))


def _scene():
    from osp_pyro.simulate import simulate_scene
    return simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)


def test_fitted_rule_choice_reads_how_the_fit_chose_its_rule():
    from inference.fit.place import fitted_rule_choice
    assert fitted_rule_choice(_file({"toward": 2.0, "near": 1.0})) == "auto"
    assert fitted_rule_choice(_file({"toward": 2.0, "near": 1.0, "scene": 3.0})) == "auto-scene"
    assert fitted_rule_choice(_file()) is None                 # one rule given to the fit: no choice to repeat
    assert fitted_rule_choice(_file({"toward": 2.0})) is None


def test_adapt_refits_under_the_rule_of_the_lower_loss_on_the_place_when_the_fit_chose_so():
    from inference.fit.place import adapt
    from inference.fit.scales import fit_scale_classes
    from osp_pyro.place import pop_sigma_v, pop_sigma_x
    scene = _scene()
    P = _file({"toward": 2.0, "near": 1.0})       # the fit preferred near on its clips; the place decides for itself
    res = adapt(P, scene.table, site="new", refit=True)
    losses = res.record["ahead_rule_loss"]
    assert set(losses) == {"toward", "near"}
    best = min(losses, key=losses.get)
    assert res.params.ahead_rule == best == res.record["ahead_rule"]
    # the adapted table is exactly the class step's fit under that rule on the place's tracks
    start = P.single_walk().replace(sigma_v=pop_sigma_v(P), sigma_x=pop_sigma_x(P), ahead_rule=best)
    sf = fit_scale_classes(scene.table, start, 2, every=8, past_classes=1, ahead_prior=True)
    assert res.record["loss"] == sf.loss == losses[best]
    assert res.params.scale_probs == sf.params.scale_probs and res.params.sigma_v == sf.params.sigma_v
    assert res.params.ahead_scale_probs == sf.params.ahead_scale_probs and res.params.sigma_x == sf.params.sigma_x


def test_adapt_keeps_a_given_rule_and_the_old_behaviour_is_one_switch_away(monkeypatch):
    import inference.fit.place as place
    scene = _scene()
    kept = place.adapt(_file(), scene.table, site="new", refit=True)         # fitted under one rule: kept
    assert "ahead_rule_loss" not in kept.record and kept.params.ahead_rule == "toward"
    monkeypatch.setattr(place, "ADAPT_RULE_AS_FITTED", False)
    old = place.adapt(_file({"toward": 2.0, "near": 1.0}), scene.table, site="new", refit=True)
    assert "ahead_rule_loss" not in old.record and old.params.ahead_rule == "toward"
    assert old.params.scale_probs == kept.params.scale_probs      # the same fit as a file given that rule
