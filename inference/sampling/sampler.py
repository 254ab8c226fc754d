"""OSP prediction by importance sampling (``osp``, ``osp-av``, ``osp-no-vehicles``): the default, correct sampler.

One chunk of pedestrian-windows goes ``proposal`` (q = 1 and gain-h draws of v_0..v_29) -> ``weights`` (the
observed window's importance weights) -> ``forward`` (50 free steps), everything relative to each window's
origin ``xhat_29`` and shifted back in float64 at the end. ``run_chunks`` runs the chunks, optionally in forked
workers (keyed noise: results do not depend on chunking, order or workers); ``predict_osp`` is the predictor.
Vehicles: ``config.vehicles`` ``"cv"`` (``geometry.extrapolate_vehicles``), ``"true"`` (the AV scenario) or
``"none"``. Options: ``inference.options.SamplerOptions``.
"""
from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

import torch
from torch import Tensor

from inference.importance import DecisionMarginals
from inference.sampling.context import Context, make_context, read_options
from inference.sampling.forward import OUT_DTYPE, forward
from inference.sampling.heading import from_frame, heading_frame, to_frame, vehicles_to_frame
from inference.sampling.noise import noise_mixture
from inference.sampling.stepgain import step_gain_weights
from inference.sampling.vehicles import Vehicles
from inference.types import PredictConfig, Prediction, check_prediction, name_windows
from inference.util import scratch
from inference.util.forked import forked_map
from inference.util.noise import window_keys
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.drift import preferred_drift
from osp_pyro.params import OSPParams


def relative_observations(windows: Windows) -> tuple[Tensor, Tensor]:
    """(origin [B, 2] = xhat_29, observed positions relative to it [B, n_obs, 2]), float64."""
    obs = windows.observed.to(torch.float64)
    origin = obs[:, -1].clone()
    return origin, obs - origin[:, None]


def predict_chunk(windows: Windows, params: OSPParams, config: PredictConfig, ctx: Context,
                  out: Tensor | None = None, weights_fn: Callable = step_gain_weights) -> Prediction:
    """The OSP importance sampler on one chunk (``out``: optional float64 buffer for the samples; ``weights_fn``:
    the observed window's importance step, ``stepgain.step_gain_weights`` or ``csis.csis_weights``)."""
    origin, obs = relative_observations(windows)
    frame = heading_frame(windows.observed, params)     # None unless the transient is anisotropic (sampling.heading)
    obs = to_frame(obs, frame)
    B, n_obs, _ = obs.shape
    K = config.n_samples
    rows = ctx.bank.bank.rows(window_keys(windows.index), K)                # [B, K]
    veh = vehicles_to_frame(Vehicles.of(windows, config.vehicles, params.min_vehicle_speed, origin), frame)
    w, _ = weights_fn(ctx, obs, veh, rows)          # observed_weights + the mixture where yields were likely
    weights = torch.softmax(w.log_ratio, -1)
    if ctx.random_walk:
        v29, vcenter = w.vmean[:, -1][:, None] + w.dev29, w.vmean[:, -1]
    else:
        # E[v_29 | data] = E_q[v_29] + sum_k (w_k - 1/K) dev_k: the proposal's mean is exact (E_q[dev] = 0),
        # so with uniform weights (no candidate observed) the estimate is exact, not a Monte Carlo mean.
        vcenter = w.vmean[:, -1] + ((weights - 1.0 / K)[..., None] * w.dev29).sum(1)
        v29 = vcenter[:, None].expand(B, K, 2)
    scale = w.scale if ctx.random_walk else None                       # each sample's f_c (J > 1)
    e29 = w.transient                                                   # each sample's transient (sampling.transient)
    # one rho: e_29 held at the weighted mean, as v_29; each class its own rho (w.e_rho): every sample keeps its
    # e_29 and decays at its class's rate, so the samples keep their importance weights
    if e29 is not None and not ctx.random_walk and w.e_rho is None:
        e29 = (weights[..., None] * e29).sum(1, keepdim=True).expand(B, K, 2)
    drift = preferred_drift(windows.observed.double(), params) if params.drifting else None   # osp_pyro.drift
    drift = None if drift is None else to_frame(drift, frame)
    samples, st_fwd = forward(ctx, origin if frame is None else torch.zeros_like(origin), v29, veh, rows, n_obs,
                              windows.n_pred, vcenter, out, scale, e29, w.e_rho, drift)
    if frame is not None:                              # back to x / y, then the origin
        samples.copy_(from_frame(samples.to(torch.float64), frame) + origin[:, None, None])
    info = {"collapsed": int((w.ess < ctx.options.collapse_fraction * K).sum()), "ess_sum": float(w.ess.sum()),
            "n_windows": B, "refined": w.refined, **w.stats, **st_fwd}
    # Held-constant forward: every sample is a draw of the decisions given the same velocity, so equally weighted.
    # The observed steps' decisions are those of the weighted draws of v either way (``w.decisions``).
    out_w = weights if ctx.random_walk or w.e_rho is not None else torch.full_like(weights, 1.0 / K)
    pred = Prediction(samples=samples, weights=out_w.to(windows.observed.dtype), ess=w.ess, info=info)
    if w.decisions is not None:
        d = w.decisions
        pred.p_attention, pred.p_none, pred.p_yield, pred.p_scale = d.p_attention, d.p_none, d.p_yield, d.p_scale
    return pred


def add_info(total: dict, part: dict) -> dict:
    """Sum the diagnostics of ``part`` into ``total``."""
    for k, v in part.items():
        total[k] = total.get(k, 0) + v
    return total


@lru_cache(maxsize=1)
def stream_buffer(shape: tuple, dtype: torch.dtype = OUT_DTYPE) -> Tensor:
    """The one reused sample buffer of ``run_chunks(keep=False)`` in this process, touched once (a long-running
    worker, such as a Dask worker running one chunk per task, then pays for fresh pages once, not per call)."""
    return torch.empty(shape, dtype=dtype).fill_(0.0)


def run_chunks(windows: Windows, params: OSPParams, config: PredictConfig, ctx: Context, chunk: int,
               workers: int = 1, keep: bool = True, chunk_fn: Callable = predict_chunk,
               single_sample: bool = False, out_dtype: torch.dtype | None = None) -> tuple[Prediction | None, dict]:
    """``chunk_fn`` (a ``predict_chunk``) over ``windows`` chunk by chunk; ``workers`` > 1 forks that many
    processes, each taking every ``workers``-th chunk (the chunks are independent: keyed noise, no shared state).

    ``keep``: write samples, weights, ESS (and ``single_sample`` flags) into one output (shared memory with
    workers); otherwise every worker reuses a single chunk buffer and only the diagnostics come back
    (``bench``: a streaming predictor, whose peak memory is not that of all of DUT's samples). ``out_dtype``: the
    samples' dtype, float64 (None: ``util.scratch.positions_dtype``, float64 unless the caller stores float32), or
    float32: the float64 samples rounded once (``forward``).
    """
    B, K, n_pred = len(windows), config.n_samples, windows.n_pred
    out_dtype = out_dtype or scratch.positions_dtype(OUT_DTYPE)
    starts = list(range(0, B, chunk))
    # predict_chunk (or a partial of it) and the sigma_x mixture (``noise.NoiseMixture``) give decisions
    decide = keep and ctx.decisions and (getattr(chunk_fn, "func", chunk_fn) is predict_chunk
                                         or getattr(chunk_fn, "decisions", False))
    if keep:
        # (forked workers write into shared memory; one process may reuse its buffer: ``util.scratch``)
        samples = torch.empty(B, K, n_pred, 2, dtype=out_dtype) if workers > 1 else \
            scratch.empty("samples", (B, K, n_pred, 2), out_dtype)
        weights = torch.empty(B, K, dtype=windows.observed.dtype)
        ess = torch.empty(B, dtype=torch.float64)
        single = torch.zeros(B, dtype=torch.bool)
        n, V = windows.n_obs - 1, windows.vehicle_mask.shape[1]
        dec = [torch.empty(*s, dtype=torch.float64) for s in ((B, n, V), (B, n), (B, n), (B, params.n_scales))] \
            if decide else []
        if workers > 1:
            for t in (samples, weights, ess, single, *dec):
                t.share_memory_()

    def work(rank: int) -> dict:
        info: dict = {}
        buf = None if keep else stream_buffer((min(chunk, B), K, n_pred, 2), out_dtype)
        with torch.inference_mode():
            for a in starts[rank::workers]:
                b = min(a + chunk, B)
                part = windows.select(torch.arange(a, b))
                pred = chunk_fn(part, params, config, ctx, out=samples[a:b] if keep else buf)
                if keep:
                    weights[a:b], ess[a:b] = pred.weights, pred.ess
                    if pred.single_sample is not None:
                        single[a:b] = pred.single_sample
                    for t, part in zip(dec, (pred.p_attention, pred.p_none, pred.p_yield, pred.p_scale)):
                        t[a:b] = part
                add_info(info, pred.info)
        return info

    info: dict = {}
    for part in forked_map(work, range(max(workers, 1)), workers):
        add_info(info, part)
    if not keep:
        return None, info
    pred = Prediction(samples, weights, ess, single if single_sample else None, info)
    if decide:
        pred.p_attention, pred.p_none, pred.p_yield, pred.p_scale = dec
    return pred, info


def check_observed(windows: Windows, params: OSPParams | None) -> None:
    """The samplers' inputs: parameters given, observed positions finite."""
    if params is None:
        raise ValueError("OSP needs parameters")
    bad = ~torch.isfinite(windows.observed).flatten(1).all(-1)
    if bad.any():
        raise ValueError(f"observed positions must be finite: {name_windows(windows, bad)}")


def predict_osp(windows: Windows, params: OSPParams, config: PredictConfig) -> Prediction:
    """Weighted samples [B, K, n_pred, 2] of the OSP posterior predictive: float64 absolute positions, exact to
    the hot dtype relative to each window's origin xhat_29 (the module docstring; float32, the same rounded once,
    inside ``util.scratch.reusing(positions=torch.float32)``)."""
    check_observed(windows, params)
    opts = read_options(config)
    with torch_threads(opts.threads):
        ctx = make_context(params, config, windows.n_obs, windows.n_pred, options=opts)
        # a place's sigma_x over its spread: the mixture over its nodes (sampling.noise; one node: None)
        mixture = noise_mixture(params, config, windows, opts, predict_chunk)
        pred, _ = run_chunks(windows, params, config, ctx, opts.chunk_size, opts.workers,
                             chunk_fn=mixture or predict_chunk)
    return check_prediction(windows, pred)


def window_decisions(windows: Windows, params: OSPParams, n_samples: int = 100, seed: int = 0,
                     config: PredictConfig | None = None) -> DecisionMarginals:
    """The decisions of every pedestrian-window as ``predict_osp`` returns them with its samples: a reading of
    the one sampler's prediction (``config``, default ``PredictConfig(n_samples, seed)``)."""
    return DecisionMarginals.of(predict_osp(windows, params, config or PredictConfig(n_samples=n_samples, seed=seed)))


def track_context(observed: Tensor, vehicles: Tensor, vehicle_velocities: Tensor, vehicle_present: Tensor,
                  params: OSPParams, config: PredictConfig) -> tuple[Context, Tensor, Vehicles, Tensor]:
    """The sampler's inputs for whole tracks of any length T (``observed`` [B, T, 2]; ``vehicles``,
    ``vehicle_velocities`` [B, V, >= T, 2]; ``vehicle_present`` [B, V, >= T] bool): (context, positions relative
    to each track's last one [B, T, 2], vehicles, bank rows [B, K] from row 0)."""
    obs = observed.to(torch.float64)
    B, T, _ = obs.shape
    origin = obs[:, -1].clone()
    ms = params.min_vehicle_speed
    vel = vehicle_velocities.to(torch.float64)
    speed = vel.norm(dim=-1)
    heading = vel / speed.clamp_min(ms)[..., None]
    normal = torch.stack([-heading[..., 1], heading[..., 0]], -1)
    present = vehicle_present.bool()
    veh = Vehicles(vehicles.to(torch.float64) - origin[:, None, None], vel, heading, normal, present & (speed > ms),
                   present.any(-1), ms)
    ctx = make_context(params, config, T, 2)
    return ctx, obs - origin[:, None], veh, ctx.bank.bank.rows(torch.zeros(B, dtype=torch.long), config.n_samples)


def track_decisions(observed: Tensor, vehicles: Tensor, vehicle_velocities: Tensor, vehicle_present: Tensor,
                    params: OSPParams, n_samples: int = 100, seed: int = 0,
                    config: PredictConfig | None = None) -> DecisionMarginals:
    """The decisions of whole tracks (``track_context``) by the sampler's observed-window weights with
    ``n_samples`` draws of v (bank ``seed``, or ``config``): the decisions figure of ``osp-pyro plot``."""
    config = config or PredictConfig(n_samples=n_samples, seed=seed)
    ctx, obs, veh, rows = track_context(observed, vehicles, vehicle_velocities, vehicle_present, params, config)
    return step_gain_weights(ctx, obs, veh, rows)[0].decisions
