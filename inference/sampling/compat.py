"""The ORIGINAL OSP code's prediction sampler (``osp-compat``, ``osp-av-compat``; ``--paper-compat``).

This reproduces the heuristics of the authors' public implementation, read from its source. It is *not* a proper importance sampler; use it to reproduce the paper's Table I, not to predict.
It is built from the default sampler's pieces (bank, vehicles, kernels, forward, chunk runner).

1. **Velocity paths.** K paths ``v_0..v_29`` from the Gaussian posterior of a driftless random walk (per-step
   sd ``sigma_v``) given the 29 observed one-step velocities with observation sd ``sqrt(2) sigma_x / dt`` (the
   differencing noise of two positions, treated as white), drawn by FFBS with keyed noise. *Open detail,
   chosen:* the observed velocity of frame t is the backward difference ``vo_t = (xhat_t - xhat_{t-1}) / dt``
   (t = 1..29) and observes ``v_t``; frame 0 repeats frame 1's (``geometry.vehicle_velocities``).
2. **Always-interacting pedestrians.** A pedestrian whose candidate set is non-empty in every one of the 30
   observed frames (at ``(xhat_t, vo_t)`` and the vehicles at t) gets all K paths equal to 1.4 m/s along its
   mean heading ``(xhat_29 - xhat_0) / |.|`` (weights then uniform).
3. **Weights.** ``w_k = softmax_k(-nll_k)``, ``nll_k = sum_{t=0..29} min_{(r, q)} [-log p(r) - log P(q | r)
   + 0.5 (dt / sigma_x)^2 |v_model - vo_t|^2]`` with ``v_model = f_u(|pe_r|) v_k,t`` when yielding and
   ``v_k,t`` otherwise; with no candidate only the quadratic term (q = 1). A profile likelihood that takes
   the best ``(r, q)`` per frame instead of summing; not an importance ratio.
4. **No vehicle.** A window without any vehicle falls back to constant velocity: K copies of one path,
   uniform weights, ``Prediction.single_sample`` set, so the compat metric (``metrics.compat_weights``)
   doubles its error as the original's does. *Open detail, chosen:* "no vehicle" means no vehicle present in
   all 80 frames, moving or not (``options["fallback"] = "no-moving"``: no moving vehicle; ``"none"``: never).
5. **Forward.** 50 steps, ``r`` and ``q`` redrawn at every step from the step's mixture at the simulated
   state (``forward.py``), desired velocity a random walk with ``sigma_v``; candidates have ``x_par >= 0``
   (``l = 0``), also in the weights and in step 2. A vehicle slower than ``options["min_speed"]`` (default
   1e-6 m/s: any motion defines a heading, as in the original) at a frame has no frame there.

``options["posterior"] = "free"`` is an alternative reading of step 1: the velocity posterior given only the
frames without a candidate (what would make step 2 necessary).
"""
from __future__ import annotations

import torch
from torch import Tensor

from inference.importance import ess_of, normalise
from inference.kalman import BackwardGains, backward_deviations, backward_gains, rts_smoother, velocity_model
from inference.sampling.context import Context, make_context, read_options
from inference.sampling.forward import forward
from inference.sampling.sampler import check_observed, relative_observations, run_chunks
from inference.sampling.vehicles import Vehicles, pair_candidates, pair_major, slots
from inference.types import PredictConfig, Prediction, check_prediction
from inference.util.noise import window_keys
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.geometry import constant_velocity, vehicle_velocities
from osp_pyro.model import V0_SCALE
from osp_pyro.params import OSPParams

COMPAT_SPEED = 1.4           # m/s, the desired speed given to always-interacting pedestrians


def always_interacting(obs: Tensor, veh: Vehicles, l: float, u_max: float, dt: float) -> Tensor:
    """[B] bool: R_t non-empty in every observed frame, at (xhat_t, vo_t) and the vehicles at t."""
    return veh.candidates(obs, vehicle_velocities(obs, dt), l, u_max).any(1).all(-1)


def profile_nll(ctx: Context, obs: Tensor, veh: Vehicles, vmean: Tensor, rows: Tensor, vo: Tensor,
                vs: Tensor | None = None) -> Tensor:
    """nll_k of the original weights, [B, K] float64 (the module docstring, step 3).

    The velocity samples are ``vmean + dev[rows]`` (shared FFBS deviations), or ``vs`` [B, K, T, 2].
    """
    p, hot, bank, kn = ctx.params, ctx.dtype, ctx.bank, ctx.kernel
    B, K = rows.shape
    T = obs.shape[1]
    c = 0.5 * (p.dt / p.sigma_x) ** 2
    # The quadratic of q = 1 in every frame: sum_t |v_kt - vo_t|^2, v_kt = vmean_t + dev_kt.
    resid = (vmean - vo)[:, None] + bank.proposal.dev[rows] if vs is None else vs - vo[:, None]
    nll = c * (resid * resid).sum((-1, -2))
    # Frames with a candidate: add min over (r, q) of the cost minus the q = 1 quadratic.
    rel, lat, geo = veh.geometry(obs, kn.l, p.u_max)
    if not geo.any():
        return nll
    geo = pair_major(geo)
    rel, vel, nrm, lat = (pair_major(a).to(hot) for a in (rel, veh.vel[:, :, :T], veh.normal[:, :, :T], lat))
    vm, vof = vmean.reshape(B * T, 2).to(hot), vo.reshape(B * T, 2).to(hot)
    extra = torch.zeros(B, K, dtype=hot)
    for g, pairs, sls in slots(geo):
        block = max(1, ctx.max_elems // (K * g))
        for start in range(0, len(pairs), block):
            pr, sl = pairs[start:start + block], sls[start:start + block]
            b, t = pr // T, pr % T
            if vs is None:
                key = rows[b, 0]
                vx = bank.take(bank.proposal.dev_x, t, key, K).add_(vm[pr][:, :1])[..., None]   # [P, K, 1]
                vy = bank.take(bank.proposal.dev_y, t, key, K).add_(vm[pr][:, 1:])[..., None]
            else:
                vpk = vs[b, :, t].to(hot)                                       # [P, K, 2]
                vx, vy = vpk[..., :1].contiguous(), vpk[..., 1:].contiguous()
            prel, pvel, lt, cand = pair_candidates(pr, sl, rel, vel, nrm, lat, vx, vy)   # cand [P, K, g]
            inter = ctx.interaction(kn, cand, prel[:, None, :, 0], prel[:, None, :, 1], vx, vy,
                                    pvel[:, None, :, 0], pvel[:, None, :, 1], lt)
            vov = vof[pr]
            dv = vx * vov[:, None, None, 0] + vy * vov[:, None, None, 1]      # v . vo
            v2 = vx * vx + vy * vy
            fu = inter.influence
            dq = c * ((fu * fu - 1) * v2 - 2 * (fu - 1) * dv)                # yield quadratic minus q = 1 quadratic
            cost = torch.minimum(-inter.log_attention - inter.log_yield + dq,
                                 -inter.log_attention - inter.log_continue)   # [P, K, g], +inf off R_t
            best = torch.where(cand.any(-1), cost.amin(-1), 0.0)
            extra.index_add_(0, b, best)
    return nll + extra.to(torch.float64)


def free_frame_paths(ctx: Context, obs: Tensor, veh: Vehicles, vo: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
    """(samples [B, K, T, 2], smoothed means [B, T, 2]): the velocity posterior given only the frames
    without a candidate (``options["posterior"] = "free"``), keyed FFBS with per-window gains."""
    T = obs.shape[1]
    mask = ~veh.candidates(obs, vo, ctx.kernel.l, ctx.params.u_max).any(1)     # [B, T] interaction-free frames
    mask[:, 0] = False                                                   # vo_0 repeats vo_1
    model = velocity_model(ctx.obs_sd, ctx.params.sigma_v, prior_vel_sd=V0_SCALE)
    gains = backward_gains(model, mask)                                  # shared by the window's K samples
    ms = rts_smoother(model, vo, mask).mean[..., 0]                      # [B, T, 2]
    dev = backward_deviations(BackwardGains(gains.gain[:, None], gains.cond_sd[:, None]),
                              ctx.bank.bank.normal[rows][:, :, :T])      # [B, K, T, 2]
    return ms[:, None] + dev, ms


def fallback_windows(windows: Windows, rule: str) -> Tensor:
    """[B] bool: the windows predicted by constant velocity (step 4)."""
    if rule == "no-vehicle":
        n_veh = torch.tensor((windows.scenes["n_vehicles"] + windows.scenes["n_vehicles_stationary"]).to_numpy())
        return n_veh[windows.scene] == 0
    if rule == "no-moving":
        return ~windows.with_vehicle
    return torch.zeros(len(windows), dtype=torch.bool)


def compat_chunk(windows: Windows, params: OSPParams, config: PredictConfig, ctx: Context,
                 out: Tensor | None = None) -> Prediction:
    """The original sampler on one chunk (``run_chunks``'s ``chunk_fn``)."""
    origin, obs = relative_observations(windows)
    B, T, _ = obs.shape
    K = config.n_samples
    opts, bank = ctx.options, ctx.bank
    rows = bank.bank.rows(window_keys(windows.index), K)
    vo = vehicle_velocities(obs, params.dt)                              # [B, T, 2]
    vmean = bank.proposal.mean(vo[:, 1:])                                # E[v_t | vo_1..vo_29]
    veh = Vehicles.of(windows, config.vehicles, opts.min_speed, origin)
    fallback = fallback_windows(windows, opts.fallback)
    if config.vehicles == "none":
        fallback = torch.zeros(B, dtype=torch.bool)
    # Step 2: always-interacting pedestrians walk at 1.4 m/s along their mean heading.
    fixed = always_interacting(obs, veh, ctx.kernel.l, params.u_max, params.dt) & ~fallback
    heading = obs[:, -1] - obs[:, 0]
    heading = heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    vs = None
    if opts.posterior == "free":
        vs, vmean = free_frame_paths(ctx, obs, veh, vo, rows)
    # Step 3: weights.
    # The importance step with the profile likelihood as its "log ratio" (not an importance ratio: module doc).
    weights = normalise(-profile_nll(ctx, obs, veh, vmean, rows, vo, vs)).weights
    weights[fixed | fallback] = 1.0 / K
    ess = ess_of(weights)
    # Step 5: forward from v_29 (the fixed pedestrians: 1.4 m/s, no spread).
    v29 = (vmean[:, -1][:, None] + bank.proposal.dev[rows, T - 1]) if vs is None else vs[:, :, -1].clone()
    vcenter = vmean[:, -1].clone()
    v29[fixed] = (COMPAT_SPEED * heading[fixed])[:, None].expand(-1, K, -1)
    vcenter[fixed] = COMPAT_SPEED * heading[fixed]
    samples, st_fwd = forward(ctx, origin, v29, veh, rows, T, windows.n_pred, vcenter, out)
    if fallback.any():
        cv = constant_velocity(obs[fallback], windows.n_pred) + origin[fallback, None]
        samples[fallback] = cv[:, None].expand(-1, K, -1, -1)
    info = {"n_windows": B, "cv_fallback": int(fallback.sum()), "fixed_speed": int(fixed.sum()),
            "collapsed": int((ess < opts.collapse_fraction * K).sum()), **st_fwd}
    return Prediction(samples=samples, weights=weights.to(windows.observed.dtype), ess=ess,
                      single_sample=fallback, info=info)


def predict_osp_compat(windows: Windows, params: OSPParams, config: PredictConfig) -> Prediction:
    """The original code's sampler (module docstring); ``single_sample`` flags its CV fallback."""
    check_observed(windows, params)
    opts = read_options(config, compat=True)
    with torch_threads(opts.threads):
        ctx = make_context(params, config, windows.n_obs, windows.n_pred, compat=True, options=opts)
        pred, _ = run_chunks(windows, params, config, ctx, opts.chunk_size, opts.workers, chunk_fn=compat_chunk,
                             single_sample=True)
    return check_prediction(windows, pred)
