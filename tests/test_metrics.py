"""Metrics against brute force, the paper-compat defect and the fitted-bandwidth NLL (proper scores: test_scores.py)."""
import math

import pytest
import torch

from inference.baselines import constant_velocity
from inference.evaluation.metrics import (
    BANDWIDTHS,
    best_bandwidth_nll,
    best_gaussian_sigma,
    kde_nll,
    kde_nll_grid,
    summarize,
    validate_weights,
    window_metrics,
)

torch.manual_seed(0)


def random_case(B=7, K=5, T=50):
    samples = torch.randn(B, K, T, 2, dtype=torch.float64)
    truth = torch.randn(B, T, 2, dtype=torch.float64)
    w = torch.rand(B, K, dtype=torch.float64)
    return samples, w / w.sum(-1, keepdim=True), truth


def test_weights_are_validated():
    s, w, x = random_case()
    for bad in (w * 1.1, torch.where(w > 0.3, -w, w), w.masked_fill(w > 0.3, float("nan"))):
        with pytest.raises(ValueError):
            window_metrics(s, bad, x)


def test_expected_distance_and_rmse_brute_force():
    s, w, x = random_case()
    m = window_metrics(s, w, x)
    for b in range(s.shape[0]):
        for j, step in enumerate((10, 20, 30, 40, 50)):
            d = [math.dist(s[b, k, step - 1].tolist(), x[b, step - 1].tolist()) for k in range(s.shape[1])]
            assert m.ed[b, j] == pytest.approx(sum(wk * dk for wk, dk in zip(w[b].tolist(), d, strict=True)), abs=1e-12)
            assert m.se[b, j] == pytest.approx(sum(wk * dk**2 for wk, dk in zip(w[b].tolist(), d, strict=True)), abs=1e-12)
        dist = (s[b] - x[b]).norm(dim=-1)          # [K, T]
        assert m.min_ade[b] == pytest.approx(float(dist.mean(-1).min()), abs=1e-12)
        assert m.min_fde[b] == pytest.approx(float(dist[:, -1].min()), abs=1e-12)
        mean = (w[b, :, None, None] * s[b]).sum(0)
        assert m.ade[b] == pytest.approx(float((mean - x[b]).norm(dim=-1).mean()), abs=1e-12)


def test_float32_samples_match_float64_metrics():
    """The samplers' float32 samples are scored in float32 sums: on DUT-sized coordinates (tens of metres) the
    per-window metrics agree with float64 scoring to far below a millimetre, and come back in truth's dtype."""
    s, w, x = random_case(B=64, K=100)
    s, x = s + 40.0, x + 40.0
    m64, m32 = window_metrics(s, w, x), window_metrics(s.float(), w, x)
    for name in ("ed", "se", "mean_d", "ade", "fde", "eade", "efde", "min_ade", "min_fde"):
        a, b = getattr(m64, name), getattr(m32, name)
        assert b.dtype == torch.float64
        assert torch.allclose(a, b, rtol=0, atol=2e-5), name


def test_paper_compat_doubles_single_sample_methods_only():
    s, w, x = random_case(K=1)
    ok, compat = window_metrics(s, w, x), window_metrics(s, w, x, paper_compat=True)
    assert torch.allclose(compat.ed, 2 * ok.ed) and torch.allclose(compat.se, 2 * ok.se)
    s, w, x = random_case(K=4)
    flag = torch.tensor([True, False, False, True, False, False, False])
    ok, compat = window_metrics(s, w, x), window_metrics(s, w, x, paper_compat=True, single_sample=flag)
    assert torch.allclose(compat.ed[flag], 2 * ok.ed[flag]) and torch.allclose(compat.ed[~flag], ok.ed[~flag])


def test_best_bandwidth_matches_closed_form_for_a_point_prediction():
    s, w, x = random_case(B=2000, K=1)
    m = window_metrics(s, w, x)
    rows = summarize(m, deterministic=True)
    nll, h = best_bandwidth_nll(m.nll_grid)        # the grid search used for sampled methods
    for j, r in enumerate(rows):
        # grid step 11.6 % in h; the parabola through three grid points lands within 1 %
        assert r["nll_fitted_bandwidth"] == pytest.approx(float(h[j]), rel=1e-2)
        assert r["nll_fitted_bw"] == pytest.approx(float(nll[j]), abs=1e-3)   # the parabola vertex, not a new evaluation
    assert torch.allclose(best_gaussian_sigma(m.se),
                          torch.tensor([r["nll_fitted_bandwidth"] for r in rows], dtype=torch.float64))


def test_kde_densities_integrate_to_one():
    s, w, _ = random_case(B=1, K=6, T=1)
    g = torch.linspace(-8, 8, 321, dtype=torch.float64)
    xx, yy = torch.meshgrid(g, g, indexing="ij")
    pts = torch.stack([xx, yy], -1).reshape(-1, 1, 2)          # [N, T=1, 2] as a batch of truths
    n = len(pts)
    scott = kde_nll(s.expand(n, -1, -1, -1), w.expand(n, -1), pts)
    fixed = kde_nll_grid(s.expand(n, -1, -1, -1), w.expand(n, -1), pts, BANDWIDTHS[40:41])
    cell = float(g[1] - g[0]) ** 2
    for nll in (scott[:, 0], fixed[:, 0, 0]):
        assert float(torch.exp(-nll).sum()) * cell == pytest.approx(1.0, abs=1e-4)


def test_validate_weights_accepts_rows_summing_to_one():
    _, w, _ = random_case()
    assert validate_weights(w) is w


def test_constant_velocity_is_mean_displacement():
    obs = torch.cumsum(torch.randn(3, 30, 2, dtype=torch.float64), 1)
    pred = constant_velocity(obs, 50)
    step = (obs[:, -1] - obs[:, 0]) / 29
    assert torch.allclose(pred[:, 0], obs[:, -1] + step) and torch.allclose(pred[:, -1], obs[:, -1] + 50 * step)
    recent = constant_velocity(obs, 5, m=10)
    assert torch.allclose(recent[:, 0], obs[:, -1] + (obs[:, -1] - obs[:, -11]) / 10)
