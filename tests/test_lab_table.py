"""The comparison table's pieces: the k-hat share (ArviZ PSIS), the scores at 1 and 5 s, the combination of window
sets and the rows at the best budget."""
import pytest
import torch

from inference.evaluation.metrics import predictive_scores
from inference.lab.prior import prior_windows
from inference.lab.table import SCORE_COLUMNS, combine, horizon_scores, inference_table, khat_share
from inference.types import HORIZON_STEPS, PredictConfig
from osp_pyro.params import get_params


def test_khat_share_counts_heavy_tails_and_not_exact_proposals():
    g = torch.Generator().manual_seed(0)
    equal = torch.zeros(5, 100, dtype=torch.float64)                      # an exact proposal: no tail
    light = 0.1 * torch.randn(5, 100, generator=g, dtype=torch.float64)   # k-hat well below 0.5
    # weights with a Pareto tail of index 1 / k = 1 (k = 1): log w = -log U
    heavy = -torch.log(torch.rand(5, 1000, generator=g, dtype=torch.float64))
    assert khat_share(equal) == 0.0
    assert khat_share(light) == 0.0
    assert khat_share(heavy) >= 0.8


def test_combine_weights_by_windows_and_keeps_the_parts():
    a = {"route": "osp", "budget": 100, "windows": 30, "ess": 90.0, "khat_over_07": 0.0,
         **{c: 1.0 for c in SCORE_COLUMNS}, "seconds_per_window": 0.01, "logz_bias": -0.01, "logz_sd": 0.02,
         "logz_windows": 2}
    b = {**a, "windows": 10, "ess": 50.0, "khat_over_07": 0.4, **{c: 2.0 for c in SCORE_COLUMNS},
         "seconds_per_window": 0.03, "logz_bias": -0.05, "logz_sd": 0.1, "logz_windows": 6}
    row = combine({"dut": a, "simulated": b})
    assert all(row[c] == pytest.approx(1.25) for c in SCORE_COLUMNS) and row["budget"] == 100
    assert row["windows"] == 40 and row["ess"] == pytest.approx(80.0) and row["khat_over_07"] == pytest.approx(0.1)
    assert row["seconds_per_window"] == pytest.approx(0.015) and row["ess_per_s"] == pytest.approx(80 / 0.015)
    assert row["logz_bias"] == pytest.approx(-0.04) and row["logz_sd"] == pytest.approx(0.08)
    assert row["dut"] is a and row["simulated"] is b
    none = combine({"dut": {**a, "khat_over_07": None, "logz_bias": None}})
    assert none["khat_over_07"] is None and none["logz_bias"] is None


def test_horizon_scores_are_the_predictive_scores_at_1_and_5_s():
    g = torch.Generator().manual_seed(1)
    B, K, T = 40, 50, HORIZON_STEPS[-1]
    samples = torch.randn(B, K, T, 2, generator=g, dtype=torch.float64).cumsum(2)
    weights = torch.softmax(torch.randn(B, K, generator=g, dtype=torch.float64), -1)
    future = torch.randn(B, T, 2, generator=g, dtype=torch.float64).cumsum(1)
    got = horizon_scores(samples, weights, future)
    assert set(got) == set(SCORE_COLUMNS)
    for h, step in (("1s", HORIZON_STEPS[0] - 1), ("5s", T - 1)):
        one = predictive_scores(samples[:, :, step:step + 1], weights, future[:, step:step + 1])
        # the energy's pairwise part is float32 (metrics.predictive_scores), in blocks that depend on T
        assert got[f"energy_{h}"] == pytest.approx(float(one.energy.mean()), rel=1e-6)
        assert got[f"nll_{h}"] == pytest.approx(float(one.nll.mean()), rel=1e-9)
        assert got[f"cov50_{h}"] == float((one.hdr <= 0.5 + 1e-9).double().mean())
        assert got[f"cov90_{h}"] == float((one.hdr <= 0.9 + 1e-9).double().mean())


def test_the_table_gives_each_weighted_route_again_at_its_best_budget():
    params = get_params("anderson2020-ind")
    windows, _ = prior_windows(params, 6, seed=3)
    rows = inference_table({"simulated": windows}, params, routes=("osp",), config=PredictConfig(n_samples=20),
                           n_evidence=0, best_budget=60)
    assert [(r["route"], r["budget"]) for r in rows] == [("osp", 20), ("osp", 60)]
    assert all(0.0 <= r["cov50_5s"] <= r["cov90_5s"] <= 1.0 for r in rows)


def test_a_row_in_chunks_of_windows_has_the_same_figures(monkeypatch):
    import inference.lab.table as table
    params = get_params("anderson2020-ind")
    windows, _ = prior_windows(params, 6, seed=4)
    cfg = PredictConfig(n_samples=30)
    whole = table.route_row("osp", windows, params, cfg, 0, 1, 1000)
    monkeypatch.setattr(table, "DRAWS_PER_CALL", 2 * 30)                  # chunks of two windows
    parts = table.route_row("osp", windows, params, cfg, 0, 1, 1000)
    for key in ("ess", "khat_over_07", *SCORE_COLUMNS):
        assert parts[key] == pytest.approx(whole[key], rel=1e-12, abs=1e-12), key
