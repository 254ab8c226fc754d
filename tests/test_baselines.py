"""Baselines and the no-vehicle ablation.

(a) ``osp-no-vehicles``, as registered, predicts exactly what ``osp`` predicts on the same windows with no
    vehicle tensor at all, whatever the vehicles were, and differs from ``osp`` where vehicles are present;
(b) ``baselines.tune``: cv-recent's vectorised criterion is the metrics module's mean E[d] of
    ``constant_velocity`` for each m, the chosen m is its argmin, kalman-cv's sigma_v is the ML value,
    explicit options win;
(c) leave-clips-out: a fold's tuned m / sigma_v depend on its training clips only.
"""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from inference.baselines import TUNED, constant_velocity, cv_recent_errors, kalman_cv_sigma_v, tune
from inference.evaluation.crossval import clip_weights, evaluate_crossval, folds
from inference.evaluation.metrics import window_metrics
from inference.types import PredictConfig
from inference.evaluation.methods import get_predictor
from osp_pyro.data import load, make_windows
from osp_pyro.params import OSPParams, get_params

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def table(tt_dut):
    return load(tt_dut, "tt")


@pytest.fixture(scope="module")
def dut(table):
    return make_windows(table)


def _predict(name, windows, params, config=PredictConfig()):
    predictor, cfg, _ = get_predictor(name, config)
    return predictor(windows, params, cfg)


def test_no_vehicles_ablation_removes_every_vehicle(dut):
    sub = dut.select(torch.arange(0, len(dut), 233))
    params = get_params("anderson2020-ind")
    ablated = _predict("osp-no-vehicles", sub, params)
    # An empty vehicle set as data (V = 0), not as a mask: a path that ignored the mask would still differ here.
    empty = replace(sub, vehicles=sub.vehicles[:, :0], vehicle_mask=sub.vehicle_mask[:, :0])
    alone = _predict("osp", empty, params)
    assert torch.equal(ablated.samples, alone.samples) and torch.equal(ablated.weights, alone.weights)
    # Whatever the vehicles are (here other scenes' vehicles, padding slots unmasked too), nothing changes.
    other = replace(sub, vehicles=sub.vehicles.flip(0), vehicle_mask=torch.ones_like(sub.vehicle_mask))
    assert torch.equal(_predict("osp-no-vehicles", other, params).samples, ablated.samples)
    assert not torch.equal(_predict("osp", other, params).samples, ablated.samples)
    # Not vacuous: with vehicles, osp differs, and only on windows whose scene has a moving vehicle.
    full = _predict("osp", sub, params)
    differs = (full.samples != ablated.samples).flatten(1).any(-1) | (full.weights != ablated.weights).any(-1)
    has_vehicle = sub.vehicle_mask[sub.scene].any(-1)
    assert differs.sum() >= 10
    assert not (differs & ~has_vehicle).any()


def test_cv_recent_criterion_is_the_mean_ed_of_each_m(dut):
    sub = dut.select(torch.arange(0, len(dut), 37))
    err = cv_recent_errors(sub, chunk_size=500)               # several chunks
    assert err.shape == (sub.n_obs - 1,)
    for m in (1, 2, 9, 10, 29):
        pred = constant_velocity(sub.observed.double(), sub.n_pred, m)
        ed = window_metrics(pred[:, None], torch.ones(len(sub), 1, dtype=pred.dtype), sub.future.double()).ed
        assert float(err[m - 1]) == pytest.approx(float(ed.mean()), rel=1e-12)
    cfg = tune("cv-recent", sub, PredictConfig(options={"forward": "sample"}))
    assert cfg.options == {"forward": "sample", "m": int(err.argmin()) + 1}


def test_tune_kalman_cv_and_explicit_options(dut):
    sub = dut.select(torch.arange(0, len(dut), 101))
    cfg = tune("kalman-cv", sub, PredictConfig())
    assert cfg.options["sigma_v"] == kalman_cv_sigma_v(sub)
    assert tune("kalman-cv", sub, PredictConfig(options={"sigma_x": 0.1})).options["sigma_v"] == \
        kalman_cv_sigma_v(sub, 0.1)
    for method, key in TUNED.items():
        given = PredictConfig(options={key: 7})
        assert tune(method, sub, given) is given
    for method in ("cv", "osp", "osp-no-vehicles"):
        assert tune(method, sub, PredictConfig()) == PredictConfig()
    with pytest.raises(ValueError):
        tune("cv-recent", sub.select(torch.arange(0)), PredictConfig())


def _accelerating(windows, rows):
    """``windows`` with the pedestrian-windows ``rows`` replaced by tracks turning at 2 m/s^2."""
    t = torch.arange(windows.n_obs + windows.n_pred, dtype=windows.observed.dtype)[:, None] * windows.dt
    track = windows.observed[rows, :1] + t * torch.tensor([1.0, 0.0]) + 0.5 * t**2 * torch.tensor([0.0, 2.0])
    observed, future = windows.observed.clone(), windows.future.clone()
    observed[rows], future[rows] = track[:, :windows.n_obs], track[:, windows.n_obs:]
    return replace(windows, observed=observed, future=future)


def test_fold_tuning_uses_training_clips_only(table, dut, capsys):
    sub = dut.select(torch.arange(0, len(dut), 10))
    fold_list = folds(clip_weights(table, sub), 4, 0)
    params = {c: OSPParams() for c in table["clip"].unique()}
    run = lambda w: evaluate_crossval(table, w, ["cv-recent", "kalman-cv"], 4, params_by_clip=params).attrs["tuned"]
    before = run(sub)
    out = capsys.readouterr().out
    assert all(f"{m} fold {i}: {TUNED[m]} = " in out for m in TUNED for i in range(4))
    held = next(i for i, f in enumerate(fold_list) if "roundabout_05" in f)
    rows = torch.tensor(sub.index["clip"].isin(fold_list[held]).to_numpy()).nonzero().squeeze(-1)
    after = run(_accelerating(sub, rows))
    for method, key in TUNED.items():
        assert before[method][held] == after[method][held]
        # Not vacuous: the same change, seen in training by every other fold, moves their choice.
        for i in set(before[method]) - {held}:
            assert before[method][i][key] != after[method][i][key], (method, i)
