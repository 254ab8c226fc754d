"""Metrics for weighted trajectory samples, per pedestrian-window, at the paper's horizons.

Shapes: samples ``[B, K, T, 2]``, weights ``[B, K]`` (each row sums to 1),
truth ``[B, T, 2]``. The paper's metrics are taken *at* t = 1..5 s (steps
10, 20, ..., 50), not averaged over time:

    E[d_t]  = mean_i sum_k w_ik |xhat_ikt - x_it|
    RMSE_t  = sqrt(mean_i sum_k w_ik |xhat_ikt - x_it|^2)

``paper_compat=True`` reproduces the original evaluation code's defect: a
single-sample (deterministic) prediction gets a weight row of two ones, so
its E[d] is doubled and its RMSE multiplied by sqrt(2). It is a defect, kept
only to show that the paper's Table I can be reproduced.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from inference.types import HORIZON_STEPS



def validate_weights(weights: Tensor, atol: float = 1e-6) -> Tensor:
    """Raise unless every weight is finite, non-negative and each row sums to 1."""
    if not torch.isfinite(weights).all():
        raise ValueError(f"weights: {int((~torch.isfinite(weights)).sum())} non-finite entries")
    if (weights < 0).any():
        raise ValueError("weights: negative entries")
    err = (weights.sum(-1) - 1).abs().max()
    if err > atol:
        raise ValueError(f"weights: rows must sum to 1 (worst deviation {float(err):.2e})")
    return weights


def compat_weights(weights: Tensor, single_sample: Tensor | None = None) -> Tensor:
    """The original code's weights: single-sample predictions get a row of two ones (sum 2).

    ``single_sample`` [B] marks windows predicted deterministically inside a sampled batch
    (the original OSP falls back to CV on windows without vehicles); K = 1 means all of them.
    """
    if weights.shape[-1] == 1:
        return weights * 2.0
    if single_sample is None:
        return weights
    return torch.where(single_sample[:, None], weights * 2.0, weights)


@dataclass
class WindowMetrics:
    """Per pedestrian-window metric values at the horizons (H = len(horizons))."""
    ed: Tensor        # [B, H] expected distance sum_k w_k |xhat_k - x|
    se: Tensor        # [B, H] expected squared distance (RMSE is sqrt of its mean)
    mean_d: Tensor    # [B, H] distance of the weighted mean prediction
    mean_pred: Tensor  # [B, H, 2] the weighted mean prediction (for ``inference.headroom``)
    ade: Tensor       # [B]    ADE over the whole horizon of the weighted mean
    fde: Tensor       # [B]    FDE of the weighted mean
    eade: Tensor      # [B]    expected ADE, sum_k w_k ADE_k
    efde: Tensor      # [B]    expected FDE
    min_ade: Tensor   # [B]    best of K samples
    min_fde: Tensor   # [B]
    nll: Tensor       # [B, H] -log density of the truth under the Scott's-rule KDE (nats); NaN for K = 1
    nll_grid: Tensor  # [B, H, G] -log density under the KDE with bandwidth BANDWIDTHS[g] (K = 1: a Gaussian)


# Bandwidths (m) over which the best-fitting KDE bandwidth of each horizon is searched.
BANDWIDTHS = torch.logspace(-2, 1, 64, dtype=torch.float64)


def kde_nll_grid(samples: Tensor, weights: Tensor, truth: Tensor, bandwidths: Tensor = BANDWIDTHS) -> Tensor:
    """-log sum_k w_k N(truth; sample_k, h^2 I_2) for every bandwidth h: [B, T, G] (samples [B, K, T, 2])."""
    # The kernel sums run in float32 with the samples last (contiguous reductions): the bulk of evaluation
    # time. Squared distances are shifted by their minimum and the weights by their maximum in float64 and
    # added back there, so the result is accurate to ~1e-5 relative (~1e-6 nats on means over windows).
    sq = ((samples.double() - truth[:, None].double()) ** 2).sum(-1).transpose(1, 2)   # [B, T, K]
    m = sq.amin(-1, keepdim=True)                                                 # [B, T, 1]
    rel = (sq - m).float()[:, :, None]                                            # [B, T, 1, K]
    log_w = weights.double().clamp_min(1e-300).log()
    w_max = log_w.amax(-1, keepdim=True)                                          # [B, 1]
    log_w = (log_w - w_max).float()[:, None, None]                                # [B, 1, 1, K]
    w_max = w_max[:, :, None]                                                     # [B, 1, 1]
    inv = 1 / (2 * bandwidths**2)                                                 # [G]
    inv32 = inv.float()[:, None]
    const = m * inv + torch.log(2 * math.pi * bandwidths**2) - w_max               # [B, T, G]
    lse = torch.empty(const.shape, dtype=torch.float32)
    # Blocks of windows small enough (~8 MB temporaries) to be reused by the allocator: fresh pages cost
    # more than the arithmetic here.
    step = max(1, (1 << 21) // max(1, rel.shape[1] * len(bandwidths) * rel.shape[-1]))
    for a in range(0, len(rel), step):
        # exponents <= 0; clamping them at -87 keeps exp() off float32 denormals (10x slower) and changes
        # a sum by < K e^-87, negligible (< 1e-8 relative) wherever the sum is > e^-65; other rows are
        # recomputed exactly below.
        expo = torch.addcmul(log_w[a:a + step], rel[a:a + step], inv32, value=-1.0)   # [b, T, G, K]
        torch.sum(expo.clamp_min_(-87.0).exp_(), -1, out=lse[a:a + step])
    lse = lse.log_().double()
    bad = lse < -65.0
    if bad.any():
        b, t, g = bad.nonzero(as_tuple=True)
        lse[bad] = torch.logsumexp(log_w[b, 0, 0].double() - rel[b, t, 0].double() * inv[g, None], -1)
    return (const - lse).to(truth.dtype)


def best_bandwidth_nll(nll_grid: Tensor, bandwidths: Tensor = BANDWIDTHS) -> tuple[Tensor, Tensor]:
    """The bandwidth minimising the mean NLL over windows, per horizon: (nll [H], bandwidth [H]).

    Refined by a parabola in log h through the best grid point and its neighbours.
    """
    mean = nll_grid.mean(0)                                                       # [H, G]
    g = mean.argmin(-1).clamp(1, len(bandwidths) - 2)
    rows = torch.arange(mean.shape[0])
    f0, f1, f2 = mean[rows, g - 1], mean[rows, g], mean[rows, g + 1]
    step = math.log(bandwidths[1] / bandwidths[0])
    denom = f0 - 2 * f1 + f2
    shift = torch.where(denom > 0, 0.5 * (f0 - f2) / denom, torch.zeros_like(denom)).clamp(-1, 1)
    nll = torch.where(denom > 0, f1 - 0.25 * (f0 - f2) * shift, f1)
    return nll, bandwidths[g] * torch.exp(shift * step)


def kde_bandwidth(samples: Tensor, weights: Tensor) -> Tensor:
    """Scott's rule for a 2-D isotropic Gaussian KDE with weighted samples: [B, T].

    h = sigma * n_eff^(-1/6), sigma the weighted per-axis standard deviation
    averaged over axes, n_eff = 1 / sum w^2; floored at 1 cm so that collapsed
    sample sets stay finite.
    """
    mean = (weights[..., None, None] * samples).sum(1, keepdim=True)
    var = (weights[..., None, None] * (samples - mean) ** 2).sum(1).mean(-1)      # [B, T]
    n_eff = 1.0 / (weights**2).sum(-1, keepdim=True)
    return (var.sqrt() * n_eff ** (-1 / 6)).clamp_min(0.01)


def kde_nll(samples: Tensor, weights: Tensor, truth: Tensor) -> Tensor:
    """-log of the weighted Gaussian KDE density at the truth, [B, T]."""
    h = kde_bandwidth(samples, weights)                                           # [B, T]
    sq = ((samples - truth[:, None]) ** 2).sum(-1)                                # [B, K, T]
    log_k = -sq / (2 * h[:, None] ** 2) - torch.log(2 * math.pi * h[:, None] ** 2)
    return -torch.logsumexp(log_k + weights.clamp_min(1e-300).log()[..., None], dim=1)


def gaussian_nll(pred: Tensor, truth: Tensor, sigma: Tensor) -> Tensor:
    """-log N(truth; pred, sigma^2 I_2) for a deterministic prediction [B, T, 2], sigma [T]: [B, T]."""
    sq = ((pred - truth) ** 2).sum(-1)
    return sq / (2 * sigma**2) + torch.log(2 * math.pi * sigma**2)


def best_gaussian_sigma(se: Tensor) -> Tensor:
    """The maximum-likelihood isotropic spread of a deterministic predictor: sqrt(mean |err|^2 / 2), [H]."""
    return (se.mean(0) / 2).sqrt()


def window_metrics(samples: Tensor, weights: Tensor, truth: Tensor, horizons=HORIZON_STEPS,
                   paper_compat: bool = False, single_sample: Tensor | None = None) -> WindowMetrics:
    """All metrics for one batch; weights validated (then doubled for single samples with ``paper_compat``)."""
    validate_weights(weights)
    w = compat_weights(weights, single_sample) if paper_compat else weights
    idx = torch.tensor([h - 1 for h in horizons])
    # The [B, K, T] sums run in the samples' dtype (float32 from the samplers: ~1e-5 m resolution at 100 m,
    # far below any error measured here; float64 samples stay float64). Per-window results: truth's dtype.
    hot, out = samples.dtype, truth.dtype
    dist = (samples - truth.to(hot)[:, None]).norm(dim=-1)      # [B, K, T]
    d_h, d_mean, d_last = dist[..., idx], dist.mean(-1), dist[..., -1]   # [B, K, H], [B, K], [B, K]
    w_hot = w.to(hot)
    wd = w_hot[..., None]
    mean_pred = (weights.to(hot)[..., None, None] * samples).sum(1)   # [B, T, 2]
    mean_dist = (mean_pred - truth.to(hot)).norm(dim=-1)        # [B, T]
    nll = (kde_nll(samples[:, :, idx], weights, truth[:, idx]) if samples.shape[1] > 1
           else torch.full((len(truth), len(idx)), float("nan"), dtype=truth.dtype))
    return WindowMetrics(
        ed=(wd * d_h).sum(1).to(out),
        se=(wd * d_h**2).sum(1).to(out),
        mean_d=mean_dist[:, idx].to(out),
        mean_pred=mean_pred[:, idx].to(out),
        ade=mean_dist.mean(-1).to(out),
        fde=mean_dist[:, -1].to(out),
        eade=(w_hot * d_mean).sum(1).to(out),
        efde=(w_hot * d_last).sum(1).to(out),
        min_ade=d_mean.min(1).values.to(out),
        min_fde=d_last.min(1).values.to(out),
        nll=nll,
        nll_grid=kde_nll_grid(samples[:, :, idx], weights, truth[:, idx]),
    )


def concat_metrics(parts: list[WindowMetrics]) -> WindowMetrics:
    return WindowMetrics(**{k: torch.cat([getattr(p, k) for p in parts]) for k in WindowMetrics.__dataclass_fields__})


def select_metrics(m: WindowMetrics, idx: Tensor) -> WindowMetrics:
    return WindowMetrics(**{k: getattr(m, k)[idx] for k in WindowMetrics.__dataclass_fields__})


def summarize(m: WindowMetrics, horizons=HORIZON_STEPS, dt: float = 0.1, deterministic: bool = False) -> list[dict]:
    """One row per horizon: n, ed, rmse, and the other metrics averaged over pedestrian-windows.

    ``nll`` is the same rule for every method: the mean -log density of the
    truth under an isotropic Gaussian KDE of the weighted samples whose
    bandwidth (``nll_bandwidth``, one per horizon) best fits these windows.
    For a deterministic predictor that is the Gaussian around it with the
    best-fitting spread (closed form); for samples the bandwidth is searched on
    ``BANDWIDTHS``. ``nll_scott`` is the KDE with Scott's rule per window
    (samples only). Both fits use the evaluated windows: favourable to every
    method alike.
    """
    if deterministic:
        sigma = best_gaussian_sigma(m.se)
        nll = (m.se / (2 * sigma**2) + torch.log(2 * math.pi * sigma**2)).mean(0)
        scott = torch.full((len(horizons),), float("nan"))
    else:
        nll, sigma = best_bandwidth_nll(m.nll_grid)
        scott = m.nll.mean(0)
    rows = []
    for j, h in enumerate(horizons):
        rows.append({
            "horizon_s": round(h * dt, 6), "n": int(m.ed.shape[0]),
            "ed": float(m.ed[:, j].mean()), "rmse": float(m.se[:, j].mean().sqrt()),
            "mean_d": float(m.mean_d[:, j].mean()), "nll": float(nll[j]), "nll_bandwidth": float(sigma[j]),
            "nll_scott": float(scott[j]),
            "ade": float(m.ade.mean()), "fde": float(m.fde.mean()), "eade": float(m.eade.mean()),
            "efde": float(m.efde.mean()), "min_ade": float(m.min_ade.mean()), "min_fde": float(m.min_fde.mean()),
        })
    return rows
