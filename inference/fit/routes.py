"""One entry point for the three ways of fitting (u, beta, sigma_v): ``block-descent``, ``svi-map``, ``svi-normal``.

``fit_route(table, method, clips=...)`` fits on the whole tracks of ``clips`` by ``inference.fit.block_descent.fit``
(the paper's block descent) or ``inference.fit.svi.fit_svi`` (Pyro SVI, r and q enumerated), both on the same data
preparation (``inference.tracks``: ``make_tracks`` / ``estimate_candidates`` / ``exclusions`` / ``smooth``), and reports the
wall-clock seconds and how many pedestrians the route could use. ``use_all`` (SVI only) also keeps the
pedestrians with several candidate vehicles at some step, which the pseudo-likelihood must drop: the block
descent cannot use them, so asking for it is an error rather than a silent no-op.

Then the scale class of the desired-velocity random walk (``OSPParams.velocity_scales``, ``scale_probs`` and
``sigma_v`` with it) is fitted on the same clips by ``inference.fit.scales.fit_scale_classes`` (the composite
predictive likelihood at 1..5 s under q = 1): ``scale_classes`` J classes, by default ``params.n_scales`` when
``params`` are given and 1 otherwise (the paper's single random walk; ``osp-pyro fit --scale-classes 3``,
``evaluate --params cv:K --fit-options '{"scale_classes": 3}'``); J = 1 skips the step.

Used by the leave-clips-out cross-validation (``inference.evaluation.crossval.crossval_params(fit_method=...)``,
``osp-pyro evaluate --params cv:4 --fit-method ...``) and by ``inference.evaluation.recovery``. The route names
are ``inference.fit.FIT_METHODS``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import pandas as pd

from osp_pyro.data import select_clips
from osp_pyro.params import OSPParams

from inference.fit import FIT_METHODS
from inference.fit.scales import fit_scale_classes


@dataclass
class RouteFit:
    params: OSPParams
    method: str
    seconds: float                # wall clock of the whole fit, data preparation included
    pedestrians_used: int
    pedestrians_total: int
    use_all: bool
    result: object                # the route's own result (block_descent.FitResult or svi.SVIResult)


def fit_route(table: pd.DataFrame, method: str = "block-descent", params: OSPParams | None = None, *,
              clips=None, seed: int = 0, use_all: bool = False, progress: bool = False,
              scale_classes: int | None = None, **kwargs) -> RouteFit:
    """Fit by ``method`` on ``clips`` (default: all clips of ``table``), then the scale classes (module docstring);
    ``kwargs`` go to the route's function."""
    if method not in FIT_METHODS:
        raise ValueError(f"unknown fit method {method!r}; expected one of {', '.join(FIT_METHODS)}")
    if use_all and method == "block-descent":
        raise ValueError("use_all needs an SVI route: the block descent's pseudo-likelihood cannot use pedestrians "
                         "with several candidate vehicles at a step")
    table = select_clips(table, clips)
    t0 = time.perf_counter()
    if method == "block-descent":
        from inference.fit.block_descent import fit
        res = fit(table, params, seed=seed, progress=progress, **kwargs)
        counts = res.counts
    else:
        from inference.fit.svi import fit_svi
        res = fit_svi(table, params, method=method, seed=seed, use_all=use_all, progress=progress, **kwargs)
        counts = res.record["counts"]
    fitted = res.params
    J = scale_classes if scale_classes is not None else (params.n_scales if params is not None else 1)
    if int(J) > 1:
        sf = fit_scale_classes(table, fitted, int(J))
        fitted = sf.params.replace(extra={**fitted.extra, "scale_classes": sf.record})
    seconds = time.perf_counter() - t0
    return RouteFit(fitted, method, seconds, int(counts["pedestrians_used"]), int(counts["pedestrians_total"]),
                    use_all, res)
