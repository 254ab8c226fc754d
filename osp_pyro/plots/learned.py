"""The learned functions (the paper's Fig. 3): the risk f_beta over (tau, d) and the vehicle influence f_u."""
from __future__ import annotations

import math

import numpy as np
import torch
from matplotlib.figure import Figure

from ..functions import continue_logit, influence
from ..params import OSPParams
from .style import COLORS, VEHICLE_LENGTH, WIDE_EDGE, as_array, finish, log_ticks, new_axes, vehicle_patch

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
    over (log10 tau, log10 d), with the decision contour P(q = 0) = 0.5 in white (the paper's Fig. 3 left); the
    legend names the contour, the grid nodes of the bilinear f_beta and the points.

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
    fig, ax = new_axes(ax, (4.6, 3.8))
    values = g[kind]
    if kind == "risk":
        label = r"risk $-f_\beta$ = logit P(yield)"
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
        cs.set_path_effects(WIDE_EDGE)
        ax.plot([], [], color=COLORS["contour"], lw=1.8, path_effects=WIDE_EDGE, label="P(yield) = 0.5")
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
        pts = [as_array(a) for a in points]
        lt = np.clip(pts[0], params.grid_lo, params.grid_hi)
        ld = np.clip(pts[1], params.grid_lo, params.grid_hi)
        if len(pts) > 2:
            y = pts[2].astype(bool)
            ax.scatter(lt[~y], ld[~y], s=3, c="white", edgecolors="none", alpha=0.5, label="continued")
            ax.scatter(lt[y], ld[y], s=3, c="#d62728", edgecolors="none", alpha=0.5, label="yielded")
        else:
            ax.scatter(lt, ld, s=6, c="white", edgecolors="none", alpha=0.6)
        drawn_points = (lt, ld)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=7, framealpha=0.5, facecolor="0.35", labelcolor="white",
                  markerscale=2)
    lo, hi = params.grid_lo, params.grid_hi
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    log_ticks(ax.xaxis, lo, hi)
    log_ticks(ax.yaxis, lo, hi)
    ax.set_xlabel(r"time to closest approach $\tau$ (s, log scale)")
    ax.set_ylabel(r"closest distance $d$ (m, log scale)")
    if title:
        ax.set_title(title)
    return finish(fig, {**g, "kind": kind, "values": values, "contour": contour, "points": drawn_points})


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
    ax1.add_patch(vehicle_patch(np.array([0.0, -VEHICLE_LENGTH / 2 - 0.3]), math.pi / 2, facecolor=COLORS["vehicle"],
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
    return finish(fig, {"x_perp": x_perp.numpy(), "f_u": f, "nodes": nodes, "node_values": np.asarray(params.u),
                         "v_desired": v_desired, "arrow_lateral": L, "arrow_longitudinal": P, "arrow_dx": dx,
                         "arrow_dy": dy, "arrow_f": fa})
