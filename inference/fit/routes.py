"""One entry point for the three ways of fitting (u, beta, sigma_v): ``block-descent``, ``svi-map``, ``svi-normal``.

``fit_route(table, method, clips=...)`` fits on the whole tracks of ``clips`` by ``inference.fit.block_descent.fit``
(the paper's block descent) or ``inference.fit.svi.fit_svi`` (Pyro SVI, r and q enumerated), both on the same data
preparation (``inference.fit.tracks``: ``make_tracks`` / ``estimate_candidates`` / ``exclusions`` / ``smooth``), and reports the
wall-clock seconds and how many pedestrians the route could use. ``use_all`` (SVI only) also keeps the
pedestrians with several candidate vehicles at some step, which the pseudo-likelihood must drop: the block
descent cannot use them, so asking for it is an error rather than a silent no-op.

Then the scale class of the desired-velocity random walk (``OSPParams.velocity_scales``, ``future_scales``,
``scale_probs``, and ``sigma_v`` and ``sigma_x`` with them) is fitted on the same clips by
``inference.fit.scales.fit_scale_classes`` (the composite predictive likelihood at 1..5 s under q = 1): J = ``scale_classes`` free-step sds, each paired with one of
``past_classes`` P observed-window sds (P J classes with a joint prior; ``past_classes=None``: J classes whose
free-step sd is their observed one), by default J = ``DEFAULT_CLASSES`` (4) and P = ``DEFAULT_PAST_CLASSES`` (2),
or J = 1 when the given ``params`` have one class. J = 1 skips the step and keeps the paper's single random walk
(``osp-pyro fit --scale-classes 1``, ``evaluate --params cv:K --fit-options '{"scale_classes": 1}'``).
Why classes: one Gaussian random walk is too wide in the core of the 1..5 s errors and too narrow in their
tails (its 50 % regions held the truth in 71-75 % of DUT windows); the class mixture is the model's own account of
calm and manoeuvring windows, and 2 x 4 pairs with the vehicle-ahead prior are the table measured calibrated best under cv:4 (docs/results, the
predictive distribution). With ``ahead_prior`` (the default) the classes' prior has a second table for the
windows with a vehicle ahead (``OSPParams.ahead_scale_probs``). When that step moves sigma_x
(``fit_sigma_x``), the route fits u and beta once more at the new sigma_x (``refit``): measured on DUT, u and beta
fitted at the paper's 0.05 m and predicted with a fitted 0.02 m made the vehicles hurt the predictive.

By default (``DEFAULT_PLACES``) the route then fits the place level's population (``inference.fit.place``) and adds
it to the parameters, whose own table is unchanged: what ``osp-pyro adapt`` and a place the fit never saw need
(``osp_pyro.place.for_sites``). ``ahead_rule`` ``"auto"`` (``DEFAULT_AHEAD_RULE``) fits the classes under both
rules of what a vehicle ahead is and keeps the lower training loss (``class_step``): on DUT and on each of its
cv:4 folds that is the candidate rule, so its fits are those of that rule.

Used by the leave-clips-out cross-validation (``inference.evaluation.crossval.crossval_params(fit_method=...)``,
``osp-pyro evaluate --params cv:4 --fit-method ...``) and by ``inference.evaluation.recovery``. The route names
are ``inference.fit.FIT_METHODS``.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import pandas as pd

from inference.fit import (
    DEFAULT_AHEAD_RULE,
    DEFAULT_CLASSES,
    DEFAULT_FIT_METHOD,
    DEFAULT_FREE_STEPS,
    DEFAULT_INLINE_PRIOR,
    DEFAULT_PAST_CLASSES,
    DEFAULT_PLACES,
    DEFAULT_PREFERRED_SPEED,
    DEFAULT_TRANSIENT,
    DEFAULT_TRANSIENT_AXES,
    DEFAULT_YIELD_FORM,
    FIT_METHODS,
    FREE_STEPS,
    TRANSIENT_AXES,
    YIELD_FORMS,
)
from inference.fit.scales import ScaleFit, class_step, class_step_rules, fit_scale_classes  # noqa: F401
from inference.util.threads import torch_threads
from osp_pyro.data import select_clips
from osp_pyro.params import OSPParams

log = logging.getLogger(__name__)        # the CLI shows these lines on stderr


@dataclass
class RouteFit:
    params: OSPParams
    method: str
    seconds: float                # wall clock of the whole fit, data preparation included
    pedestrians_used: int
    pedestrians_total: int
    use_all: bool
    result: object                # the route's own result (block_descent.FitResult or svi.SVIResult)


def fit_route(table: pd.DataFrame, method: str = DEFAULT_FIT_METHOD, params: OSPParams | None = None, *,
              clips=None, seed: int = 0, use_all: bool = False, progress: bool = False,
              scale_classes: int | None = None, past_classes: int | None = DEFAULT_PAST_CLASSES,
              fit_sigma_x: bool = True, refit: bool = True, ahead_prior: bool = True, places: bool = DEFAULT_PLACES,
              transient: bool = DEFAULT_TRANSIENT, ahead_rule: str | None = DEFAULT_AHEAD_RULE,
              free_steps: str = DEFAULT_FREE_STEPS, preferred_speed: bool = DEFAULT_PREFERRED_SPEED,
              yield_form: str = DEFAULT_YIELD_FORM, inline_prior: bool = DEFAULT_INLINE_PRIOR,
              transient_axes: str = DEFAULT_TRANSIENT_AXES, transient_free_decay: bool = False,
              adapt_clip_spread: bool = False, adapt_ahead_rule: str | None = None, **kwargs) -> RouteFit:
    """Fit by ``method`` on ``clips`` (default: all clips of ``table``), then the scale classes and sigma_x
    (``fit_sigma_x``) and, with ``ahead_prior``, their prior where a vehicle is ahead; then, with ``refit`` and a
    new sigma_x, u and beta again (module docstring); with ``places`` (and J > 1) the place level's population
    (``inference.fit.place.fit_population``: the parameters keep their own table and hold the population too);
    ``ahead_rule``
    (``scale_classes``: ``"toward"``, ``"near"`` or ``"auto"``; None: the one ``params`` has) says what the classes'
    second prior table calls a vehicle ahead; ``free_steps`` (``FREE_STEPS``): ``"damped"`` fits the free steps' damping
    ``free_rho`` with the classes (J > 1), ``"walk"`` keeps the random walk; ``preferred_speed`` fits the free steps'
    drift toward a preferred speed with the classes (``OSPParams.preferred_speed``, J > 1); ``yield_form``
    (``YIELD_FORMS``) ``"none"`` sets f_u = 1 after the fit (``without_yield``); ``inline_prior`` (with
    ``ahead_prior``) gives the classes a third prior table for a vehicle ahead along the walking line
    (``OSPParams.inline_scale_probs``; no place level then); ``transient_axes`` (``TRANSIENT_AXES``) ``"heading"``
    fits the transient anisotropic in the observed heading's frame (``OSPParams.transient_along``; needs a transient
    and J > 1; no place level then, whose closed form is isotropic); ``transient_free_decay`` fits the class
    transients' own decay on the free steps (``OSPParams.class_transient_free_rhos``; needs transient ``"class"``);
    ``adapt_clip_spread`` (needs ``places``) records in ``extra`` that ``inference.fit.place.adapt`` integrates a new
    clip over the spread of the place's clips (``refit_place(clip_spread=True)``), ``adapt_ahead_rule`` (e.g.
    ``"auto-scene"``; needs ``places``) the rule its refit chooses the vehicle context by
    (``refit_place(ahead_rule=...)``; ``ahead_rule`` ``"auto-scene"`` with ``places`` implies it); ``kwargs`` go to
    the route's function."""
    if method not in FIT_METHODS:
        raise ValueError(f"unknown fit method {method!r}; expected one of {', '.join(FIT_METHODS)}")
    if use_all and method == "block-descent":
        raise ValueError("use_all needs an SVI route: the block descent's pseudo-likelihood cannot use pedestrians "
                         "with several candidate vehicles at a step")
    if free_steps not in FREE_STEPS:
        raise ValueError(f"free_steps must be one of {list(FREE_STEPS)}, got {free_steps!r}")
    if yield_form not in YIELD_FORMS:
        raise ValueError(f"yield_form must be one of {list(YIELD_FORMS)}, got {yield_form!r}")
    if transient_axes not in TRANSIENT_AXES:
        raise ValueError(f"transient_axes must be one of {list(TRANSIENT_AXES)}, got {transient_axes!r}")
    if transient_axes == "heading" and not transient:
        raise ValueError("transient_axes 'heading' needs a transient (transient 'shared' or 'class')")
    if transient_free_decay and transient != "class":
        raise ValueError("transient_free_decay needs class transients (transient 'class')")
    if (adapt_clip_spread or adapt_ahead_rule) and not places:      # refused before the fit, not after it
        raise ValueError("adapt_clip_spread and adapt_ahead_rule are options of adapt, which needs the place "
                         "level (places)")
    if adapt_ahead_rule is not None:
        class_step_rules(adapt_ahead_rule)
    table = select_clips(table, clips)
    # one torch thread unless told (the routes' own default): the scale step's many small operations on 2 shared
    # threads took minutes where one thread takes seconds
    with torch_threads(kwargs.get("threads", 1)):
        rf = _fit_route(table, method, params, seed=seed, use_all=use_all, progress=progress,
                        scale_classes=scale_classes, past_classes=past_classes, fit_sigma_x=fit_sigma_x,
                        refit=refit, ahead_prior=ahead_prior, transient=transient, ahead_rule=ahead_rule,
                        damped=free_steps == "damped", preferred=bool(preferred_speed), inline=bool(inline_prior),
                        axes=transient_axes, free_decay=bool(transient_free_decay), **kwargs)
        if yield_form == "none":
            rf = replace(rf, params=without_yield(rf.params))
        if places and rf.params.n_scales > 1:      # the place level on top of the classes (inference.fit.place)
            rf = with_population(rf, table, seed)
        if ahead_rule == "auto-scene" and places and adapt_ahead_rule is None:
            adapt_ahead_rule = ahead_rule      # the file's adaptation chooses its place's rule as this fit chose its own
        options = {k: v for k, v in (("clip_spread", bool(adapt_clip_spread)), ("ahead_rule", adapt_ahead_rule)) if v}
        if options:                 # only when asked: a default fit's file is unchanged
            from inference.fit.place import ADAPT_OPTIONS
            p = rf.params
            rf = replace(rf, params=p.replace(extra={**p.extra, ADAPT_OPTIONS: options}))
        return rf


def without_yield(params: OSPParams) -> OSPParams:
    """``params`` with f_u = 1 at every node: a yield no longer changes the step (the fitted u kept in ``extra``)."""
    return params.replace(u=(1.0,) * params.n_u, extra={**params.extra, "yield_form": "none", "fitted_u": list(params.u)})


def with_population(rf: RouteFit, table: pd.DataFrame, seed: int) -> RouteFit:
    """``rf`` with the place level's population (``inference.fit.place.fit_population``); if its fit diverges (a
    degenerate class table, e.g. noise-free tracks), the route's fit without it, said in a warning and in
    ``extra["population_fit"]["skipped"]`` (``osp-pyro adapt`` then refuses the file, naming the reason)."""
    from inference.fit.place import PlaceFitError, fit_population
    t0 = time.perf_counter()
    try:
        params = fit_population(table, rf.params, seed=seed).params
    except PlaceFitError as e:
        log.warning(f"no population fitted: {e}")
        params = rf.params.replace(extra={**rf.params.extra, "population_fit": {"skipped": str(e)}})
    return replace(rf, params=params, seconds=rf.seconds + time.perf_counter() - t0)


def _fit_route(table: pd.DataFrame, method: str, params: OSPParams | None, *, seed: int, use_all: bool,
               progress: bool, scale_classes: int | None, past_classes: int | None, fit_sigma_x: bool, refit: bool,
               ahead_prior: bool, transient: bool = False, ahead_rule: str | None = None, damped: bool = False,
               preferred: bool = False, inline: bool = False, axes: str = DEFAULT_TRANSIENT_AXES,
               free_decay: bool = False, **kwargs) -> RouteFit:
    t0 = time.perf_counter()

    def route(start: OSPParams | None):
        if method == "block-descent":
            from inference.fit.block_descent import fit
            res = fit(table, start, seed=seed, progress=progress, **kwargs)
            return res, res.counts
        from inference.fit.svi import fit_svi
        res = fit_svi(table, start, method=method, seed=seed, use_all=use_all, progress=progress, **kwargs)
        return res, res.record["counts"]

    J = scale_classes if scale_classes is not None else (
        1 if params is not None and params.n_scales == 1 else DEFAULT_CLASSES)
    if damped and int(J) == 1:     # the damping is fitted by the class step, which J = 1 skips
        raise ValueError("free_steps 'damped' is fitted with the scale classes: it needs scale_classes > 1")
    if preferred and int(J) == 1:  # the same for the drift
        raise ValueError("preferred_speed is fitted with the scale classes: it needs scale_classes > 1")
    if axes == "heading" and int(J) == 1:     # and for the transient's axes
        raise ValueError("transient_axes 'heading' is fitted with the scale classes: it needs scale_classes > 1")
    one_class = None if params is None else params.single_walk()
    if int(J) > 1 and _first_fit_unused(method, kwargs):
        return _scales_then_fit(table, method, one_class or OSPParams(), int(J), t0, seed=seed, use_all=use_all,
                                progress=progress, past_classes=past_classes, fit_sigma_x=fit_sigma_x, refit=refit,
                                ahead_prior=ahead_prior, transient=transient, ahead_rule=ahead_rule, damped=damped,
                                preferred=preferred, inline=inline, axes=axes, free_decay=free_decay, **kwargs)
    res, counts = route(one_class)
    fitted = res.params
    if int(J) > 1:
        sf = class_step(table, fitted, int(J), ahead_rule, past_classes=past_classes, fit_sigma_x=fit_sigma_x,
                           ahead_prior=ahead_prior, transient=transient, damped=damped, preferred=preferred,
                           inline=inline, axes=axes, free_decay=free_decay)
        record = sf.record
        if refit and sf.params.sigma_x != fitted.sigma_x:
            # u and beta are fitted again at the observation noise the predictions will use: the yield evidence
            # of an observed step is a difference of its Gaussians (sigma_x), so u, beta fitted at another one
            # mistake noise for yielding or miss it.
            res, counts = route(fitted.replace(sigma_x=sf.params.sigma_x))
            record = {**record, "route_refitted_at_sigma_x": sf.params.sigma_x}
        fitted = sf.params.replace(u=res.params.u, beta=res.params.beta,
                                   extra={**res.params.extra, "scale_classes": record})
    seconds = time.perf_counter() - t0
    return RouteFit(fitted, method, seconds, int(counts["pedestrians_used"]), int(counts["pedestrians_total"]),
                    use_all, res)


def _first_fit_unused(method: str, kwargs: dict) -> bool:
    """Whether the route's first fit (before the scale classes) only supplies the scale step's starting sigma_v: an
    SVI route whose sigma_v is the data preparation's Kalman ML one and whose u, beta start neutral, so that the
    fit at the new sigma_x does not depend on the first one. Then ``_scales_then_fit`` skips it."""
    return (method != "block-descent" and not kwargs.get("learn_sigma_v")
            and isinstance(kwargs.get("init", "neutral"), str) and kwargs.get("init", "neutral") == "neutral")


def _scales_then_fit(table: pd.DataFrame, method: str, start: OSPParams, J: int, t0: float, *, seed: int,
                     use_all: bool, progress: bool, past_classes, fit_sigma_x: bool, refit: bool, ahead_prior: bool,
                     transient: bool = False, ahead_rule: str | None = None, damped: bool = False,
                     preferred: bool = False, inline: bool = False, axes: str = DEFAULT_TRANSIENT_AXES,
                     free_decay: bool = False, **kwargs) -> RouteFit:
    """The scale classes from the data preparation's sigma_v, then the one SVI fit whose u, beta are kept (at the
    scale step's sigma_x with ``refit``): the same result as fitting, fitting the classes and refitting, without
    the first fit, whose u and beta would be replaced (``_first_fit_unused``)."""
    from inference.fit.steps import prepare_data
    from inference.fit.svi import fit_svi
    prep = {k: kwargs[k] for k in ("latent_v", "segment_length") if k in kwargs}
    data = kwargs.pop("data", None) or prepare_data(table, start, use_all=use_all, **prep)
    sf = class_step(table, start.replace(sigma_v=data.sigma_v), J, ahead_rule, past_classes=past_classes,
                       fit_sigma_x=fit_sigma_x, ahead_prior=ahead_prior, transient=transient, damped=damped,
                       preferred=preferred, inline=inline, axes=axes, free_decay=free_decay)
    record = sf.record
    again = refit and sf.params.sigma_x != start.sigma_x
    if again:       # u, beta at the noise the predictions use (see fit_route)
        record = {**record, "route_refitted_at_sigma_x": sf.params.sigma_x}
        start = start.replace(sigma_x=sf.params.sigma_x)
        data = prepare_data(table, start, use_all=use_all, tracks=data.training, **prep)    # smoothed at sigma_x
    res = fit_svi(table, start, method=method, seed=seed, use_all=use_all, progress=progress, data=data, **kwargs)
    fitted = sf.params.replace(u=res.params.u, beta=res.params.beta, source=res.params.source,
                               extra={**res.params.extra, "scale_classes": record})
    counts = res.record["counts"]
    return RouteFit(fitted, method, time.perf_counter() - t0, int(counts["pedestrians_used"]),
                    int(counts["pedestrians_total"]), use_all, res)
