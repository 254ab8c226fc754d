"""Figures checked at the level of their data (osp_pyro.plots, inference.cli.plot), and rendered with Agg."""
from __future__ import annotations

import io
import math
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
import torch

from osp_pyro import plots
from osp_pyro.data import background
from osp_pyro.functions import continue_logit, influence
from osp_pyro.params import OSPParams, get_params

PRESETS = ["anderson2020-ind", "anderson2020-dut"]

# ROI width x height in pixels of every DUT clip (../shared/data/README.md Sec. 1.7).
ROI = {
    "intersection_01": (757, 677), "intersection_02": (751, 663), "intersection_03": (806, 665),
    "intersection_04": (838, 670), "intersection_05": (859, 727), "intersection_06": (799, 705),
    "intersection_07": (865, 708), "intersection_08": (882, 641), "intersection_09": (912, 718),
    "intersection_10": (894, 633), "intersection_11": (724, 629), "intersection_12": (786, 631),
    "intersection_13": (812, 741), "intersection_14": (793, 649), "intersection_15": (800, 709),
    "intersection_16": (751, 736), "intersection_17": (768, 724), "roundabout_01": (797, 699),
    "roundabout_02": (575, 598), "roundabout_03": (1059, 789), "roundabout_04": (1309, 655),
    "roundabout_05": (1531, 778), "roundabout_06": (763, 682), "roundabout_07": (1100, 623),
    "roundabout_08": (583, 528), "roundabout_09": (808, 571), "roundabout_10": (1530, 819),
    "roundabout_11": (1199, 582),
}
PNG_SIZE_ROUNDABOUT_02 = (628, 568)        # the one PNG that is not the ROI size (README Sec. 1.5)


def render(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=60)
    data = buf.getvalue()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    return data


# ----------------------------------------------------------------------------------------------
# risk
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("preset", PRESETS)
def test_risk_grid_equals_parameters_at_the_nodes(preset):
    p = get_params(preset)
    fig, d = plots.plot_risk(p)
    n_b = p.n_b
    grid = np.asarray(p.beta[1:]).reshape(n_b, n_b)              # rows log10 d, columns log10 tau
    idx = [int(np.argmin(np.abs(d["log_tau"] - x))) for x in d["node_log"]]
    assert np.allclose(d["log_tau"][idx], d["node_log"], atol=1e-12)
    at_nodes = d["values"][np.ix_(idx, idx)]
    np.testing.assert_allclose(at_nodes, -(p.beta[0] + grid), atol=1e-9)
    # the plotted array is the one drawn, and it is -f_beta everywhere on the grid
    mesh = fig.axes[0].collections[0]
    np.testing.assert_allclose(np.asarray(mesh.get_array()).reshape(d["values"].shape), d["values"])
    lt, ld = torch.meshgrid(torch.tensor(d["log_tau"]), torch.tensor(d["log_d"]), indexing="xy")
    expected = -continue_logit(lt, ld, torch.tensor(p.beta, dtype=torch.float64), p.grid_lo, p.grid_hi)
    np.testing.assert_allclose(d["risk"], expected.numpy(), atol=1e-9)
    np.testing.assert_allclose(d["p_yield"], 1 / (1 + np.exp(-d["risk"])), atol=1e-12)
    # the white contour is where P(yield) = 0.5
    assert d["contour"], "the presets have a decision boundary inside the grid"
    pts = np.concatenate(d["contour"])
    logit = continue_logit(torch.tensor(pts[:, 0]), torch.tensor(pts[:, 1]),
                           torch.tensor(p.beta, dtype=torch.float64), p.grid_lo, p.grid_hi)
    assert float(torch.sigmoid(-logit).sub(0.5).abs().max()) < 0.02
    render(fig)


def test_risk_p_yield_kind_and_points():
    p = get_params("anderson2020-dut")
    rng = np.random.default_rng(0)
    pts = (rng.uniform(0, 1.6, 50), rng.uniform(0, 1.6, 50), rng.random(50) < 0.3)
    fig, d = plots.plot_risk(p, kind="p_yield", points=pts)
    assert d["values"] is d["p_yield"] and d["values"].min() >= 0 and d["values"].max() <= 1
    assert len(d["points"][0]) == 50
    render(fig)
    with pytest.raises(ValueError):
        plots.plot_risk(p, kind="nonsense")


def test_risk_without_a_boundary_draws_no_contour():
    p = OSPParams(beta=(5.0,) + (0.0,) * 25)                     # P(yield) = sigmoid(-5) everywhere
    fig, d = plots.plot_risk(p)
    assert d["contour"] == []
    render(fig)


# ----------------------------------------------------------------------------------------------
# influence
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("preset", PRESETS)
def test_influence_curve_equals_f_u(preset):
    p = get_params(preset)
    fig, d = plots.plot_influence(p)
    u, _ = p.tensors()
    np.testing.assert_allclose(d["f_u"], influence(torch.tensor(d["x_perp"]), u, p.u_max).numpy(), atol=1e-12)
    line = [ln for ln in fig.axes[0].lines if ln.get_label() == "$f_u$"][0]
    np.testing.assert_allclose(line.get_xdata(), d["x_perp"])
    np.testing.assert_allclose(line.get_ydata(), d["f_u"])
    for k, value in enumerate(p.u):                              # nodes at 0, 1, ..., u_max m, both sides
        for sign in (-1, 1):
            j = int(np.argmin(np.abs(d["x_perp"] - sign * k)))
            assert d["f_u"][j] == pytest.approx(value, abs=1e-12)
    # arrows: a 1 m/s desired velocity toward the path, scaled by f_u at the pedestrian's position
    f = influence(torch.tensor(d["arrow_lateral"]), u, p.u_max).numpy()
    np.testing.assert_allclose(d["arrow_f"], f)
    np.testing.assert_allclose(d["arrow_dx"], -np.sign(d["arrow_lateral"]) * f * 1.0)
    assert np.all(d["arrow_dy"] == 0) and np.all(np.abs(d["arrow_lateral"]) <= p.u_max)
    q = [c for c in fig.axes[1].collections if isinstance(c, matplotlib.quiver.Quiver)][0]
    np.testing.assert_allclose(q.U, d["arrow_dx"])
    render(fig)


# ----------------------------------------------------------------------------------------------
# prediction densities
# ----------------------------------------------------------------------------------------------

def _toy_prediction(K=300, n_pred=50, seed=0):
    rng = np.random.default_rng(seed)
    observed = np.stack([np.linspace(0, 3.6, 30), np.full(30, 1.0)], -1)
    t = np.arange(1, n_pred + 1) * 0.1
    speed = rng.choice([0.2, 1.2], size=K, p=[0.4, 0.6])[:, None]            # a bimodal yield / walk-on
    samples = np.stack([3.6 + speed * t + 0.1 * rng.standard_normal((K, n_pred)) * np.sqrt(t),
                        1.0 + 0.15 * rng.standard_normal((K, n_pred)) * np.sqrt(t)], -1)
    weights = rng.random(K)
    weights /= weights.sum()
    truth = np.stack([3.6 + 1.1 * t, np.full(n_pred, 1.05)], -1)
    vehicles = np.zeros((2, 80, 2))
    vehicles[0, :, 0] = 7.0
    vehicles[0, :, 1] = np.linspace(-15, 12, 80)
    return samples, weights, observed, truth, vehicles


def test_prediction_densities_integrate_to_one():
    samples, weights, observed, truth, vehicles = _toy_prediction()
    fig, d = plots.plot_prediction(torch.tensor(samples), torch.tensor(weights), observed, truth,
                                   torch.tensor(vehicles), steps=(30, 50))
    assert [dd["step"] for dd in d["densities"]] == [30, 50]
    for dd in d["densities"]:
        dens, area = dd["density"], dd["cell_area"]
        assert dens.shape == (len(dd["y"]), len(dd["x"])) and np.all(dens >= 0)
        assert dd["mass"] == pytest.approx(float(dens.sum() * area))
        assert abs(dd["mass"] - 1.0) < 1e-2, dd["mass"]
        # the cells are the view: centres spaced by the cell size, inside the panel limits
        x0, x1, y0, y1 = d["view"]
        assert dd["x"][0] > x0 and dd["x"][-1] < x1 and dd["y"][0] > y0 and dd["y"][-1] < y1
        assert area == pytest.approx((x1 - x0) / len(dd["x"]) * (y1 - y0) / len(dd["y"]))
        # the density is the weighted Gaussian KDE of that step's samples (brute force at a few cells)
        h, pts = dd["bandwidth"], samples[:, dd["step"] - 1]
        for i, j in [(10, 20), (len(dd["y"]) // 2, len(dd["x"]) // 2), (100, 150)]:
            c = np.array([dd["x"][j], dd["y"][i]])
            ref = (weights * np.exp(-((pts - c) ** 2).sum(-1) / (2 * h * h))).sum() / (2 * math.pi * h * h)
            assert dens[i, j] == pytest.approx(ref, rel=1e-9, abs=1e-300)
        # HDR thresholds: the 90 % region holds ~90 % of the mass
        inside = dens[dens >= dd["hdr"][0.9]].sum() * area
        assert inside == pytest.approx(0.9, abs=0.02)
    # the first vehicle row is drawn, the all-zero padding row is not
    assert len(d["vehicles"]) == 1
    render(fig)


def test_prediction_view_given_and_uniform_weights():
    samples, _, observed, truth, vehicles = _toy_prediction()
    fig, d = plots.plot_prediction(samples, None, observed, None, None, view=(0, 12, -5, 7), steps=(10, 30, 50))
    assert len(fig.axes) == 3 + 1                                   # three panels and the colour bar
    assert d["view"] == (0.0, 12.0, -5.0, 7.0)
    for dd in d["densities"]:
        assert abs(dd["mass"] - 1.0) < 1e-2
    fig, d = plots.plot_prediction(samples, None, observed, None, None, view=(40, 50, 40, 50))
    assert all(dd["mass"] < 1e-6 for dd in d["densities"])         # nothing predicted there
    with pytest.raises(ValueError):
        plots.plot_prediction(samples, None, observed, None, None, steps=(0, 51))


def test_prediction_legend_names_every_contour_and_the_off_image_area():
    samples, weights, observed, truth, vehicles = _toy_prediction()
    fig, d = plots.plot_prediction(samples, weights, observed, truth, vehicles, levels=(0.5, 0.9))
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "50% highest-density region" in labels and "90% highest-density region" in labels
    assert "outside the drone image" not in labels                      # no image, nothing outside it
    image = np.ones((40, 60, 3))
    extent = (0.0, 6.0, -1.0, 3.0)                                      # smaller than the view
    fig, d = plots.plot_prediction(samples, weights, observed, truth, vehicles, background=(image, extent))
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "outside the drone image" in labels
    render(fig)


def test_background_extent_is_roi_over_ratio(data_root):
    assert set(ROI) == {p.name.replace("_background_GSOC.png", "")
                        for p in (data_root / "dut" / "data" / "backgrounds").glob("*.png")}
    for clip, (w, h) in ROI.items():
        image, extent = background.load_background(data_root, clip)
        ratio = background.read_ratio(data_root, clip)
        assert 20 < ratio < 30
        if clip == "roundabout_02":                                 # the PNG is not the ROI: the pixel rule on the PNG
            w, h = PNG_SIZE_ROUNDABOUT_02
        assert image.shape[:2] == (h, w), clip
        assert extent == pytest.approx((0.0, w / ratio, -h / ratio, 0.0)), clip
    # the data folder may be given as the data root, dut/ or dut/data
    a = background.load_background(data_root / "dut", "intersection_05")[1]
    b = background.load_background(data_root / "dut" / "data", "intersection_05")[1]
    assert a == b
    with pytest.raises(FileNotFoundError):
        background.load_background(data_root, "no_such_clip")


def test_prediction_over_a_dut_background(data_root, tt_dut):
    from osp_pyro.data import load, make_windows
    clip = "intersection_05"
    w = make_windows(load(tt_dut / f"{clip}.txt", "tt"))
    i = int(torch.nonzero(w.vehicle_mask[w.scene].any(-1))[0])
    rng = np.random.default_rng(1)
    last = w.observed[i, -1].numpy()
    vel = (w.observed[i, -1] - w.observed[i, -2]).numpy() / w.dt
    t = np.arange(1, 51)[:, None] * w.dt
    samples = last + vel * t + 0.2 * np.sqrt(t) * rng.standard_normal((100, 50, 2))
    veh, vm = w.vehicle_tracks()
    bg = background.load_background(data_root, clip)
    fig, d = plots.plot_prediction(samples, None, w.observed[i], w.future[i], veh[i], background=bg,
                                   vehicle_mask=vm[i])
    assert d["background_extent"] == bg[1]
    for ax in fig.axes[:2]:
        images = ax.get_images()
        assert images[0].get_extent() == pytest.approx(list(bg[1]))         # the background, in meters
        assert images[1].get_extent() == pytest.approx(list(d["view"]))     # the density grid
    # the pedestrians of this clip lie on the image (canonical y = -file y)
    x, y = w.observed[..., 0], w.observed[..., 1]
    assert float(x.min()) >= bg[1][0] and float(x.max()) <= bg[1][1]
    assert float(y.min()) >= bg[1][2] and float(y.max()) <= bg[1][3]
    # image + ratio gives the same extent as the pair
    ratio = background.read_ratio(data_root, clip)
    _, d2 = plots.plot_prediction(samples, None, w.observed[i], w.future[i], veh[i], background=bg[0], ratio=ratio,
                                  vehicle_mask=vm[i])
    assert d2["background_extent"] == pytest.approx(bg[1])
    with pytest.raises(ValueError):
        plots.plot_prediction(samples, None, w.observed[i], None, None, background=bg[0])
    render(fig)


# ----------------------------------------------------------------------------------------------
# decisions, ESS, calibration
# ----------------------------------------------------------------------------------------------

def test_coverage_curves_keep_one_distinct_colour_per_method():
    levels = np.linspace(0.05, 0.95, 19)
    methods = ["cv-gauss", "cv-recent-gauss", "kalman-cv", "osp-no-vehicles", "osp"]
    _, d = plots.plot_coverage({m: levels for m in methods}, levels)
    assert len(set(d["colors"].values())) == len(methods)
    assert all(d["colors"][m] == plots.METHOD_COLORS[m] for m in methods)
    # the same method keeps its colour in another figure, whatever else is drawn with it
    _, d2 = plots.plot_coverage({m: levels for m in ["osp", "cv", "osp-compat", "t + 1 s"]}, levels)
    assert d2["colors"]["osp"] == d["colors"]["osp"]
    assert len(set(d2["colors"].values())) == 4


def test_decisions_data():
    T = 40
    pa = np.zeros((T, 2))
    pa[5:25, 0] = 0.7
    pa[5:25, 1] = 0.3
    py = np.where(np.arange(T) > 10, 0.6, 0.05)
    fig, d = plots.plot_decisions(pa, py, dt=0.1, vehicle_labels=["car A", "car B"], true_yield=py > 0.5, split=2.9)
    np.testing.assert_allclose(d["times"], 0.1 * np.arange(1, T + 1))
    np.testing.assert_allclose(d["p_none"], 1 - pa.sum(1))
    np.testing.assert_allclose(d["p_yield"], py)
    _, d2 = plots.plot_decisions(np.c_[pa, 1 - pa.sum(1)], py, none_last=True)
    np.testing.assert_allclose(d2["p_attention"], pa)
    render(fig)
    with pytest.raises(ValueError):
        plots.plot_decisions(pa[:-1], py)


def test_ess_histogram():
    ess = np.r_[np.full(30, 1.5), np.linspace(5, 100, 70)]
    fig, d = plots.plot_ess(torch.tensor(ess), n_samples=100)
    assert d["counts"].sum() == 100
    assert d["n_collapsed"] == 30 and d["threshold"] == 5.0
    assert d["median"] == pytest.approx(np.median(ess))
    render(fig)


def test_hdr_pvalues_are_uniform_for_a_calibrated_predictor():
    g = torch.Generator().manual_seed(0)
    B, K = 500, 150
    samples = torch.randn(B, K, 2, generator=g, dtype=torch.float64)
    truth = torch.randn(B, 2, generator=g, dtype=torch.float64)
    w = torch.full((B, K), 1.0 / K, dtype=torch.float64)
    p = plots.hdr_pvalues(samples, w, truth)
    levels = np.linspace(0.1, 0.9, 9)
    cover = (p[:, None] <= levels).mean(0)
    assert np.abs(cover - levels).max() < 0.08, cover
    # truth from a wider distribution: the predictor is over-confident, coverage falls below nominal
    p_wide = plots.hdr_pvalues(samples, w, 2.5 * truth)
    assert np.all((p_wide[:, None] <= levels).mean(0) < 0.6 * levels)
    # and a mass far away from the samples is in no region below level 1
    p_far = plots.hdr_pvalues(samples[:10], w[:10], truth[:10] + 50.0)
    assert np.all(p_far == pytest.approx(1.0))


def test_calibration_figure_data():
    g = torch.Generator().manual_seed(1)
    B, K, S = 300, 100, 50
    scale = torch.linspace(0.05, 1.0, S, dtype=torch.float64)[None, None, :, None]
    samples = scale * torch.randn(B, K, S, 2, generator=g, dtype=torch.float64)
    truth = scale[:, 0] * torch.randn(B, S, 2, generator=g, dtype=torch.float64)
    w = torch.softmax(0.1 * torch.randn(B, K, generator=g, dtype=torch.float64), -1)
    fig, d = plots.plot_calibration(samples, w, truth, steps=(10, 50))
    assert set(d["coverage"]) == {10, 50} and d["n_windows"] == B
    for s in (10, 50):
        np.testing.assert_allclose(d["coverage"][s], (d["pvalues"][s][:, None] <= d["levels"] + 1e-12).mean(0))
        assert np.all(np.diff(d["coverage"][s]) >= 0)
        assert np.abs(d["coverage"][s] - d["levels"]).max() < 0.1
    render(fig)


# ----------------------------------------------------------------------------------------------
# inference.posterior.discrete.decisions_given_draws, the sampler's track_decisions and inference.cli.plot
# ----------------------------------------------------------------------------------------------

def test_decision_marginals_given_v_match_enumeration(tt_dut):
    """With v fixed, the decisions reduce to the exact discrete posterior given v, which
    ``TraceEnum_ELBO.compute_marginals`` computes by enumeration on ``osp_model``."""
    from pyro import poutine
    from pyro.infer import TraceEnum_ELBO

    from inference.posterior.discrete import decisions_given_draws, kalman_velocity_posterior
    from inference.sampling.sampler import track_decisions
    from osp_pyro.data import load, make_windows
    from osp_pyro.geometry import vehicle_velocities
    from osp_pyro.model import osp_model, velocity_data

    w = make_windows(load(tt_dut / "intersection_05.txt", "tt"))
    w = w.select(torch.arange(0, len(w), 60))
    p = get_params("anderson2020-ind")
    veh, vm = w.vehicle_tracks()
    veh = veh[:, :, :w.n_obs].double()
    obs = w.observed.double()
    v = kalman_velocity_posterior(w.observed, p)[0]
    model = poutine.condition(osp_model, data=velocity_data(v[:, :w.n_obs - 1]))
    marg = TraceEnum_ELBO(max_plate_nesting=1).compute_marginals(model, lambda *a: None, obs, veh, vm, p)
    r = torch.stack([marg[f"r_{t}"].probs for t in range(1, w.n_obs)], 1)                     # [B, T-1, V+1]
    q0 = torch.stack([1 - marg[f"q_{t}"].probs for t in range(1, w.n_obs)], 1)
    present = vm[..., None].expand(-1, -1, w.n_obs)
    d = decisions_given_draws(w.observed, veh, vehicle_velocities(veh, p.dt), present, p, v=v)
    assert float(q0.max()) > 0.5                                  # some step does yield
    torch.testing.assert_close(d.p_attention, r[..., :-1], atol=1e-10, rtol=0)
    torch.testing.assert_close(d.p_none, r[..., -1], atol=1e-10, rtol=0)
    torch.testing.assert_close(d.p_yield, q0, atol=1e-10, rtol=0)
    # integrated over v by the sampler's weighted draws: still probabilities
    d = track_decisions(w.observed, veh, vehicle_velocities(veh, p.dt), present, p, n_samples=200)
    torch.testing.assert_close(d.p_attention.sum(-1) + d.p_none, torch.ones_like(d.p_none), atol=1e-9, rtol=0)
    assert bool((d.p_yield <= d.p_attention.sum(-1) + 1e-12).all())
    assert bool(((d.ess >= 1) & (d.ess <= 200)).all())


def _args(**kw):
    base = dict(what="all", data=None, format=None, fps=None, params=None, out=None)
    return SimpleNamespace(**{**base, **kw})


def test_cmd_plot_embedded_scene(tmp_path, monkeypatch, capsys):
    from inference.cli import plot as plot_cmd
    monkeypatch.setattr(plot_cmd, "MAX_WINDOWS", 120)              # keep the test short
    written = plot_cmd.cmd_plot(_args(out=str(tmp_path)))
    names = [p.name for p in written]
    assert names == [f"{n}.png" for n in plot_cmd.FIGURES]
    out = capsys.readouterr().out
    for p in written:
        assert p.exists() and p.read_bytes()[:4] == b"\x89PNG" and str(p) in out
    with pytest.raises(ValueError):
        plot_cmd.cmd_plot(_args(what="nonsense", out=str(tmp_path)))


def test_cmd_plot_dut_clip_draws_the_background(tmp_path, monkeypatch, tt_dut, data_root):
    from inference.cli import plot as plot_cmd
    monkeypatch.setattr(plot_cmd, "MAX_WINDOWS", 100)
    args = _args(what="prediction", data=str(tt_dut / "intersection_05.txt"), out=str(tmp_path))
    ctx = plot_cmd.PlotContext(args)
    fig, d = plot_cmd.fig_prediction(ctx)
    assert d["background_extent"] is not None
    assert d["background_extent"][1] == pytest.approx(859 / background.read_ratio(data_root, "intersection_05"))
    assert all(abs(dd["mass"] - 1) < 0.02 for dd in d["densities"])
    written = plot_cmd.cmd_plot(args)
    assert [p.name for p in written] == ["prediction.png"]


def test_cli_plot_risk(tmp_path):
    from inference.cli.main import main
    assert main(["plot", "risk", "--params", "anderson2020-dut", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "risk.png").exists()
