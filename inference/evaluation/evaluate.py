"""Evaluation: run methods chunk by chunk over the same windows and tabulate the metrics per subset."""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from inference.evaluation.methods import check_options, check_transients, get_predictor
from inference.evaluation.metrics import (
    HORIZON_STEPS,
    WindowMetrics,
    concat_metrics,
    select_metrics,
    summarize,
    window_metrics,
)
from inference.evaluation.subsets import subset_mask
from inference.types import PredictConfig, check_prediction
from osp_pyro.data import Windows
from osp_pyro.params import OSPParams

log = logging.getLogger(__name__)        # the CLI shows these lines on stderr; a library user configures logging

MIN_CLIPS = 5        # a clip bootstrap from fewer clips gives no interval: with 1 clip every resample is that clip

CSV_COLUMNS = ["method", "subset", "horizon_s", "n", "ed", "rmse", "mean_d", "energy", "nll", "cov50", "cov90",
               "nll_fitted_bw", "nll_fitted_bandwidth", "ade", "fde", "eade", "efde", "min_ade", "min_fde", "seconds"]


@dataclass
class MethodResult:
    method: str
    metrics: WindowMetrics
    deterministic: bool
    seconds: float
    info: dict


def run_method(name: str, windows: Windows, params: OSPParams | None, config: PredictConfig,
               chunk_size: int = 2048, progress: bool = True) -> MethodResult:
    """Predict every window of ``windows`` with method ``name`` and keep the per-window metrics."""
    if not windows.has_future:
        raise ValueError("these are live windows (no recorded future): there is nothing to score them against; "
                         "evaluate on windows made by make_windows from recorded tracks")
    predictor, cfg, needs_params = get_predictor(name, config)
    if needs_params and params is None:
        raise ValueError(f"method {name} needs --params (a preset or a JSON file)")
    check_transients(name, () if params is None else params.parts, config.paper_compat)
    parts, info, k = [], {}, 1
    t0 = time.perf_counter()
    for chunk in tqdm(list(windows.chunks(chunk_size)), desc=name, disable=not progress, leave=False):
        pred = check_prediction(chunk, predictor(chunk, params, cfg))       # every method: never a NaN result
        k = pred.weights.shape[1]
        parts.append(window_metrics(pred.samples, pred.weights, chunk.future, paper_compat=config.paper_compat,
                                    single_sample=pred.single_sample))
        for key, value in pred.info.items():
            if isinstance(value, (int, float)):
                info[key] = info.get(key, 0) + value
    if info.get("collapsed"):
        # never silent: these windows are scored like the others, but their weights rest on few samples
        log.warning(f"{name}: weights collapsed (ESS below the collapse fraction of K) in {info['collapsed']} of "
                    f"{len(windows)} pedestrian-windows")
    if "ess_sum" in info:
        line = f"{name}: mean ESS {info['ess_sum'] / max(len(windows), 1):.1f} of K = {k}"
        if info.get("pareto_k_n"):
            n = info["pareto_k_n"]
            line += (f"; Pareto k > 0.5 in {info['pareto_k_gt_0.5'] / n:.1%}, > 0.7 in "
                     f"{info['pareto_k_gt_0.7'] / n:.1%} of {n} guide windows")
        log.info(line)
    return MethodResult(name, concat_metrics(parts), k == 1, time.perf_counter() - t0, info)


def check_results(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` if every number in it is finite; otherwise a ValueError naming the rows and columns (a NaN or an
    infinity is never a result)."""
    num = df.select_dtypes("number")
    bad = ~np.isfinite(num.to_numpy(dtype=float))
    if bad.any():
        rows, cols = np.nonzero(bad)
        where = sorted({f"{df['method'].iloc[r]} {df['subset'].iloc[r]} {df['horizon_s'].iloc[r]} s {num.columns[c]}"
                        for r, c in zip(rows[:5], cols[:5])})
        raise ValueError(f"non-finite results in {int(bad.sum())} cell(s): {'; '.join(where)}")
    return df


def evaluate(windows: Windows, methods: list[str], params: OSPParams | None = None,
             config: PredictConfig = PredictConfig(), subsets=("all",), chunk_size: int = 2048,
             progress: bool = True, per_window: dict | None = None, runner=None) -> pd.DataFrame:
    """One row per method, subset and horizon (columns ``CSV_COLUMNS``); ``per_window``, if a dict, receives
    each method's ``WindowMetrics`` in window order (for ``compare``). ``runner``: called as ``run_method``
    (default), e.g. ``inference.evaluation.distributed.ShardedRunner`` to predict on a Dask cluster."""
    check_options(methods, config.options, config.paper_compat)
    masks = {s: subset_mask(windows, s, params) for s in subsets}
    rows = []
    for name in methods:
        res = (runner or run_method)(name, windows, params, config, chunk_size, progress)
        if per_window is not None:
            per_window[name] = res.metrics
        for subset, mask in masks.items():
            if not mask.any():
                continue
            m = select_metrics(res.metrics, mask.nonzero().squeeze(-1))
            for row in summarize(m, dt=windows.dt, deterministic=res.deterministic):
                rows.append({"method": name, "subset": subset, **row, "seconds": round(res.seconds, 3)})
    return check_results(pd.DataFrame(rows, columns=CSV_COLUMNS))


def clip_bca(gap_sums: np.ndarray, counts: np.ndarray, draws: int = 2000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """95 % BCa interval (scipy.stats.bootstrap, clips resampled) of the pooled gap sum_c g_c / sum_c n_c per column:
    ``gap_sums`` [C, H] per-clip sums of a per-window gap, ``counts`` [C] windows per clip. (lo [H], hi [H]); a
    single clip, or a gap that is the same in every resample, gives the point value at both ends."""
    from scipy.stats import bootstrap
    point = gap_sums.sum(0) / counts.sum()
    if len(counts) < 2:
        return point.copy(), point.copy()
    lo, hi = np.empty_like(point), np.empty_like(point)
    for h in range(gap_sums.shape[1]):
        g = gap_sums[:, h]
        if np.allclose(g * counts.sum(), counts * g.sum(), rtol=0, atol=1e-12):    # g_c / n_c constant: no spread
            lo[h] = hi[h] = point[h]
            continue
        res = bootstrap((g, counts), lambda g, n, axis=-1: g.sum(axis) / n.sum(axis), paired=True, vectorized=True,
                        n_resamples=draws, method="BCa", random_state=np.random.default_rng(seed))
        lo[h], hi[h] = res.confidence_interval
    return lo, hi


def compare(per_window: dict, a: str, b: str, windows: Windows, masks: dict[str, torch.Tensor],
            draws: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Method ``a`` minus method ``b`` on the same windows: E[d], RMSE, energy-score and NLL gaps per subset
    (``masks``: name -> [B] bool, as ``subset_mask`` gives) and horizon, with 95 % bootstrap intervals over clips.

    Windows of one clip share pedestrians, vehicles and scene, so they are not independent: the bootstrap
    resamples whole clips with replacement (``draws`` times, numpy seed ``seed`` for each subset) and recomputes the pooled
    gap, E[d]: mean_i (ed_a - ed_b), RMSE: sqrt(mean_i se_a) - sqrt(mean_i se_b) (percentile intervals).
    The energy and NLL gaps, mean_i (x_a - x_b), get BCa intervals (``clip_bca``): with 16-28 clips of very
    unequal sizes a percentile interval of a pooled mean is skewed. ``clips_a_better`` (E[d]) and
    ``clips_a_better_energy``: clips (with windows in the subset) where ``a``'s mean is below ``b``'s.
    With fewer than ``MIN_CLIPS`` clips in a subset its intervals are NaN (no interval: a bootstrap over one or
    a few clips has no spread to show, and a zero-width interval would read as significant); ``format_comparison``
    prints them "n/a (k clips)".
    """
    ma, mb = per_window[a], per_window[b]
    clip_codes, _ = pd.factorize(windows.index["clip"])
    rows = []
    for subset, mask in masks.items():
        rng = np.random.default_rng(seed)        # per subset: an interval does not depend on the other subsets asked
        mask = mask.numpy()
        if not mask.any():
            continue
        codes = clip_codes[mask]
        present = np.unique(codes)
        local = np.searchsorted(present, codes)                               # clip index among present
        C = len(present)
        # per-clip sums [C, H] of the four per-window quantities, and window counts [C]
        per_clip = lambda x: np.stack([np.bincount(local, weights=col, minlength=C) for col in x[mask].T], 1)  # noqa: B023, E731 (used in this iteration only)
        ea, eb = per_clip(ma.ed.double().numpy()), per_clip(mb.ed.double().numpy())
        sa, sb = per_clip(ma.se.double().numpy()), per_clip(mb.se.double().numpy())
        n = np.bincount(local, minlength=C).astype(float)
        gy = per_clip(ma.energy.double().numpy() - mb.energy.double().numpy())
        gn = per_clip(ma.nll.double().numpy() - mb.nll.double().numpy())
        energy_ci, nll_ci = clip_bca(gy, n, draws, seed), clip_bca(gn, n, draws, seed)
        picks = rng.integers(0, C, (draws, C))
        times = np.stack([np.bincount(p, minlength=C) for p in picks]).astype(float)   # [draws, C]
        tot = times @ n                                                        # [draws]
        ed_gap = (times @ (ea - eb)) / tot[:, None]                            # [draws, H]
        rmse_gap = np.sqrt((times @ sa) / tot[:, None]) - np.sqrt((times @ sb) / tot[:, None])
        N = n.sum()
        for h, step in enumerate(HORIZON_STEPS):
            rows.append({
                "a": a, "b": b, "subset": subset, "horizon_s": round(step * windows.dt, 6), "n": int(N),
                "clips": C, "ed_a": ea[:, h].sum() / N, "ed_b": eb[:, h].sum() / N,
                "ed_gap": (ea[:, h] - eb[:, h]).sum() / N,
                "ed_gap_lo": float(np.percentile(ed_gap[:, h], 2.5)), "ed_gap_hi": float(np.percentile(ed_gap[:, h], 97.5)),
                "rmse_a": math.sqrt(sa[:, h].sum() / N), "rmse_b": math.sqrt(sb[:, h].sum() / N),
                "rmse_gap": math.sqrt(sa[:, h].sum() / N) - math.sqrt(sb[:, h].sum() / N),
                "rmse_gap_lo": float(np.percentile(rmse_gap[:, h], 2.5)),
                "rmse_gap_hi": float(np.percentile(rmse_gap[:, h], 97.5)),
                "clips_a_better": int((ea[:, h] < eb[:, h]).sum()),
                "energy_gap": gy[:, h].sum() / N, "energy_gap_lo": energy_ci[0][h], "energy_gap_hi": energy_ci[1][h],
                "nll_gap": gn[:, h].sum() / N, "nll_gap_lo": nll_ci[0][h], "nll_gap_hi": nll_ci[1][h],
                "clips_a_better_energy": int((gy[:, h] < 0).sum()),
            })
            if C < MIN_CLIPS:
                rows[-1].update({k: math.nan for k in rows[-1] if k.endswith(("_lo", "_hi"))})
    return pd.DataFrame(rows)


def format_comparison(df: pd.DataFrame, names) -> str:
    """The comparison table as text, an interval that could not be computed as "n/a (k clips)", and why."""
    head = (f"{names[0]} - {', '.join(names[1:])}, same windows; 95 % intervals: bootstrap over clips "
            f"(2000 draws; BCa for energy and nll)")
    shown = df.copy()
    few = shown["clips"] < MIN_CLIPS
    for col in [c for c in shown.columns if c.endswith(("_lo", "_hi"))]:
        shown[col] = [f"n/a ({c} clip{'s' * (c != 1)})" if f else f"{v:.4f}"
                      for v, c, f in zip(shown[col], shown["clips"], few, strict=True)]
    lines = [head, shown.to_string(index=False, float_format=lambda x: f"{x:.4f}")]
    if few.any():
        lines.append(f"intervals n/a: a clip bootstrap needs at least {MIN_CLIPS} clips (windows of one clip "
                     f"share pedestrians, vehicles and scene: they are not independent draws)")
    return "\n".join(lines)


def format_table(df: pd.DataFrame) -> str:
    """A Table-I-like text table: rows horizon, columns E[d]/RMSE per method (and subset)."""
    lines = []
    for (subset, method), g in df.groupby(["subset", "method"], sort=False):
        lines.append(f"{method} [{subset}, n={int(g['n'].iloc[0])}]")
        lines.append("  t(s)   E[d]   RMSE  meanD  energy      NLL  cov50  cov90")
        for _, r in g.iterrows():
            lines.append(f"  {r.horizon_s:4.1f}  {r.ed:5.3f}  {r.rmse:5.3f}  {r.mean_d:5.3f}  {r.energy:6.3f}  "
                         f"{r.nll:7.3f}  {r.cov50:5.3f}  {r.cov90:5.3f}")
        r = g.iloc[0]
        lines.append(f"  ADE {r.ade:.3f} FDE {r.fde:.3f} E[ADE] {r.eade:.3f} E[FDE] {r.efde:.3f} "
                     f"minADE {r.min_ade:.3f} minFDE {r.min_fde:.3f}  ({r.seconds:.1f} s)")
    return "\n".join(lines)
