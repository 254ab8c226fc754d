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

Engines (``engine``, svi-map with v fixed only): with v fixed the AutoDelta guide's ELBO is the log joint
``log p(xhat | u, beta) + log p(u) + log p(beta)`` with (r, q) summed out per step, i.e. the model's one step
likelihood (``osp_pyro.interaction.step_log_likelihood``) summed over the steps, scaled by N / b on a mini-batch as
Pyro's plate scales it. ``"direct"`` (the default) takes the same ClippedAdam steps on that sum (AutoDelta's
coordinates for u, the same seeded batches, clipping and learning-rate decay) without Pyro's tracing, which was
most of the fit's time (tests/test_fit.py checks the objective against ``TraceEnum_ELBO``, its gradient against
central differences, and the steps against Pyro's). ``"pyro"``: ``pyro.infer.SVI`` itself. svi-normal and latent
v always run through Pyro.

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
import torch
from torch import Tensor

from inference.fit import FIT_METHODS
from inference.fit.steps import DTYPE, PreparedData, StepData, prepare_data, steps_model
from inference.optim import ClippedAdam
from inference.util.threads import torch_threads
from osp_pyro.interaction import step_log_likelihood
from osp_pyro.params import OSPParams

METHODS = tuple(m for m in FIT_METHODS if m.startswith("svi-"))     # the SVI routes: svi-map, svi-normal
DEFAULTS = {"epochs": 60, "batch_size": 256, "lr": 0.2, "lr_final": 0.05}
ENGINES = ("direct", "pyro")   # svi-map with v fixed: the same Adam steps on the model's step likelihood, or Pyro's SVI
ADAM = {"betas": (0.9, 0.99), "clip_norm": 100.0, "eps": 1e-8}      # ClippedAdam's settings (both engines)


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
            epochs: int = DEFAULTS["epochs"], batch_size: int = DEFAULTS["batch_size"], lr: float = DEFAULTS["lr"],
            use_all: bool = False, progress: bool = True, latent_v: bool = False, learn_sigma_v: bool = False,
            segment_length: int | None = None, init: str | OSPParams = "neutral",
            lr_final: float = DEFAULTS["lr_final"], threads: int | None = 1, max_seconds: float | None = None,
            data: PreparedData | None = None, lr_local: float = 0.005, obs_noise: str = "model",
            engine: str = "direct") -> SVIResult:
    """Fit u, beta (and with ``latent_v`` + ``learn_sigma_v`` sigma_v) by SVI, r and q enumerated (module doc).

    ``params``: fixed settings (sigma_x, dt, l, u_max, grids, priors; default ``OSPParams()``). ``init``:
    ``"neutral"`` (u = 0.5, beta = 0), ``"params"`` or an ``OSPParams``. ``epochs`` passes over the segments in
    mini-batches of ``batch_size`` segments; ClippedAdam with the learning rate decaying geometrically from
    ``lr`` to ``lr * lr_final`` over the run (``lr_local`` for the locations of the local v guide).
    ``obs_noise``: ``"model"`` (the anchored model's sd ``sigma_x``) or ``"differenced"`` (``sqrt(2) sigma_x``,
    the actual sd of ``xhat_{s+1} - xhat_s`` around ``g v dt`` when both positions carry independent noise;
    the written params keep ``sigma_x``) -- see the module docstring for what it changes. ``max_seconds`` stops
    after the epoch that exceeds it. ``data``: a ``prepare_data`` result to reuse. ``engine`` (svi-map with v
    fixed only; module docstring): ``"direct"`` or ``"pyro"`` (which clears Pyro's param store).
    """
    _check(method, obs_noise, latent_v, learn_sigma_v, engine)
    params = params or OSPParams()
    t_start = time.perf_counter()
    with torch_threads(threads):
        if data is None:
            data = prepare_data(table, params, use_all=use_all, latent_v=latent_v, learn_sigma_v=learn_sigma_v,
                                segment_length=segment_length)
        noise = math.sqrt(2.0) if obs_noise == "differenced" else 1.0
        model_params = params.replace(sigma_v=data.sigma_v, sigma_x=params.sigma_x * noise)
        init_values = _init_globals(params, init)
        n_batches = max(1, math.ceil(len(data.steps) / batch_size))
        lrd = lr_final ** (1.0 / max(1, epochs * n_batches))
        schedule = {"epochs": int(epochs), "batch_size": int(batch_size), "lr": float(lr), "lrd": lrd,
                    "lr_local": lr_local, "seed": int(seed), "progress": progress, "max_seconds": max_seconds,
                    "t_start": t_start}
        direct = method == "svi-map" and not latent_v and engine == "direct"
        run = (_run_direct(data.steps, model_params, init_values, schedule) if direct else
               _run_pyro(data, model_params, init_values, schedule, method, latent_v, learn_sigma_v))
    seconds = time.perf_counter() - t_start
    settings = {"method": method, "n_batches_per_epoch": n_batches, "batch_size": batch_size, "lr": lr,
                "lr_final": lr * lr_final, "obs_noise": obs_noise, "latent_v": latent_v,
                "learn_sigma_v": learn_sigma_v, "use_all": use_all, "seed": seed,
                "init": init if isinstance(init, str) else "params",
                "engine": "direct" if direct else "pyro"}
    return _result(params, data, table, run, settings, seconds)


def _check(method: str, obs_noise: str, latent_v: bool, learn_sigma_v: bool, engine: str) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if obs_noise not in ("model", "differenced"):
        raise ValueError(f"obs_noise must be 'model' or 'differenced', got {obs_noise!r}")
    if learn_sigma_v and not latent_v:
        raise ValueError("learn_sigma_v needs latent_v=True (with v fixed at a smoothed path sigma_v is biased low)")
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")


@dataclass
class _Run:
    """What an engine returns: the fitted globals (constrained) and its history."""
    median: dict              # u, beta (and sigma_v) at the end
    elbo: list                # mean mini-batch ELBO per epoch
    seconds_per_epoch: list
    final_elbo: float | None  # the full-data ELBO at the end (svi-map, v fixed)
    setup_seconds: float
    guide: object = None
    posterior: dict = field(default_factory=dict)


def _batches(N: int, schedule: dict):
    """The mini-batches of every epoch: a fresh seeded permutation of the N segments per epoch, cut in
    ``batch_size`` pieces; stops after the epoch that passes ``max_seconds``. Yields (epoch-end flag, batch)."""
    gen = torch.Generator().manual_seed(schedule["seed"])
    for _ in range(schedule["epochs"]):
        batches = torch.randperm(N, generator=gen).split(schedule["batch_size"])
        for i, batch in enumerate(batches):
            yield i == len(batches) - 1, batch
        limit = schedule["max_seconds"]
        if limit is not None and time.perf_counter() - schedule["t_start"] > limit:
            return


def _epochs(step, N: int, schedule: dict, desc: str) -> tuple[list[float], list[float]]:
    """Run ``step(batch) -> loss`` over ``_batches``; (ELBO per epoch, the mean of its batches' -loss; seconds per
    epoch), with a progress bar."""
    from tqdm.auto import tqdm
    bar = tqdm(total=schedule["epochs"], desc=desc, disable=not schedule["progress"], leave=False)
    hist, secs, losses, t0 = [], [], [], time.perf_counter()
    for last, batch in _batches(N, schedule):
        losses.append(step(batch))
        if last:
            hist.append(-float(np.mean(losses)))
            secs.append(time.perf_counter() - t0)
            losses, t0 = [], time.perf_counter()
            bar.update()
            bar.set_postfix(elbo=f"{hist[-1]:.2f}")
    bar.close()
    return hist, secs


def _map_objective(sd: StepData, params: OSPParams, priors: dict):
    """``-log p(xhat, u, beta)`` of the v-fixed steps model with (r, q) summed out, on a subsample scaled by
    N / b as Pyro's plate does: exactly what ``TraceEnum_ELBO`` gives for the AutoDelta guide (tests/test_guides.py)."""
    N = len(sd)

    def loss(u: Tensor, beta: Tensor, idx: Tensor | None = None) -> Tensor:
        part = sd.select(idx)
        ll = step_log_likelihood(part.anchor, part.obs, part.v, part.veh_pos, part.veh_vel, part.veh_mask, params,
                                 u=u, beta=beta)                                                   # [L, b]
        scale = 1.0 if idx is None else N / len(idx)
        return -(scale * torch.where(part.step_mask, ll, 0.0).sum() + priors["u"].log_prob(u)
                 + priors["beta"].log_prob(beta))
    return loss


def _run_direct(sd: StepData, params: OSPParams, init_values: dict, schedule: dict) -> _Run:
    """svi-map with v fixed: AutoDelta's ClippedAdam steps (same unconstrained coordinates, seeded batches, clipping,
    learning-rate decay) on ``_map_objective``, without Pyro's trace machinery (module docstring)."""

    from osp_pyro.model import default_priors
    priors = default_priors(params, DTYPE)
    to_u = torch.distributions.biject_to(priors["u"].support)         # AutoDelta's coordinates for u
    theta = [to_u.inv(init_values["u"]).clone(), init_values["beta"].clone()]
    for x in theta:
        x.requires_grad_(True)
    loss_of = _map_objective(sd, params, priors)
    adam = ClippedAdam(theta, schedule["lr"], schedule["lrd"], **ADAM)

    def step(batch) -> float:
        loss = loss_of(to_u(theta[0]), theta[1], batch)
        adam.step(torch.autograd.grad(loss, theta))
        return float(loss.detach())

    hist, secs = _epochs(step, len(sd), schedule, "svi-map")
    with torch.no_grad():
        u, beta = to_u(theta[0]), theta[1].detach().clone()
        final = -float(loss_of(u, beta))
    return _Run({"u": u, "beta": beta}, hist, secs, final, 0.0)


def _run_pyro(data: PreparedData, params: OSPParams, init_values: dict, schedule: dict, method: str,
              latent_v: bool, learn_sigma_v: bool) -> _Run:
    """Pyro's SVI: AutoDelta (svi-map) or AutoNormal (svi-normal) on the globals, with latent v an AutoNormal local
    guide on the increments; ``TraceEnum_ELBO``, ``pyro.optim.ClippedAdam`` (module docstring)."""
    import pyro
    from pyro import poutine
    from pyro.infer import SVI, TraceEnum_ELBO
    from pyro.infer.autoguide import AutoDelta, AutoGuideList, AutoNormal, init_to_value
    sd, N = data.steps, len(data.steps)
    sample_params = ("u", "beta", "sigma_v") if learn_sigma_v else ("u", "beta")

    def model(subsample=None):
        steps_model(sd, params, sample_params=sample_params, v_mode="increments" if latent_v else "data",
                    subsample=subsample)

    if learn_sigma_v:
        init_values["sigma_v"] = torch.tensor(data.sigma_v, dtype=DTYPE)
    if latent_v:
        v_seg = sd.v.transpose(0, 1)                                          # [N, L, 2]
        init_values["v0"] = v_seg[:, 0]
        init_values["dv"] = v_seg[:, 1:] - v_seg[:, :-1]
    pyro.clear_param_store()
    init_fn = init_to_value(values=init_values)
    globals_, local = list(sample_params), (["v0", "dv"] if latent_v else [])
    plates = dict(create_plates=lambda subsample=None: pyro.plate("segments", N, dim=-1, subsample=subsample))
    if method == "svi-map" and latent_v:
        guide = AutoGuideList(model, **plates)
        guide.append(AutoDelta(poutine.block(model, expose=globals_), init_loc_fn=init_fn))
        guide.append(AutoNormal(poutine.block(model, expose=local), init_loc_fn=init_fn, init_scale=0.01))
    elif method == "svi-map":
        guide = AutoDelta(poutine.block(model, expose=globals_), init_loc_fn=init_fn, **plates)
    else:
        guide = AutoNormal(poutine.block(model, expose=globals_ + local), init_loc_fn=init_fn, init_scale=0.01,
                           **plates)

    def optim_args(name: str) -> dict:
        # the local v parameters (m/s, increments ~ sigma_v) need far smaller steps than the globals
        is_local = "locs.v0" in name or "locs.dv" in name
        return {"lr": schedule["lr_local"] if is_local else schedule["lr"], "lrd": schedule["lrd"],
                "betas": ADAM["betas"], "clip_norm": ADAM["clip_norm"]}

    elbo = TraceEnum_ELBO(max_plate_nesting=2)
    svi = SVI(model, guide, pyro.optim.ClippedAdam(optim_args), elbo)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(schedule["seed"])
        t_setup = time.perf_counter()
        guide(subsample=None)                        # set the guide up on the full data (init values are full size)
        importlib.import_module("torch._dynamo")    # torch.optim imports it on first use: seconds, once per process
        setup_seconds = time.perf_counter() - t_setup
        hist, secs = _epochs(lambda batch: svi.step(subsample=batch), N, schedule, method)
        with torch.no_grad():
            final = -elbo.loss(model, guide) if method == "svi-map" and not latent_v else None
        some = torch.arange(min(N, schedule["batch_size"]))
        median = {k: v.detach() for k, v in guide.median(subsample=some).items() if k in globals_}
        posterior = {}
        if method == "svi-normal":
            qs = guide.quantiles([0.05, 0.5, 0.95], subsample=some)
            posterior = {k: [x.detach().tolist() for x in qs[k]] for k in globals_}
    return _Run(median, hist, secs, final, setup_seconds, guide, posterior)


def _result(params: OSPParams, data: PreparedData, table: pd.DataFrame, run: _Run, settings: dict,
            seconds: float) -> SVIResult:
    """The fitted OSPParams (provenance in ``extra``) and the record of the run."""
    method, latent_v, learn_sigma_v = settings["method"], settings["latent_v"], settings["learn_sigma_v"]
    hist = run.elbo
    u = run.median["u"].clamp(-1.0, 1.0)
    fitted_sigma_v = float(run.median["sigma_v"]) if learn_sigma_v else data.sigma_v
    record = {
        **settings, "elbo": hist, "seconds_per_epoch": run.seconds_per_epoch, "epochs": len(hist),
        "final_elbo": run.final_elbo, "counts": data.counts, "prepare_seconds": round(data.seconds, 3),
        "setup_seconds": round(run.setup_seconds, 3), "seconds": round(seconds, 3),
        "sigma_v_kalman": data.sigma_v, "sigma_v_std_error": data.smoothed.std_error,
    }
    engine = "the model's step likelihood, direct" if settings["engine"] == "direct" else "Pyro SVI, TraceEnum_ELBO"
    extra = {
        "method": f"{method} ({engine}; r, q enumerated; "
                  f"{'latent v, AutoNormal local guide' if latent_v else 'v fixed at the Kalman-smoothed estimates'})",
        "counts": data.counts, "epochs": len(hist), "elbo_last": hist[-1] if hist else None,
        "final_elbo": run.final_elbo, "seconds": round(seconds, 3), "seed": settings["seed"],
        "use_all": settings["use_all"], "latent_v": latent_v, "obs_noise": settings["obs_noise"],
        "engine": settings["engine"],
        "data": {"clips": sorted(data.tracks.index["clip"].unique().tolist()), "rows": int(len(table))},
        "sigma_v_source": "SVI" if learn_sigma_v else "Kalman ML (inference.fit.tracks.smooth)",
    }
    if run.posterior:
        extra["posterior_quantiles_5_50_95"] = run.posterior
    fitted = params.replace(u=tuple(u.tolist()), beta=tuple(run.median["beta"].tolist()), sigma_v=fitted_sigma_v,
                            source=f"fitted by osp-pyro {method} on {data.tracks.index['clip'].nunique()} clip(s)",
                            extra=extra)
    return SVIResult(fitted, record, run.guide, data, run.posterior)
