"""Simulation-based calibration of a prediction route (Talts, Betancourt, Simpson, Vehtari and Gelman, 2018).

Draw windows and their latents from the model's prior predictive (``inference.lab.prior``), run the route on each
window, and rank every true value among L draws resampled by weight from the route's weighted posterior draws.
If the route's posterior is the model's, the weighted posterior CDF at the truth (its PIT) is uniform over the
prior, and the rank among L draws resampled from it with replacement is Binomial(L, PIT), uniform on 0 .. L.
Discrete statistics tie with the truth: the rank is the number of draws below it plus a uniform share of the ties
(randomised tie-breaking keeps it uniform). Each statistic's ranks are binned and tested with Pearson's
chi-square (scipy.stats.chisquare).

Statistics (index conventions of ``docs/design.md``): ``v_x``, ``v_y`` the desired velocity v_29 at the last
observed frame (it moves x_29 to x_30); ``x1_x`` .. ``x5_y`` the position 1 s and 5 s ahead; ``scale`` the
window's scale class (only with J > 1 classes); ``yields`` the number of yielding steps (q_t = 0) among the observed steps 1 .. 29.

``control="wide"`` moves every draw 1.5x away from its weighted mean before resampling: a posterior that is too
wide, which a working SBC must reject (a hump in the ranks).

The result also splits the same ranks by the route's ESS, a function of the data (so each part is uniform under
a correct posterior): windows whose weights are all but uniform, where the q = 1 proposal is the posterior, and
the others, where the decisions shape it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy import stats
from torch import Tensor

from inference.lab.draws import ROUTES, RouteDraws, observed_yields, route_draws
from inference.lab.prior import Truth, prior_windows, yield_count
from inference.nuts.kernel import HOPS
from inference.nuts.route import nuts_paths
from inference.types import HORIZON_STEPS, PredictConfig
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.params import OSPParams

SBC_ROUTES = (*ROUTES, "osp-nuts")
# osp-nuts: per window 2 chains (in 2 forked processes unless the windows are: the same draws) of 50 warm-up
# steps (the step size only: the mass matrix is fixed, nuts.kernel) and 50 draws each, with its mode hops after
# every transition, all kept at K = 100 (NUTS draws of this target are nearly uncorrelated, and SBC needs nearly
# independent draws; with another K they are evenly spaced over the chains)
NUTS_SBC = {"num_samples": 50, "warmup": 50, "chains": 2, "workers": 2}
STATISTICS = ("v_x", "v_y", "x1_x", "x1_y", "x5_x", "x5_y", "scale", "yields")
CONTROLS = ("wide",)
WIDE = 1.5                      # --control wide: draws moved this many times their distance from the weighted mean
RANK_DRAWS = 99                 # L: ranks 0 .. 99, 100 values, so 5, 10, 20 bins are equal
FLAT_ESS = 0.99                 # windows with ESS >= this x K: weights all but uniform (the decisions barely matter)


@dataclass
class SBCResult:
    """Ranks [N] in 0 .. ``draws`` per statistic, their chi-square p-values, and what they came from."""
    ranks: dict[str, np.ndarray]
    p_values: dict[str, float]
    n_bins: int
    draws: int
    info: dict = field(default_factory=dict)


def statistics(windows: Windows, truth: Truth, draws: RouteDraws, params: OSPParams,
               generator: torch.Generator) -> dict[str, tuple[Tensor, Tensor]]:
    """statistic -> (true value [N], the route's draws [N, K]) (module docstring)."""
    last = windows.n_obs - 1
    s1, s5 = HORIZON_STEPS[0] - 1, HORIZON_STEPS[-1] - 1
    yields = observed_yields(windows, draws.v, generator, params)
    out = {"v_x": (truth.v[:, last, 0], draws.v[:, :, last, 0]), "v_y": (truth.v[:, last, 1], draws.v[:, :, last, 1])}
    for name, s in (("x1", s1), ("x5", s5)):
        for axis, a in (("x", 0), ("y", 1)):
            out[f"{name}_{axis}"] = (windows.future[:, s, a], draws.samples[:, :, s, a])
    if params.n_scales > 1:                      # J = 1: no scale class, a constant (no test)
        out["scale"] = (truth.scale, draws.scale)
    out["yields"] = (yield_count(truth.q, windows.n_obs), yields)
    return {k: (t.to(torch.float64), d.to(torch.float64)) for k, (t, d) in out.items()}


def ranks_of(true: Tensor, draws: Tensor, weights: Tensor, generator: torch.Generator, L: int = RANK_DRAWS,
             control: str | None = None) -> Tensor:
    """[N] long in 0 .. L: the rank of ``true`` [N] among L draws resampled by ``weights`` [N, K] from ``draws``
    [N, K], ties broken uniformly at random; ``control="wide"`` widens the draws first (module docstring)."""
    if control == "wide":
        mean = (weights * draws).sum(-1, keepdim=True)
        draws = mean + WIDE * (draws - mean)
    elif control is not None:
        raise ValueError(f"control must be one of {CONTROLS} or None, got {control!r}")
    pick = torch.multinomial(weights, L, replacement=True, generator=generator)     # [N, L]
    chosen = draws.gather(1, pick)
    below = (chosen < true[:, None]).sum(-1)
    ties = (chosen == true[:, None]).sum(-1)
    share = torch.rand(len(true), generator=generator, dtype=torch.float64)
    return below + torch.floor(share * (ties + 1)).long()


def n_bins_for(n: int) -> int:
    """Equal bins of the L + 1 = 100 rank values with at least 5 windows expected in each (20 at most)."""
    return next((b for b in (20, 10, 5) if n / b >= 5), 2)


def uniformity_p(ranks: np.ndarray, L: int, n_bins: int) -> float:
    """Pearson chi-square p-value of the rank histogram (``n_bins`` equal bins of 0 .. L) against uniform."""
    counts = np.bincount(np.asarray(ranks) * n_bins // (L + 1), minlength=n_bins)
    return float(stats.chisquare(counts).pvalue)


def run_sbc(params: OSPParams, n_windows: int, seed: int = 0, method: str = "osp", control: str | None = None,
            config: PredictConfig | None = None, scenes: str = "vehicles", workers: int = 1) -> SBCResult:
    """SBC of ``method`` over ``n_windows`` prior-predictive windows (``scenes``: ``"vehicles"``, or ``"none"``:
    no vehicle, where the model is linear-Gaussian and the route's proposal is its exact posterior); ``workers``
    (osp-nuts only): forked processes for the windows, the same draws whatever their number."""
    if method not in SBC_ROUTES:
        raise ValueError(f"validate sbc: method {method!r} is not available; routes: {', '.join(SBC_ROUTES)}")
    if control not in (None, *CONTROLS):
        raise ValueError(f"validate sbc: control must be one of {CONTROLS}, got {control!r}")
    config = config or PredictConfig(seed=seed)
    start = time.perf_counter()
    with torch_threads(1):             # small tensors: one thread is faster, and far faster on a loaded machine
        windows, truth = prior_windows(params, n_windows, seed=seed, with_vehicles=scenes == "vehicles")
        t_sim = time.perf_counter() - start
        draws = nuts_draws(windows, params, config, workers=workers) if method == "osp-nuts" else route_draws(
            method, windows, params, config)
        gen = torch.Generator().manual_seed(int(seed) + 1)
        weights = draws.weights
        ranks, p_values = {}, {}
        n_bins = n_bins_for(n_windows)
        constant = []
        for name, (true, d) in statistics(windows, truth, draws, params, gen).items():
            if bool((d == true[:, None]).all()):    # every truth and draw equal (no yield without vehicles): no test
                constant.append(name)
                continue
            r = ranks_of(true, d, weights, gen, RANK_DRAWS, control).numpy()
            ranks[name], p_values[name] = r, uniformity_p(r, RANK_DRAWS, n_bins)
    # The same ranks split by a function of the data only (conditioning on data keeps them uniform under a correct
    # posterior; a split on the latents would not): windows whose weights are all but uniform, and the others.
    flat = (draws.ess >= FLAT_ESS * config.n_samples).numpy()
    by_ess = {}
    for label, sel in ((f"ess>={FLAT_ESS:g}K", flat), (f"ess<{FLAT_ESS:g}K", ~flat)):
        if sel.sum() >= 10:
            by_ess[label] = {"windows": int(sel.sum()), "p_values": {
                k: uniformity_p(r[sel], RANK_DRAWS, n_bins_for(int(sel.sum()))) for k, r in ranks.items()}}
    info = {"method": method, "windows": n_windows, "seed": seed, "control": control, "scenes": scenes,
            "samples": config.n_samples, "ess_mean": float(draws.ess.mean()),
            "refined": int(((draws.gain != 1.0) & (draws.gain != 0.0)).sum()),
            "step_gain": int((draws.gain == 0.0).sum()), "seconds_simulate": round(t_sim, 2),
            "seconds": round(time.perf_counter() - start, 2), "constant": constant,
            "nuts": {**NUTS_SBC, "hops": HOPS, "window_workers": workers} if method == "osp-nuts" else None}
    return SBCResult(ranks, p_values, n_bins, RANK_DRAWS, {**info, "by_ess": by_ess})


def nuts_draws(windows: Windows, params: OSPParams, config: PredictConfig, nuts: dict | None = None,
               workers: int = 1) -> RouteDraws:
    """``osp-nuts``'s draws as ``RouteDraws`` (``NUTS_SBC`` or ``nuts``: chains, warm-up, draws; ``workers``: forked
    processes for the windows): K kept NUTS draws of v with equal weights (so their weights' ESS is K), J = 1, the
    future from each draw's forward run."""
    pred, v = nuts_paths(windows, params, config, **(nuts or NUTS_SBC), window_workers=workers)
    B, K = pred.weights.shape
    return RouteDraws(torch.zeros(B, K, dtype=torch.float64), v, torch.zeros(B, K, dtype=torch.long),
                      torch.ones(B, dtype=torch.float64), pred.samples, torch.full((B,), float(K)))


def rank_figure(result: SBCResult, path) -> None:
    """One rank histogram per statistic, with the 99 % band of a uniform histogram's bin counts (binomial)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(result.ranks)
    cols = 4
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False)
    n = len(next(iter(result.ranks.values())))
    b, L = result.n_bins, result.draws
    lo, hi = stats.binom.ppf([0.005, 0.995], n, 1 / b)
    for ax, name in zip(axes.flat, names):
        counts = np.bincount(result.ranks[name] * b // (L + 1), minlength=b)
        ax.axhspan(lo, hi, color="0.85", zorder=0)
        ax.bar(np.arange(b), counts, width=0.9, color="C0")
        ax.set_title(f"{name}  p = {result.p_values[name]:.2g}", fontsize=9)
        ax.set_xticks([])
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    i = result.info
    fig.suptitle(f"SBC {i['method']}{' control ' + i['control'] if i['control'] else ''}: {n} windows, "
                 f"ranks among {L} draws, {b} bins (band: 99 % of a uniform bin)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


__all__ = [
    "CONTROLS",
    "NUTS_SBC",
    "SBC_ROUTES",
    "STATISTICS",
    "SBCResult",
    "n_bins_for",
    "nuts_draws",
    "rank_figure",
    "ranks_of",
    "run_sbc",
    "statistics",
    "uniformity_p",
]
