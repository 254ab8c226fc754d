"""Leave-clips-out cross-validation: parameters fitted on other clips, scored on the held-out clips' windows.

Fold assignment (``folds``)
---------------------------
Grouped by clip: every clip is in exactly one test fold, so no pedestrian, vehicle or frame of a test clip is
ever seen by the fit that scores it (windows of one clip overlap heavily and share pedestrians: splitting
windows would leak). Folds are balanced by the number of pedestrian-windows (the unit every metric averages
over) with the longest-processing-time rule: clips in decreasing order of pedestrian-windows, each to the fold
with the fewest so far (ties: the lower fold). ``seed`` shuffles the clips before that (stable) sort, so it
only breaks ties between clips of equal size, and then permutes the fold labels; the assignment is a pure
function of (clips, weights, k, seed). On the 10 Hz DUT copy one clip (roundabout_03) holds 57 % of
the pedestrian-windows (39,548 of 69,909), so with k = 4 it is a fold on its own: balance is limited by the
largest clip.

Leave-scene-type-out (``scene_folds``): one fold per scene type, the clip name without its trailing number
(``intersection_05`` -> ``intersection``), so every type is predicted with parameters fitted on the other
types' clips only (DUT: intersection clips fitted on the roundabouts, and the reverse). ``cv_folds`` reads the
``--params`` spec: ``cv:K`` (K >= 2) or ``cv:scene``.

``crossval_params(table, k)`` fits once per fold on the other folds' clips (whole tracks of those clips; by
``inference.fit.block_descent.fit``, or with ``fit_method="svi-map"|"svi-normal"`` by ``inference.fit.svi.fit_svi``, via
``inference.fit.routes.fit_route``) and returns the parameters to use for every clip. ``evaluate_crossval`` runs each
method per fold on the held-out windows with that fold's parameters (``inference.evaluation.evaluate.run_method``),
pools the per-window metrics of all folds back into the original window order and summarises them exactly as
``inference.evaluation.evaluate.evaluate`` does (same columns, same subsets). A baseline's own tuned quantity (cv-recent's
``m``, kalman-cv's ``sigma_v``: ``inference.baselines.tune``) is chosen per fold on the training clips' windows
(``fold_config``), logged, and kept in ``DataFrame.attrs["tuned"]``.

Places (``osp_pyro.place``): when a fold's fit holds a population (``cv:scene`` by default,
``inference.evaluation.experiment.SCENE_PLACES``; else ``--fit-options '{"places": true}'``), each held-out clip is predicted at its site
(``Windows.sites``): with the fit's own table if the fit has seen the site, else as an unseen place
(``osp_pyro.place.for_sites``). Adaptation
(``adapt_plan``: ``--params adapt:P.json``; ``scene_adapt_plan``: ``--params cv:scene-adapt``): the clips to score
are cut into 4 folds as ``cv:4`` cuts them; fold f is scored with the population adapted (``inference.fit.place.adapt``: by
default the place's own class table fitted there) on the clips of fold (f + 1) mod 4, and the baselines' spreads are tuned on those same clips (never on a scored one).
"""
from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np
import pandas as pd
import torch

from inference.evaluation.evaluate import CSV_COLUMNS, check_results, run_method
from inference.evaluation.methods import check_options
from inference.evaluation.metrics import concat_metrics, select_metrics, summarize
from inference.evaluation.subsets import subset_mask
from inference.fit import DEFAULT_FIT_METHOD
from inference.types import PredictConfig
from osp_pyro.data import Windows, make_windows
from osp_pyro.data.table import default_site
from osp_pyro.params import OSPParams
from osp_pyro.place import for_sites, population_of

log = logging.getLogger(__name__)        # the CLI shows these lines on stderr


def clip_weights(table: pd.DataFrame | None = None, windows: Windows | None = None) -> pd.Series:
    """Pedestrian-windows per clip (every clip of ``table`` listed, 0 if it has no window)."""
    if windows is None:
        if table is None:
            raise ValueError("clip_weights needs a table or windows")
        windows = make_windows(table)
    w = windows.index.groupby("clip").size()
    if table is not None:
        w = w.reindex(sorted(table["clip"].unique()), fill_value=0)
    return w.astype(int)


def folds(clips, k: int = 4, seed: int = 0, weights=None) -> list[list[str]]:
    """``k`` lists of clip names (see the module docstring); every clip in exactly one.

    ``clips``: a mapping / ``pd.Series`` clip -> number of pedestrian-windows, a ``Windows`` object, or a
    sequence of names (with ``weights`` a matching sequence or mapping; default 1 each).
    """
    if isinstance(clips, Windows):
        clips = clip_weights(windows=clips)
    if isinstance(clips, (Mapping, pd.Series)):
        names = [str(c) for c in clips.keys()]
        w = [float(clips[c]) for c in clips.keys()]
    else:
        names = [str(c) for c in clips]
        if weights is None:
            w = [1.0] * len(names)
        elif isinstance(weights, (Mapping, pd.Series)):
            w = [float(weights[c]) for c in names]
        else:
            w = [float(x) for x in weights]
    if len(set(names)) != len(names):
        raise ValueError("folds: clip names must be unique")
    if len(w) != len(names):
        raise ValueError("folds: weights must match the clips")
    if not 1 <= k <= len(names):
        raise ValueError(f"folds: k = {k} must be between 1 and the number of clips ({len(names)})")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(names))
    order = sorted(order, key=lambda i: -w[i])               # stable: ties keep the shuffled order
    load = [0.0] * k
    out: list[list[str]] = [[] for _ in range(k)]
    for i in order:
        j = min(range(k), key=lambda f: (load[f], f))
        out[j].append(names[i])
        load[j] += w[i]
    perm = rng.permutation(k)
    return [sorted(out[j]) for j in perm]


def scene_type(clip: str) -> str:
    """The scene type of a clip: its name without a trailing ``_<number>`` (``roundabout_03`` -> ``roundabout``)."""
    head, _, tail = str(clip).rpartition("_")
    return head if head and tail.isdigit() else str(clip)


def scene_folds(clips) -> list[list[str]]:
    """One fold per scene type (sorted by type), each the sorted clips of that type; needs two types or more."""
    by_type: dict[str, list[str]] = {}
    for c in sorted(str(c) for c in clips):
        by_type.setdefault(scene_type(c), []).append(c)
    if len(by_type) < 2:
        raise ValueError(f"cv:scene and cv:scene-adapt need clips of at least two scene types; found "
                         f"{sorted(by_type) or 'no clip'}")
    return [by_type[t] for t in sorted(by_type)]


def cv_folds(spec: str, table: pd.DataFrame, windows: Windows | None = None, seed: int = 0) -> list[list[str]]:
    """The folds of a ``--params`` spec: ``cv:K`` -> ``folds`` (K >= 2, balanced on ``windows``' clip weights),
    ``cv:scene`` -> ``scene_folds``; anything else is a ValueError naming the spec."""
    kind = spec[3:] if spec.startswith("cv:") else None
    if kind == "scene":
        return scene_folds(table["clip"].unique())
    if kind is None or not kind.isdigit() or int(kind) < 2:
        raise ValueError(f"unknown cross-validation spec {spec!r}: expected cv:K with K >= 2 folds of clips "
                         "(e.g. cv:4) or cv:scene (leave one scene type out)")
    return folds(clip_weights(table, windows), int(kind), seed)


def crossval_params(table: pd.DataFrame, k: int = 4, *, windows: Windows | None = None, seed: int = 0,
                    fold_list: list[list[str]] | None = None, progress: bool = False,
                    fit_method: str = DEFAULT_FIT_METHOD, use_all: bool = False, places: bool = False,
                    **fit_kwargs) -> dict[str, OSPParams]:
    """clip -> parameters fitted on the clips of the other folds, by ``fit_method`` (``inference.fit.routes``:
    ``block-descent`` = ``inference.fit.block_descent.fit``, ``svi-map`` / ``svi-normal`` = ``inference.fit.svi.fit_svi``,
    ``use_all`` for SVI; ``places``: with the place level, so that a clip at a site no training clip has is
    predicted as an unseen place); each fold's fit seconds and pedestrian counts go to ``extra["crossval"]``."""
    from inference.fit.routes import fit_route

    fold_list = fold_list or folds(clip_weights(table, windows), k, seed)
    all_clips = sorted(table["clip"].unique())
    out = {}
    for i, test in enumerate(fold_list):
        train = [c for c in all_clips if c not in set(test)]
        if not train:
            raise ValueError(f"fold {i} leaves no training clip")
        res = fit_route(table, fit_method, clips=train, progress=progress, seed=seed, use_all=use_all, places=places,
                        **fit_kwargs)
        p = res.params.replace(extra={**res.params.extra, "crossval": {
            "fold": i, "k": len(fold_list), "test_clips": list(test), "train_clips": train,
            "fit_method": fit_method, "use_all": use_all, "fit_seconds": round(res.seconds, 3),
            "pedestrians_used": res.pedestrians_used, "pedestrians_total": res.pedestrians_total}})
        sites, tables = clip_sites(table), {}          # one table per site of the fold (its windows one call)
        for c in test:
            out[c] = tables.setdefault(sites[c], for_sites(p, [sites[c]]))
    return out


def clip_sites(table: pd.DataFrame) -> dict[str, str]:
    """clip -> its site (the ``site`` column, else ``default_site``)."""
    if "site" in table.columns:
        return {str(c): str(s) for c, s in table.groupby("clip")["site"].first().items()}
    return {str(c): default_site(c) for c in table["clip"].unique()}


def _adapted(params: OSPParams, table: pd.DataFrame, test: list[str], adapt_clips: list[str], fold: int, k: int,
             seed: int) -> OSPParams:
    """``params`` adapted on ``adapt_clips`` (one new place), for scoring ``test``; the fold's record in extra."""
    from inference.fit.place import adapt
    from osp_pyro.data import select_clips
    res = adapt(params, select_clips(table, adapt_clips), seed=seed)
    return res.params.replace(extra={**res.params.extra, "crossval": {
        "fold": fold, "k": k, "test_clips": list(test), "train_clips": list(adapt_clips), "fit_method": "adapt",
        "use_all": False, "fit_seconds": res.seconds, "pedestrians_used": res.record["windows"],
        "pedestrians_total": res.record["windows"]}})


def adapt_plan(table: pd.DataFrame, windows: Windows, params: OSPParams, *, seed: int = 0, k: int = 4,
               fold_offset: int = 0) -> tuple[list[list[str]], dict, list[list[str]]]:
    """(folds, clip -> parameters, adaptation clips of each fold) of ``--params adapt:P``: the data's clips in ``k``
    folds (``folds``), fold f scored with ``params`` adapted on fold (f + 1) mod k (the baselines tuned there too)."""
    if population_of(params) is None:
        raise ValueError("adapt: needs parameters with a population (the place level): these have none (an older "
                         "file, or fitted with --no-places); fit them again with `osp-pyro fit`")
    fold_list = folds(clip_weights(table, windows), k, seed)
    by_clip, tune = {}, []
    for f, test in enumerate(fold_list):
        adapt_clips = fold_list[(f + 1) % k]
        p = _adapted(params, table, test, adapt_clips, fold_offset + f, k, seed)
        by_clip.update({c: p for c in test})
        tune.append(adapt_clips)
    return fold_list, by_clip, tune


def scene_adapt_plan(table: pd.DataFrame, windows: Windows, *, seed: int = 0, progress: bool = False,
                     fit_method: str = DEFAULT_FIT_METHOD, use_all: bool = False,
                     **fit_kwargs) -> tuple[list[list[str]], dict, list[list[str]]]:
    """``--params cv:scene-adapt``: for each scene type T the population fitted on the other types' clips, then
    ``adapt_plan`` on T's clips (4 folds of T's clips, adapt on fold f + 1, score fold f)."""
    from inference.fit.routes import fit_route
    from osp_pyro.data import select_clips
    by_type = scene_folds(table["clip"].unique())
    fold_list, by_clip, tune = [], {}, []
    for clips in by_type:
        others = [c for c in sorted(table["clip"].unique()) if c not in set(clips)]
        res = fit_route(table, fit_method, clips=others, progress=progress, seed=seed, use_all=use_all,
                        **{"places": True, **fit_kwargs})          # the population the scored type adapts
        sub = select_clips(table, clips)
        keep = np.flatnonzero(windows.index["clip"].isin(clips).to_numpy())
        f, b, t = adapt_plan(sub, windows.select(torch.from_numpy(keep)), res.params, seed=seed,
                             fold_offset=len(fold_list))
        fold_list += f
        by_clip.update(b)
        tune += t
    return fold_list, by_clip, tune


def fold_summary(params_by_clip: dict) -> pd.DataFrame:
    """One row per cross-validation fold (from the ``extra["crossval"]`` that ``crossval_params`` writes)."""
    seen, rows = set(), []
    for p in params_by_clip.values():
        cv = p.extra.get("crossval", {})
        if cv.get("fold") is None or cv["fold"] in seen:
            continue
        seen.add(cv["fold"])
        rows.append({"fold": cv["fold"], "fit_method": cv.get("fit_method"), "use_all": cv.get("use_all", False),
                     "fit_seconds": cv.get("fit_seconds"), "pedestrians_used": cv.get("pedestrians_used"),
                     "pedestrians_total": cv.get("pedestrians_total"), "train_clips": len(cv["train_clips"]),
                     "test_clips": len(cv["test_clips"])})
    return pd.DataFrame(rows).sort_values("fold").reset_index(drop=True)


def fold_config(method: str, windows: Windows, test_clips, config: PredictConfig, fold: int | None = None,
                verbose: bool = True, train_clips=None) -> PredictConfig:
    """``config`` with ``method``'s tuned options chosen on the windows of every clip *not* in ``test_clips`` (or,
    given, of ``train_clips``: the adaptation clips)."""
    from inference.baselines import TUNED, tune
    clip = windows.index["clip"]
    chosen = clip.isin(list(train_clips)) if train_clips is not None else ~clip.isin(list(test_clips))
    train = windows.select(torch.from_numpy(np.flatnonzero(chosen.to_numpy())))
    cfg = tune(method, train, config)
    keys = TUNED.get(method, ())
    if verbose and keys:
        told = []
        for key in keys:
            how = "given" if key in config.options else f"tuned on {len(train)} training pedestrian-windows"
            told.append(f"{key} = {_show(cfg.options[key])} ({how})")
        log.info(f"{method} fold {fold}: " + "; ".join(told))
    return cfg


def _show(value) -> str:
    """A tuned option for the log: a number, or a per-step list shown at the horizons 1..5 s."""
    if isinstance(value, (list, tuple)):
        from inference.types import HORIZON_STEPS
        at = [value[s - 1] for s in HORIZON_STEPS if s <= len(value)]
        return "[" + ", ".join(f"{v:.3g}" for v in at) + "] at 1..5 s"
    return f"{value:.6g}"


def evaluate_crossval(table: pd.DataFrame, windows: Windows, methods, k: int = 4,
                      config: PredictConfig = PredictConfig(), subsets=("all",), *, seed: int = 0,
                      chunk_size: int = 2048, progress: bool = False, params_by_clip: dict | None = None,
                      fold_list: list[list[str]] | None = None, per_window: dict | None = None,
                      runner=None, tune_clips: list[list[str]] | None = None, **fit_kwargs) -> pd.DataFrame:
    """Table-I-style metrics (columns ``inference.evaluation.evaluate.CSV_COLUMNS``) with leave-clips-out parameters.

    ``params_by_clip`` (from ``crossval_params``) may be given to reuse fits; otherwise they are fitted here.
    ``fold_list``: the folds of those fits (default ``folds`` of ``windows``' clip weights: give it when
    ``windows`` is a subset of the windows the folds were balanced on). ``per_window``: as for
    ``inference.evaluation.evaluate.evaluate``; ``runner``: as for ``evaluate`` (each fold's windows with one parameter set
    are one call). ``tune_clips``: per fold, the clips the baselines are tuned on (default: the other folds').
    """
    methods = [methods] if isinstance(methods, str) else list(methods)
    check_options(methods, config.options, config.paper_compat)
    fold_list = fold_list or folds(clip_weights(table, windows), k, seed)
    if params_by_clip is None:
        params_by_clip = crossval_params(table, k, fold_list=fold_list, seed=seed, progress=progress, **fit_kwargs)
    clip_of = windows.index["clip"].to_numpy()
    missing = sorted(set(clip_of) - set(params_by_clip))
    if missing:
        raise ValueError(f"no cross-validated parameters for clip(s) {missing}")
    # Subsets describe the windows, not the parameters: the fixed geometry settings are the same in every fold.
    masks = {s: subset_mask(windows, s, next(iter(params_by_clip.values()))) for s in subsets}
    rows, tuned = [], {}
    for name in methods:
        parts, order, seconds, deterministic = [], [], 0.0, True
        for i, test in enumerate(fold_list):
            idx = np.flatnonzero(np.isin(clip_of, test))
            if len(idx) == 0:
                continue
            cfg = fold_config(name, windows, test, config, i, train_clips=None if tune_clips is None else tune_clips[i])
            tuned.setdefault(name, {})[i] = {k: cfg.options[k] for k in cfg.options.keys() - config.options.keys()}
            groups: dict[int, list] = {}          # the fold's windows by parameter set (one per site)
            for j in idx:
                groups.setdefault(id(params_by_clip[clip_of[j]]), []).append(j)
            for members in groups.values():
                sel = np.asarray(members)
                res = (runner or run_method)(name, windows.select(torch.from_numpy(sel)), params_by_clip[clip_of[sel[0]]],
                                             cfg, chunk_size, progress)
                parts.append(res.metrics)
                order.append(sel)
                seconds += res.seconds
                deterministic &= res.deterministic
        pooled = concat_metrics(parts)
        inverse = torch.empty(len(windows), dtype=torch.long)
        inverse[torch.from_numpy(np.concatenate(order))] = torch.arange(len(windows))
        pooled = select_metrics(pooled, inverse)                 # back in window order
        if per_window is not None:
            per_window[name] = pooled
        for subset, mask in masks.items():
            if not mask.any():
                continue
            m = select_metrics(pooled, mask.nonzero().squeeze(-1))
            for row in summarize(m, dt=windows.dt, deterministic=deterministic):
                rows.append({"method": name, "subset": subset, **row, "seconds": round(seconds, 3)})
    df = check_results(pd.DataFrame(rows, columns=CSV_COLUMNS))
    df.attrs["tuned"] = tuned
    return df
