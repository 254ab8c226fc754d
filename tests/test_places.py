"""The place level: the class table at a place against closed forms, the places plate of the Pyro model, recovery of
a population's spread on simulated places, adaptation toward a new place's truth, and the protocols' refusals."""
import math

import numpy as np
import pandas as pd
import pyro
import pyro.distributions as dist
import pytest
import torch
from pyro import poutine

from osp_pyro.data import Windows
from osp_pyro.model import osp_model
from osp_pyro.params import OSPParams
from osp_pyro.place import PlaceEffect, Population, at_place, class_logits, population_of

pytestmark = pytest.mark.usefixtures("one_thread")

BASE = dict(u=[1.0] * 7, beta=[0.0] * 26, sigma_v=0.01, sigma_x=0.02, dt=0.1)


def with_population(logit_sd=0.0, scale_sd=0.0, places=None, ahead=False):
    pop = Population((1.0, 1.0), (1.0, 3.0), (math.log(0.6), math.log(0.4)),
                     (math.log(0.3), math.log(0.7)) if ahead else (), logit_sd, scale_sd, 0.0, 0.0, places or {})
    return OSPParams(**BASE, velocity_scales=(1.0, 1.0), scale_probs=(0.6, 0.4), future_scales=(1.0, 3.0),
                     population=pop.to_dict())


def test_at_place_without_spread_is_the_base_table():
    p = at_place(with_population())
    J = len(p.scale_probs)
    assert J == 2 * 3                                          # 2 classes x 3 quadrature nodes
    probs = torch.tensor(p.scale_probs, dtype=torch.float64).view(2, 3).sum(1)
    assert torch.allclose(probs, torch.tensor([0.6, 0.4], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(torch.tensor(p.future_scales, dtype=torch.float64).view(2, 3), torch.tensor([[1.0] * 3, [3.0] * 3],
                                                                                dtype=torch.float64))
    assert {k: p.place[k] for k in ("site", "seen", "nodes")} == {"site": None, "seen": False, "nodes": 3}
    assert p.place["effect"]["log_noise"] == 0.0 and p.sigma_x == BASE["sigma_x"]


def test_at_place_integrates_the_scale_effect_in_closed_form():
    """E[(f exp(eta))^2] under eta ~ N(m, s^2) is f^2 exp(2m + 2s^2): the quadrature's free-step variance."""
    s, m = 0.3, 0.2
    eff = PlaceEffect((0.0, 0.0), (0.0, 0.0), m, s)
    p = at_place(with_population(places={"here": eff}), "here")
    w = torch.tensor(p.scale_probs, dtype=torch.float64).view(2, 3)
    f2 = torch.tensor(p.future_scales, dtype=torch.float64).view(2, 3).square()
    for c, f in enumerate((1.0, 3.0)):
        second = float((w[c] * f2[c]).sum() / w[c].sum())
        assert second == pytest.approx(f * f * math.exp(2 * m + 2 * s * s), rel=2e-3)
    assert p.place["seen"] and p.place["site"] == "here"


def test_at_place_logit_spread_matches_the_mean_of_softmax():
    """The class prior at an unseen place is E[softmax(logit pi + delta)] (checked against a larger Monte Carlo)."""
    p = at_place(with_population(logit_sd=1.5))
    probs = torch.tensor(p.scale_probs, dtype=torch.float64).view(2, 3).sum(1)
    g = torch.Generator().manual_seed(7)
    d = 1.5 * torch.randn(400000, 2, generator=g, dtype=torch.float64)
    ref = torch.softmax(torch.tensor([math.log(0.6), math.log(0.4)], dtype=torch.float64) + d, -1).mean(0)
    assert torch.allclose(probs, ref, atol=0.01)
    assert float(probs[0]) < 0.6


def test_at_place_moves_sigma_x_by_the_places_noise_effect_and_back():
    """A place's xi sets sigma_x = sigma_x(population) exp(xi); a second at_place starts from the population's again,
    and an unseen place sits at the sites' mean effect."""
    from osp_pyro.place import pop_sigma_v, pop_sigma_x
    eff = PlaceEffect((0.0, 0.0), (0.0, 0.0), 0.0, 0.0, 10, 0.2, 0.0, 0.4, 0.0)
    p = at_place(with_population(places={"x": eff}), "x")
    assert p.sigma_x == pytest.approx(BASE["sigma_x"] * math.exp(0.4), rel=1e-12)
    assert p.sigma_v == pytest.approx(BASE["sigma_v"] * math.exp(0.2), rel=1e-12)
    assert pop_sigma_x(p) == pytest.approx(BASE["sigma_x"]) and pop_sigma_v(p) == pytest.approx(BASE["sigma_v"])
    q = at_place(p)                                                 # unseen, from the table at "x"
    assert q.sigma_x == pytest.approx(BASE["sigma_x"]) and not q.place["seen"]
    pop = Population(**{**population_of(p).__dict__, "log_noise": -0.3})
    u = at_place(p.replace(population=pop.to_dict()))
    assert u.sigma_x == pytest.approx(BASE["sigma_x"] * math.exp(-0.3), rel=1e-12)


def test_old_files_have_no_population_and_at_place_refuses_them():
    p = OSPParams(**BASE)
    assert population_of(p) is None
    with pytest.raises(ValueError, match="no population"):
        at_place(p)


def test_population_round_trips_through_json(tmp_path):
    p = at_place(with_population(0.4, 0.2, places={"x": PlaceEffect((0.1, -0.1), (0.05, 0.05), 0.3, 0.02, 10)}))
    p.to_json(tmp_path / "p.json")
    q = OSPParams.load(tmp_path / "p.json")
    assert q.population == p.population and population_of(q).places["x"].log_scale == 0.3
    assert q.scale_probs == p.scale_probs


def test_osp_model_places_plate_sets_each_windows_class_prior():
    """With ``place``, the scale site's logits are logit pi(a) + delta[place], and f_c exp(eta[place]) the free sd."""
    p = with_population(0.5, 0.3, ahead=True)
    B = 5
    obs = torch.cumsum(0.1 * torch.ones(B, 4, 2, dtype=torch.float64), 1)
    veh, vm = torch.zeros(B, 0, 8, 2, dtype=torch.float64), torch.zeros(B, 0, dtype=torch.bool)
    place = torch.tensor([0, 1, 1, 2, 0])
    pyro.set_rng_seed(0)
    tr = poutine.trace(osp_model).get_trace(obs, veh, vm, p, n_free=4, place=place)
    delta, eta = tr.nodes["place_logits"]["value"], tr.nodes["place_scale"]["value"]
    assert tr.nodes["place_past"]["value"].shape == (3,)
    assert delta.shape == (3, 4) and eta.shape == (3,)                   # 2 classes x 2 tables, 3 places
    pop = population_of(p)
    want = class_logits(pop, delta[place], torch.zeros(B, dtype=torch.bool))
    got = tr.nodes["scale"]["fn"].logits
    assert torch.allclose(got, torch.log_softmax(want, -1), atol=1e-12)
    lp = tr.nodes["place_scale"]["fn"].log_prob(eta)
    assert torch.allclose(lp, dist.Normal(0.0, 0.3).log_prob(eta).double())


def simulated_windows(etas, n=150, seed=0, classes=((1.0, 0.6), (3.0, 0.4)), sigma=0.01, sx=0.02):
    """Independent windows of a scale-class random walk (no vehicle); clip k's free-step sds are f_c exp(eta_k)."""
    g = torch.Generator().manual_seed(seed)
    obs, fut, clips = [], [], []
    f = torch.tensor([c[0] for c in classes], dtype=torch.float64)
    pi = torch.tensor([c[1] for c in classes], dtype=torch.float64)
    for k, eta in enumerate(etas):
        c = torch.multinomial(pi, n, True, generator=g)
        v0 = 1.2 * torch.randn(n, 1, 2, generator=g, dtype=torch.float64)
        dv_obs = sigma * torch.randn(n, 29, 2, generator=g, dtype=torch.float64)
        dv_free = sigma * (f[c] * math.exp(eta))[:, None, None] * torch.randn(n, 50, 2, generator=g, dtype=torch.float64)
        v = v0 + torch.cat([torch.zeros(n, 1, 2, dtype=torch.float64), dv_obs, dv_free], 1).cumsum(1)  # [n, 80, 2]
        x = torch.cat([torch.zeros(n, 1, 2, dtype=torch.float64), 0.1 * v[:, :-1].cumsum(1)], 1)
        obs.append(x[:, :30] + sx * torch.randn(n, 30, 2, generator=g, dtype=torch.float64))
        fut.append(x[:, 30:])
        clips += [f"c{k:02d}"] * n
    B = len(clips)
    return Windows(observed=torch.cat(obs), future=torch.cat(fut), scene=torch.arange(B),
                   vehicles=torch.zeros(B, 0, 80, 2, dtype=torch.float64), vehicle_mask=torch.zeros(B, 0, dtype=torch.bool),
                   index=pd.DataFrame({"clip": clips, "start_frame": range(B), "agent_id": 0, "scene": range(B),
                                       "site": "sim"}),
                   scenes=pd.DataFrame({"clip": clips, "start_frame": range(B)}))


def sim_params():
    return OSPParams(**BASE, velocity_scales=(1.0, 1.0), future_scales=(1.0, 3.0), scale_probs=(0.6, 0.4))


def test_population_fit_recovers_the_clips_spread_and_adapt_moves_toward_the_truth():
    from inference.fit.place import adapt_windows, population_of_windows
    rng = np.random.default_rng(1)
    etas = rng.normal(0.0, 0.4, 12)
    fit = population_of_windows(simulated_windows(etas), sim_params(), iters=300)
    pop = population_of(fit.params)
    assert pop.clip_scale_sd == pytest.approx(float(np.std(etas)), abs=0.15)
    assert pop.scale_sd >= pop.clip_scale_sd                      # a new site adds the sites' spread
    # one site: tau_s ~ HalfNormal(the clips' spread), E tau_s^2 = c^2, known to (1 + 1/1) of it, plus a clip's c^2
    for total, clip in ((pop.scale_sd, pop.clip_scale_sd), (pop.noise_sd, pop.clip_noise_sd),
                        (pop.logit_sd, pop.clip_logit_sd)):
        assert total == pytest.approx(math.sqrt(3) * clip, rel=0.01)
    new = simulated_windows([0.6] * 4, n=100, seed=5)       # four clips of a new site: its effect, not one clip's
    q = adapt_windows(new, fit.params, site="new").params
    eff = population_of(q).places["new"]
    assert eff.log_scale == pytest.approx(0.6, abs=0.2)
    assert q.place["site"] == "new" and q.place["seen"]


def test_adapt_refuses_parameters_without_a_population():
    from inference.fit.place import adapt
    with pytest.raises(ValueError, match="population"):
        adapt(sim_params(), pd.DataFrame())


def test_adapt_refuses_data_without_a_long_enough_track(tmp_path):
    from inference.fit.place import adapt
    from osp_pyro.data import DataError, load
    rows = [("a", f, 1, "pedestrian", 0.1 * f, 0.0) for f in range(30)]
    pd.DataFrame(rows, columns=["clip", "frame", "agent_id", "agent_type", "x", "y"]).to_csv(tmp_path / "s.csv",
                                                                                          index=False)
    p = at_place(with_population())
    with pytest.raises(DataError, match="no pedestrian track long enough"):
        adapt(p, load(tmp_path / "s.csv", "table", fps=10))


def test_site_spread_is_the_prior_with_one_site_and_learns_from_several():
    from inference.fit.place import site_spread
    assert site_spread(torch.zeros(1, 8, dtype=torch.float64), 1.0) == pytest.approx(1.0, rel=0.01)
    wide = torch.tensor([[-1.0] * 8, [1.0] * 8, [0.5] * 8, [-0.5] * 8], dtype=torch.float64)
    narrow = 0.01 * wide
    assert site_spread(narrow, 1.0) < 0.01 < site_spread(wide, 1.0)


def test_cli_adapt_exits_2_on_an_old_parameter_file(tmp_path, capsys, tt_dut):
    from inference.cli.main import main
    OSPParams(**BASE).to_json(tmp_path / "old.json")
    code = main(["adapt", "--params", str(tmp_path / "old.json"), "--data", str(tt_dut / "intersection_05.txt"),
                 "--format", "tt", "--out", str(tmp_path / "q.json")])
    assert code == 2 and "no population" in capsys.readouterr().err
    assert not (tmp_path / "q.json").exists()


def test_cv_scene_adapt_on_one_scene_type_exits_2(tmp_path, capsys, tt_dut):
    from inference.cli.main import main
    code = main(["evaluate", "--data", str(tt_dut / "intersection_05.txt"), "--format", "tt", "--method", "cv",
                 "--params", "cv:scene-adapt", "--out", str(tmp_path / "r.csv")])
    assert code == 2 and "two scene types" in capsys.readouterr().err


def test_place_data_terms_equal_the_scale_fits_closed_form():
    """PlaceData's evidence, means and variances (closed form, z_h = h dt v_m without free steps) equal
    inference.fit.scales.predictive's Gaussian conditioning, at zeta = 0 and with the sds scaled by exp(zeta)."""
    from inference.fit.place import PlaceData, base_population
    from inference.fit.scales import predictive, window_data
    from inference.kalman import class_log_evidence
    w = simulated_windows([0.0, 0.3], n=20)
    place = torch.tensor([0] * 20 + [1] * 20)
    zeta = torch.tensor([0.0, 0.4], dtype=torch.float64)
    xi = torch.tensor([0.3, -0.2], dtype=torch.float64)
    y, z = window_data(w)
    # tied observed-window sds (computed once for both classes) and distinct ones, in the (past, free) pairs' layout
    for scales in ((1.0, 1.0), (1.0, 2.5, 1.0, 2.5), (1.0, 1.0, 2.5, 2.5)):
        J = len(scales)
        p = sim_params().replace(velocity_scales=scales, future_scales=(1.0, 3.0) * (J // 2),
                                 scale_probs=(1.0 / J,) * J)
        ev, d2, var0 = PlaceData(w, p, base_population(p), place).observed_terms(zeta, xi)
        for k in (0, 1):
            sig = torch.tensor(scales, dtype=torch.float64) * p.sigma_v * math.exp(float(zeta[k]))
            sel = place == k
            r = p.sigma_x / p.dt * math.exp(float(xi[k]))
            _, mean, var = predictive(y[sel], sig, torch.zeros(J, dtype=torch.float64), r, p.dt,
                                      free_sigmas=torch.zeros(J, dtype=torch.float64))
            assert torch.allclose(ev[sel], class_log_evidence(y[sel], sig, r), rtol=1e-9, atol=1e-6)
            assert torch.allclose(d2[sel], (z[sel][:, None] - mean).square().sum(-1), rtol=1e-7, atol=1e-9)
            assert torch.allclose(var0[sel], var.expand_as(var0[sel]), rtol=1e-7, atol=1e-12)


def test_adapt_plan_never_scores_a_window_of_an_adaptation_clip():
    """adapt:P: 4 folds of the data's clips; fold f scored with P adapted on fold (f + 1) mod 4, whose clips the
    baselines are tuned on too; no scored clip was adapted on."""
    from inference.evaluation.crossval import adapt_plan
    from osp_pyro.data import make_windows
    from osp_pyro.simulate import simulate_scene
    scene = simulate_scene(n_clips=4, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=3)
    w = make_windows(scene.table)
    P = at_place(with_population(0.5, 0.3))
    fold_list, by_clip, tune = adapt_plan(scene.table, w, P.replace(dt=w.dt), seed=0)
    assert len(fold_list) == 4 and sorted(c for f in fold_list for c in f) == sorted(scene.table["clip"].unique())
    for f, test in enumerate(fold_list):
        assert tune[f] == fold_list[(f + 1) % 4] and set(tune[f]).isdisjoint(test)
        for c in test:
            q = by_clip[c]
            assert set(q.extra["crossval"]["train_clips"]) == set(tune[f]) and q.place["seen"]
    with pytest.raises(ValueError, match="population"):
        adapt_plan(scene.table, w, sim_params(), seed=0)


def test_refit_place_fits_the_places_own_table_and_keeps_the_population():
    """adapt(refit=True): the place's class table is inference.fit.scales' fit on its tracks alone (the same numbers
    as calling it directly), u and beta the population's, the population kept, and its sigma_v / sigma_x found again."""
    from inference.fit.place import adapt
    from inference.fit.scales import fit_scale_classes
    from osp_pyro.place import pop_sigma_v, pop_sigma_x
    from osp_pyro.simulate import simulate_scene
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    P = at_place(with_population()).replace(dt=0.1)
    q = adapt(P, scene.table, site="new", refit=True).params
    ref = fit_scale_classes(scene.table, P.single_walk(), 2, every=8, past_classes=1, ahead_prior=False).params
    assert q.velocity_scales == ref.velocity_scales and q.scale_probs == ref.scale_probs
    assert q.sigma_x == ref.sigma_x and q.u == P.u and q.population == P.population
    assert pop_sigma_v(q) == pytest.approx(BASE["sigma_v"]) and pop_sigma_x(q) == pytest.approx(BASE["sigma_x"])
    assert q.place["site"] == "new" and q.place["seen"] and q.place["refit"]


def test_refit_place_refits_the_files_class_transients_at_the_place():
    """A file with class transients (``--fit-options '{"transient": "class"}'``) adapts to a place with its
    transients refitted there, as the class table is: the same numbers as inference.fit.scales' class-transient fit."""
    from inference.fit.place import adapt
    from inference.fit.scales import fit_scale_classes
    from osp_pyro.simulate import simulate_scene
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    P = at_place(with_population()).replace(dt=0.1)
    P = P.replace(class_transient_scales=(0.05,) * P.n_scales, class_transient_rhos=(0.9,) * P.n_scales)
    q = adapt(P, scene.table, site="new", refit=True).params
    ref = fit_scale_classes(scene.table, P.single_walk(), 2, every=8, past_classes=1, ahead_prior=False,
                            transient="class").params
    assert q.has_transient and len(q.class_transient_scales) == q.n_scales
    assert q.transients == ref.transients and q.velocity_scales == ref.velocity_scales


def test_cv_scene_fits_the_place_level_unless_told_not_to(monkeypatch):
    """cv:scene predicts each scene type as an unseen place (its fits hold the population); cv:K does not
    (tests/test_places_default.py: what cv:K passes)."""
    import inference.evaluation.experiment as ex
    seen = []
    monkeypatch.setattr(ex, "crossval_params", lambda *a, **k: seen.append(k) or {})
    for spec, options in (("cv:scene", {}), ("cv:scene", {"places": False}), ("cv:4", {})):
        ex.fold_plan(ex.ParamsSpec(None, spec), None, None, [["a"], ["b"]], None, ex.FitSettings(options=options), 0,
                     False)
    assert [k.get("places") for k in seen] == [True, False, False]


def test_new_clip_noise_sd_is_the_clips_spread_around_a_window_weighted_mean_of_clips():
    """A new clip's xi around a place fitted on clips of n_k windows (each the place's xi plus a clip effect of sd
    omega): sd omega sqrt(1 + sum n_k^2 / (sum n_k)^2), in closed form and by simulating the two levels."""
    from osp_pyro.place import new_clip_noise_sd
    pop = Population((1.0,), (1.0,), (0.0,), (), 0.0, 0.0, clip_noise_sd=0.2)
    n = np.array([100.0, 300.0, 0.0])                       # a clip without a window does not count
    assert new_clip_noise_sd(pop, n) == pytest.approx(0.2 * math.sqrt(1 + (100 ** 2 + 300 ** 2) / 400 ** 2), rel=1e-12)
    assert new_clip_noise_sd(pop, [50]) == pytest.approx(0.2 * math.sqrt(2), rel=1e-12)
    rng = np.random.default_rng(0)
    site = rng.normal(0.0, 1.0, 200_000)
    clips = site[:, None] + rng.normal(0.0, 0.2, (200_000, 2))
    fitted = clips @ (n[:2] / n[:2].sum())
    new = site + rng.normal(0.0, 0.2, 200_000)
    assert float(np.std(new - fitted)) == pytest.approx(new_clip_noise_sd(pop, n), rel=0.01)
    with pytest.raises(ValueError, match="no clip"):
        new_clip_noise_sd(pop, [0])


def test_refit_place_integrates_a_new_clips_sigma_x_over_the_clips_spread():
    """The refit adaptation's table is for a new clip at the place: it records ``new_clip_noise_sd`` of its
    clips, and ``noise_nodes`` are Gauss-Hermite nodes of log sigma_x with that mean and sd (exact moments)."""
    from inference.fit.place import adapt
    from osp_pyro.data import make_windows
    from osp_pyro.place import NOISE_NODES, new_clip_noise_sd, noise_nodes
    from osp_pyro.simulate import simulate_scene
    scene = simulate_scene(n_clips=2, pedestrians_per_clip=6, clip_seconds=20.0, track_seconds=(8.5, 10.0), seed=4)
    pop = Population((1.0, 1.0), (1.0, 3.0), (math.log(0.6), math.log(0.4)), (), 0.0, 0.0, clip_noise_sd=0.15)
    P = at_place(OSPParams(**BASE, velocity_scales=(1.0, 1.0), scale_probs=(0.6, 0.4), future_scales=(1.0, 3.0),
                           population=pop.to_dict()))
    q = adapt(P, scene.table, site="new", refit=True).params
    counts = make_windows(scene.table).index.groupby("clip").size().to_numpy()
    assert len(counts) == 2 and q.place["noise_sd"] == pytest.approx(new_clip_noise_sd(pop, counts), rel=1e-12)
    xs, ws = noise_nodes(q)
    logs, w = np.log(np.asarray(xs)), np.asarray(ws)
    assert len(xs) == NOISE_NODES and w.sum() == pytest.approx(1.0, abs=1e-12)
    assert float(w @ logs) == pytest.approx(math.log(q.sigma_x), abs=1e-12)
    assert math.sqrt(float(w @ (logs - math.log(q.sigma_x)) ** 2)) == pytest.approx(q.place["noise_sd"], rel=1e-10)


def test_clip_table_is_each_clips_own_coverage_which_a_pooled_subset_mixes():
    """A clip too wide (every HDR mass small) and one too narrow (every mass large) pool to a nominal-looking cov50;
    ``clip_table`` gives each clip's own share of windows with mass <= 0.5 / 0.9 and its mean energy."""
    from inference.evaluation.experiment import clip_table
    from inference.evaluation.metrics import WindowMetrics
    n = 100
    hdr = torch.cat([torch.full((n, 5), 0.2), torch.full((n, 5), 0.95)]).double()        # wide clip, narrow clip
    energy = torch.cat([torch.ones(n, 5), 3 * torch.ones(n, 5)]).double()
    z = torch.zeros(2 * n, dtype=torch.float64)
    m = WindowMetrics(ed=energy, se=energy, mean_d=energy, mean_pred=torch.zeros(2 * n, 5, 2), ade=z, fde=z, eade=z,
                      efde=z, min_ade=z, min_fde=z, energy=energy, nll=energy, hdr=hdr, nll_grid=energy[..., None])
    clips = np.array(["b_wide"] * n + ["a_narrow"] * n)
    sites = np.array(["roundabout"] * n + ["intersection"] * n)
    table = clip_table({"osp": m}, clips, sites, 0.1)
    assert float((hdr <= 0.5).double().mean()) == 0.5                                     # pooled: looks nominal
    assert len(table) == 2 * 5 and set(table.columns) == {"method", "clip", "site", "horizon_s", "n", "energy",
                                                           "cov50", "cov90"}
    wide, narrow = table[table["clip"] == "b_wide"], table[table["clip"] == "a_narrow"]
    assert (wide.cov50 == 1).all() and (wide.cov90 == 1).all() and (wide.site == "roundabout").all()
    assert (narrow.cov50 == 0).all() and (narrow.cov90 == 0).all() and (narrow.site == "intersection").all()
    assert np.allclose(wide.energy, 1.0) and np.allclose(narrow.energy, 3.0) and (table.n == n).all()
    assert wide.horizon_s.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]


def test_evaluate_by_clip_writes_each_clips_rows_beside_the_results(tmp_path, capsys, tt_dut):
    """``evaluate --by-clip``: <out>.clips.csv; on one clip its rows are the results' own 'all' rows."""
    from inference.cli.main import main
    out = tmp_path / "r.csv"
    code = main(["evaluate", "--data", str(tt_dut / "intersection_05.txt"), "--format", "tt", "--method",
                 "cv-gauss", "--by-clip", "--every", "5", "--no-progress", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    res, clips = pd.read_csv(out), pd.read_csv(tmp_path / "r.clips.csv")
    assert set(clips["clip"]) == {"intersection_05"} and len(clips) == 5
    for col in ("energy", "cov50", "cov90", "n"):
        assert np.allclose(clips[col], res[res.subset == "all"][col]), col


def test_a_cross_validated_evaluate_without_by_clip_writes_no_clip_table(tmp_path, capsys, tt_dut, monkeypatch):
    """cv:K with --compare and no --by-clip: the results and the comparison, and no clip table (the folds'
    clip -> parameters map once shadowed the by_clip flag, and the run failed after scoring, writing nothing)."""
    import inference.evaluation.experiment as ex
    from inference.cli.main import main
    from osp_pyro import get_params

    def fitted(table, k, *, fold_list, **kwargs):
        p = get_params("anderson2020-dut")
        return {c: p.replace(extra={"crossval": {"fold": f, "fit_method": "none", "fit_seconds": 0.0,
                                                 "pedestrians_used": 1, "pedestrians_total": 1,
                                                 "train_clips": [], "test_clips": list(clips)}})
                for f, clips in enumerate(fold_list) for c in clips}
    monkeypatch.setattr(ex, "crossval_params", fitted)
    out = tmp_path / "r.csv"
    code = main(["evaluate", "--data", str(tt_dut), "--format", "tt", "--method", "cv,cv-gauss", "--params", "cv:2",
                 "--compare", "cv-gauss,cv", "--every", "50", "--no-progress", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    assert out.exists() and (tmp_path / "r.compare.csv").exists() and not (tmp_path / "r.clips.csv").exists()
