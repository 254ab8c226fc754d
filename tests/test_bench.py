"""``osp-pyro bench``: what each bench times and reports (not how fast: speed lives in the benches themselves)."""
from __future__ import annotations

import pytest

import osp_pyro.data
from inference.cli import bench
from inference.cli.config import BenchArgs
from osp_pyro.simulate import simulate_scene

pytestmark = pytest.mark.usefixtures("one_thread")


def test_bench_fit_times_the_default_route_as_osp_pyro_fit_runs_it(monkeypatch):
    """bench fit runs ``fit_route`` with the CLI's defaults (svi-map, 4 x 2 scale classes) and reports its method,
    its scale classes and the seconds, the table's loading included (here a small simulated table)."""
    from inference.fit import DEFAULT_CLASSES, DEFAULT_FIT_METHOD, DEFAULT_PAST_CLASSES
    from inference.fit.routes import fit_route
    table = simulate_scene(n_clips=1, pedestrians_per_clip=8, clip_seconds=20.0, track_seconds=(8.5, 10.0),
                           seed=4).table
    monkeypatch.setattr(osp_pyro.data, "load", lambda *a, **k: table)
    got = bench.bench_fit(BenchArgs(what="fit"))
    assert got["method"] == DEFAULT_FIT_METHOD == "svi-map"
    assert got["scale_classes"] == DEFAULT_CLASSES * DEFAULT_PAST_CLASSES
    assert got["seconds"] >= got["fit_seconds"] > 0 and round(got["refitted_at_sigma_x"], 6) == got["sigma_x"]
    want = fit_route(table, DEFAULT_FIT_METHOD, seed=0, scale_classes=DEFAULT_CLASSES).params
    assert got["u"] == [round(x, 4) for x in want.u] and got["sigma_v"] == round(want.sigma_v, 6)


def test_bench_predict_times_the_default_fits_preset_unless_told(monkeypatch):
    monkeypatch.delenv("OSP_BENCH_PARAMS", raising=False)
    assert bench.bench_params(BenchArgs()) == bench.DEFAULT_BENCH_PARAMS == "osp-pyro-dut"
    assert bench.bench_params(BenchArgs(params="anderson2020-ind")) == "anderson2020-ind"
    monkeypatch.setenv("OSP_BENCH_PARAMS", "anderson2020-dut")
    assert bench.bench_params(BenchArgs(params=None)) == "anderson2020-dut"
