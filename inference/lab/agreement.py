"""osp against the NUTS reference (issue 28): on single windows, the posterior mean and sd of v_29 (v at the last
observed step) from ``osp``'s weighted draws and from ``nuts.kernel``, and their differences in combined Monte Carlo
standard errors: osp's ``sd / sqrt(ESS)`` (mean) and ``sd / sqrt(2 ESS)`` (sd), NUTS's ArviZ ``mcse``.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from inference.lab.draws import osp_draws
from inference.nuts.kernel import nuts_window
from inference.types import PredictConfig
from osp_pyro.data import Windows
from osp_pyro.params import OSPParams


def weighted_moments(weights: torch.Tensor, v: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(mean [2], sd [2]) of draws ``v`` [K, 2] under normalised ``weights`` [K]."""
    mean = (weights[:, None] * v).sum(0)
    sd = (weights[:, None] * (v - mean).square()).sum(0).sqrt()
    return mean.numpy(), sd.numpy()


def window_agreement(osp_w: torch.Tensor, osp_v: torch.Tensor, osp_ess: float, nuts) -> dict:
    """One window's row: both routes' mean and sd of v_29, the differences in combined MC standard errors."""
    mean, sd = weighted_moments(osp_w, osp_v)
    se_mean = np.hypot(sd / np.sqrt(osp_ess), nuts.mcse_mean)
    se_sd = np.hypot(sd / np.sqrt(2 * osp_ess), nuts.mcse_sd)
    z_mean, z_sd = np.abs(mean - nuts.mean) / se_mean, np.abs(sd - nuts.sd) / se_sd
    return {"osp_mean": mean.tolist(), "osp_sd": sd.tolist(), "osp_ess": osp_ess,
            "nuts_mean": nuts.mean.tolist(), "nuts_sd": nuts.sd.tolist(), "nuts_rhat": nuts.rhat.tolist(),
            "nuts_ess_bulk": nuts.ess_bulk.tolist(), "z_mean": z_mean.tolist(), "z_sd": z_sd.tolist(),
            "rhat_ok": bool((nuts.rhat < RHAT_MAX).all()), "agree": bool((z_mean < 3).all() and (z_sd < 3).all())}


# NUTS's own convergence rule (Vehtari et al. 2021, "Rank-normalization, folding, and localization"): every R-hat
# below 1.01 and every bulk ESS at least 400; a window that misses it needs longer chains, whatever osp says.
RHAT_MAX, ESS_BULK_MIN = 1.01, 400


def converged(row: dict) -> bool:
    """Whether a ``window_agreement`` row's NUTS chains meet the convergence rule (``RHAT_MAX``, ``ESS_BULK_MIN``)."""
    return max(row["nuts_rhat"]) < RHAT_MAX and min(row["nuts_ess_bulk"]) >= ESS_BULK_MIN


def nuts_agreement(windows: Windows, params: OSPParams, config: PredictConfig | None = None,
                   num_samples: int = 500, warmup: int = 500, chains: int = 4, on_row=None,
                   workers: int = 1, first: int = 0, only=None) -> list[dict]:
    """One ``window_agreement`` row per window of ``windows`` and NUTS's wall time (``on_row(rows)`` after each, for
    partial output); ``workers``: forked processes for the chains (the same draws); ``first``: start at that window;
    ``only``: just these windows (window b's NUTS seed is b, so runs over parts of ``windows`` give the rows one run
    would)."""
    d = osp_draws(windows, params, config)
    rows = []
    for b in (only if only is not None else range(first, len(windows))):
        start = time.perf_counter()
        r = nuts_window(windows.select([b]), params, num_samples, warmup, chains, seed=b, workers=workers)
        rows.append({"window": b, **window_agreement(d.weights[b], d.v[b, :, -1], float(d.ess[b]), r),
                     "nuts_seconds": round(time.perf_counter() - start, 1)})
        if on_row is not None:
            on_row(rows)
    return rows


__all__ = ["converged", "nuts_agreement", "weighted_moments", "window_agreement"]
