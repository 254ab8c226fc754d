"""Metrics for weighted trajectory samples, per pedestrian-window, at the paper's horizons.

Shapes: samples ``[B, K, T, 2]``, weights ``[B, K]`` (each row sums to 1),
truth ``[B, T, 2]``. The paper's metrics are taken *at* t = 1..5 s (steps
10, 20, ..., 50), not averaged over time:

    E[d_t]  = mean_i sum_k w_ik |xhat_ikt - x_it|
    RMSE_t  = sqrt(mean_i sum_k w_ik |xhat_ikt - x_it|^2)

Proper scores of the whole predictive (``predictive_scores``), also at the horizons, all from the samples
and weights alone (nothing about them is fitted on the truths they are scored on):

    energy_t = sum_k w_k |x_k - y| - 1/2 sum_kj w_k w_j |x_k - x_j|    (energy score, m; K = 1: E[d])
    nll_t    = -log p(y),  p = sum_k w_k N(x_k, h^2 I_2),  h = Scott's rule of the samples (>= MIN_BANDWIDTH)
    cov_a    = share of windows with hdr_t <= a,  hdr_t = sum_k w_k [p_-k(x_k) >= p(y)]

``hdr`` is the predictive mass at least as dense as the truth (the truth lies in the level-a
highest-density region iff hdr <= a); ``p_-k`` is the density at sample k without its own kernel.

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

from inference.optim import best_gaussian_sigma
from inference.types import HORIZON_STEPS
from inference.util.threads import torch_threads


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
    mean_pred: Tensor  # [B, H, 2] the weighted mean prediction (for ``inference.evaluation.headroom``)
    ade: Tensor       # [B]    ADE over the whole horizon of the weighted mean
    fde: Tensor       # [B]    FDE of the weighted mean
    eade: Tensor      # [B]    expected ADE, sum_k w_k ADE_k
    efde: Tensor      # [B]    expected FDE
    min_ade: Tensor   # [B]    best of K samples
    min_fde: Tensor   # [B]
    energy: Tensor    # [B, H] energy score (``predictive_scores``)
    nll: Tensor       # [B, H] -log density of the truth under the truth-free KDE (Scott's rule, floored; nats)
    hdr: Tensor       # [B, H] predictive mass at least as dense as the truth (in the level-a HDR iff <= a)
    nll_grid: Tensor  # [B, H, G] -log density under the KDE with bandwidth BANDWIDTHS[g] (K = 1: a Gaussian)


# The truth-free density's bandwidth floor (m). A deterministic method (K = 1) or a collapsed sample set has
# no spread of its own; its honest density is a point mass (nll = +inf, coverage 0). The floor keeps every
# figure finite while saying the same thing: a point forecast is a Gaussian of sd 1 cm, so a 1 m miss costs
# 1 / (2 * 0.01^2) = 5000 nats. 1 cm is also below any position resolution of the data (DUT: ~ 5 cm noise).
MIN_BANDWIDTH = 0.01

HDR_LEVELS = (0.5, 0.9)      # the coverage columns cov50, cov90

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
        # exponents <= 0; clamping them at -87 keeps exp() off float32 denormals (slow paths) and changes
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

    h = sigma * n_eff^(-1/6), sigma the root of the weighted per-axis variance
    averaged over axes, n_eff = 1 / sum w^2; floored at ``MIN_BANDWIDTH`` so that
    collapsed sample sets stay finite. A rule of the samples alone: never of the truth.
    """
    mean = (weights[..., None, None] * samples).sum(1, keepdim=True)
    var = (weights[..., None, None] * (samples - mean) ** 2).sum(1).mean(-1)      # [B, T]
    n_eff = 1.0 / (weights**2).sum(-1, keepdim=True)
    return (var.sqrt() * n_eff ** (-1 / 6)).clamp_min(MIN_BANDWIDTH)


def kde_nll(samples: Tensor, weights: Tensor, truth: Tensor, h: Tensor | None = None) -> Tensor:
    """-log of the weighted Gaussian KDE density at the truth, [B, T]; ``h`` [B, T] default ``kde_bandwidth``."""
    h = kde_bandwidth(samples, weights) if h is None else h                       # [B, T]
    sq = ((samples - truth[:, None]) ** 2).sum(-1)                                # [B, K, T]
    log_k = -sq / (2 * h[:, None] ** 2) - torch.log(2 * math.pi * h[:, None] ** 2)
    return -torch.logsumexp(log_k + weights.clamp_min(1e-300).log()[..., None], dim=1)


def _pairwise_block(x: Tensor, w: Tensor, inv: Tensor, buffers: Tensor) -> tuple[Tensor, Tensor]:
    """For n windows: sum_kj w_k w_j |x_k - x_j| [n, T] and log sum_{j != k} w_j exp(-|x_k - x_j|^2 inv) / (1 - w_k)
    [n, T, K] (the leave-one-out density without its normaliser; the full one where w_k is ~ 1).

    ``x`` [n, T, 2, K] float32 centred samples, ``w`` [n, K] float64, ``inv`` [n, T] = 1 / (2 h^2).
    """
    n = len(x)
    wf, log_w = w.float(), w.clamp_min(1e-300).log()                            # [n, K]
    d2 = torch.sub(x[:, :, 0, :, None], x[:, :, 0, None, :], out=buffers[0, :n]).square_()
    dy = torch.sub(x[:, :, 1, :, None], x[:, :, 1, None, :], out=buffers[1, :n])
    d2.addcmul_(dy, dy)                                                           # [n, T, K, K] squared distances
    pair = torch.einsum("ntkj,nj->ntk", torch.sqrt(d2, out=buffers[1, :n]), wf)   # [n, T, K] sum_j w_j |x_k - x_j|
    spread = (pair * wf[:, None]).sum(-1).double()                               # [n, T]
    # An infinite distance to itself removes each sample's own kernel from its log-sum-exp.
    d2.diagonal(dim1=-2, dim2=-1).fill_(math.inf)
    expo = torch.addcmul(log_w.float()[:, None, None, :], d2, inv[:, :, None, None], value=-1.0,
                         out=buffers[1, :n])
    others = torch.logsumexp(expo, -1).double()                                   # [n, T, K] log sum_{j != k}
    # A sample holding (nearly) all the mass has no other sample to be judged by: its full density (own kernel
    # exp(0) = 1, weight w_k) is the peak. Elsewhere, renormalise the others' mass 1 - w_k to one.
    alone = ((1 - w) < 1e-6)[:, None]                                             # [n, 1, K]
    full = torch.logaddexp(others, log_w[:, None])
    return spread, torch.where(alone, full, others - torch.log1p(-w)[:, None])


@dataclass
class PredictiveScores:
    """Proper scores of the weighted-sample predictive at each window and step (see the module docstring)."""
    energy: Tensor    # [B, T] energy score (m)
    nll: Tensor       # [B, T] -log p(truth), p the truth-free KDE (nats)
    hdr: Tensor       # [B, T] predictive mass at least as dense as the truth, in [0, 1]


def predictive_scores(samples: Tensor, weights: Tensor, truth: Tensor, block_elements: int = 1 << 20) -> PredictiveScores:
    """Energy score, truth-free NLL and HDR mass of weighted samples [B, K, T, 2] (weights [B, K], truth [B, T, 2]).

    Density: p = sum_k w_k N(x_k, h^2 I_2) with h = ``kde_bandwidth`` (Scott's rule on the samples, floored at
    ``MIN_BANDWIDTH``): a rule of the samples alone, so no evaluated truth shapes it (unlike ``nll_grid``'s
    bandwidth search).

    HDR mass: the truth lies in the level-a highest-density region {p >= c_a} iff the predictive mass at least
    as dense as it, hdr = P_{X ~ predictive}(p(X) >= p(y)), is <= a. It is estimated over the weighted samples,
    each sample's density taken *leave-one-out*, p_-k(x_k) = sum_{j != k} w_j N(x_k; x_j, h^2) / (1 - w_k):
    the truth has no kernel of its own in p, and a sample's own kernel (1 / (2 pi h^2 K) for equal weights)
    would make every sample look denser than a fresh draw, so coverage would come out low. With it removed,
    truth and samples are exchangeable under a calibrated sampler and P(hdr <= a) = (floor(a K) + 1) / (K + 1)
    whatever the bandwidth (0.505 and 0.901 at K = 100). This is the rule of ``osp_pyro.plots.hdr_pvalues``
    (the calibration figure), here in log space and batched over steps.
    A sample holding all the mass (K = 1, or 1 - w_k below 1e-6) has no other sample: its density is the
    full one, the peak, so the truth is inside no region (coverage 0, the honest answer for a point mass);
    K equal copies of one path give the same.

    Pairwise work is [b, T, K, K] per block of windows (``block_elements`` entries, ~4 MB float32): at
    K = 100 that is 1e4 pairs per window and step, the bulk of the cost. Coordinates are centred per window
    and step (in float64) before the float32 differences, so float32 loses nothing at DUT coordinates.
    """
    B, K, T, _ = samples.shape
    w = weights.double()
    h = kde_bandwidth(samples.double(), w)                                       # [B, T]
    nll = kde_nll(samples.double(), w, truth.double(), h)                         # [B, T]
    d_truth = (samples.double() - truth.double()[:, None]).norm(dim=-1)          # [B, K, T]
    e_truth = (w[..., None] * d_truth).sum(1)                                     # [B, T]  E|X - y|
    # samples per window and step, axes before samples: [B, T, 2, K], centred at the weighted mean
    x = samples.double().permute(0, 2, 3, 1)
    x = (x - (w[:, None, None] * x).sum(-1, keepdim=True)).float()
    inv = (1 / (2 * h**2)).float()                                                # [B, T]
    spread = torch.empty(B, T, dtype=torch.float64)                                # E|X - X'|
    log_loo = torch.empty(B, T, K, dtype=torch.float64)                            # log p_-k(x_k) + log(2 pi h^2)
    step = max(1, block_elements // (T * K * K))
    # Two [step, T, K, K] buffers reused by every block: fresh pages per block would cost more than the
    # arithmetic. One torch thread: intra-op threads only add synchronisation to blocks this small
    # (``inference.util.threads``).
    buffers = torch.empty(2, min(step, B), T, K, K)
    with torch_threads(1):
        for a in range(0, B, step):
            rows = slice(a, a + step)
            spread[rows], log_loo[rows] = _pairwise_block(x[rows], w[rows], inv[rows], buffers)
    # Both densities with their common normaliser 1 / (2 pi h^2): log p(y) = -nll.
    log_loo = log_loo - torch.log(2 * math.pi * h**2)[..., None]
    hdr = (w[:, None] * (log_loo >= -nll[..., None])).sum(-1).clamp(0, 1)        # [B, T]
    out = truth.dtype
    return PredictiveScores(energy=(e_truth - 0.5 * spread).to(out), nll=nll.to(out), hdr=hdr.to(out))


def hdr_coverage(hdr: Tensor, levels) -> Tensor:
    """[..., L]: share of windows (dim 0 of ``hdr`` [n, ...]) whose truth lies in the level-a HDR, hdr <= a.

    + 1e-9: a mass of exactly a (50 of 100 equal weights) must not fail on the float sum's last bit."""
    lv = torch.as_tensor(levels, dtype=torch.float64)
    return (hdr.double()[..., None] <= lv + 1e-9).double().mean(0)


def gaussian_nll(pred: Tensor, truth: Tensor, sigma: Tensor) -> Tensor:
    """-log N(truth; pred, sigma^2 I_2) for a deterministic prediction [B, T, 2], sigma [T]: [B, T]."""
    sq = ((pred - truth) ** 2).sum(-1)
    return sq / (2 * sigma**2) + torch.log(2 * math.pi * sigma**2)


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
    # proper scores with the method's own weights (never the paper-compat doubling)
    scores = predictive_scores(samples[:, :, idx], weights, truth[:, idx])
    with torch_threads(1):          # small blocks: intra-op threads only add synchronisation
        grid = kde_nll_grid(samples[:, :, idx], weights, truth[:, idx])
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
        energy=scores.energy,
        nll=scores.nll,
        hdr=scores.hdr,
        nll_grid=grid,
    )


def concat_metrics(parts: list[WindowMetrics]) -> WindowMetrics:
    return WindowMetrics(**{k: torch.cat([getattr(p, k) for p in parts]) for k in WindowMetrics.__dataclass_fields__})


def select_metrics(m: WindowMetrics, idx: Tensor) -> WindowMetrics:
    return WindowMetrics(**{k: getattr(m, k)[idx] for k in WindowMetrics.__dataclass_fields__})


def summarize(m: WindowMetrics, horizons=HORIZON_STEPS, dt: float = 0.1, deterministic: bool = False) -> list[dict]:
    """One row per horizon: n, ed, rmse, the proper scores and the other metrics averaged over pedestrian-windows.

    ``energy``, ``nll``, ``cov50``, ``cov90`` score the predictive as the method gives it, by one rule for every
    method (``predictive_scores``): nothing in them is fitted on the windows scored.

    ``nll_fitted_bw`` is a different, favourable question: the mean -log density of the truth under an isotropic
    Gaussian KDE of the weighted samples whose bandwidth (``nll_fitted_bandwidth``, one per horizon) best fits
    *these* windows. For a deterministic predictor that is the Gaussian around it with the best-fitting spread
    (closed form); for samples the bandwidth is searched on ``BANDWIDTHS``. It uses the evaluated truths, so it
    is an upper bound on what a spread could achieve, not a score of the method's own predictive.
    """
    if deterministic:
        sigma = best_gaussian_sigma(m.se)
        fitted = (m.se / (2 * sigma**2) + torch.log(2 * math.pi * sigma**2)).mean(0)
    else:
        fitted, sigma = best_bandwidth_nll(m.nll_grid)
    rows = []
    for j, h in enumerate(horizons):
        rows.append({
            "horizon_s": round(h * dt, 6), "n": int(m.ed.shape[0]),
            "ed": float(m.ed[:, j].mean()), "rmse": float(m.se[:, j].mean().sqrt()),
            "mean_d": float(m.mean_d[:, j].mean()), "energy": float(m.energy[:, j].mean()),
            "nll": float(m.nll[:, j].mean()),
            **{f"cov{round(100 * a)}": float(c) for a, c in zip(HDR_LEVELS, hdr_coverage(m.hdr[:, j], HDR_LEVELS), strict=True)},
            "nll_fitted_bw": float(fitted[j]), "nll_fitted_bandwidth": float(sigma[j]),
            "ade": float(m.ade.mean()), "fde": float(m.fde.mean()), "eade": float(m.eade.mean()),
            "efde": float(m.efde.mean()), "min_ade": float(m.min_ade.mean()), "min_fde": float(m.min_fde.mean()),
        })
    return rows
