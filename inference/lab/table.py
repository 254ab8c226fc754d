"""The comparison table of the prediction routes (``osp-pyro bench inference``): one row per route on the same
windows. The routes that exist (``osp``, ``osp-guide``, ``osp-csis``, ``osp-smc``, ``osp-nuts``), DUT windows and
prior-predictive ones; every route predicts the posterior predictive (``osp-guide`` with ``forward: "sample"``,
osp's default, instead of its own point reading). ``osp-nuts`` (``inference.nuts.route``, called here with the
table's own NUTS settings) runs on the first ``nuts_windows`` windows of each set only (``NUTS_FULL``, said in its
row), so its energy and timing are of those windows.

Columns: ``ess`` (mean Kish ESS of the importance weights), ``ess_per_s`` (mean ESS / wall seconds per window),
``khat_over_07`` (share of windows whose PSIS k-hat, ArviZ's ``psislw``, is above 0.7; windows with equal weights,
where the proposal is exact, have no tail and count as below), ``energy_5s`` (energy score at 5 s, m),
``seconds_per_window`` (the route's wall time over the windows / their number), ``logz_bias`` and ``logz_sd``
(``inference.lab.evidence.evidence_bias`` on the first ``n_evidence`` windows with a vehicle, one reference per
window set shared by the routes; ``osp-guide``'s from its full importance weights, ``evidence.guide_log_evidence``;
None for a route that gives no evidence estimate, with a ``note`` saying why). ``osp-nuts``' ``ess`` is ArviZ's
bulk ESS of its NUTS draws of v_29 (the smaller axis), and it has no importance weights, so no k-hat and no
evidence.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import replace
from functools import partial

import numpy as np
import torch

from inference.evaluation.methods import get_predictor
from inference.evaluation.metrics import hdr_coverage, predictive_scores
from inference.lab.draws import ROUTES, osp_draws
from inference.lab.evidence import evidence_bias, reference_log_evidence
from inference.nuts.route import predict_nuts
from inference.types import HORIZON_STEPS, PredictConfig
from osp_pyro.data import Windows
from osp_pyro.params import OSPParams

TABLE_ROUTES = ("osp", "osp-guide", "osp-csis", "osp-smc", "osp-nuts")
# per window set: NUTS costs minutes per window on 2 cores (predict_nuts' default 500 + 500 would take hours), so the
# table's reference runs 4 chains of 150 + 150 on the first window of each set (declared in its row)
NUTS_FULL = {"windows": 1, "num_samples": 150, "warmup": 150, "chains": 4}
NUTS_QUICK = {"windows": 1, "num_samples": 50, "warmup": 50, "chains": 2}   # a smoke run, not a reference
SCORE_COLUMNS = tuple(f"{m}_{h}" for h in ("1s", "5s") for m in ("energy", "nll", "cov50", "cov90"))
# each weighted route again at its best budget: ten times the draws (declared in its row's "budget"); NUTS's own
# budget is NUTS_FULL's
BEST_BUDGET = 1000
DRAWS_PER_CALL = 256_000     # windows x K per predictor call (at K = 100 one call for either window set)
EVIDENCE_ROUTES = (*ROUTES, "osp-guide")     # the routes with an evidence estimate (``evidence.route_log_evidence``)
NOTES = {
    "osp-nuts": "khat, logz: MCMC draws carry no importance weights and no normalising constant; ess: ArviZ bulk "
                "ESS of the NUTS draws of v_29; only the first nuts_windows windows of each set",
}


def khat_share(log_weights: torch.Tensor) -> float:
    """Share of rows of ``log_weights`` [B, K] with PSIS k-hat > 0.7 (ArviZ); rows of equal weights count as below."""
    import arviz as az
    lw = log_weights.double().numpy()
    flat = np.ptp(lw, axis=-1) < 1e-9
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")              # ArviZ warns on every k-hat > 0.7: that is what is counted
        _, k = az.psislw(lw - lw.max(-1, keepdims=True))
    k = np.where(flat, 0.0, np.nan_to_num(np.asarray(k), nan=0.0))
    return float((k > 0.7).mean())


def route_predictor(route: str, config: PredictConfig, nuts: dict, params: OSPParams):
    """(predictor, config) of ``route`` for ``params``: the registry's, or the lab's ``osp-nuts`` with NUTS settings
    ``nuts``."""
    if route == "osp-nuts":
        return partial(predict_nuts, **nuts), config
    predictor, cfg, _ = get_predictor(route, config, params)
    if route == "osp-guide":          # the posterior predictive, as osp's default (its own default is the point one)
        cfg = cfg.with_options(forward="sample")
    return predictor, cfg


def horizon_scores(samples, weights, future) -> dict[str, float]:
    """The predictive's mean energy, NLL, cov50 and cov90 at 1 s and 5 s (``SCORE_COLUMNS``), over the windows."""
    steps = [HORIZON_STEPS[0] - 1, HORIZON_STEPS[-1] - 1]
    sc = predictive_scores(samples[:, :, steps], weights.double(), future[:, steps])               # [B, 2] each
    cover = hdr_coverage(sc.hdr, [0.5, 0.9])                                                       # [2, 2]
    out = {}
    for i, h in enumerate(("1s", "5s")):
        out.update({f"energy_{h}": float(sc.energy[:, i].mean()), f"nll_{h}": float(sc.nll[:, i].mean()),
                    f"cov50_{h}": float(cover[i, 0]), f"cov90_{h}": float(cover[i, 1])})
    return out


def evidence_windows(windows: Windows, n: int) -> Windows:
    """The first ``n`` windows of ``windows`` with a vehicle: those the evidence columns are measured on."""
    return windows.select(windows.with_vehicle.nonzero().squeeze(-1)[:n])


def route_row(route: str, windows: Windows, params: OSPParams, config: PredictConfig, n_evidence: int,
              evidence_seeds: int, n_reference: int, nuts: dict | None = None, reference=None) -> dict:
    """One row of the table for ``route`` on ``windows`` (module docstring); ``nuts``: ``windows`` (how many) and
    the ``predict_nuts`` settings for ``osp-nuts``; ``reference``: the evidence windows' reference (log Z, ESS) if
    already computed (``evidence_bias``)."""
    nuts = dict(nuts or {})
    n_nuts = nuts.pop("windows", 2)
    if route == "osp-nuts":
        windows = windows.select(torch.arange(min(n_nuts, len(windows))))
    predictor, cfg = route_predictor(route, config, nuts, params)
    # in chunks of windows at a large K (osp-guide at K = 1000 on 1,093 windows at once outgrew 14 GB); every
    # route's draws are keyed per window, so chunks change no figure but the time
    step = max(1, DRAWS_PER_CALL // config.n_samples)
    t0 = time.perf_counter()
    preds = [predictor(windows.select(torch.arange(a, min(a + step, len(windows)))), params, cfg)
             for a in range(0, len(windows), step)]
    seconds = (time.perf_counter() - t0) / len(windows)
    samples, weights, ess = (torch.cat([getattr(p, f) for p in preds]) for f in ("samples", "weights", "ess"))
    logws = [p.log_weights if p.log_weights is not None else p.info.get("log_weights") for p in preds]
    logw = None if any(lw is None for lw in logws) else torch.cat(logws)
    if route in ROUTES and logw is None:           # the sampler's log weights, re-derived (untimed)
        logw = osp_draws(windows, params, config, method=route).log_weights
    row = {"route": route, "budget": int(samples.shape[1]), "windows": len(windows), "ess": float(ess.mean()),
           "ess_per_s": float(ess.mean()) / seconds, "khat_over_07": None if logw is None else khat_share(logw),
           **horizon_scores(samples, weights, windows.future), "seconds_per_window": seconds,
           "logz_bias": None, "logz_sd": None}
    if route in NOTES:
        row["note"] = NOTES[route]
    if route == "osp-nuts":
        row["nuts"] = {"windows_per_set": n_nuts, **nuts}
    if route in EVIDENCE_ROUTES and n_evidence:
        ev = evidence_bias(evidence_windows(windows, n_evidence), params, range(evidence_seeds), n_reference, config,
                           route, reference)
        row.update(logz_bias=ev["logz_bias"], logz_sd=ev["logz_sd"], logz_windows=ev["windows"])
    return row


def combine(parts: dict[str, dict]) -> dict:
    """One row from the rows of the same route on several window sets: window-weighted means (the evidence
    columns weighted by their evidence windows), the parts kept under their names."""
    first = next(iter(parts.values()))
    n = {k: r["windows"] for k, r in parts.items()}
    total = sum(n.values())
    row = {"route": first["route"], "budget": first["budget"], "windows": total}
    for col in ("ess", "khat_over_07", *SCORE_COLUMNS, "seconds_per_window"):
        vals = [r[col] for r in parts.values()]
        row[col] = None if None in vals else sum(r[col] * n[k] for k, r in parts.items()) / total
    row["ess_per_s"] = row["ess"] / row["seconds_per_window"]
    ev = {k: r for k, r in parts.items() if r.get("logz_bias") is not None}
    m = sum(r["logz_windows"] for r in ev.values())
    row["logz_bias"] = sum(r["logz_bias"] * r["logz_windows"] for r in ev.values()) / m if ev else None
    row["logz_sd"] = sum(r["logz_sd"] * r["logz_windows"] for r in ev.values()) / m if ev else None
    if "note" in first:
        row["note"] = first["note"]
    return {**row, **parts}


def inference_table(window_sets: dict[str, Windows], params: OSPParams, routes=TABLE_ROUTES,
                    config: PredictConfig | None = None, n_evidence: int = 8, evidence_seeds: int = 10,
                    n_reference: int = 100_000, nuts: dict | None = None, on_row=None,
                    best_budget: int | None = BEST_BUDGET, keep: dict | None = None) -> list[dict]:
    """One row per route in ``routes`` at ``config``'s K, then each weighted route again at K = ``best_budget``
    (none if None), over the same named window sets (``combine``); ``nuts`` as ``route_row``. Every route's
    evidence is measured against one reference per window set (the same windows, the same draws).
    ``on_row(rows)``: called with the rows so far after each route (to save a long run as it goes); ``keep``:
    rows already measured, by (route, K), taken as they are (a run resumed after an interruption)."""
    config = config or PredictConfig()
    if params.parts:              # the simulations, the reference evidence and osp-guide / -smc / -nuts have neither
        raise ValueError(f"inference table: the lab's simulated windows, reference evidence and routes model neither "
                         f"transients nor damped free steps, but the parameters have {' and '.join(sorted(params.parts))}"
                         f"; use parameters fitted without the fit options transient and free_steps")
    runs = [(r, config) for r in routes]
    if best_budget is not None and best_budget != config.n_samples:
        runs += [(r, replace(config, n_samples=best_budget)) for r in routes if r != "osp-nuts"]
    refs = {}
    if n_evidence and any(r in EVIDENCE_ROUTES for r in routes):
        refs = {name: reference_log_evidence(evidence_windows(w, n_evidence), params, n_reference)
                for name, w in window_sets.items()}
    rows = []
    keep = keep or {}
    for r, cfg in runs:
        if (r, cfg.n_samples) in keep:
            rows.append(keep[(r, cfg.n_samples)])
            continue
        rows.append(combine({name: route_row(r, w, params, cfg, n_evidence, evidence_seeds, n_reference, nuts,
                                             refs.get(name)) for name, w in window_sets.items()}))
        if on_row is not None:
            on_row(list(rows))
    return rows


__all__ = ["BEST_BUDGET", "EVIDENCE_ROUTES", "NOTES", "NUTS_FULL", "NUTS_QUICK", "SCORE_COLUMNS", "TABLE_ROUTES",
           "combine", "evidence_windows", "horizon_scores", "inference_table", "khat_share", "route_predictor",
           "route_row"]
