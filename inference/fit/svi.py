"""Pyro SVI for OSP (``fit_svi``): the globals fitted with r_t and q_t summed out by ``TraceEnum_ELBO``.

What is fitted
==============
The globals ``u`` (f_u nodes, prior: the model's truncated normal on [-1, 1]) and ``beta`` (risk grid, Normal
prior) -- optionally ``sigma_v`` -- of the anchored OSP model (``docs/design.md``), on **the block descent's
training data** (``inference.fit.steps.prepare_data``: the tracks, exclusions, sigma_v and smoothed v of
``inference.fit.tracks``), by the time-plated form of the model's one transition
(``osp_pyro.model.osp_steps_model``: ``plate("steps", L, dim=-2)`` inside ``plate("segments", N, dim=-1,
subsample=...)``; no Python loop over pedestrians or time, one ``r``, one ``q`` and one observation site per
model call, ``TraceEnum_ELBO(max_plate_nesting=2)``). Mini-batches are segments (chunks of pedestrians'
tracks): ``pyro.plate(subsample=...)`` with a fresh permutation every epoch.

**Default: v fixed (conditioned) at the Kalman-smoothed estimates**, as in the paper. Why: (1) it is the paper's
estimator with the hard per-step q replaced by the exact sum over (r, q), so the two fits differ only in that
(the comparison is clean); (2) given v the steps are conditionally independent (anchored observations), so the
objective is an exact marginal likelihood of (u, beta), deterministic up to mini-batching, and only steps with a
candidate carry information; (3) on simulated scenes it recovers the truth better than the latent-v option
below. Its cost: v is estimated as if nobody yielded outside Q and is not refined by the fit.
``latent_v=True`` makes v latent with an ``AutoNormal`` local guide on the non-centred increments ``(v0, dv)``:
``v_0 ~ N(0, V0_SCALE^2 I)``, ``dv ~ N(0, sigma_v^2 I)``, initialised at the smoothed v, whole tracks per row by
default (segments shorter than a yielding stretch let v drop to the yielding speed); ``learn_sigma_v=True``
then also fits sigma_v (with v fixed at a *smoothed* path sigma_v would be biased low, so it is not offered
there). On simulated scenes it is *worse* than v fixed: the mean-field guide on a random walk is a poor
posterior. It is an option, not a recommendation.

``obs_noise="differenced"`` (not the default, which is the model as designed): the anchored likelihood says
``xhat_{s+1} - xhat_s ~ N(g v dt, sigma_x^2)``, but when both positions carry independent noise the difference has
variance ``2 sigma_x^2``; with the model's ``sigma_x`` the mixture mistakes position noise for yielding. Using
``sqrt(2) sigma_x`` in the SVI likelihood recovers simulated truths better (``tests/test_guides.py`` checks the
direction). The predictor's weights use the same anchored model, so the change belongs in the model
(``docs/design.md``), not only here.

Guides: ``svi-map`` = ``AutoDelta`` (MAP in the constrained space: u lives on the prior's support
``interval(-1, 1)``, a sigmoid bijection, so it stays strictly inside [-1, 1]); ``svi-normal`` = ``AutoNormal``
(mean field; the params written are the posterior medians, 5/50/95 % quantiles go to ``extra``). Note that with
v fixed this posterior ignores the uncertainty of v and of sigma_v (it is narrower than the truth).
"""
from __future__ import annotations

import importlib
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pyro
import torch
from pyro import poutine
from pyro.infer import SVI, TraceEnum_ELBO
from pyro.infer.autoguide import AutoDelta, AutoGuideList, AutoNormal, init_to_value
from torch import Tensor

from osp_pyro.params import OSPParams

from inference.fit import FIT_METHODS
from inference.fit.steps import DTYPE, PreparedData, prepare_data, steps_model
from inference.util.threads import torch_threads

METHODS = tuple(m for m in FIT_METHODS if m.startswith("svi-"))     # the SVI routes: svi-map, svi-normal
DEFAULTS = {"epochs": 60, "batch_size": 256, "lr": 0.2, "lr_final": 0.05}


@dataclass
class SVIResult:
    params: OSPParams
    record: dict              # elbo [epochs], seconds [epochs], counts, settings, ...
    guide: object = None
    data: PreparedData | None = None
    posterior: dict = field(default_factory=dict)   # svi-normal: quantiles per site


def _init_globals(params: OSPParams, init: str | OSPParams) -> dict[str, Tensor]:
    if isinstance(init, OSPParams):
        u0, b0 = init.tensors(DTYPE)
    elif init == "neutral":
        u0, b0 = torch.full((params.n_u,), 0.5, dtype=DTYPE), torch.zeros(len(params.beta), dtype=DTYPE)
    elif init == "params":
        u0, b0 = params.tensors(DTYPE)
    else:
        raise ValueError(f"init must be 'neutral', 'params' or an OSPParams, got {init!r}")
    return {"u": u0.clamp(-0.98, 0.98), "beta": b0}


def fit_svi(table: pd.DataFrame, params: OSPParams | None = None, *, method: str = "svi-map", seed: int = 0,
            epochs: int | None = None, batch_size: int | None = None, lr: float | None = None,
            use_all: bool = False, progress: bool = True, latent_v: bool = False, learn_sigma_v: bool = False,
            segment_length: int | None = None, init: str | OSPParams = "neutral", lr_final: float | None = None,
            threads: int | None = 1, max_seconds: float | None = None, data: PreparedData | None = None,
            lr_local: float = 0.005, obs_noise: str = "model") -> SVIResult:
    """Fit u, beta (and with ``latent_v`` + ``learn_sigma_v`` sigma_v) by SVI, r and q enumerated (module doc).

    ``params``: fixed settings (sigma_x, dt, l, u_max, grids, priors; default ``OSPParams()``). ``init``:
    ``"neutral"`` (u = 0.5, beta = 0), ``"params"`` or an ``OSPParams``. ``epochs`` passes over the segments in
    mini-batches of ``batch_size`` segments; ClippedAdam with the learning rate decaying geometrically from
    ``lr`` to ``lr * lr_final`` over the run (``lr_local`` for the locations of the local v guide).
    ``obs_noise``: ``"model"`` (the anchored model's sd ``sigma_x``) or ``"differenced"`` (``sqrt(2) sigma_x``,
    the actual sd of ``xhat_{s+1} - xhat_s`` around ``g v dt`` when both positions carry independent noise;
    the written params keep ``sigma_x``) -- see the module docstring for what it changes. ``max_seconds`` stops
    after the epoch that exceeds it. ``data``: a ``prepare_data`` result to reuse. Clears Pyro's param store.
    """
    from tqdm.auto import tqdm

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if obs_noise not in ("model", "differenced"):
        raise ValueError(f"obs_noise must be 'model' or 'differenced', got {obs_noise!r}")
    if learn_sigma_v and not latent_v:
        raise ValueError("learn_sigma_v needs latent_v=True (with v fixed at a smoothed path sigma_v is biased low)")
    params = params or OSPParams()
    epochs = int(epochs or DEFAULTS["epochs"])
    batch_size = int(batch_size or DEFAULTS["batch_size"])
    lr = float(lr or DEFAULTS["lr"])
    lr_final = float(lr_final or DEFAULTS["lr_final"])
    t_start = time.perf_counter()
    with torch_threads(threads):
        if data is None:
            data = prepare_data(table, params, use_all=use_all, latent_v=latent_v, learn_sigma_v=learn_sigma_v,
                                segment_length=segment_length)
        sd = data.steps
        N = len(sd)
        sigma_v = data.sigma_v
        noise = math.sqrt(2.0) if obs_noise == "differenced" else 1.0
        model_params = params.replace(sigma_v=sigma_v, sigma_x=params.sigma_x * noise)
        sample_params = ("u", "beta", "sigma_v") if learn_sigma_v else ("u", "beta")
        v_mode = "increments" if latent_v else "data"

        def model(subsample=None):
            steps_model(sd, model_params, sample_params=sample_params, v_mode=v_mode, subsample=subsample)

        init_values = _init_globals(params, init)
        if learn_sigma_v:
            init_values["sigma_v"] = torch.tensor(sigma_v, dtype=DTYPE)
        if latent_v:
            v_seg = sd.v.transpose(0, 1)                                          # [N, L, 2]
            init_values["v0"] = v_seg[:, 0]
            init_values["dv"] = v_seg[:, 1:] - v_seg[:, :-1]
        pyro.clear_param_store()

        def create_plates(subsample=None):
            return pyro.plate("segments", N, dim=-1, subsample=subsample)

        init_fn = init_to_value(values=init_values)
        globals_ = list(sample_params)
        local = ["v0", "dv"] if latent_v else []
        if method == "svi-map" and latent_v:
            guide = AutoGuideList(model, create_plates=create_plates)
            guide.append(AutoDelta(poutine.block(model, expose=globals_), init_loc_fn=init_fn))
            guide.append(AutoNormal(poutine.block(model, expose=local), init_loc_fn=init_fn, init_scale=0.01))
        elif method == "svi-map":
            guide = AutoDelta(poutine.block(model, expose=globals_), init_loc_fn=init_fn, create_plates=create_plates)
        else:
            guide = AutoNormal(poutine.block(model, expose=globals_ + local), init_loc_fn=init_fn, init_scale=0.01,
                               create_plates=create_plates)

        n_batches = max(1, math.ceil(N / batch_size))
        total_steps = epochs * n_batches
        lrd = lr_final ** (1.0 / max(1, total_steps))

        def optim_args(name: str) -> dict:
            # the local v parameters (m/s, increments ~ sigma_v) need far smaller steps than the globals
            is_local = "locs.v0" in name or "locs.dv" in name
            return {"lr": lr_local if is_local else lr, "lrd": lrd, "betas": (0.9, 0.99), "clip_norm": 100.0}

        optim = pyro.optim.ClippedAdam(optim_args)
        elbo = TraceEnum_ELBO(max_plate_nesting=2)
        svi = SVI(model, guide, optim, elbo)
        gen = torch.Generator().manual_seed(int(seed))
        hist, secs = [], []
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            t_setup = time.perf_counter()
            guide(subsample=None)                        # set the guide up on the full data (init values are full size)
            importlib.import_module("torch._dynamo")    # torch.optim imports it on first use: seconds, once per process
            setup_seconds = time.perf_counter() - t_setup
            bar = tqdm(range(epochs), desc=method, disable=not progress, leave=False)
            for _ in bar:
                t0 = time.perf_counter()
                perm = torch.randperm(N, generator=gen)
                losses = [svi.step(subsample=batch) for batch in perm.split(batch_size)]
                secs.append(time.perf_counter() - t0)
                hist.append(-float(np.mean(losses)))
                bar.set_postfix(elbo=f"{hist[-1]:.2f}")
                if max_seconds is not None and time.perf_counter() - t_start > max_seconds:
                    break
            with torch.no_grad():
                final = -elbo.loss(model, guide) if method == "svi-map" and not latent_v else None

            median = {k: v.detach() for k, v in guide.median(subsample=torch.arange(min(N, batch_size))).items()
                      if k in globals_}
            posterior = {}
            if method == "svi-normal":
                qs = guide.quantiles([0.05, 0.5, 0.95], subsample=torch.arange(min(N, batch_size)))
                posterior = {k: [x.detach().tolist() for x in qs[k]] for k in globals_}
    u = median["u"].clamp(-1.0, 1.0)
    beta = median["beta"]
    fitted_sigma_v = float(median["sigma_v"]) if learn_sigma_v else sigma_v
    seconds = time.perf_counter() - t_start
    record = {
        "method": method, "elbo": hist, "seconds_per_epoch": secs, "epochs": len(hist),
        "final_elbo": final, "n_batches_per_epoch": n_batches, "batch_size": batch_size, "lr": lr,
        "lr_final": lr * lr_final, "obs_noise": obs_noise, "latent_v": latent_v, "learn_sigma_v": learn_sigma_v,
        "use_all": use_all,
        "init": init if isinstance(init, str) else "params", "seed": seed,
        "counts": data.counts, "prepare_seconds": round(data.seconds, 3), "setup_seconds": round(setup_seconds, 3),
        "seconds": round(seconds, 3),
        "sigma_v_kalman": sigma_v, "sigma_v_std_error": data.smoothed.std_error,
    }
    extra = {
        "method": f"{method} (Pyro SVI, TraceEnum_ELBO with r, q enumerated; "
                  f"{'latent v, AutoNormal local guide' if latent_v else 'v fixed at the Kalman-smoothed estimates'})",
        "counts": data.counts, "epochs": len(hist), "elbo_last": hist[-1] if hist else None, "final_elbo": final,
        "seconds": round(seconds, 3), "seed": seed, "use_all": use_all, "latent_v": latent_v, "obs_noise": obs_noise,
        "data": {"clips": sorted(data.tracks.index["clip"].unique().tolist()), "rows": int(len(table))},
        "sigma_v_source": "SVI" if learn_sigma_v else "Kalman ML (inference.fit.tracks.smooth)",
    }
    if posterior:
        extra["posterior_quantiles_5_50_95"] = posterior
    fitted = params.replace(u=tuple(u.tolist()), beta=tuple(beta.tolist()), sigma_v=fitted_sigma_v,
                            source=f"fitted by osp-pyro {method} on {data.tracks.index['clip'].nunique()} clip(s)",
                            extra=extra)
    return SVIResult(fitted, record, guide, data, posterior)


