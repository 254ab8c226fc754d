"""What the figures share: colours (one fixed colour per prediction method), the vehicle outline, and the
small helpers every ``plot_*`` function uses (arrays in, ``(fig, data)`` out)."""
from __future__ import annotations

import math

import numpy as np
import torch
from matplotlib import patheffects
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

VEHICLE_LENGTH = 4.2      # m, DUT median (README Sec. 1.4), for drawing only
VEHICLE_WIDTH = 1.7       # m
COLORS = {"observed": "#222222", "truth": "#ff7f0e", "vehicle": "#1f77b4", "contour": "white"}
# One colour per prediction method in every figure (the Okabe-Ito palette, distinct under the common colour
# vision deficiencies): the OSP family warm, the baselines cool, a method's "-compat" twin its colour.
OKABE_ITO = ("#D55E00", "#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#000000", "#999999", "#F0E442")
METHOD_COLORS = {"osp": "#D55E00", "osp-no-vehicles": "#E69F00", "osp-guide": "#CC79A7", "osp-av": "#F0E442",
                 "kalman-cv": "#0072B2", "cv-gauss": "#56B4E9", "cv-recent-gauss": "#009E73", "cv": "#000000",
                 "cv-recent": "#999999"}
BASELINES = ("cv", "cv-recent", "cv-gauss", "cv-recent-gauss", "kalman-cv")
OUTLINE = [patheffects.withStroke(linewidth=3.2, foreground="white")]       # dark lines readable on an image
EDGE = [patheffects.withStroke(linewidth=1.9, foreground="0.15")]           # thin white lines readable on white
WIDE_EDGE = [patheffects.withStroke(linewidth=3.0, foreground="0.15")]      # the same for 1.8-wide lines


def as_array(x, dtype=np.float64) -> np.ndarray | None:
    """A tensor, list or array as a numpy array of ``dtype`` (None stays None)."""
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def finish(fig: Figure, data: dict) -> tuple[Figure, dict]:
    """``(fig, data)`` with the data also attached as ``fig.osp_data``."""
    fig.osp_data = data
    return fig, data


def new_axes(ax, figsize) -> tuple[Figure, object]:
    """The given axes and its figure, or a new constrained-layout figure with one axes."""
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def log_ticks(axis, lo: float, hi: float) -> None:
    """Ticks of a log10-valued axis labelled in natural units (1, 2, 5, 10, 20, ...)."""
    values = [m * 10.0**e for e in range(-3, 4) for m in (1, 2, 5)]
    ticks = [math.log10(v) for v in values if lo - 1e-9 <= math.log10(v) <= hi + 1e-9]
    axis.set_major_locator(FixedLocator(ticks))
    axis.set_major_formatter(FuncFormatter(lambda t, _: f"{10**t:g}"))
    axis.set_minor_locator(NullLocator())


def vehicle_patch(center, heading: float, **kw) -> Polygon:
    """A vehicle's outline (VEHICLE_LENGTH x VEHICLE_WIDTH, pointed at the front) at ``center``, ``heading`` rad."""
    c, s = math.cos(heading), math.sin(heading)
    l, w = VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2
    body = np.array([[-l, -w], [l - 0.5, -w], [l, 0.0], [l - 0.5, w], [-l, w]])
    return Polygon(center + body @ np.array([[c, s], [-s, c]]), closed=True, **kw)
