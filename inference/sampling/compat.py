"""The ORIGINAL OSP code's prediction sampler (``--paper-compat``, or ``options["sampler"] = "compat"``).

This reproduces the heuristics of the authors' public implementation as
``../shared/reference/method_notes.md`` describes them. It is *not* a proper
importance sampler and is kept apart from the default (``importance.py``);
use it to reproduce the paper's Table I, not to predict.

What the original does (and this module does)
--------------------------------------------
1. **Velocity paths.** 100 paths ``v_0..v_29`` from the Gaussian posterior of
   a driftless random walk (per-step sd ``sigma_v``) given the 29 observed
   one-step velocities with observation sd ``sqrt(2) sigma_x / dt`` (the
   differencing noise of two positions, treated as white). Drawn jointly by
   forward-filter backward-sample (``inference.kalman.velocity_model``) with
   keyed noise. *Open detail, chosen:* the observed one-step velocity of
   frame t is the backward difference ``vo_t = (xhat_t - xhat_{t-1}) / dt``
   (t = 1..29) and observes ``v_t``; frame 0 repeats frame 1's (the
   convention of ``geometry.vehicle_velocities``), so there are 30 frames.
2. **Always-interacting pedestrians.** A pedestrian whose candidate set is
   non-empty in every one of the 30 observed frames (evaluated at
   ``(xhat_t, vo_t)`` and the vehicles at t) gets all 100 paths equal to
   1.4 m/s along its mean heading ``(xhat_29 - xhat_0) / |.|`` (weights then
   uniform).
3. **Weights.** ``w_k = softmax_k(-nll_k)``,
   ``nll_k = sum_{t=0..29} min_{(r, q)} [-log p(r) - log P(q | r)
   + 0.5 (dt / sigma_x)^2 |v_model - vo_t|^2]`` with ``v_model = f_u(|pe_r|) v_k,t``
   when yielding and ``v_k,t`` otherwise; with no candidate only the
   quadratic term (q = 1). A profile likelihood that takes the best ``(r, q)``
   per frame instead of summing; not an importance ratio.
4. **No vehicle.** A window without any vehicle falls back to the CV
   prediction (``baselines.constant_velocity``): K copies of one path,
   uniform weights, ``Prediction.single_sample`` set, so the compat metric
   (``metrics.compat_weights``) doubles its error as the original's does.
   *Open detail, chosen:* "no vehicle" means no vehicle present in all 80
   frames at all, moving or not (``options["fallback"] = "no-moving"``
   switches to "no moving vehicle").
5. **Forward.** 50 steps, ``r`` and ``q`` redrawn independently at every
   step from the step's mixture at the simulated state (the forward of
   ``importance.py``, shared), desired velocity a random walk with
   ``sigma_v``; candidates in prediction have ``x_par >= 0``
   (``interaction(..., l=0.0)``), also in the weights and in step 2.
   Vehicles are points with a velocity; one slower than ``options["min_speed"]``
   (default 1e-6 m/s: any motion defines a heading, as in the original) at a
   frame has no frame there.

Everything else (noise bank, vehicles scenario, vectorisation and the
fast mixture kernel) is shared with ``importance.py``.

How close it is (full 10 Hz DUT copy, inD parameters, seed 0)
-------------------------------------------------------------
With the metric defect (``--paper-compat``): E[d] 0.243 0.512 0.798 1.093 1.391,
RMSE 0.307 0.648 1.010 1.378 1.747 at 1..5 s (paper's Table I: 0.22 0.49 0.78
1.09 1.41 / 0.30 0.64 1.01 1.37 1.74; the notes' re-run of the original: 0.24
0.51 0.79 1.09 1.39). With correct weights: 0.225 0.473 0.737 1.010 1.285 /
0.296 0.625 0.974 1.327 1.680 (notes: 0.223 0.470 0.734 1.006 1.281 / 0.292
0.621 0.969 1.321 1.673). Weights: median ESS 55 (notes: 53), but the 10th
percentile is about 48, not the notes' 6: some detail of the original's
weights is not reproduced. ``options["posterior"] = "free"`` (an alternative
reading: the velocity posterior given only the frames without a candidate,
which is what would make step 2 necessary) gives a heavier ESS tail (10th
percentile 18 among sampled windows, 4 counting the CV fallback as 1) but
metrics further from both references (E[d] 0.245 0.516 0.806 1.105 1.407 /
RMSE 0.310 0.656 1.022 1.395 1.771 as printed, on every 10th window), so the
default stays "all".
"""
from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.nn.functional import logsigmoid

from osp_pyro.data import Windows
from osp_pyro.functions import influence
from osp_pyro.params import OSPParams
from inference.baselines import constant_velocity
from inference.sampling.importance import _DTYPES, _Ctx, _Risk, _Vehicles, _bank, _forward, _pair_candidates, _slots
from inference.util.noise import window_keys
from inference.types import Prediction, PredictConfig

COMPAT_SPEED = 1.4           # m/s, the desired speed given to always-interacting pedestrians
COMPAT_L = 0.0               # candidates have x_par >= 0 in the original predictor


def _context(params: OSPParams, config: PredictConfig, n_obs: int, n_pred: int) -> _Ctx:
    dtype = _DTYPES[str(config.options.get("dtype", "float32"))]
    out_dtype = _DTYPES[str(config.options.get("out_dtype", "float32"))]
    kernel = str(config.options.get("kernel", "fast"))
    obs_sd = math.sqrt(2.0) * params.sigma_x / params.dt
    bank = _bank(int(config.seed), n_obs, n_pred, float(params.sigma_v), float(obs_sd), float(params.dt), dtype, 1)
    l = float(config.options.get("l", COMPAT_L))
    return _Ctx(params, l, dtype, out_dtype, kernel, _Risk.of(params, dtype), torch.tensor(params.u, dtype=dtype),
                bank, config.n_samples)


def _backward_velocities(obs: Tensor, dt: float) -> Tensor:
    """[B, T, 2] one-step velocities (xhat_t - xhat_{t-1}) / dt, the first frame repeating the second's."""
    vo = (obs[:, 1:] - obs[:, :-1]) / dt
    return torch.cat([vo[:, :1], vo], 1)


def _frame_geometry(obs: Tensor, veh: _Vehicles, l: float, u_max: float):
    """Per (window, frame, vehicle): relative position, lateral coordinate, geometric candidacy [B, V, T]."""
    T = obs.shape[1]
    rel = obs[:, None] - veh.pos[:, :, :T]                         # [B, V, T, 2]
    par = (rel * veh.heading[:, :, :T]).sum(-1)
    lat = (rel * veh.normal[:, :, :T]).sum(-1)
    geo = veh.ok[:, :, :T] & (par >= -l) & (lat.abs() <= u_max)
    return rel, lat, geo


def always_interacting(obs: Tensor, veh: _Vehicles, l: float, u_max: float, dt: float) -> Tensor:
    """[B] bool: R_t non-empty in every observed frame, at (xhat_t, vo_t) and the vehicles at t."""
    vo = _backward_velocities(obs, dt)
    rel, lat, geo = _frame_geometry(obs, veh, l, u_max)
    T = obs.shape[1]
    vn = (vo[:, None] * veh.normal[:, :, :T]).sum(-1)
    cand = geo & ((lat * vn < 0) | (lat == 0))
    return cand.any(1).all(-1)


def _profile_nll(ctx: _Ctx, obs: Tensor, veh: _Vehicles, vmean: Tensor, rows: Tensor, vo: Tensor,
                 vs: Tensor | None = None) -> Tensor:
    """nll_k of the original weights, [B, K] float64 (see the module docstring, step 3).

    The velocity samples are ``vmean + dev[rows]`` (shared FFBS deviations), or ``vs`` [B, K, T, 2].
    """
    p, hot, bank = ctx.params, ctx.dtype, ctx.bank
    B, K = rows.shape
    T = obs.shape[1]
    c = 0.5 * (p.dt / p.sigma_x) ** 2
    # The quadratic of q = 1 in every frame: sum_t |v_kt - vo_t|^2, v_kt = vmean_t + dev_kt.
    resid = (vmean - vo)[:, None] + bank.proposal.dev[rows] if vs is None else vs - vo[:, None]
    nll = c * (resid * resid).sum((-1, -2))
    # Frames with a candidate: add min over (r, q) of the cost minus the q = 1 quadratic.
    rel, lat, geo = _frame_geometry(obs, veh, ctx.l, p.u_max)
    if not geo.any():
        return nll
    V = geo.shape[1]
    pm = lambda a: a.transpose(1, 2).reshape(B * T, V, *a.shape[3:])
    geo = pm(geo)
    rel, vel, nrm, lat = pm(rel).to(hot), pm(veh.vel[:, :, :T]).to(hot), pm(veh.normal[:, :, :T]).to(hot), pm(lat).to(hot)
    vm, vof = vmean.reshape(B * T, 2).to(hot), vo.reshape(B * T, 2).to(hot)
    extra = torch.zeros(B, K, dtype=hot)
    for g, pairs, slots in _slots(geo):
        block = max(1, ctx.max_elems // (K * g))
        for start in range(0, len(pairs), block):
            pr, sl = pairs[start:start + block], slots[start:start + block]
            b, t = pr // T, pr % T
            if vs is None:
                key = rows[b, 0]
                vx = bank.take(bank.proposal.dev_x, t, key, K).add_(vm[pr][:, :1])[..., None]   # [P, K, 1]
                vy = bank.take(bank.proposal.dev_y, t, key, K).add_(vm[pr][:, 1:])[..., None]
            else:
                vpk = vs[b, :, t].to(hot)                                       # [P, K, 2]
                vx, vy = vpk[..., :1].contiguous(), vpk[..., 1:].contiguous()
            prel, pvel, lt, cand = _pair_candidates(pr, sl, rel, vel, nrm, lat, vx, vy)   # cand [P, K, g]
            if ctx.kernel == "reference":
                v = torch.cat([vx, vy], -1)
                xs = obs[b, t].to(hot)[:, None].expand(-1, K, -1)
                ys = (obs[b, t][:, None] - prel.to(torch.float64)).to(hot)[:, None].expand(-1, K, -1, -1)
                from osp_pyro.interaction import interaction
                inter = interaction(xs, v, ys, pvel[:, None].expand(-1, K, -1, -1), cand, p, l=ctx.l)
                log_att, lq0, lq1, fu = inter.log_attention, inter.log_yield, inter.log_continue, inter.influence
            else:
                px, py = prel[:, None, :, 0], prel[:, None, :, 1]
                z = ctx.risk.logit(px, py, px * px + py * py, (vx - pvel[:, None, :, 0]), vy - pvel[:, None, :, 1])
                att = torch.where(cand, -z, float("-inf"))
                any_c = cand.any(-1, keepdim=True)
                log_att = torch.where(any_c, att - torch.logsumexp(torch.where(any_c, att, 0.0), -1, keepdim=True), att)
                lq0, lq1 = logsigmoid(-z), logsigmoid(z)
                fu = influence(lt, ctx.u, p.u_max)
            vov = vof[pr]
            dv = vx * vov[:, None, None, 0] + vy * vov[:, None, None, 1]      # v . vo
            v2 = vx * vx + vy * vy
            dq = c * ((fu * fu - 1) * v2 - 2 * (fu - 1) * dv)                # yield quadratic minus q = 1 quadratic
            cost = torch.minimum(-log_att - lq0 + dq, -log_att - lq1)         # [P, K, g], +inf off R_t
            best = cost.amin(-1)
            best = torch.where(cand.any(-1), best, 0.0)
            extra.index_add_(0, b, best)
    return nll + extra.to(torch.float64)


def _free_frame_paths(ctx: _Ctx, obs: Tensor, veh: _Vehicles, vo: Tensor, rows: Tensor, params: OSPParams):
    """(samples [B, K, T, 2], smoothed means [B, T, 2]): the velocity posterior given only the frames
    without a candidate (experimental reading, ``options["posterior"] = "free"``), keyed FFBS."""
    from inference.kalman import kalman_filter, velocity_model
    T = obs.shape[1]
    rel, lat, geo = _frame_geometry(obs, veh, ctx.l, params.u_max)
    vn = (vo[:, None] * veh.normal[:, :, :T]).sum(-1)
    inter = (geo & ((lat * vn < 0) | (lat == 0))).any(1)                  # [B, T]
    mask = ~inter
    mask[:, 0] = False                                                   # vo_0 repeats vo_1
    model = velocity_model(math.sqrt(2.0) * params.sigma_x / params.dt, params.sigma_v, prior_vel_sd=2.0)
    f = kalman_filter(model, vo, mask)
    m, P = f.mean[..., 0], f.cov[:, :, 0, 0, 0]                           # [B, T, 2], [B, T]
    mp, Pp = f.pred_mean[..., 0], f.pred_cov[:, :, 0, 0, 0]
    z = ctx.bank.bank.normal[rows][:, :, :T]                              # [B, K, T, 2]
    out = torch.empty_like(z)
    out[:, :, -1] = m[:, None, -1] + P[:, -1, None, None].sqrt() * z[:, :, -1]
    ms = torch.empty_like(m)
    ms[:, -1] = m[:, -1]
    for t in range(T - 2, -1, -1):
        J = (P[:, t] / Pp[:, t + 1])[:, None]
        cond = (P[:, t] * (1 - J[:, 0])).clamp_min(0).sqrt()[:, None, None]
        out[:, :, t] = m[:, None, t] + J[..., None] * (out[:, :, t + 1] - mp[:, None, t + 1]) + cond * z[:, :, t]
        ms[:, t] = m[:, t] + J * (ms[:, t + 1] - mp[:, t + 1])
    return out, ms


def _compat_chunk(windows: Windows, params: OSPParams, config: PredictConfig, ctx: _Ctx) -> Prediction:
    obs = windows.observed.to(torch.float64)
    B, T, _ = obs.shape
    K = config.n_samples
    dt = params.dt
    bank = ctx.bank
    rows = bank.bank.rows(window_keys(windows.index), K)
    vo = _backward_velocities(obs, dt)                            # [B, T, 2]
    vmean = torch.einsum("tj,bjc->btc", bank.proposal.smoother, vo[:, 1:])  # E[v_t | vo_1..vo_29]
    min_speed = float(config.options.get("min_speed", 1e-6))
    veh = _Vehicles.of(windows, config.vehicles, min_speed)
    # Step 4: windows without any vehicle fall back to CV.
    fallback_rule = str(config.options.get("fallback", "no-vehicle"))
    if fallback_rule == "no-vehicle":
        n_veh = torch.tensor((windows.scenes["n_vehicles"] + windows.scenes["n_vehicles_stationary"]).to_numpy())
        fallback = n_veh[windows.scene] == 0
    elif fallback_rule == "no-moving":
        fallback = ~windows.vehicle_mask[windows.scene].any(-1)
    elif fallback_rule == "none":
        fallback = torch.zeros(B, dtype=torch.bool)
    else:
        raise ValueError(f"options['fallback'] must be 'no-vehicle', 'no-moving' or 'none', got {fallback_rule!r}")
    if config.vehicles == "none":
        fallback = torch.zeros(B, dtype=torch.bool) if fallback_rule != "none" else fallback
    # Step 2: always-interacting pedestrians walk at 1.4 m/s along their mean heading.
    fixed = always_interacting(obs, veh, ctx.l, params.u_max, dt) & ~fallback
    heading = obs[:, -1] - obs[:, 0]
    heading = heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    vs = None
    if str(config.options.get("posterior", "all")) == "free":
        vs, vmean = _free_frame_paths(ctx, obs, veh, vo, rows, params)
    # Step 3: weights.
    nll = _profile_nll(ctx, obs, veh, vmean, rows, vo, vs)
    weights = torch.softmax(-nll, -1)
    weights[fixed | fallback] = 1.0 / K
    ess = 1.0 / (weights * weights).sum(-1)
    # Step 5: forward from v_29 (the fixed pedestrians: 1.4 m/s, no spread).
    v29 = (vmean[:, -1][:, None] + bank.proposal.dev[rows, T - 1]) if vs is None else vs[:, :, -1].clone()
    vcenter = vmean[:, -1].clone()
    v29[fixed] = (COMPAT_SPEED * heading[fixed])[:, None].expand(-1, K, -1)
    vcenter[fixed] = COMPAT_SPEED * heading[fixed]
    samples, st_fwd = _forward(ctx, obs[:, -1], v29, veh, rows, T, windows.n_pred, vcenter)
    if fallback.any():
        cv = constant_velocity(obs[fallback], windows.n_pred).to(samples.dtype)
        samples[fallback] = cv[:, None].expand(-1, K, -1, -1)
    info = {"n_windows": B, "cv_fallback": int(fallback.sum()), "fixed_speed": int(fixed.sum()),
            "collapsed": int((ess < 0.05 * K).sum()), **st_fwd}
    return Prediction(samples=samples, weights=weights.to(windows.observed.dtype), ess=ess,
                      single_sample=fallback, info=info)


def predict_osp_compat(windows: Windows, params: OSPParams, config: PredictConfig) -> Prediction:
    """The original code's sampler (module docstring); ``single_sample`` flags its CV fallback."""
    if params is None:
        raise ValueError("OSP needs parameters")
    ctx = _context(params, config, windows.n_obs, windows.n_pred)
    chunk = int(config.options.get("chunk_size", 4096))
    with torch.inference_mode():
        parts = [_compat_chunk(c, params, config, ctx) for c in windows.chunks(chunk)]
    if len(parts) == 1:
        return parts[0]
    info = {}
    for part in parts:
        for k, v in part.info.items():
            info[k] = info.get(k, 0) + v
    return Prediction(torch.cat([p.samples for p in parts]), torch.cat([p.weights for p in parts]),
                      torch.cat([p.ess for p in parts]), torch.cat([p.single_sample for p in parts]), info)
