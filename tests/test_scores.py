"""The proper scores (``inference.evaluation.metrics.predictive_scores``) against their definitions and closed forms.

Energy score: brute force on small weighted sets, E[d] for a point, and the Gaussian closed form
(E|X - y| a Rice mean, E|X - X'| a Rayleigh mean, both from scipy). NLL: scipy's ``gaussian_kde`` with
the same bandwidth, and the point forecast's floored Gaussian. HDR coverage: a calibrated Gaussian sampler
covers a; a mis-scaled one covers what the chi-square law says; importance-weighted samples are calibrated
too; the region is the disk of radius s sqrt(chi2.ppf(a, 2)); a point forecast covers nothing.
"""
import math

import numpy as np
import pytest
import torch
from scipy import stats

from inference.evaluation.metrics import (
    HDR_LEVELS,
    MIN_BANDWIDTH,
    kde_bandwidth,
    kde_nll,
    predictive_scores,
    summarize,
    window_metrics,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def gaussian_case(B, K, sd_pred=1.0, sd_truth=1.0, seed=0):
    """B windows, one step: K draws of N(0, sd_pred^2 I) and a truth from N(0, sd_truth^2 I)."""
    g = torch.Generator().manual_seed(seed)
    x = sd_pred * torch.randn(B, K, 1, 2, generator=g, dtype=torch.float64)
    y = sd_truth * torch.randn(B, 1, 2, generator=g, dtype=torch.float64)
    return x, torch.full((B, K), 1.0 / K, dtype=torch.float64), y


def coverage(hdr, a):
    return float((hdr <= a + 1e-9).double().mean())


def test_energy_score_is_its_definition_on_small_weighted_sets():
    g = torch.Generator().manual_seed(1)
    for K in (1, 2, 5):
        x = torch.randn(4, K, 3, 2, generator=g, dtype=torch.float64)
        y = torch.randn(4, 3, 2, generator=g, dtype=torch.float64)
        w = torch.rand(4, K, generator=g, dtype=torch.float64)
        w = w / w.sum(-1, keepdim=True)
        es = predictive_scores(x, w, y).energy
        for b in range(4):
            for t in range(3):
                d = lambda u, v: math.dist(u.tolist(), v.tolist())
                near = sum(w[b, k] * d(x[b, k, t], y[b, t]) for k in range(K))
                spread = sum(w[b, k] * w[b, j] * d(x[b, k, t], x[b, j, t]) for k in range(K) for j in range(K))
                assert float(es[b, t]) == pytest.approx(float(near - 0.5 * spread), abs=1e-6)
    # K = 1: the energy score is the distance, E[d]
    m = window_metrics(x[:, :1, :1].expand(-1, -1, 50, -1).contiguous(), torch.ones(4, 1, dtype=torch.float64),
                       y[:, :1].expand(-1, 50, -1).contiguous())
    assert torch.allclose(m.energy, m.ed, atol=1e-12)


def test_energy_score_of_gaussian_samples_matches_the_closed_form():
    # For N(mu, s^2 I_2): E|X - y| is the mean of a Rice(|y - mu| / s, scale s) variable and E|X - X'| that of
    # a Rayleigh(scale sqrt(2) s). The weighted sample score is the score of the K-point distribution, whose
    # E|X - X'| is (K - 1) / K of the continuous one (the k = j pairs are zero).
    s, K = 0.7, 1000
    x, w, _ = gaussian_case(40, K, s)
    offsets = torch.linspace(0, 3, 40, dtype=torch.float64)
    y = torch.stack([offsets, torch.zeros_like(offsets)], -1)[:, None]          # [40, 1, 2]: |y - mu| = offset
    es = predictive_scores(x.float(), w, y).energy[:, 0]
    exact = torch.tensor([stats.rice.mean(float(o) / s, scale=s) for o in offsets]) \
        - 0.5 * (K - 1) / K * stats.rayleigh.mean(scale=math.sqrt(2) * s)
    err = es - exact
    # Monte Carlo error of one window: ~ s / sqrt(K) = 0.022; of the mean over 40 windows ~ 0.004
    assert float(err.abs().max()) < 0.1
    assert abs(float(err.mean())) < 0.012


def test_kde_nll_matches_scipy_gaussian_kde():
    # Four-fold rotations of a weighted point set about the origin: the weighted covariance is isotropic, c I,
    # so scipy's kernel covariance (data covariance * factor^2) is h^2 I for factor = h / sqrt(c).
    g = torch.Generator().manual_seed(2)
    base = torch.randn(6, 2, generator=g, dtype=torch.float64)
    rot = torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=torch.float64)
    pts = torch.cat([base @ torch.linalg.matrix_power(rot, r).T for r in range(4)])     # [24, 2]
    w = torch.rand(6, generator=g, dtype=torch.float64).repeat(4)
    w = w / w.sum()
    truth = 2 * torch.randn(30, 2, generator=g, dtype=torch.float64)
    cov = np.cov(pts.numpy().T, aweights=w.numpy())
    assert cov[0, 1] == pytest.approx(0, abs=1e-12) and cov[0, 0] == pytest.approx(cov[1, 1], rel=1e-12)
    B = len(truth)
    samples, weights = pts[None, :, None].expand(B, -1, -1, -1), w[None].expand(B, -1)
    for h in (0.05, 0.4, 1.5):
        kde = stats.gaussian_kde(pts.numpy().T, bw_method=h / math.sqrt(cov[0, 0]), weights=w.numpy())
        ours = kde_nll(samples, weights, truth[:, None], torch.full((B, 1), h, dtype=torch.float64))[:, 0]
        assert np.allclose(-ours.numpy(), kde.logpdf(truth.numpy().T), rtol=0, atol=1e-9)
    # Scott's rule: scipy's factor n_eff^(-1/6) times the (isotropic, population) weighted sd
    kde = stats.gaussian_kde(pts.numpy().T, weights=w.numpy())
    mean = (w[:, None] * pts).sum(0)
    sd = float(((w[:, None] * (pts - mean) ** 2).sum(0).mean()).sqrt())
    assert float(kde_bandwidth(samples[:1], weights[:1])) == pytest.approx(sd * kde.scotts_factor(), rel=1e-12)


def test_nll_of_gaussian_samples_is_the_smoothed_gaussian():
    # The KDE of N(0, s^2 I) draws with bandwidth h averages to N(0, (s^2 + h^2) I); for truths from N(0, s^2 I)
    # the expected -log density is log(2 pi v) + s^2 / v with v = s^2 + h^2.
    s, K = 0.5, 2000
    x, w, y = gaussian_case(400, K, s, s, seed=3)
    sc = predictive_scores(x.float(), w, y)
    v = s**2 + kde_bandwidth(x, w)[:, 0] ** 2
    expected = torch.log(2 * math.pi * v) + s**2 / v
    assert float(sc.nll.mean()) == pytest.approx(float(expected.mean()), abs=0.08)   # per-window sd of nll ~ 1


def test_a_calibrated_gaussian_sampler_covers_its_level():
    K = 100
    x, w, y = gaussian_case(20000, K, seed=4)
    hdr = predictive_scores(x.float(), w, y).hdr
    for a in HDR_LEVELS:
        # truth and the K samples exchangeable: P(hdr <= a) = (floor(a K) + 1) / (K + 1), here 0.505 and 0.901
        assert coverage(hdr, a) == pytest.approx((math.floor(a * K) + 1) / (K + 1), abs=0.015)


@pytest.mark.parametrize("ratio", [0.5, 2.0])
def test_a_mis_scaled_gaussian_covers_what_the_chi_square_law_says(ratio):
    # The level-a region of N(0, s^2 I_2) is the disk |x|^2 <= s^2 chi2.ppf(a, 2) (= -2 s^2 ln(1 - a)); truths
    # from N(0, (s / ratio)^2 I) fall in it with probability chi2.cdf(ratio^2 chi2.ppf(a, 2), 2). With K = 100
    # the KDE's level set also has small islands around the outermost samples, which truths from a wider law
    # hit a little more often (0.467 for 0.438 at a = 0.9, ratio 0.5): hence 0.04, not the calibrated 0.015.
    x, w, y = gaussian_case(20000, 100, sd_pred=1.0, sd_truth=1.0 / ratio, seed=5)
    hdr = predictive_scores(x.float(), w, y).hdr
    for a in HDR_LEVELS:
        assert stats.chi2.ppf(a, 2) == pytest.approx(-2 * math.log(1 - a), rel=1e-12)
        assert coverage(hdr, a) == pytest.approx(stats.chi2.cdf(ratio**2 * stats.chi2.ppf(a, 2), 2), abs=0.04)


def test_the_region_is_the_gaussian_disk():
    # One predictive of K = 1500 draws of N(0, s^2 I), judged at points on circles just inside and just outside
    # the radius s sqrt(chi2.ppf(a, 2)) in 12 directions.
    s, K = 0.8, 1500
    x, w, _ = gaussian_case(1, K, s, seed=6)
    angles = torch.arange(12, dtype=torch.float64) * (2 * math.pi / 12)
    u = torch.stack([angles.cos(), angles.sin()], -1)
    for a in HDR_LEVELS:
        r = s * math.sqrt(stats.chi2.ppf(a, 2))
        for scale, inside in ((0.85, True), (1.15, False)):
            y = (scale * r * u)[:, None]                                          # [12, 1, 2]
            hdr = predictive_scores(x.expand(12, -1, -1, -1), w.expand(12, -1), y).hdr[:, 0]
            assert bool(((hdr <= a) == inside).all()), (a, scale, hdr.tolist())


def test_importance_weighted_samples_are_calibrated():
    # Draws from a proposal N(0, 2^2 I) weighted by p / q for the target N(0, I) (ESS ~ 40 of 100), truths from
    # the target: the weighted leave-one-out rule covers a.
    x, _, y = gaussian_case(20000, 100, sd_pred=2.0, sd_truth=1.0, seed=7)
    sq = (x[:, :, 0] ** 2).sum(-1)
    w = torch.softmax(-0.5 * sq + 0.5 * sq / 4, -1)
    hdr = predictive_scores(x.float(), w, y).hdr
    for a in HDR_LEVELS:
        assert coverage(hdr, a) == pytest.approx(a, abs=0.03)


def test_a_point_forecast_has_the_floored_gaussian_nll_and_covers_nothing():
    g = torch.Generator().manual_seed(8)
    pred = torch.randn(50, 1, 5, 2, generator=g, dtype=torch.float64)
    y = pred[:, 0] + 0.3 * torch.randn(50, 5, 2, generator=g, dtype=torch.float64)
    y[0, 0] = pred[0, 0, 0]                                                       # one exact hit
    one = predictive_scores(pred, torch.ones(50, 1, dtype=torch.float64), y)
    d2 = ((pred[:, 0] - y) ** 2).sum(-1)
    h = MIN_BANDWIDTH
    assert torch.allclose(one.nll, d2 / (2 * h**2) + math.log(2 * math.pi * h**2), rtol=1e-12, atol=1e-9)
    assert torch.allclose(one.energy, d2.sqrt(), atol=1e-12)
    assert bool((one.hdr == 1).all())                 # the point is denser than the truth: no region holds it
    assert torch.isfinite(one.nll).all()
    # K copies of the same path, and a set whose mass is on one sample, are the same point mass
    copies = predictive_scores(pred.expand(-1, 100, -1, -1), torch.full((50, 100), 0.01, dtype=torch.float64), y)
    assert torch.allclose(copies.nll, one.nll) and torch.allclose(copies.energy, one.energy, atol=1e-6)
    assert bool((copies.hdr > 0.99).all())
    spread = torch.cat([pred, pred + torch.randn(50, 9, 5, 2, generator=g, dtype=torch.float64)], 1)
    lumped = torch.cat([torch.ones(50, 1), torch.zeros(50, 9)], 1).double()
    massed = predictive_scores(spread, lumped, y)
    assert torch.allclose(massed.energy, one.energy, atol=1e-6) and bool((massed.hdr == 1).all())


def test_scores_do_not_depend_on_blocks_or_float32_samples():
    x, w, y = gaussian_case(300, 50, seed=9)
    x, y = x + 40.0, y + 40.0                                                    # DUT-sized coordinates
    ref = predictive_scores(x, w, y)
    blocked = predictive_scores(x, w, y, block_elements=3 * 50 * 50)
    f32 = predictive_scores(x.float(), w, y)
    for name in ("energy", "nll", "hdr"):
        # the pairwise sums run in float32 whatever the input: other blocks, other summation order (~1e-7)
        assert torch.allclose(getattr(blocked, name), getattr(ref, name), rtol=0, atol=1e-6), name
        assert torch.allclose(getattr(f32, name), getattr(ref, name), rtol=0, atol=1e-4), name
        assert getattr(f32, name).dtype == torch.float64


def test_summary_rows_carry_the_scores_and_no_nan():
    x, w, y = gaussian_case(500, 20, seed=10)
    samples = x.expand(-1, -1, 50, -1).contiguous()
    truth = y.expand(-1, 50, -1).contiguous()
    for s, wt in ((samples, w), (samples[:, :1], torch.ones(500, 1, dtype=torch.float64))):
        m = window_metrics(s, wt, truth)
        rows = summarize(m, deterministic=s.shape[1] == 1)
        for j, r in enumerate(rows):
            assert r["energy"] == pytest.approx(float(m.energy[:, j].mean()))
            assert r["cov50"] == pytest.approx(coverage(m.hdr[:, j], 0.5))
            assert r["cov90"] == pytest.approx(coverage(m.hdr[:, j], 0.9))
            assert all(math.isfinite(v) for v in r.values())
