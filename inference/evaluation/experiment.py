"""The evaluation workflow behind ``osp-pyro evaluate``: parameters (a preset, a file, or fitted here by
leave-clips-out cross-validation), every method on the same windows, the paired comparison and the headroom
study, returned as DataFrames (the CLI only prints and writes them)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch

from inference.baselines import tune
from inference.evaluation.crossval import (
    adapt_plan,
    clip_weights,
    crossval_params,
    cv_folds,
    evaluate_crossval,
    fold_summary,
    folds,
    scene_adapt_plan,
    scene_folds,
)
from inference.evaluation.evaluate import compare, evaluate
from inference.evaluation.headroom import fold_of, headroom
from inference.evaluation.methods import check_model_parts, check_options, fitted_parts
from inference.evaluation.metrics import HDR_LEVELS, hdr_coverage
from inference.evaluation.subsets import subset_mask
from inference.fit import (
    DEFAULT_FIT_METHOD,
    DEFAULT_FREE_STEPS,
    DEFAULT_PREFERRED_SPEED,
    DEFAULT_TRANSIENT,
    DEFAULT_TRANSIENT_AXES,
)
from inference.types import HORIZON_STEPS, PredictConfig
from osp_pyro.data import Windows
from osp_pyro.params import get_params
from osp_pyro.place import for_sites, population_of

# cv:scene fits the place level: a scored scene type is predicted as an unseen place of the population, whose spread
# the training clips give (osp_pyro.place); measured better calibrated there than the route's table alone
SCENE_PLACES = True


@dataclass(frozen=True)
class ParamsSpec:
    """What ``--params`` asks for: a preset / JSON file (``source``), parameters fitted here by cross-validation
    (``cv``: ``cv:K`` leave-clips-out folds or ``cv:scene`` leave-scene-type-out), or adapted here to the data's
    place (``adapt``: ``adapt:P.json`` keeps P's population, ``cv:scene-adapt`` fits it on the other scene type;
    ``inference.evaluation.crossval.adapt_plan``)."""
    source: str | None
    cv: str | None = None
    adapt: str | None = None

    @classmethod
    def parse(cls, spec: str | None) -> ParamsSpec:
        if spec is not None and spec.startswith("adapt:"):
            if not spec[6:]:
                raise ValueError("adapt: needs a parameter file with a population: --params adapt:P.json")
            return cls(None, None, spec[6:])
        if spec == "cv:scene-adapt":
            return cls(None, None, spec)
        if spec is None or not spec.startswith("cv:"):
            return cls(spec)
        kind = spec[3:]
        if kind != "scene" and (not kind.isdigit() or int(kind) < 2):
            raise ValueError(f"unknown cross-validation spec {spec!r}: expected cv:K with K >= 2 folds of clips "
                             "(e.g. cv:4), cv:scene (leave one scene type out), cv:scene-adapt or adapt:P.json")
        return cls(None, spec)

    @property
    def fitted_here(self) -> bool:
        return self.cv is not None or self.adapt is not None


@dataclass(frozen=True)
class FitSettings:
    """How the folds' parameters are fitted (only with ``cv:K``)."""
    method: str = DEFAULT_FIT_METHOD
    use_all: bool = False
    options: dict = field(default_factory=dict)


@dataclass
class ExperimentResult:
    results: pd.DataFrame                     # inference.evaluation.evaluate.CSV_COLUMNS (+ fit columns with cv:K)
    folds: pd.DataFrame | None = None         # one row per fold's fit (cv:K)
    comparison: pd.DataFrame | None = None    # compare(A, B) for each B: paired gaps with clip-bootstrap intervals
    coverage: pd.DataFrame | None = None      # coverage_table: HDR coverage per method, subset, horizon and level
    headroom: pd.DataFrame | None = None      # headroom(METHOD)
    clips: pd.DataFrame | None = None         # clip_table: energy and coverage per method, clip and horizon
    notes: list[str] = field(default_factory=list)   # what was chosen on the way (tuned baselines, scoring subset)


def check_request(spec: ParamsSpec, table: pd.DataFrame, windows: Windows, methods: list[str],
                  config: PredictConfig, fit: FitSettings, compare_pair, headroom_of) -> tuple:
    """Everything ``run_experiment`` can refuse, before any fit: the options, the spec, the compare pair, the
    parameters' dt and population. Returns (the given parameters or None, the parameters to adapt or None)."""
    check_options(methods, config.options, config.paper_compat)
    if compare_pair and (len(compare_pair) < 2 or not set(compare_pair) <= set(methods)):
        raise ValueError(f"--compare needs two or more of the --method names (A,B[,C..]: A against each), got "
                         f"{','.join(compare_pair)!r}")
    if headroom_of and headroom_of not in methods:
        raise ValueError(f"--headroom needs one of the --method names, got {headroom_of!r}")
    if not (spec.cv or spec.adapt == "cv:scene-adapt") and fit != FitSettings():
        raise ValueError("--fit-method, --use-all and --fit-options need --params cv:K or cv:scene-adapt "
                         "(parameters fitted here)")
    params_given = get_params(spec.source) if spec.source else None
    adapt_from = get_params(spec.adapt) if spec.adapt and spec.adapt != "cv:scene-adapt" else None
    if adapt_from is not None:
        adapt_from.check_dt(windows.dt, "the data")
        if population_of(adapt_from) is None:
            raise ValueError(f"--params adapt:{spec.adapt}: these parameters have no population (an older file, or "
                             "fitted with --no-places); fit them again with `osp-pyro fit`")
    if spec.adapt == "cv:scene-adapt":
        scene_folds(table["clip"].unique())          # two scene types, or a clear error before any fit
    if params_given is not None:
        params_given.check_dt(windows.dt, "the data")
        # a file with a population predicts a place it never saw as the population's new place (osp_pyro.place)
        params_given = for_sites(params_given, windows.sites)
    # parameters with transients or damped free steps (given, adapted from, or the folds' fit options) for a method
    # without them
    given = params_given if params_given is not None else adapt_from
    opts = {"transient": DEFAULT_TRANSIENT, "free_steps": DEFAULT_FREE_STEPS,
            "preferred_speed": DEFAULT_PREFERRED_SPEED, "transient_axes": DEFAULT_TRANSIENT_AXES, **fit.options}
    parts = given.parts if given is not None else (fitted_parts(opts) if spec.fitted_here else set())
    check_model_parts(methods, parts, config.paper_compat)
    return params_given, adapt_from


def run_experiment(table: pd.DataFrame, windows: Windows, methods: list[str], params: str | None,
                   config: PredictConfig, subsets: list[str], *, fit: FitSettings = FitSettings(),
                   every: int = 1, compare_pair: tuple[str, str] | None = None, headroom_of: str | None = None,
                   chunk_size: int = 2048, progress: bool = False, runner=None,
                   coverage: bool = False, by_clip: bool = False) -> ExperimentResult:
    """Score ``methods`` on ``windows`` (every ``every``-th) of ``table``; see the module docstring.

    ``runner``: how each method's windows are predicted and scored, called as ``evaluate.run_method`` (the
    default); ``inference.evaluation.distributed.ShardedRunner`` runs them on a Dask cluster. ``coverage``: also
    the HDR coverage of every method at nominal levels 0.05..0.99 (``coverage_table``), for calibration curves.
    ``by_clip``: also every method's energy and coverage on each clip's windows alone (``clip_table``).

    Everything that can be refused is checked before any fit: the options, the spec, the compare pair."""
    spec = ParamsSpec.parse(params)
    params_given, adapt_from = check_request(spec, table, windows, methods, config, fit, compare_pair, headroom_of)
    notes = []
    all_windows = windows
    if every > 1:
        # every N-th pedestrian-window is scored (the fits still see every track of their training clips)
        windows = windows.select(torch.arange(0, len(windows), every))
        notes.append(f"scoring every {every}th pedestrian-window: {len(windows)}")
    per_window = {} if compare_pair or headroom_of or coverage or by_clip else None
    # The fits' folds (cv:K: clip folds balanced on all windows; cv:scene: one per scene type), and the headroom
    # learners' (clip folds: cv:K's, else four balanced ones: two scene types are too few to train and stop on)
    fold_list = cv_folds(spec.cv, table, all_windows, config.seed) if spec.cv else None
    headroom_folds = (fold_list if spec.cv and spec.cv != "cv:scene" else
                      folds(clip_weights(table, all_windows), 4, config.seed)) if headroom_of else None
    fsum = None
    if spec.fitted_here:
        # Every window is predicted with parameters fitted on the other folds' clips (or adapted on another fold's
        # clips), and the baselines' own m / sigma_v / spreads are chosen per fold on those clips too
        # (crossval.fold_config).
        fold_list, params_by_clip, tune_clips = fold_plan(spec, table, all_windows, fold_list, adapt_from, fit,
                                                          config.seed, progress)
        fsum = fold_summary(params_by_clip)
        params_used = next(iter(params_by_clip.values()))   # the subsets' geometry settings (the same in every fold)
        df = evaluate_crossval(table, windows, methods, len(fold_list), config, subsets, seed=config.seed,
                               chunk_size=chunk_size, progress=progress, params_by_clip=params_by_clip,
                               fold_list=fold_list, per_window=per_window, runner=runner, tune_clips=tune_clips)
        # trailing columns only (the CSV_COLUMNS stay first): the fits behind the rows
        df = df.assign(fit_method=fit.method + ("+all" if fit.use_all else ""),
                       fit_seconds=round(float(fsum["fit_seconds"].sum()), 3),
                       fit_pedestrians_used=float(fsum["pedestrians_used"].mean()),
                       fit_pedestrians_total=float(fsum["pedestrians_total"].mean()))
    else:
        random_walk = {"kalman-cv", "cv-gauss", "cv-recent-gauss"} & set(methods)
        if random_walk and "sigma_v" not in config.options:
            # One ML sigma_v from the observed frames of all windows (no future frame), so it does not depend on
            # chunks; the Gaussian baselines' spread comes from it too (baselines.gauss_sigma). cv-recent keeps
            # its default m here: choosing m, or fitting a spread to the errors, would use these windows' futures.
            config = tune("kalman-cv", windows, config)
            notes.append(f"{', '.join(sorted(random_walk))}: sigma_v = {config.options['sigma_v']:.4f} m/s per "
                         f"step (ML on the observed frames)")
        params_used = params_given
        df = evaluate(windows, methods, params_used, config, subsets=subsets, chunk_size=chunk_size,
                      progress=progress, per_window=per_window, runner=runner)
    result = ExperimentResult(df, fsum, notes=notes)
    if per_window is not None:
        masks = {s: subset_mask(windows, s, params_used) for s in subsets}    # once, for compare and headroom
        if compare_pair:
            a = compare_pair[0]
            result.comparison = pd.concat([compare(per_window, a, b, windows, masks, seed=config.seed)
                                           for b in compare_pair[1:]], ignore_index=True)
        if coverage:
            result.coverage = coverage_table(per_window, masks, windows.dt)
        if by_clip:
            result.clips = clip_table(per_window, windows.index["clip"].to_numpy(), windows.sites, windows.dt)
        if headroom_of:
            result.headroom = headroom(windows, per_window[headroom_of].mean_pred,
                                       fold_of(windows, headroom_folds), masks, seed=config.seed)
    return result


def fold_plan(spec: ParamsSpec, table: pd.DataFrame, windows: Windows, fold_list, adapt_from, fit: FitSettings,
              seed: int, progress: bool):
    """(folds, clip -> parameters, the clips each fold's baselines are tuned on or None: the other folds') of a
    spec fitted here: cv:K / cv:scene (``crossval_params``), adapt:P.json (``adapt_plan``), cv:scene-adapt."""
    if spec.cv:
        # cv:scene scores a place no fit saw: its fits hold the place level, so that each scored type is predicted
        # as an unseen place (``SCENE_PLACES``; --fit-options '{"places": false}' for the route alone). cv:K scores
        # clips of the places its fits saw, with their own table: the population would go unused on DUT, and where
        # every clip is its own site (citr_dev) it would make each scored clip a new place ('{"places": true}').
        options = {"places": spec.cv == "cv:scene" and SCENE_PLACES, **fit.options}
        return fold_list, crossval_params(table, len(fold_list), fold_list=fold_list, seed=seed, progress=progress,
                                          fit_method=fit.method, use_all=fit.use_all, **options), None
    if adapt_from is not None:
        return adapt_plan(table, windows, adapt_from, seed=seed)
    return scene_adapt_plan(table, windows, seed=seed, progress=progress, fit_method=fit.method,
                            use_all=fit.use_all, **fit.options)


COVERAGE_LEVELS = tuple(round(0.05 * i, 2) for i in range(1, 20)) + (0.99,)


def coverage_table(per_window: dict, masks: dict, dt: float, levels=COVERAGE_LEVELS) -> pd.DataFrame:
    """Share of windows whose truth lies in each method's level-a HDR (per-window HDR mass <= a), per subset and
    horizon: columns method, subset, horizon_s, level, coverage, n. At a = 0.5, 0.9 it is the results' cov50, cov90."""
    rows = []
    for method, m in per_window.items():
        for subset, mask in masks.items():
            cover = hdr_coverage(m.hdr[mask], levels)                                        # [H, L]
            for h, step in enumerate(HORIZON_STEPS):
                rows += [{"method": method, "subset": subset, "horizon_s": round(step * dt, 6), "level": float(a),
                          "coverage": float(cover[h, i]), "n": int(mask.sum())} for i, a in enumerate(levels)]
    return pd.DataFrame(rows)



def clip_table(per_window: dict, clips, sites, dt: float) -> pd.DataFrame:
    """Every method's mean energy, cov50 and cov90 on each clip's windows alone (``clips``, ``sites`` [B], one per
    window): columns method, clip, site, horizon_s, n, energy, cov50, cov90. Why: a pooled coverage is a mixture
    of the clips' (a clip too narrow and one too wide pool to nominal; a clip holding most windows sets it)."""
    clips, sites = np.asarray(clips).astype(str), np.asarray(sites).astype(str)
    rows = []
    for method, m in per_window.items():
        for clip in sorted(set(clips)):
            idx = torch.from_numpy(np.flatnonzero(clips == clip))
            cover = hdr_coverage(m.hdr[idx], HDR_LEVELS)                                     # [H, 2]
            energy = m.energy[idx].double().mean(0)                                          # [H]
            rows += [{"method": method, "clip": clip, "site": sites[int(idx[0])], "horizon_s": round(step * dt, 6),
                      "n": len(idx), "energy": float(energy[h]),
                      **{f"cov{round(100 * a)}": float(cover[h, i]) for i, a in enumerate(HDR_LEVELS)}}
                     for h, step in enumerate(HORIZON_STEPS)]
    return pd.DataFrame(rows)
