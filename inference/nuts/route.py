"""``osp-nuts``: the NUTS reference as a prediction route. Per window, ``nuts.kernel`` draws v_0 .. v_29 from the
observed window's posterior (4 chains, the decisions summed out), then the osp sampler's forward sampling
(``sampling.forward``) runs from K of those draws of v_29, evenly spaced over the pooled chains, equally weighted.

Slow by design (seconds to a minute per window: every NUTS step costs tens of gradient evaluations), for small
window counts: more than ``MAX_WINDOWS`` windows is refused. J = 1 only (``nuts.kernel``). ``nuts_paths`` also
returns the kept draws of v_0 .. v_29, for simulation-based calibration (``lab.sbc``), which runs it on more
windows. In the registry of methods as ``osp-nuts`` (``inference.evaluation.methods``), at its default budget;
the lab's table, agreement script and SBC call it with their own.
"""
from __future__ import annotations

import numpy as np
import torch

from inference.nuts.kernel import NutsResult, nuts_window
from inference.sampling.context import make_context, read_options
from inference.sampling.forward import forward
from inference.sampling.sampler import check_observed, relative_observations
from inference.sampling.vehicles import Vehicles
from inference.types import PredictConfig, Prediction, check_prediction
from inference.util.forked import forked_map
from inference.util.noise import window_keys
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.params import OSPParams

MAX_WINDOWS = 64
DTYPE = torch.float64


def window_seed(config: PredictConfig, key: int) -> int:
    """NUTS's seed for one window: from the config's seed and the window's key, so independent of batch order
    (below 4e6: ``nuts_window`` seeds chain c with ``seed * 1000 + c``, and numpy takes 32 bits)."""
    return (int(config.seed) * 1_000_003 + int(key)) % 4_000_000


def thin(draws: np.ndarray, k: int) -> torch.Tensor:
    """[k, ...] of the pooled ``draws`` [chains, S, ...], evenly spaced (all chains equally)."""
    pooled = draws.reshape(-1, *draws.shape[2:])
    idx = np.linspace(0, len(pooled) - 1, k).round().astype(int)
    return torch.as_tensor(pooled[idx], dtype=DTYPE)


def predict_nuts(windows: Windows, params: OSPParams, config: PredictConfig, num_samples: int = 500,
                 warmup: int = 500, chains: int = 4, workers: int = 1) -> Prediction:
    """``osp-nuts``: equally weighted samples [B, K, n_pred, 2] of the posterior predictive (module docstring).

    ``Prediction.ess`` is ArviZ's bulk ESS of the NUTS draws of v_29 (the smaller of x and y, over all
    ``chains x num_samples`` draws, not the K kept); ``info["rhat_max"]`` the largest R-hat."""
    if len(windows) > MAX_WINDOWS:
        raise ValueError(f"osp-nuts is a slow reference for small window counts: at most {MAX_WINDOWS} windows, "
                         f"got {len(windows)} (select fewer, e.g. every 64th)")
    return nuts_paths(windows, params, config, num_samples, warmup, chains, workers)[0]


def nuts_paths(windows: Windows, params: OSPParams, config: PredictConfig, num_samples: int = 500,
               warmup: int = 500, chains: int = 4, workers: int = 1,
               window_workers: int = 1) -> tuple[Prediction, torch.Tensor]:
    """(``predict_nuts``'s Prediction, the K kept NUTS draws [B, K, n_obs, 2] of v_0 .. v_29 behind its samples),
    for any number of windows (simulation-based calibration runs it on hundreds); ``workers``: forked processes
    for each window's chains; ``window_workers`` (> 1): forked processes for the windows instead, each running its
    windows' chains one after another. The draws are the same either way (each chain's seed is its window's key's
    and its own number)."""
    if not len(windows):
        raise ValueError("osp-nuts: no windows to predict")
    check_observed(windows, params)
    K = config.n_samples
    keys = window_keys(windows.index)
    chain_workers = 1 if window_workers > 1 else workers
    one = lambda b: nuts_window(windows.select([b]), params, num_samples, warmup, chains,          # noqa: E731
                                window_seed(config, int(keys[b])), chain_workers)
    results: list[NutsResult] = list(forked_map(one, range(len(windows)), window_workers))
    paths = torch.stack([thin(r.v, K) for r in results])                                # [B, K, n_obs, 2]
    v29 = paths[:, :, -1]                                                                # [B, K, 2]
    opts = read_options(config)
    with torch_threads(opts.threads), torch.inference_mode():
        ctx = make_context(params, config, windows.n_obs, windows.n_pred, options=opts)
        origin, _ = relative_observations(windows)
        veh = Vehicles.of(windows, config.vehicles, params.min_vehicle_speed, origin)
        centre = v29.mean(1)
        start = v29 if ctx.random_walk else centre[:, None].expand_as(v29)
        rows = ctx.bank.bank.rows(keys, K)
        samples, _ = forward(ctx, origin, start, veh, rows, windows.n_obs, windows.n_pred, centre)
    ess = torch.tensor([float(r.ess_bulk.min()) for r in results], dtype=DTYPE)
    info = {"n_windows": len(windows), "rhat_max": max(float(r.rhat.max()) for r in results),
            "chains": chains, "num_samples": num_samples, "warmup": warmup}
    pred = Prediction(samples=samples, weights=torch.full((len(windows), K), 1.0 / K, dtype=windows.observed.dtype),
                      ess=ess, info=info)
    return check_prediction(windows, pred), paths


__all__ = ["MAX_WINDOWS", "nuts_paths", "predict_nuts"]
