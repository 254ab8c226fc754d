"""The default fit's file holds the place level: which table it predicts a seen site, a new place and a mixture with,
how ``evaluate --params FILE`` and cv:K route them, and the CLI's ``--places`` / ``--no-places``."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from osp_pyro.params import OSPParams
from osp_pyro.place import PlaceEffect, Population, at_place, for_sites

pytestmark = pytest.mark.usefixtures("one_thread")

BASE = dict(u=[1.0] * 7, beta=[0.0] * 26, sigma_v=0.01, sigma_x=0.02, dt=0.1)


def default_file() -> OSPParams:
    """A file as the default fit writes it: its own (route's) table, a population that has seen two sites, no place."""
    seen = PlaceEffect((0.1, -0.1), (0.05, 0.05), 0.2, 0.03, 10)
    pop = Population((1.0, 1.0), (1.0, 3.0), (math.log(0.5), math.log(0.5)), (), 0.4, 0.3, 0.2, 0.1,
                     {"intersection": seen, "roundabout": seen}, noise_sd=0.2, clip_noise_sd=0.1)
    return OSPParams(**BASE, velocity_scales=(1.0, 1.0), scale_probs=(0.6, 0.4), future_scales=(1.0, 3.0),
                     population=pop.to_dict())


def test_a_seen_site_keeps_the_files_own_table_and_a_new_place_gets_the_populations():
    p = default_file()
    assert for_sites(p, np.array(["roundabout", "intersection", "roundabout"])) is p
    new = for_sites(p, np.array(["vci_back", "p2p_bi"]))              # citr_dev: every clip its own site, none seen
    want = at_place(p)
    assert new.place["site"] is None and not new.place["seen"]
    assert new.scale_probs == want.scale_probs and new.future_scales == want.future_scales
    assert new.n_scales > p.n_scales and new.place["noise_nodes"] > 1     # integrated over the place effect
    one = for_sites(p, ["vci_back"])
    assert one.place["site"] == "vci_back" and not one.place["seen"] and one.scale_probs == want.scale_probs


def test_each_class_keeps_its_transient_at_every_node_of_a_place():
    """Class transients (``--fit-options '{"transient": "class"}'``) follow their class into the place's table: each of
    class c's nodes has class c's scale and rho, and a file without them stays without them."""
    from dataclasses import replace
    p = replace(default_file(), class_transient_scales=(0.1, 0.3), class_transient_rhos=(0.5, 0.95))
    for q in (at_place(p), at_place(p, "roundabout")):
        nodes = q.n_scales // p.n_scales
        assert nodes > 1 and q.transients == tuple(
            tuple(v for v in values for _ in range(nodes)) for values in ((0.1, 0.3), (0.5, 0.95)))
    assert not at_place(default_file()).class_transient_scales


def test_seen_and_new_sites_at_once_are_an_error_and_files_at_a_place_or_without_a_population_are_kept():
    p = default_file()
    with pytest.raises(ValueError, match=r"\['roundabout'\] were seen .* \['vci_back'\] were not"):
        for_sites(p, ["roundabout", "vci_back"])
    placed = at_place(p, "roundabout")                  # an adapted or a place's file: its table everywhere
    assert for_sites(placed, ["vci_back"]) is placed
    old = OSPParams(**BASE)
    assert for_sites(old, ["vci_back"]) is old


def test_evaluate_with_a_file_predicts_a_new_place_as_the_populations(tmp_path):
    import inference.evaluation.experiment as ex
    from inference.types import PredictConfig
    default_file().to_json(tmp_path / "p.json")
    spec = ex.ParamsSpec.parse(str(tmp_path / "p.json"))
    for sites, seen in ((["vci_back", "p2p_bi"], False), (["roundabout"], None)):
        windows = SimpleNamespace(sites=np.array(sites), dt=0.1)
        given, _ = ex.check_request(spec, None, windows, ["osp"], PredictConfig(), ex.FitSettings(), None, None)
        assert (given.place or {}).get("seen") is seen


def test_cv_k_fits_without_the_place_level_unless_told(monkeypatch):
    """cv:K scores clips of the places its fits saw (their own table: the population would go unused, or make
    every citr_dev clip a new place); cv:scene fits it, as before."""
    import inference.evaluation.experiment as ex
    seen = []
    monkeypatch.setattr(ex, "crossval_params", lambda *a, **k: seen.append(k) or {})
    for spec, options in (("cv:4", {}), ("cv:4", {"places": True}), ("cv:scene", {})):
        ex.fold_plan(ex.ParamsSpec(None, spec), None, None, [["a"], ["b"]], None, ex.FitSettings(options=options), 0,
                     False)
    assert [k["places"] for k in seen] == [False, True, True]


def test_the_fit_command_fits_the_place_level_unless_told_not_to():
    from inference.cli.config import FitArgs, parse
    from inference.cli.main import build_parser
    parser = build_parser()
    assert parse(FitArgs, parser.parse_args(["fit"])).places is True
    assert parse(FitArgs, parser.parse_args(["fit", "--no-places"])).places is False
    assert parse(FitArgs, parser.parse_args(["fit", "--places"])).places is True


def test_predict_with_a_default_file_predicts_a_site_it_never_saw_as_a_new_place(tmp_path, monkeypatch, tt_dut):
    import inference.prediction.forecast as forecast
    from inference.cli.main import main
    from osp_pyro.data import load
    default_file().to_json(tmp_path / "p.json")
    table = load(tt_dut / "intersection_05.txt", "tt")
    table.assign(site="elsewhere").to_csv(tmp_path / "new.csv", index=False)
    used = []

    class Stop(Exception):
        pass

    def capture(windows, params, *a, **k):          # the forecast's parameters, before any prediction
        used.append(params)
        raise Stop

    monkeypatch.setattr(forecast, "write_forecast", capture)
    for data in (["--data", str(tt_dut / "intersection_05.txt")],
                 ["--data", str(tmp_path / "new.csv"), "--format", "table", "--fps", "10"]):
        with pytest.raises(Stop):
            main(["predict", *data, "--params", str(tmp_path / "p.json"), "--method", "cv",
                  "--out", str(tmp_path / "f.zarr"), "--no-progress"])
    assert used[0].place == {} and used[1].place["site"] == "elsewhere" and not used[1].place["seen"]


def test_a_diverging_place_fit_is_said_and_leaves_the_routes_fit_without_a_population(monkeypatch, caplog):
    """The place level's SVI on a degenerate table (here: a likelihood of NaN) is a ``PlaceFitError`` naming the
    step; the default route then keeps its own fit, says so, and records why (adapt refuses such a file)."""
    import torch

    import inference.fit.place as place
    from inference.fit.routes import RouteFit, with_population
    p = default_file().replace(population={})
    data = place.PlaceData.__new__(place.PlaceData)
    data.place, data.weight = torch.zeros(3, dtype=torch.long), 0.2
    monkeypatch.setattr(place.PlaceData, "nll", lambda self, *a: torch.full((3,), float("nan"), dtype=torch.float64))
    pop = place.base_population(p)
    with pytest.raises(place.PlaceFitError, match="diverged at step 1 of 5 on 3 windows"):
        place._svi(data, pop, 1, torch.zeros(1, dtype=torch.long), True, 5, 0)

    def diverge(*a, **k):
        raise place.PlaceFitError("the place level's SVI diverged at step 3")

    monkeypatch.setattr(place, "fit_population", diverge)
    rf = RouteFit(p, "svi-map", 1.0, 5, 5, False, None)
    with caplog.at_level("WARNING"):
        out = with_population(rf, None, 0)
    assert not out.params.population and "diverged at step 3" in out.params.extra["population_fit"]["skipped"]
    assert "no population fitted" in caplog.text


def test_fit_takes_the_model_options_by_flag(tt_dut, tmp_path, capsys):
    """``osp-pyro fit --transient class --free-steps damped`` writes a file with both parts (what evaluate's
    ``--fit-options '{"transient": "class", "free_steps": "damped"}'`` fits), and says what it fitted."""
    from inference.cli.main import main
    out = tmp_path / "p.json"
    assert main(["fit", "--clips", "intersection_01", "--transient", "class", "--free-steps", "damped",
                 "--no-places", "--out", str(out)]) == 0
    p = OSPParams.load(out)
    assert p.parts == {"transients", "damped free steps"}
    assert len(set(p.transients[0])) > 1 and 0 < p.free_rho < 1
    said = capsys.readouterr().out
    assert "transients: sd" in said and "damped free steps: rho" in said
    out3 = tmp_path / "r.json"
    assert main(["fit", "--clips", "intersection_01", "--transient", "class", "--transient-free-decay",
                 "--no-places", "--out", str(out3)]) == 0
    r = OSPParams.load(out3)
    assert "transient free decay" in r.parts and len(r.class_transient_free_rhos) == len(r.class_transient_rhos)
    assert "transient decay on the predicted steps" in capsys.readouterr().out
    out2 = tmp_path / "q.json"
    assert main(["fit", "--clips", "intersection_01", "--preferred-speed", "--yield-form", "none", "--no-places",
                 "--out", str(out2)]) == 0
    q = OSPParams.load(out2)
    assert q.preferred_speed > 0 and all(x == 1.0 for x in q.u) and "preferred speed:" in capsys.readouterr().out
