"""Predicted position densities of one pedestrian-window over the clip's background (the paper's Fig. 4)."""
from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from ..data.background import background_extent
from .style import COLORS, EDGE, OUTLINE, as_array, finish, vehicle_patch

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
    points, weights = as_array(points), as_array(weights)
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
    contours (white with a dark edge: solid for each level, dashed for the widest; named in the legend), the
    observed track (black), the truth up to that step (orange, dot at the step), and each vehicle's track up to
    that step (blue) with its outline at that step. Where the view leaves the background image the panel is
    hatched grey ("outside the image" in the legend).
    data: ``steps``, ``view``, ``background_extent``, and ``densities``: one dict per step with ``x`` [nx],
    ``y`` [ny] (cell centres), ``density`` [ny, nx] (1/m^2), ``cell_area``, ``bandwidth``, ``mass``
    (density sum x cell area: ~1 when the view holds the predicted mass), ``hdr`` {level: threshold}.
    """
    samples = as_array(samples)
    K, n_pred = samples.shape[:2]
    weights = np.full(K, 1.0 / K) if weights is None else as_array(weights)
    weights = weights / weights.sum()
    observed, truth = as_array(observed), as_array(truth)
    steps = tuple(int(s) for s in steps)
    if not all(1 <= s <= n_pred for s in steps):
        raise ValueError(f"steps must lie in 1..{n_pred}, got {steps}")
    veh = _real_vehicles(vehicles, vehicle_mask, len(observed) + n_pred)
    image, extent = _background_image(background, ratio)
    if view is None:
        lo, hi = _content_box(observed, truth, samples, weights, steps)
        h_max = max(scott_bandwidth(samples[:, s - 1], weights) for s in steps) if bandwidth is None else bandwidth
        view = _view(lo, hi, margin=max(2.0, 3.5 * h_max), min_span=10.0, extent=extent)
    view = tuple(float(v) for v in view)
    dens = _densities(samples, weights, steps, view, int(resolution), bandwidth, levels, dt)

    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    norm = Normalize(0.0, max(float(d["density"].max()) for d in dens) or 1.0)
    fig = Figure(figsize=(4.3 * len(steps) + 0.9, 4.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(steps), sharex=True, sharey=True))
    for ax, dd in zip(axes, dens, strict=True):
        _draw_background(ax, image, extent, view)
        _draw_density(ax, dd, colormaps[cmap], norm, view)
        _draw_hdr(ax, dd, levels)
        _draw_tracks(ax, observed, truth, veh, dd["step"])
        ax.set_xlim(view[0], view[1])
        ax.set_ylim(view[2], view[3])
        ax.set_aspect("equal")
        ax.text(0.03, 0.97, f"t + {dd['t']:g} s", transform=ax.transAxes, ha="left", va="top", fontsize=10,
                bbox=dict(boxstyle="round,pad=0.25", fc="white", ec="none", alpha=0.85), zorder=10)
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    axes[0].legend(handles=_legend_handles(axes[0], levels, image is not None and not _inside(view, extent)),
                   loc="lower right", fontsize=7, framealpha=0.85)
    fig.colorbar(ScalarMappable(norm=norm, cmap=colormaps[cmap]), ax=list(axes), shrink=0.85, pad=0.01,
                 label=f"predicted density (1/m$^2$)\nweighted KDE of the {K} samples")
    if title:
        fig.suptitle(title, fontsize=10)
    return finish(fig, {"steps": steps, "view": view, "background_extent": extent, "densities": dens,
                         "vehicles": veh})


def _real_vehicles(vehicles, vehicle_mask, n_frames: int) -> np.ndarray:
    """[V', n_frames, 2]: the window's vehicles without padding (``vehicle_mask``, else not all zeros)."""
    veh = as_array(vehicles)
    if veh is None or not len(veh):
        return np.zeros((0, n_frames, 2))
    keep = as_array(vehicle_mask, bool) if vehicle_mask is not None else np.abs(veh).reshape(len(veh), -1).max(1) > 0
    return veh[keep]


def _background_image(background, ratio: float | None):
    """(image, extent) from an image and its pixels per meter, or from an (image, extent) pair; (None, None)."""
    if background is None:
        return None, None
    if isinstance(background, tuple):
        image, extent = background
        return image, tuple(float(e) for e in extent)
    if ratio is None:
        raise ValueError("a background image needs its ratio (pixels per meter), or pass (image, extent)")
    image = np.asarray(background)
    return image, background_extent(image.shape, ratio)


def _inside(view, extent) -> bool:
    return (extent[0] <= view[0] and view[1] <= extent[1] and min(extent[2:]) <= view[2]
            and view[3] <= max(extent[2:]))


def _densities(samples, weights, steps, view, resolution: int, bandwidth, levels, dt: float) -> list[dict]:
    """Per step the weighted KDE of the samples on a ``resolution``-square grid over ``view``, with its HDR
    thresholds: the dicts of ``plot_prediction``'s ``densities``."""
    cx = (view[1] - view[0]) / resolution
    cy = (view[3] - view[2]) / resolution
    x = view[0] + cx * (np.arange(resolution) + 0.5)
    y = view[2] + cy * (np.arange(resolution) + 0.5)
    dens = []
    for s in steps:
        pts = samples[:, s - 1]
        h = bandwidth if bandwidth is not None else max(scott_bandwidth(pts, weights), 1.5 * max(cx, cy))
        d = kde_grid(pts, weights, x, y, h)
        dens.append({"step": s, "t": round(s * dt, 6), "x": x, "y": y, "density": d, "cell_area": cx * cy,
                     "bandwidth": h, "mass": float(d.sum() * cx * cy),
                     "hdr": {lv: _hdr_threshold(d, cx * cy, lv) for lv in levels}})
    return dens


def _draw_background(ax, image, extent, view) -> None:
    """The clip's image in meters; grey hatching off the image. Without an image, a light grid."""
    if image is None:
        ax.set_facecolor("#f4f4f4")
        ax.grid(True, color="white", lw=0.8, zorder=0)
        return
    from matplotlib.patches import Rectangle
    ax.add_patch(Rectangle((view[0], view[2]), view[1] - view[0], view[3] - view[2], facecolor="#d9d9d9",
                           edgecolor="#bdbdbd", hatch="///", lw=0, zorder=0))
    ax.imshow(image, extent=extent, origin="upper", interpolation="bilinear", zorder=1)


def _draw_density(ax, dd: dict, cm, norm, view) -> None:
    rgba = cm(norm(dd["density"]))
    rel = dd["density"] / norm.vmax
    rgba[..., 3] = np.clip(rel / 0.08, 0.0, 1.0) ** 0.8 * 0.92       # transparent where negligible
    ax.imshow(rgba, extent=view, origin="lower", interpolation="bilinear", zorder=2)


def _draw_hdr(ax, dd: dict, levels) -> None:
    """One contour per HDR level (dashed: the widest), skipped where the view holds none of that region."""
    widest = max(levels)
    for lv in levels:
        thr = dd["hdr"][lv]
        if thr > 0 and dd["density"].max() > thr:
            cs = ax.contour(dd["x"], dd["y"], dd["density"], levels=[thr], colors="white", linewidths=0.9,
                            linestyles="--" if lv == widest else "-", zorder=3)
            cs.set_path_effects(EDGE)


def _draw_tracks(ax, observed, truth, veh, step: int) -> None:
    """The observed track, the truth up to ``step`` and each vehicle's track and outline at that step."""
    frame = len(observed) - 1 + step                                 # window frame of the predicted step
    for k, track in enumerate(veh):
        ax.plot(track[: frame + 1, 0], track[: frame + 1, 1], "-", color=COLORS["vehicle"], lw=1.8, zorder=4,
                label="vehicle" if k == 0 else None)
        ax.add_patch(vehicle_patch(track[frame], _heading(track, frame), facecolor=COLORS["vehicle"],
                                    edgecolor="white", lw=0.8, alpha=0.9, zorder=5))
    ax.plot(observed[:, 0], observed[:, 1], "-", color=COLORS["observed"], lw=1.8, zorder=6,
            path_effects=OUTLINE, label="observed (3 s)")
    ax.plot(*observed[-1], "o", color=COLORS["observed"], ms=4, zorder=6)
    if truth is not None:
        path = np.concatenate([observed[-1:], truth[:step]])
        ax.plot(path[:, 0], path[:, 1], "-", color=COLORS["truth"], lw=1.8, zorder=7, path_effects=OUTLINE,
                label="ground truth")
        ax.plot(*truth[step - 1], "o", color=COLORS["truth"], mec="white", ms=6, zorder=8)


def _legend_handles(ax, levels, off_image: bool) -> list:
    """The panel's labelled lines, then one entry per HDR contour style (and the off-image hatching)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    handles = ax.get_legend_handles_labels()[0]
    widest = max(levels)
    for lv in sorted(levels):
        handles.append(Line2D([], [], color="white", lw=0.9, ls="--" if lv == widest else "-",
                              path_effects=EDGE, label=f"{lv:.0%} highest-density region"))
    if off_image:
        handles.append(Patch(facecolor="#d9d9d9", edgecolor="#bdbdbd", hatch="///", lw=0,
                             label="outside the drone image"))
    return handles
