"""Figures of the OSP model and its predictions (the paper's Figs. 3 and 4, plus diagnostics).

Matplotlib only, on the object API (``matplotlib.figure.Figure``: no pyplot state, nothing to close,
renders with any backend, Agg included). Inputs are tensors / arrays / parameters, never an inference
object: this module does not import ``inference``.

Every ``plot_*`` function returns ``(fig, data)``: the Figure and a dict with the numbers it drew (the
same arrays that went into the artists), so tests and notebooks can check a figure at the data level.
The dict is also attached as ``fig.osp_data``.

Frames and units
----------------
Positions are in meters in the canonical frame of the data table (y up). A DUT background PNG is in
the image-aligned y-down frame with pixel (u, v) = (x ratio, y_file ratio) and canonical y = -y_file,
so the image covers ``x in [0, W / ratio]``, ``y in [-H / ratio, 0]`` (``load_background``). For
``roundabout_02`` the PNG (628 x 568) is not the ROI size (575 x 598); the same pixel rule is applied
to the PNG as it is (``../shared/data/README.md`` Sec. 1.5), so its extent is the PNG size / ratio.

Functions
---------
``plot_risk``          -f_beta (risk = logit P(yield)) or P(yield) over (tau, d), contour P(q = 0) = 0.5.
``plot_influence``     f_u over the lateral distance, and a yielding pedestrian's velocity field.
``plot_prediction``    predicted position densities (weighted Gaussian KDE on a grid) at chosen steps,
                       over the clip's background, with the observed track, the truth and the vehicles.
``plot_decisions``     attention P(r_t = i) and yield P(q_t = 0) over time for one pedestrian.
``plot_ess``           distribution of the importance-sampling effective sample size.
``plot_calibration``   coverage of the predicted highest-density regions against their nominal level;
``plot_coverage``      the same curves from given coverage values (one per method, say).
``load_background``    a DUT clip's background image and its extent in canonical meters.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from matplotlib import patheffects
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

from .functions import continue_logit, influence
from .data.background import background_extent
from .params import OSPParams

__all__ = ["background_extent", "background_path", "hdr_pvalues", "kde_grid", "load_background",
           "plot_calibration", "plot_coverage", "plot_decisions", "plot_ess", "plot_influence", "plot_prediction", "plot_risk",
           "read_ratio", "risk_grid", "scott_bandwidth"]

VEHICLE_LENGTH = 4.2      # m, DUT median (README Sec. 1.4), for drawing only
VEHICLE_WIDTH = 1.7       # m
COLORS = {"observed": "#222222", "truth": "#ff7f0e", "vehicle": "#1f77b4", "contour": "white"}
_OUTLINE = [patheffects.withStroke(linewidth=3.2, foreground="white")]


def _np(x, dtype=np.float64) -> np.ndarray | None:
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _finish(fig: Figure, data: dict) -> tuple[Figure, dict]:
    fig.osp_data = data
    return fig, data


def _new_axes(ax, figsize) -> tuple[Figure, object]:
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def _log_ticks(axis, lo: float, hi: float) -> None:
    """Ticks of a log10-valued axis labelled in natural units (1, 2, 5, 10, 20, ...)."""
    values = [m * 10.0**e for e in range(-3, 4) for m in (1, 2, 5)]
    ticks = [math.log10(v) for v in values if lo - 1e-9 <= math.log10(v) <= hi + 1e-9]
    axis.set_major_locator(FixedLocator(ticks))
    axis.set_major_formatter(FuncFormatter(lambda t, _: f"{10**t:g}"))
    axis.set_minor_locator(NullLocator())


# ----------------------------------------------------------------------------------------------
# Fig. 3 left: the risk function
# ----------------------------------------------------------------------------------------------

def risk_grid(params: OSPParams, n: int | None = None) -> dict:
    """-f_beta (risk) and P(yield) on a regular grid over (log10 tau, log10 d) that contains the nodes."""
    lo, hi, n_b = params.grid_lo, params.grid_hi, params.n_b
    n = n or 40 * (n_b - 1) + 1
    log_tau = torch.linspace(lo, hi, n, dtype=torch.float64)
    log_d = torch.linspace(lo, hi, n, dtype=torch.float64)
    _, beta = params.tensors()
    logit = continue_logit(log_tau[None, :], log_d[:, None], beta, lo, hi)      # [n_d, n_tau], beta . z
    risk = -logit
    return {"log_tau": log_tau.numpy(), "log_d": log_d.numpy(), "risk": risk.numpy(),
            "p_yield": torch.sigmoid(risk).numpy(), "node_log": np.linspace(lo, hi, n_b),
            "node_risk": -(params.beta[0] + np.asarray(params.beta[1:]).reshape(n_b, n_b))}


def plot_risk(params: OSPParams, kind: str = "risk", n: int | None = None, points=None, ax=None,
              title: str | None = None, show_nodes: bool = True) -> tuple[Figure, dict]:
    """Heat map of the risk ``-f_beta = logit P(q = 0)`` (``kind="risk"``) or of ``P(q = 0)`` (``"p_yield"``)
    over (log10 tau, log10 d), with the decision contour P(q = 0) = 0.5 in white (the paper's Fig. 3 left).

    Rows of the grid are log10 d, columns log10 tau, exactly ``functions.continue_logit`` (the grid
    contains the n_b x n_b nodes, where the plotted value is ``-(bias + grid node)``).
    ``points``: optional ``(log_tau, log_d)`` or ``(log_tau, log_d, yielded)`` arrays drawn on top
    (e.g. the risk features of fitted steps, coloured by the fitted decision).
    data: ``log_tau`` [n], ``log_d`` [n], ``risk`` / ``p_yield`` [n_d, n_tau], ``values`` (the plotted
    array), ``node_log``, ``node_risk`` [n_b, n_b], ``contour`` (list of [m, 2] log10 polylines).
    """
    if kind not in ("risk", "p_yield"):
        raise ValueError(f"kind must be 'risk' or 'p_yield', got {kind!r}")
    g = risk_grid(params, n)
    fig, ax = _new_axes(ax, (4.6, 3.8))
    values = g[kind]
    if kind == "risk":
        label = r"risk $-f_\beta$ = logit P(yield)"
        vmax = float(np.abs(values).max()) or 1.0
        mesh = ax.pcolormesh(g["log_tau"], g["log_d"], values, shading="nearest", cmap="viridis", rasterized=True)
    else:
        label = "P(yield)  P(q = 0)"
        mesh = ax.pcolormesh(g["log_tau"], g["log_d"], values, shading="nearest", cmap="viridis", vmin=0.0,
                             vmax=1.0, rasterized=True)
    cbar = fig.colorbar(mesh, ax=ax, label=label, pad=0.02)
    contour = []
    p = g["p_yield"]
    if p.min() < 0.5 < p.max():
        cs = ax.contour(g["log_tau"], g["log_d"], p, levels=[0.5], colors=COLORS["contour"], linewidths=1.8)
        contour = [seg for seg in cs.allsegs[0] if len(seg)]
        if kind == "p_yield":
            cbar.ax.axhline(0.5, color=COLORS["contour"], lw=1.8)
        else:
            cbar.ax.axhline(0.0, color=COLORS["contour"], lw=1.8)
    if show_nodes:
        nt, nd = np.meshgrid(g["node_log"], g["node_log"])
        ax.plot(nt.ravel(), nd.ravel(), "+", color="white", alpha=0.55, ms=5, mew=0.8, label="grid nodes",
                clip_on=False, zorder=4)
    drawn_points = None
    if points is not None:
        pts = [_np(a) for a in points]
        lt = np.clip(pts[0], params.grid_lo, params.grid_hi)
        ld = np.clip(pts[1], params.grid_lo, params.grid_hi)
        if len(pts) > 2:
            y = pts[2].astype(bool)
            ax.scatter(lt[~y], ld[~y], s=3, c="white", edgecolors="none", alpha=0.5, label="continued")
            ax.scatter(lt[y], ld[y], s=3, c="#d62728", edgecolors="none", alpha=0.5, label="yielded")
            ax.legend(loc="upper left", fontsize=7, framealpha=0.7, markerscale=2)
        else:
            ax.scatter(lt, ld, s=6, c="white", edgecolors="none", alpha=0.6)
        drawn_points = (lt, ld)
    lo, hi = params.grid_lo, params.grid_hi
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    _log_ticks(ax.xaxis, lo, hi)
    _log_ticks(ax.yaxis, lo, hi)
    ax.set_xlabel(r"time to closest approach $\tau$ (s, log scale)")
    ax.set_ylabel(r"closest distance $d$ (m, log scale)")
    if title:
        ax.set_title(title)
    return _finish(fig, {**g, "kind": kind, "values": values, "contour": contour, "points": drawn_points})


# ----------------------------------------------------------------------------------------------
# Fig. 3 right: the vehicle influence
# ----------------------------------------------------------------------------------------------

def plot_influence(params: OSPParams, v_desired: float = 1.0, n: int = 241, rows=(2.5, 5.5, 8.5),
                   title: str | None = None) -> tuple[Figure, dict]:
    """f_u over the signed lateral distance x_perp (top) and, in the vehicle's frame seen from above
    (bottom), the velocity ``f_u(x_perp) v`` of a yielding pedestrian whose desired velocity ``v`` is
    ``v_desired`` m/s straight toward the vehicle's path (the paper's Fig. 3 right).

    Arrows (centred on the pedestrian's position, at |x_perp| = 0.5, 1.5, ..., u_max - 0.5 m) are drawn to
    scale as the displacement in 1 s (m); a negative f_u points away from the path. Pedestrians beyond
    ``u_max`` are not candidates (they never yield).
    data: ``x_perp`` [n], ``f_u`` [n], ``nodes`` [n_u], ``node_values`` [n_u], and the arrows
    ``arrow_lateral``, ``arrow_longitudinal``, ``arrow_dx``, ``arrow_dy``, ``arrow_f`` [m].
    """
    u_max = params.u_max
    u, _ = params.tensors()
    x_perp = torch.linspace(-u_max, u_max, n, dtype=torch.float64)
    f = influence(x_perp, u, u_max).numpy()
    nodes = np.linspace(0.0, u_max, params.n_u)
    xlim = (-u_max - 0.6, u_max + 0.6)

    fig = Figure(figsize=(4.6, 6.4), layout="constrained")
    ax0, ax1 = fig.subplots(2, 1, height_ratios=[1.0, 1.45])
    ax0.axhspan(0.0, 1.0, color="0.94", zorder=0)
    ax0.axhline(0.0, color="0.5", lw=0.8)
    ax0.axhline(1.0, color="0.5", lw=0.8, ls=":")
    ax0.axvline(0.0, color=COLORS["vehicle"], lw=1.0, ls="--")
    ax0.plot(x_perp.numpy(), f, color="black", lw=1.8, label=r"$f_u$")
    ax0.plot(np.r_[-nodes[::-1], nodes], np.r_[np.asarray(params.u)[::-1], params.u], "o", color="black", ms=3.5)
    ax0.set_ylabel(r"$f_u(x_\perp)$, fraction of $v$ kept")
    ax0.set_ylim(min(-1.05, float(f.min()) - 0.1), max(1.15, float(f.max()) + 0.1))
    ax0.set_xlim(*xlim)
    ax0.set_xlabel(r"lateral distance $x_\perp$ (m)")

    # Top view in the vehicle frame: the path runs along +x_par at lateral 0, pedestrians walk toward it.
    half = np.arange(0.5, u_max, 1.0)
    lat = np.r_[-half[::-1], half]
    L, P = np.meshgrid(lat, np.asarray(rows, dtype=float))
    L, P = L.ravel(), P.ravel()
    fa = influence(torch.tensor(L), u, u_max).numpy()
    toward = -np.sign(L) * v_desired                    # desired velocity, lateral component (m/s)
    dx, dy = fa * toward, np.zeros_like(fa)
    q = ax1.quiver(L, P, dx, dy, fa, angles="xy", scale_units="xy", scale=1.0, pivot="middle", cmap="coolwarm_r",
                   clim=(-1, 1), width=0.011, headwidth=3.2, headlength=3.5, headaxislength=3.2, zorder=2)
    ax1.plot(L, P, ".", color="0.35", ms=2.5, zorder=3)
    ax1.axvline(0.0, color=COLORS["vehicle"], lw=1.0, ls="--", zorder=0)
    ax1.add_patch(_vehicle_patch(np.array([0.0, -VEHICLE_LENGTH / 2 - 0.3]), math.pi / 2, facecolor=COLORS["vehicle"],
                                 edgecolor="none", zorder=3))
    for s in (-1, 1):
        ax1.axvspan(s * u_max, s * (u_max + 5), color="0.92", zorder=0)
    ax1.quiverkey(q, 0.1, 0.12, v_desired, f"{v_desired:g} m/s", labelpos="E", coordinates="axes",
                  fontproperties={"size": 7}, color="0.3")
    ax1.set_xlim(*xlim)
    ax1.set_ylim(-VEHICLE_LENGTH - 0.8, max(rows) + 1.2)
    ax1.set_aspect("equal", adjustable="box")
    ax1.set_xlabel(r"lateral distance $x_\perp$ from the vehicle's path (m)")
    ax1.set_ylabel(r"ahead of the vehicle $x_\parallel$ (m)")
    ax1.set_title("yielding velocity, desired 1 m/s toward the path (arrow: 1 s)", fontsize=8)
    fig.colorbar(q, ax=ax1, label=r"$f_u$", shrink=0.7, pad=0.02)
    if title:
        ax0.set_title(title)
    return _finish(fig, {"x_perp": x_perp.numpy(), "f_u": f, "nodes": nodes, "node_values": np.asarray(params.u),
                         "v_desired": v_desired, "arrow_lateral": L, "arrow_longitudinal": P, "arrow_dx": dx,
                         "arrow_dy": dy, "arrow_f": fa})


# ----------------------------------------------------------------------------------------------
# Fig. 4: predicted densities
# ----------------------------------------------------------------------------------------------

def scott_bandwidth(points: np.ndarray, weights: np.ndarray) -> float:
    """Scott's rule for an isotropic 2-D Gaussian KDE of weighted points [K, 2] (n_eff = 1 / sum w^2)."""
    mean = (weights[:, None] * points).sum(0)
    sd = math.sqrt(float((weights[:, None] * (points - mean) ** 2).sum(0).mean()))
    n_eff = 1.0 / float((weights**2).sum())
    return sd * n_eff ** (-1 / 6)


def kde_grid(points, weights, x: np.ndarray, y: np.ndarray, bandwidth: float) -> np.ndarray:
    """Weighted isotropic Gaussian KDE of ``points`` [K, 2] at the cell centres ``x`` [nx] x ``y`` [ny]: [ny, nx] (1/m^2)."""
    points, weights = _np(points), _np(weights)
    ex = np.exp(-0.5 * ((x[None, :] - points[:, :1]) / bandwidth) ** 2)       # [K, nx]
    ey = np.exp(-0.5 * ((y[None, :] - points[:, 1:]) / bandwidth) ** 2)       # [K, ny]
    return np.einsum("k,ky,kx->yx", weights, ey, ex) / (2 * math.pi * bandwidth**2)


def _hdr_threshold(density: np.ndarray, cell_area: float, level: float) -> float:
    """The density value whose superlevel set holds ``level`` of the grid's mass."""
    d = np.sort(density.ravel())[::-1]
    mass = np.cumsum(d) * cell_area
    i = int(np.searchsorted(mass, level * mass[-1]))
    return float(d[min(i, len(d) - 1)])


def _heading(track: np.ndarray, i: int) -> float:
    j0, j1 = max(i - 1, 0), min(i + 1, len(track) - 1)
    dxy = track[j1] - track[j0]
    return math.atan2(dxy[1], dxy[0]) if np.hypot(*dxy) > 1e-6 else 0.0


def _vehicle_patch(center, heading: float, **kw) -> Polygon:
    c, s = math.cos(heading), math.sin(heading)
    l, w = VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2
    body = np.array([[-l, -w], [l - 0.5, -w], [l, 0.0], [l - 0.5, w], [-l, w]])
    return Polygon(center + body @ np.array([[c, s], [-s, c]]), closed=True, **kw)


def _content_box(observed, truth, samples, weights, steps) -> tuple[np.ndarray, np.ndarray]:
    """Lower-left and upper-right corners of what a panel must show: the track, the truth and the samples."""
    pts = [observed]
    if truth is not None:
        pts.append(truth[: max(steps)])
    keep = weights > 1e-4 * weights.max()
    for s in steps:
        pts.append(samples[keep, s - 1])
    pts = np.concatenate(pts)
    return pts.min(0), pts.max(0)


def _view(lo, hi, margin: float, min_span: float, extent=None) -> tuple[float, float, float, float]:
    """A square view around [lo, hi] with ``margin``; slid toward the inside of the image ``extent`` as far as
    the content box and its margin stay in view (so the background fills the panel where it can)."""
    centre = (lo + hi) / 2
    span = float(max(np.max(hi - lo) + 2 * margin, min_span))
    v_lo, v_hi = centre - span / 2, centre + span / 2
    if extent is not None:
        e_lo = np.array([extent[0], min(extent[2:])])
        e_hi = np.array([extent[1], max(extent[2:])])
        want = np.maximum(e_lo - v_lo, 0.0) + np.minimum(e_hi - v_hi, 0.0)        # shift into the image
        shift = np.clip(want, (hi + margin) - v_hi, (lo - margin) - v_lo)     # keep content + margin in view
        v_lo, v_hi = v_lo + shift, v_hi + shift
    return (float(v_lo[0]), float(v_hi[0]), float(v_lo[1]), float(v_hi[1]))


def plot_prediction(samples, weights, observed, truth, vehicles, background=None, ratio: float | None = None,
                    steps=(30, 50), dt: float = 0.1, vehicle_mask=None, view=None, resolution: int = 240,
                    bandwidth: float | None = None, levels=(0.5, 0.9), title: str | None = None,
                    cmap: str = "viridis") -> tuple[Figure, dict]:
    """Predicted position densities of one pedestrian-window at ``steps`` (1-based predicted steps: 30 and 50
    are 3 s and 5 s at 10 Hz), one panel each, over the clip's background (the paper's Fig. 4).

    Args:
        samples: [K, n_pred, 2] predicted positions (m); weights: [K] (None: uniform).
        observed: [n_obs, 2] observed track; truth: [n_pred, 2] future ground truth (or None).
        vehicles: [V, n_obs + n_pred, 2] vehicle positions of the window (or None); ``vehicle_mask`` [V]
            (default: vehicles that are not all zeros, i.e. not padding).
        background: an image [H, W, 3] with ``ratio`` pixels per meter (DUT pixel rule), or the
            ``(image, extent)`` pair of ``load_background``; None: no image.
        view: (x0, x1, y0, y1) of the panels (default: a square around the track, truth and samples).
        resolution: cells per side of the density grid, which covers the view.
        bandwidth: KDE bandwidth (m); default Scott's rule, floored at 1.5 grid cells so the grid resolves it.
        levels: highest-density-region levels drawn as contours.

    Panel j shows the density at step ``steps[j]`` (viridis, transparent where it is negligible), its HDR
    contours, the observed track (black), the truth up to that step (orange, dot at the step), and each
    vehicle's track up to that step (blue) with its outline at that step.
    data: ``steps``, ``view``, ``background_extent``, and ``densities``: one dict per step with ``x`` [nx],
    ``y`` [ny] (cell centres), ``density`` [ny, nx] (1/m^2), ``cell_area``, ``bandwidth``, ``mass``
    (density sum x cell area: ~1 when the view holds the predicted mass), ``hdr`` {level: threshold}.
    """
    samples = _np(samples)
    K, n_pred = samples.shape[:2]
    weights = np.full(K, 1.0 / K) if weights is None else _np(weights)
    weights = weights / weights.sum()
    observed = _np(observed)
    truth = _np(truth)
    n_obs = len(observed)
    steps = tuple(int(s) for s in steps)
    if not all(1 <= s <= n_pred for s in steps):
        raise ValueError(f"steps must lie in 1..{n_pred}, got {steps}")
    veh = _np(vehicles)
    if veh is not None and len(veh):
        vm = _np(vehicle_mask, bool) if vehicle_mask is not None else np.abs(veh).reshape(len(veh), -1).max(1) > 0
        veh = veh[vm]
    else:
        veh = np.zeros((0, n_obs + n_pred, 2))

    image, extent = None, None
    if background is not None:
        if isinstance(background, tuple):
            image, extent = background
            extent = tuple(float(e) for e in extent)
        else:
            if ratio is None:
                raise ValueError("a background image needs its ratio (pixels per meter), or pass (image, extent)")
            image = np.asarray(background)
            extent = background_extent(image.shape, ratio)

    if view is None:
        lo, hi = _content_box(observed, truth, samples, weights, steps)
        h_max = max(scott_bandwidth(samples[:, s - 1], weights) for s in steps) if bandwidth is None else bandwidth
        view = _view(lo, hi, margin=max(2.0, 3.5 * h_max), min_span=10.0, extent=extent)
    view = tuple(float(v) for v in view)
    nx = ny = int(resolution)
    cx = (view[1] - view[0]) / nx
    cy = (view[3] - view[2]) / ny
    x = view[0] + cx * (np.arange(nx) + 0.5)
    y = view[2] + cy * (np.arange(ny) + 0.5)
    dens = []
    for s in steps:
        pts = samples[:, s - 1]
        h = bandwidth if bandwidth is not None else max(scott_bandwidth(pts, weights), 1.5 * max(cx, cy))
        d = kde_grid(pts, weights, x, y, h)
        dens.append({"step": s, "t": round(s * dt, 6), "x": x, "y": y, "density": d, "cell_area": cx * cy,
                     "bandwidth": h, "mass": float(d.sum() * cx * cy),
                     "hdr": {lv: _hdr_threshold(d, cx * cy, lv) for lv in levels}})
    vmax = max(float(d["density"].max()) for d in dens) or 1.0

    fig = Figure(figsize=(4.3 * len(steps) + 0.9, 4.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(steps), sharex=True, sharey=True))
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    cm = colormaps[cmap]
    norm = Normalize(0.0, vmax)
    for j, (ax, dd) in enumerate(zip(axes, dens)):
        s = dd["step"]
        if image is not None:
            ax.set_facecolor("#d9d9d9")                                    # off the image
            ax.imshow(image, extent=extent, origin="upper", interpolation="bilinear", zorder=0)
        else:
            ax.set_facecolor("#f4f4f4")
            ax.grid(True, color="white", lw=0.8, zorder=0)
        rgba = cm(norm(dd["density"]))
        rel = dd["density"] / vmax
        rgba[..., 3] = np.clip(rel / 0.08, 0.0, 1.0) ** 0.8 * 0.92       # transparent where negligible
        ax.imshow(rgba, extent=view, origin="lower", interpolation="bilinear", zorder=2)
        # HDR contours, widest region (lowest threshold) dashed; skipped where the view holds no mass
        thr = sorted(t for t in dd["hdr"].values() if t > 0)
        thr = [t for k, t in enumerate(thr) if k == 0 or t > thr[k - 1] * (1 + 1e-9)]
        if thr and dd["density"].max() > thr[0]:
            ax.contour(x, y, dd["density"], levels=thr, colors="white", linewidths=0.8,
                       linestyles=["--"] + ["-"] * (len(thr) - 1), zorder=3)
        frame = n_obs - 1 + s                                            # window frame of the predicted step
        for k, track in enumerate(veh):
            ax.plot(track[: frame + 1, 0], track[: frame + 1, 1], "-", color=COLORS["vehicle"], lw=1.8, zorder=4,
                    label="vehicle" if k == 0 else None)
            ax.add_patch(_vehicle_patch(track[frame], _heading(track, frame), facecolor=COLORS["vehicle"],
                                        edgecolor="white", lw=0.8, alpha=0.9, zorder=5))
        ax.plot(observed[:, 0], observed[:, 1], "-", color=COLORS["observed"], lw=1.8, zorder=6,
                path_effects=_OUTLINE, label="observed (3 s)")
        ax.plot(*observed[-1], "o", color=COLORS["observed"], ms=4, zorder=6)
        if truth is not None:
            path = np.concatenate([observed[-1:], truth[:s]])
            ax.plot(path[:, 0], path[:, 1], "-", color=COLORS["truth"], lw=1.8, zorder=7, path_effects=_OUTLINE,
                    label="ground truth")
            ax.plot(*truth[s - 1], "o", color=COLORS["truth"], mec="white", ms=6, zorder=8)
        ax.set_xlim(view[0], view[1])
        ax.set_ylim(view[2], view[3])
        ax.set_aspect("equal")
        ax.text(0.03, 0.97, f"t + {dd['t']:g} s", transform=ax.transAxes, ha="left", va="top", fontsize=10,
                bbox=dict(boxstyle="round,pad=0.25", fc="white", ec="none", alpha=0.85), zorder=10)
        ax.set_xlabel("x (m)")
        if j == 0:
            ax.set_ylabel("y (m)")
            ax.legend(loc="lower right", fontsize=7, framealpha=0.85)
    sm = ScalarMappable(norm=norm, cmap=cm)
    fig.colorbar(sm, ax=list(axes), label=r"predicted density (1/m$^2$)", shrink=0.85, pad=0.01)
    if title:
        fig.suptitle(title, fontsize=10)
    return _finish(fig, {"steps": steps, "view": view, "background_extent": extent, "densities": dens,
                         "vehicles": veh})


# ----------------------------------------------------------------------------------------------
# Decisions over time
# ----------------------------------------------------------------------------------------------

def plot_decisions(p_attention, p_yield, dt: float = 0.1, times=None, vehicle_labels=None, true_yield=None,
                   split: float | None = None, none_last: bool = False, title: str | None = None) -> tuple[Figure, dict]:
    """Attention ``P(r_t = i)`` (stacked, "none" = R_t empty or no attention, grey) and yield ``P(q_t = 0)``
    over time for one pedestrian.

    Args:
        p_attention: [T, V] probabilities of attending each vehicle at each step (rows sum to <= 1; the
            remainder is "none"); with ``none_last`` [T, V + 1], "none" last (it is recomputed as the remainder).
        p_yield: [T] P(q_t = 0) at each step.
        times: [T] seconds (default ``dt * (1 .. T)``: step t is the transition into frame t).
        true_yield: optional [T] 0/1 truth (simulated scenes), drawn as ticks.
        split: optional time (s) of the last observation, drawn as a vertical line.
    data: ``times``, ``p_attention`` [T, V], ``p_none`` [T], ``p_yield`` [T].
    """
    pa = _np(p_attention)
    py = _np(p_yield).reshape(-1)
    if pa.ndim == 1:
        pa = pa[:, None]
    T = len(py)
    if pa.shape[0] != T:
        raise ValueError(f"p_attention has {pa.shape[0]} steps, p_yield {T}")
    if none_last:
        pa = pa[:, :-1]
    p_none = np.clip(1.0 - pa.sum(1), 0.0, 1.0)
    t = _np(times) if times is not None else dt * np.arange(1, T + 1)
    labels = list(vehicle_labels) if vehicle_labels is not None else [f"vehicle {i}" for i in range(pa.shape[1])]

    fig = Figure(figsize=(6.0, 4.2), layout="constrained")
    ax0, ax1 = fig.subplots(2, 1, sharex=True)
    from matplotlib import colormaps
    colors = [colormaps["tab10"](i % 10) for i in range(pa.shape[1])]
    ax0.stackplot(t, *pa.T, p_none, labels=labels + ["none"], colors=colors + ["0.85"], step=None, alpha=0.9)
    ax0.set_ylim(0, 1)
    ax0.set_ylabel(r"attention P($r_t$)")
    ax0.legend(loc="upper left", fontsize=7, ncol=min(4, pa.shape[1] + 1), framealpha=0.8)
    ax1.fill_between(t, 0, py, color="#d62728", alpha=0.25, lw=0)
    ax1.plot(t, py, color="#d62728", lw=1.6, label=r"P(yield) = P($q_t$ = 0)")
    if true_yield is not None:
        ty = _np(true_yield).reshape(-1)
        ax1.plot(t[ty > 0.5], np.full(int((ty > 0.5).sum()), 1.02), "|", color="black", ms=6, clip_on=False,
                 label="simulated yield")
    ax1.set_ylim(0, 1.05)
    ax1.set_ylabel("P(yield)")
    ax1.set_xlabel("time (s)")
    ax1.legend(loc="upper left", fontsize=7, framealpha=0.8)
    if split is not None:
        for a in (ax0, ax1):
            a.axvline(split, color="black", lw=0.8, ls="--")
        ax1.text(split, 1.0, " prediction starts", fontsize=7, va="top", ha="left", color="0.2")
    if title:
        ax0.set_title(title)
    return _finish(fig, {"times": t, "p_attention": pa, "p_none": p_none, "p_yield": py, "labels": labels})


# ----------------------------------------------------------------------------------------------
# Diagnostics: ESS and calibration
# ----------------------------------------------------------------------------------------------

def plot_ess(ess, n_samples: int | None = None, collapse_fraction: float = 0.05, ax=None,
             title: str | None = None) -> tuple[Figure, dict]:
    """Histogram of the importance-sampling effective sample size per pedestrian-window (log bins 1..K),
    with the median and the collapse threshold ``collapse_fraction * K``.
    data: ``ess``, ``bins``, ``counts``, ``median``, ``threshold``, ``n_collapsed``, ``n_samples``.
    """
    e = _np(ess).reshape(-1)
    K = int(n_samples) if n_samples is not None else int(math.ceil(float(e.max())))
    bins = np.logspace(0.0, math.log10(max(K, 2)), 31)
    counts, _ = np.histogram(np.clip(e, 1.0, K), bins=bins)
    fig, ax = _new_axes(ax, (4.6, 3.2))
    ax.hist(np.clip(e, 1.0, K), bins=bins, color="#4c72b0", edgecolor="white", lw=0.5)
    ax.set_xscale("log")
    thr = collapse_fraction * K
    med = float(np.median(e))
    ax.axvline(med, color="black", lw=1.2, label=f"median {med:.1f}")
    ax.axvline(thr, color="#d62728", lw=1.2, ls="--", label=f"{collapse_fraction:.0%} of K = {thr:g}")
    n_col = int((e < thr).sum())
    ax.set_xlabel(f"effective sample size (of K = {K})")
    ax.set_ylabel("pedestrian-windows")
    ax.legend(fontsize=7, title=f"{n_col} of {len(e)} below threshold", title_fontsize=7)
    if title:
        ax.set_title(title)
    return _finish(fig, {"ess": e, "bins": bins, "counts": counts, "median": med, "threshold": thr,
                         "n_collapsed": n_col, "n_samples": K})


def hdr_pvalues(samples, weights, truth, bandwidth: float | None = None, chunk: int = 256) -> np.ndarray:
    """Per window the predicted mass of the region denser than the truth: [B].

    ``samples`` [B, K, 2], ``weights`` [B, K], ``truth`` [B, 2]. Density: the weighted isotropic Gaussian
    KDE of the window's samples (Scott's rule, floored at 1 cm, as ``inference.metrics.kde_bandwidth``;
    or a fixed ``bandwidth``), at the samples leave-one-out. ``p = sum_k w_k [f(x_k) >= f(truth)]``:
    the truth lies in the level-alpha highest-density region iff ``p <= alpha``, so for a calibrated
    predictor ``p`` is uniform on [0, 1] and coverage(alpha) = P(p <= alpha) = alpha.
    """
    x, w, y = (torch.as_tensor(_np(a)) for a in (samples, weights, truth))
    w = w / w.sum(-1, keepdim=True)
    out = []
    for s in range(0, len(x), chunk):
        xs, ws, ys = x[s:s + chunk], w[s:s + chunk], y[s:s + chunk]
        if bandwidth is None:
            mean = (ws[..., None] * xs).sum(1, keepdim=True)
            var = (ws[..., None] * (xs - mean) ** 2).sum(1).mean(-1)
            h = (var.sqrt() * (1.0 / (ws * ws).sum(-1)) ** (-1 / 6)).clamp_min(0.01)       # [b]
        else:
            h = torch.full((len(xs),), float(bandwidth), dtype=xs.dtype)
        h2 = (h * h)[:, None, None]
        kij = torch.exp(-((xs[:, :, None] - xs[:, None]) ** 2).sum(-1) / (2 * h2))        # [b, K, K]
        f_self = (kij * ws[:, None, :]).sum(-1) - ws                                     # leave one out
        f_self = f_self / (1.0 - ws).clamp_min(1e-12)
        f_truth = (torch.exp(-((ys[:, None] - xs) ** 2).sum(-1) / (2 * h2[:, :, 0])) * ws).sum(-1)  # [b]
        out.append((ws * (f_self >= f_truth[:, None])).sum(-1))
    return torch.cat(out).numpy()


def plot_calibration(samples, weights, truth, steps=(10, 30, 50), levels=None, dt: float = 0.1,
                     bandwidth: float | None = None, ax=None, title: str | None = None) -> tuple[Figure, dict]:
    """Coverage of the predicted highest-density regions against their nominal level, per horizon.

    ``samples`` [B, K, n_pred, 2], ``weights`` [B, K], ``truth`` [B, n_pred, 2]; ``steps`` 1-based
    predicted steps. For each window and step ``hdr_pvalues`` gives the predicted mass denser than the
    truth; ``plot_coverage`` draws the share of windows with ``p <= alpha`` per level.
    data: ``levels`` [L], ``coverage`` {step: [L]}, ``pvalues`` {step: [B]}, ``n_windows``.
    """
    x = _np(samples)
    w = _np(weights) if weights is not None else np.full(x.shape[:2], 1.0 / x.shape[1])
    y = _np(truth)
    levels = np.r_[np.linspace(0.05, 0.95, 19), 0.99] if levels is None else _np(levels)
    pv = {s: hdr_pvalues(x[:, :, s - 1], w, y[:, s - 1], bandwidth) for s in steps}
    cover = {s: (pv[s][:, None] <= levels[None, :] + 1e-12).mean(0) for s in steps}
    fig, _ = plot_coverage({f"t + {s * dt:g} s": cover[s] for s in steps}, levels, ax, title, n_windows=len(y))
    return _finish(fig, {"levels": levels, "coverage": cover, "pvalues": pv, "n_windows": len(y)})


def plot_coverage(coverage: dict, levels, ax=None, title: str | None = None,
                  n_windows: int | None = None) -> tuple[Figure, dict]:
    """One curve per entry of ``coverage`` (label -> [L] share of windows whose truth lies in the level-alpha
    highest-density region, as ``plot_calibration`` or the evaluation's ``coverage_table`` give it) against the
    nominal levels ``levels`` [L]. On the diagonal: calibrated; below: over-confident (regions too small);
    above: under-confident. data: ``levels``, ``coverage``."""
    levels = _np(levels)
    fig, ax = _new_axes(ax, (3.9, 3.7))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1.0, ls="--", label="calibrated")
    from matplotlib import colormaps
    cmap = colormaps["viridis"]
    cover = {label: _np(c) for label, c in coverage.items()}
    for i, (label, c) in enumerate(cover.items()):
        ax.plot(levels, c, "-o", ms=2.5, lw=1.5, color=cmap(i / max(len(cover) - 1, 1) * 0.85), label=label)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("nominal HDR level")
    ax.set_ylabel("empirical coverage of the truth")
    ax.legend(fontsize=7, loc="upper left", title=None if n_windows is None else f"{n_windows} windows",
              title_fontsize=7)
    if title:
        ax.set_title(title)
    return _finish(fig, {"levels": levels, "coverage": cover})
