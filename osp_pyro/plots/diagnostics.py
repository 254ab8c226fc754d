"""Diagnostics of the decisions and of the predictive: attention and yield over time, the importance weights'
ESS, and the calibration of the predicted highest-density regions."""
from __future__ import annotations

import math

import numpy as np
import torch
from matplotlib.figure import Figure

from .style import BASELINES, METHOD_COLORS, OKABE_ITO, as_array, finish, new_axes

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
    pa = as_array(p_attention)
    py = as_array(p_yield).reshape(-1)
    if pa.ndim == 1:
        pa = pa[:, None]
    T = len(py)
    if pa.shape[0] != T:
        raise ValueError(f"p_attention has {pa.shape[0]} steps, p_yield {T}")
    if none_last:
        pa = pa[:, :-1]
    p_none = np.clip(1.0 - pa.sum(1), 0.0, 1.0)
    t = as_array(times) if times is not None else dt * np.arange(1, T + 1)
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
        ty = as_array(true_yield).reshape(-1)
        ax1.plot(t[ty > 0.5], np.full(int((ty > 0.5).sum()), 1.02), "|", color="black", ms=6, clip_on=False,
                 label="simulated yield")
    ax1.set_ylim(0, 1.05)
    ax1.set_ylabel("P(yield)")
    ax1.set_xlabel("time from the first observed frame (s)" if times is None else "time (s)")
    ax1.legend(loc="upper left", fontsize=7, framealpha=0.8)
    if split is not None:
        for a in (ax0, ax1):
            a.axvline(split, color="black", lw=0.8, ls="--")
        ax1.text(split, 1.0, " prediction starts", fontsize=7, va="top", ha="left", color="0.2")
    if title:
        ax0.set_title(title)
    return finish(fig, {"times": t, "p_attention": pa, "p_none": p_none, "p_yield": py, "labels": labels})


# ----------------------------------------------------------------------------------------------
# Diagnostics: ESS and calibration
# ----------------------------------------------------------------------------------------------

def plot_ess(ess, n_samples: int | None = None, collapse_fraction: float = 0.05, ax=None,
             title: str | None = None) -> tuple[Figure, dict]:
    """Histogram of the importance-sampling effective sample size per pedestrian-window (log bins 1..K),
    with the median and the collapse threshold ``collapse_fraction * K``.
    data: ``ess``, ``bins``, ``counts``, ``median``, ``threshold``, ``n_collapsed``, ``n_samples``.
    """
    e = as_array(ess).reshape(-1)
    K = int(n_samples) if n_samples is not None else int(math.ceil(float(e.max())))
    bins = np.logspace(0.0, math.log10(max(K, 2)), 31)
    counts, _ = np.histogram(np.clip(e, 1.0, K), bins=bins)
    fig, ax = new_axes(ax, (4.6, 3.2))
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
    return finish(fig, {"ess": e, "bins": bins, "counts": counts, "median": med, "threshold": thr,
                         "n_collapsed": n_col, "n_samples": K})


def hdr_pvalues(samples, weights, truth, bandwidth: float | None = None, chunk: int = 256) -> np.ndarray:
    """Per window the predicted mass of the region denser than the truth: [B].

    ``samples`` [B, K, 2], ``weights`` [B, K], ``truth`` [B, 2]. Density: the weighted isotropic Gaussian
    KDE of the window's samples (Scott's rule, floored at 1 cm, as ``inference.evaluation.metrics.kde_bandwidth``;
    or a fixed ``bandwidth``), at the samples leave-one-out. ``p = sum_k w_k [f(x_k) >= f(truth)]``:
    the truth lies in the level-alpha highest-density region iff ``p <= alpha``, so for a calibrated
    predictor ``p`` is uniform on [0, 1] and coverage(alpha) = P(p <= alpha) = alpha.
    """
    x, w, y = (torch.as_tensor(as_array(a)) for a in (samples, weights, truth))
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
    x = as_array(samples)
    w = as_array(weights) if weights is not None else np.full(x.shape[:2], 1.0 / x.shape[1])
    y = as_array(truth)
    levels = np.r_[np.linspace(0.05, 0.95, 19), 0.99] if levels is None else as_array(levels)
    pv = {s: hdr_pvalues(x[:, :, s - 1], w, y[:, s - 1], bandwidth) for s in steps}
    cover = {s: (pv[s][:, None] <= levels[None, :] + 1e-12).mean(0) for s in steps}
    fig, _ = plot_coverage({f"t + {s * dt:g} s": cover[s] for s in steps}, levels, ax, title, n_windows=len(y))
    return finish(fig, {"levels": levels, "coverage": cover, "pvalues": pv, "n_windows": len(y)})


def curve_colors(labels) -> dict:
    """label -> colour: a method's fixed colour (``METHOD_COLORS``), other labels the unused Okabe-Ito colours
    in order, so one method looks the same in every figure and curves in one figure never share a colour."""
    out = {}
    for lb in labels:
        c = METHOD_COLORS.get(lb.removesuffix("-compat"))
        out[lb] = None if c in out.values() else c          # a method and its -compat twin in one figure
    free = [c for c in OKABE_ITO if c not in out.values()]
    for lb in labels:
        if out[lb] is None:
            out[lb] = free.pop(0) if free else "0.5"
    return out


def plot_coverage(coverage: dict, levels, ax=None, title: str | None = None,
                  n_windows: int | None = None) -> tuple[Figure, dict]:
    """One curve per entry of ``coverage`` (label -> [L] share of windows whose truth lies in the level-alpha
    highest-density region, as ``plot_calibration`` or the evaluation's ``coverage_table`` give it) against the
    nominal levels ``levels`` [L]. On the diagonal: calibrated; below: over-confident (regions too small);
    above: under-confident. Each method has its fixed colour (``curve_colors``); baselines are dashed with square
    markers. data: ``levels``, ``coverage``, ``colors``."""
    levels = as_array(levels)
    fig, ax = new_axes(ax, (3.9, 3.7))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1.0, ls="--", label="calibrated")
    cover = {label: as_array(c) for label, c in coverage.items()}
    colors = curve_colors(list(cover))
    for label, c in cover.items():
        baseline = label.removesuffix("-compat") in BASELINES
        ax.plot(levels, c, "--s" if baseline else "-o", ms=2.5, lw=1.5, color=colors[label], label=label)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("nominal level of the HDR")
    ax.set_ylabel("share of truths inside the HDR")
    ax.legend(fontsize=7, loc="best", title_fontsize=7, title="HDR: highest-density region" +
              ("" if n_windows is None else f"\n{n_windows} windows"))
    if title:
        ax.set_title(title)
    return finish(fig, {"levels": levels, "coverage": cover, "colors": colors})
