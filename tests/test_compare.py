"""evaluate.compare: the paired gap of two methods and its clip bootstrap, against a direct computation."""
import numpy as np
import pandas as pd
import pytest
import torch

from inference.evaluation.evaluate import compare
from inference.evaluation.metrics import WindowMetrics
from osp_pyro.data import Windows


def metrics(ed, se):
    B = ed.shape[0]
    z = torch.zeros(B, dtype=torch.float64)
    return WindowMetrics(ed=ed, se=se, mean_d=ed, mean_pred=torch.zeros(B, ed.shape[1], 2, dtype=ed.dtype),
                         ade=z, fde=z, eade=z, efde=z, min_ade=z, min_fde=z,
                         energy=ed, nll=ed, hdr=ed, nll_grid=ed[..., None])


def windows_with_clips(clips):
    B = len(clips)
    return Windows(observed=torch.zeros(B, 30, 2), future=torch.zeros(B, 50, 2), scene=torch.zeros(B, dtype=torch.long),
                   vehicles=torch.zeros(1, 0, 80, 2), vehicle_mask=torch.zeros(1, 0, dtype=torch.bool),
                   index=pd.DataFrame({"clip": clips, "start_frame": range(B), "agent_id": 0, "scene": 0}),
                   scenes=pd.DataFrame({"clip": ["c"], "start_frame": [0]}))


def test_gap_and_bootstrap_match_a_direct_computation():
    rng = np.random.default_rng(1)
    clips = np.repeat(["a", "b", "c", "d", "e"], [3, 7, 2, 5, 4])
    B = len(clips)
    ed_a, ed_b = torch.from_numpy(rng.random((B, 5))), torch.from_numpy(rng.random((B, 5)))
    se_a, se_b = ed_a**2 + 0.1, ed_b**2 + 0.2
    w = windows_with_clips(clips)
    everything = {"all": torch.ones(B, dtype=torch.bool)}
    out = compare({"A": metrics(ed_a, se_a), "B": metrics(ed_b, se_b)}, "A", "B", w, everything, draws=400, seed=3)
    assert len(out) == 5 and (out["n"] == B).all() and (out["clips"] == 5).all()
    assert np.allclose(out["ed_gap"], (ed_a - ed_b).mean(0).numpy(), rtol=0, atol=1e-12)
    assert np.allclose(out["rmse_gap"], (se_a.mean(0).sqrt() - se_b.mean(0).sqrt()).numpy(), rtol=0, atol=1e-12)
    # the bootstrap by its definition: resample whole clips, pool their windows, recompute the gap
    names = np.unique(clips)
    picks = np.random.default_rng(3).integers(0, len(names), (400, len(names)))
    gaps = np.array([(ed_a - ed_b).numpy()[np.concatenate([np.flatnonzero(clips == names[c]) for c in p])].mean(0)
                     for p in picks])
    assert np.allclose(out["ed_gap_lo"], np.percentile(gaps, 2.5, axis=0), atol=1e-12)
    assert np.allclose(out["ed_gap_hi"], np.percentile(gaps, 97.5, axis=0), atol=1e-12)
    per_clip_better = [sum(bool(ed_a[clips == c, h].mean() < ed_b[clips == c, h].mean()) for c in names)
                       for h in range(5)]
    assert out["clips_a_better"].tolist() == per_clip_better


def test_identical_methods_have_a_zero_gap():
    clips = np.repeat(["a", "b", "c", "d", "e"], [4, 2, 3, 1, 2])
    ed = torch.rand(len(clips), 5, dtype=torch.float64)
    m = metrics(ed, ed**2)
    everything = {"all": torch.ones(len(clips), dtype=torch.bool)}
    out = compare({"A": m, "B": m}, "A", "B", windows_with_clips(clips), everything, draws=100)
    cols = ["ed_gap", "ed_gap_lo", "ed_gap_hi", "rmse_gap", "rmse_gap_lo", "rmse_gap_hi", "clips_a_better",
            "energy_gap", "energy_gap_lo", "energy_gap_hi", "nll_gap", "nll_gap_lo", "nll_gap_hi", "clips_a_better_energy"]
    assert (out[cols].abs().to_numpy() < 1e-12).all()


def test_energy_and_nll_gaps_have_scipy_bca_intervals_over_per_clip_sums():
    """The energy / NLL gap is the pooled mean of the per-window gaps; its interval is scipy's BCa bootstrap of
    sum_c g_c / sum_c n_c over clips, built here from the windows directly."""
    from scipy.stats import bootstrap
    rng = np.random.default_rng(4)
    clips = np.repeat([f"c{i:02d}" for i in range(12)], rng.integers(1, 30, 12))     # sorted = first seen
    B = len(clips)
    ed_a, ed_b = torch.from_numpy(rng.random((B, 5))), torch.from_numpy(rng.random((B, 5)) + 0.1)
    out = compare({"A": metrics(ed_a, ed_a**2), "B": metrics(ed_b, ed_b**2)}, "A", "B", windows_with_clips(clips),
                  {"all": torch.ones(B, dtype=torch.bool)}, draws=500, seed=2)
    gap = (ed_a - ed_b).numpy()
    assert np.allclose(out["energy_gap"], gap.mean(0), atol=1e-12) and np.allclose(out["nll_gap"], gap.mean(0), atol=1e-12)
    names, code = np.unique(clips, return_inverse=True)
    n = np.bincount(code).astype(float)
    for h in range(5):
        g = np.bincount(code, weights=gap[:, h])
        want = bootstrap((g, n), lambda g, n, axis=-1: g.sum(axis) / n.sum(axis), paired=True, vectorized=True,
                         n_resamples=500, method="BCa", random_state=np.random.default_rng(2)).confidence_interval
        assert out["energy_gap_lo"][h] == pytest.approx(want.low, abs=1e-12)
        assert out["energy_gap_hi"][h] == pytest.approx(want.high, abs=1e-12)
        assert out["energy_gap_lo"][h] < out["energy_gap"][h] < out["energy_gap_hi"][h]
    assert out["clips_a_better_energy"].tolist() == [
        sum(bool(gap[clips == c, h].mean() < 0) for c in names) for h in range(5)]


def test_coverage_table_counts_hdr_masses_and_draws_per_method_curves():
    """coverage = share of windows with HDR mass <= level (so at 0.5 / 0.9 it is summarize's cov50 / cov90);
    the evaluation's calibration figure has a panel per subset and horizon, a curve per method."""
    from inference.cli.evaluate import calibration_figure
    from inference.evaluation.experiment import COVERAGE_LEVELS, coverage_table
    from inference.evaluation.metrics import summarize
    n = 200
    hdr = ((torch.arange(n, dtype=torch.float64) + 0.5) / n)[:, None].expand(n, 5)    # evenly spread masses
    ed = torch.rand(n, 5, dtype=torch.float64)
    calibrated = metrics(ed, ed**2)
    calibrated.hdr = hdr.clone()
    narrow = metrics(ed, ed**2)
    narrow.hdr = hdr.sqrt()
    narrow.nll_grid = ed[..., None].expand(n, 5, 64) + torch.linspace(0, 1, 64, dtype=torch.float64)   # summarize's grid                                                           # masses pushed up: under-covers
    masks = {"all": torch.ones(n, dtype=torch.bool), "half": torch.arange(n) < n // 2}
    table = coverage_table({"A": calibrated, "B": narrow}, masks, 0.1)
    assert len(table) == 2 * 2 * 5 * len(COVERAGE_LEVELS)
    a = table[(table.method == "A") & (table.subset == "all")]
    assert np.allclose(a["coverage"], np.floor(a["level"] * n + 0.5) / n, atol=1e-12)   # #{(i + .5)/n <= a} / n
    b = table[(table.method == "B") & (table.subset == "all") & (table.horizon_s == 1.0)]
    assert np.allclose(b["coverage"], [float((hdr[:, 0].sqrt() <= lv + 1e-9).double().mean()) for lv in b["level"]])
    rows = {r["horizon_s"]: r for r in summarize(narrow)}
    for lv, col in ((0.5, "cov50"), (0.9, "cov90")):
        got = table[(table.method == "B") & (table.subset == "all") & (table.level == lv)]
        assert np.allclose(got["coverage"], [rows[h][col] for h in got["horizon_s"]], atol=1e-12)
    half = table[(table.method == "A") & (table.subset == "half") & (table.level == 0.5)]
    assert (half["coverage"] == 1.0).all() and (half["n"] == n // 2).all()
    fig = calibration_figure(table, "test")
    assert len(fig.axes) == 2 * 3 and all(len(ax.lines) == 3 for ax in fig.axes)        # diagonal + A + B


@pytest.mark.parametrize("n_clips", [1, 4])
def test_fewer_than_five_clips_give_no_interval(n_clips):
    """A clip bootstrap over one clip resamples that clip every time: its 'interval' has zero width and reads as
    significant. Below MIN_CLIPS clips every interval is NaN, printed "n/a (k clips)" with the reason."""
    from inference.evaluation.evaluate import MIN_CLIPS, format_comparison
    assert MIN_CLIPS == 5
    clips = np.repeat([f"c{i}" for i in range(n_clips)], 6)
    rng = np.random.default_rng(1)
    a = metrics(torch.as_tensor(rng.random((len(clips), 5))), torch.as_tensor(rng.random((len(clips), 5))))
    b = metrics(torch.as_tensor(rng.random((len(clips), 5))), torch.as_tensor(rng.random((len(clips), 5))))
    out = compare({"A": a, "B": b}, "A", "B", windows_with_clips(clips), {"all": torch.ones(len(clips), dtype=torch.bool)},
                  draws=100)
    bounds = [c for c in out.columns if c.endswith(("_lo", "_hi"))]
    assert len(bounds) == 8 and out[bounds].isna().all().all()
    assert np.isfinite(out["ed_gap"]).all()                      # the point gap is still given
    text = format_comparison(out, ["A", "B"])
    assert f"n/a ({n_clips} clip" in text and "at least 5 clips" in text
