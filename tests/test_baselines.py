"""Baselines and the no-vehicle ablation.

(a) ``osp-no-vehicles``, as registered, predicts exactly what ``osp`` predicts on the same windows with no
    vehicle tensor at all, whatever the vehicles were, and differs from ``osp`` where vehicles are present;
(b) ``baselines.tune``: cv-recent's vectorised criterion is the metrics module's mean E[d] of
    ``constant_velocity`` for each m, the chosen m is its argmin, kalman-cv's sigma_v is the ML value,
    explicit options win;
(c) leave-clips-out: a fold's tuned m / sigma / sigma_v depend on its training clips only;
(d) the Gaussian baselines: their draws have the point forecast's mean and the fitted sd, are keyed by window,
    and without a tuned sigma never read a future frame; kalman-cv's draws match its analytic spread;
(e) the cross-validation specs: cv:scene splits by scene type, bad specs are one-line errors.
"""
from __future__ import annotations

import logging
from dataclasses import replace

import pandas as pd
import pytest
import torch

from inference.baselines import (
    TUNED,
    constant_velocity,
    cv_recent_errors,
    cv_step_sd,
    kalman_cv_sigma_v,
    random_walk_position_sd,
    tune,
)
from inference.evaluation.crossval import clip_weights, cv_folds, evaluate_crossval, folds, scene_folds
from inference.evaluation.methods import get_predictor
from inference.evaluation.metrics import best_gaussian_sigma, window_metrics
from inference.types import PredictConfig
from osp_pyro.data import load, make_windows
from osp_pyro.params import OSPParams, get_params

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def table(tt_dut):
    return load(tt_dut, "tt")


@pytest.fixture(scope="module")
def dut(table):
    return make_windows(table)


DEFAULT_CONFIG = PredictConfig()


def _predict(name, windows, params, config=DEFAULT_CONFIG):
    predictor, cfg, params = get_predictor(name, config, params)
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
    for method, keys in TUNED.items():
        given = PredictConfig(options={key: 7 for key in keys})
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


def test_fold_tuning_uses_training_clips_only(table, dut, caplog):
    sub = dut.select(torch.arange(0, len(dut), 10))
    fold_list = folds(clip_weights(table, sub), 4, 0)
    params = {c: OSPParams() for c in table["clip"].unique()}
    few = PredictConfig(n_samples=8)                # the tuned options are the point here, not the scores
    run = lambda w: evaluate_crossval(table, w, list(TUNED), 4, few, params_by_clip=params).attrs["tuned"]
    with caplog.at_level(logging.INFO, logger="inference"):
        before = run(sub)
    out = caplog.text                               # each fold's tuned value is said (logging, as the CLI shows it)
    assert all(f"{m} fold {i}: {TUNED[m][0]} = " in out for m in TUNED for i in range(4))
    held = next(i for i, f in enumerate(fold_list) if "roundabout_05" in f)
    rows = torch.tensor(sub.index["clip"].isin(fold_list[held]).to_numpy()).nonzero().squeeze(-1)
    after = run(_accelerating(sub, rows))
    for method, keys in TUNED.items():
        assert before[method][held] == after[method][held]
        # Not vacuous: the same change, seen in training by every other fold, moves their choice.
        for i in set(before[method]) - {held}:
            for key in keys:
                if (method, key) == ("cv-recent-gauss", "m"):
                    continue                        # the same m as cv-recent's (checked there)
                assert before[method][i][key] != after[method][i][key], (method, key, i)


def test_cv_gauss_draws_have_the_forecast_mean_and_the_fitted_sd(dut):
    sub = dut.select(torch.arange(0, len(dut), 300))
    sigma = cv_step_sd(sub, m=10)
    # the ML spread is metrics' rule on the method's own squared errors, step by step
    pred = constant_velocity(sub.observed.double(), sub.n_pred, 10)
    se = window_metrics(pred[:, None], torch.ones(len(sub), 1, dtype=pred.dtype), sub.future.double(),
                        horizons=range(1, sub.n_pred + 1)).se
    assert torch.allclose(sigma, best_gaussian_sigma(se), rtol=1e-12)
    cfg = tune("cv-recent-gauss", sub, PredictConfig(n_samples=1000, options={"m": 10}))
    assert cfg.options["m"] == 10 and torch.allclose(torch.tensor(cfg.options["sigma"], dtype=torch.float64), sigma)
    out = _predict("cv-recent-gauss", sub, None, cfg)
    assert out.samples.shape == (len(sub), 1000, sub.n_pred, 2) and torch.allclose(out.weights.sum(-1),
                                                                                   torch.ones(len(sub), dtype=torch.float64))
    dev = out.samples - pred[:, None]                                           # [B, K, T, 2]
    assert float((dev.mean(1).abs() / sigma[:, None]).max()) < 0.2            # 1000 draws: ~ 4.5 sd of a mean
    sd = dev.pow(2).mean((0, 1, 3)).sqrt()                                      # [T] per axis
    assert torch.allclose(sd, sigma, rtol=0.02)
    # keyed draws: the same window gets the same samples in any batch and order
    rev = sub.select(torch.arange(len(sub) - 1, -1, -1))
    again = _predict("cv-recent-gauss", rev, None, cfg)
    assert torch.equal(again.samples.flip(0), out.samples)


def test_gauss_without_a_tuned_sigma_reads_no_future_frame(dut):
    sub = dut.select(torch.arange(0, len(dut), 211))
    cfg = PredictConfig(options={"sigma_v": 0.05})
    a = _predict("cv-gauss", sub, None, cfg)
    b = _predict("cv-gauss", replace(sub, future=torch.zeros_like(sub.future)), None, cfg)
    assert torch.equal(a.samples, b.samples)
    # its spread is the random-walk model's: kalman-cv's draws (with the same sigma_v) have it too
    sd = random_walk_position_sd(0.05, 0.05, sub.dt, sub.n_obs, sub.n_pred)
    assert torch.allclose((a.samples - constant_velocity(sub.observed, sub.n_pred)[:, None]).pow(2)
                          .mean((0, 1, 3)).sqrt().double(), sd, rtol=0.05)
    kal = _predict("kalman-cv", sub, None, PredictConfig(n_samples=1000, options={"sigma_v": 0.05}))
    mean = _predict("kalman-cv", sub, None, PredictConfig(options={"sigma_v": 0.05, "samples": False}))
    dev = kal.samples - mean.samples
    assert float((dev.mean(1).abs() / sd[:, None].to(dev.dtype)).max()) < 0.2
    assert torch.allclose(dev.pow(2).mean((0, 1, 3)).sqrt().double(), sd, rtol=0.03)
    assert kal.samples.shape[1] == 1000 and mean.samples.shape[1] == 1


def test_cv_specs():
    clips = ["intersection_01", "intersection_02", "roundabout_01", "roundabout_03", "roundabout_10"]
    assert scene_folds(clips) == [clips[:2], clips[2:]]
    table = pd.DataFrame({"clip": clips})
    assert cv_folds("cv:scene", table) == [clips[:2], clips[2:]]
    for bad in ("cv:foo", "cv:0", "cv:1", "cv:", "cv:-2"):
        with pytest.raises(ValueError, match=bad):
            cv_folds(bad, table)
    with pytest.raises(ValueError, match=r"\['roundabout'\]"):
        cv_folds("cv:scene", table[table["clip"].str.startswith("roundabout")])
