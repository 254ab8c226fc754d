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
so the image covers ``x in [0, W / ratio]``, ``y in [-H / ratio, 0]`` (``osp_pyro.data.background``). For
``roundabout_02`` the PNG (628 x 568) is not the ROI size (575 x 598); the same pixel rule is applied
to the PNG as it is (``../shared/data/README.md`` Sec. 1.5), so its extent is the PNG size / ratio.

Functions (modules: ``learned``, ``prediction``, ``diagnostics``; shared pieces in ``style``)
---------
``plot_risk``          -f_beta (risk = logit P(yield)) or P(yield) over (tau, d), contour P(q = 0) = 0.5.
``plot_influence``     f_u over the lateral distance, and a yielding pedestrian's velocity field.
``plot_prediction``    predicted position densities (weighted Gaussian KDE on a grid) at chosen steps,
                       over the clip's background, with the observed track, the truth and the vehicles.
``plot_decisions``     attention P(r_t = i) and yield P(q_t = 0) over time for one pedestrian.
``plot_ess``           distribution of the importance-sampling effective sample size.
``plot_calibration``   coverage of the predicted highest-density regions against their nominal level;
``plot_coverage``      the same curves from given coverage values (one per method, say), each method in its
                       fixed colour-blind-safe colour (``METHOD_COLORS``).
A DUT clip's background image and its extent come from ``osp_pyro.data.background.load_background``.
"""
from .diagnostics import (
           curve_colors,
           hdr_pvalues,
           plot_calibration,
           plot_coverage,
           plot_decisions,
           plot_ess,
)
from .learned import plot_influence, plot_risk, risk_grid
from .prediction import kde_grid, plot_prediction, scott_bandwidth
from .style import BASELINES, METHOD_COLORS

__all__ = ["BASELINES", "METHOD_COLORS", "curve_colors", "hdr_pvalues", "kde_grid", "plot_calibration",
           "plot_coverage", "plot_decisions", "plot_ess", "plot_influence", "plot_prediction", "plot_risk", "risk_grid",
           "scott_bandwidth"]
