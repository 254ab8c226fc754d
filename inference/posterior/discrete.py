"""The posterior of the discrete decisions (attention r_t, yield q_t) at the observed steps.

Under the anchored model (``docs/design.md``) the steps' decisions are conditionally independent given the
desired velocities v, so given v the posterior of step t is exact and cheap: the softmax of its ``(V + 1) x 2``
terms ``log p(r_t, q_t | xhat_{t-1}, v_{t-1}) + log N(xhat_t; xhat_{t-1} + g v_{t-1} dt, sigma_x^2 I)``
(``osp_pyro.interaction.step_log_joint``; their log-sum is the step's likelihood L_t).

* ``decision_marginals``: ``P(r_t = i | data)`` and ``P(q_t = 0 | data)``, given v or with v integrated out by
  self-normalised importance sampling: target ``p(v) prod_t L_t(v_{t-1})``, proposal the q = 1 Kalman posterior
  (the same target and proposal as ``predict_osp``), so
  ``P(r_t, q_t | data) = sum_k w_k P(r_t, q_t | v^k, data)``.
* ``sample_discrete``: joint draws or the MAP path of (r, q) given v, by ``pyro.infer.infer_discrete`` on
  ``osp_model`` itself (``poutine.condition`` on v; temperature 1: joint posterior samples, 0: the MAP path).
* ``kalman_velocity_posterior``: the default v (the exact posterior of the q = 1 model, ``kalman.velocity_model``,
  as the importance sampler's proposal).
"""
from __future__ import annotations

import contextlib
from typing import NamedTuple

import torch
from pyro import poutine
from pyro.infer import infer_discrete
from torch import Tensor
from torch.distributions import Normal

from osp_pyro.data import Windows
from osp_pyro.geometry import vehicle_velocities
from osp_pyro.interaction import step_log_joint
from osp_pyro.model import V0_SCALE, osp_model, random_walk_covariance, velocity_data
from osp_pyro.params import OSPParams

from inference import kalman
from inference.util.noise import NoiseBank, window_keys

DTYPE = torch.float64


class DecisionMarginals(NamedTuple):
    """Posterior decisions at the observed steps t = 1 .. T-1 (index k is step t = k + 1)."""
    p_attention: Tensor   # [B, T-1, V] P(r_t = i | data), vehicle i
    p_none: Tensor        # [B, T-1]    P(r_t = none | data) (no candidate vehicle)
    p_yield: Tensor       # [B, T-1]    P(q_t = 0 | data)
    ess: Tensor           # [B]         effective sample size of the v draws (1 given v)


def kalman_velocity_posterior(observed: Tensor, params: OSPParams) -> tuple[Tensor, Tensor]:
    """Exact posterior of v_0..v_{T-1} in the q = 1 model (``kalman.velocity_model``: y_t = (xhat_{t+1} - xhat_t)/dt
    observes v_t with sd sigma_x / dt, t < T-1): (mean [B, T, 2], per-axis covariance [T, T], shared)."""
    obs = observed.to(DTYPE)
    B, T, _ = obs.shape
    y = torch.zeros(B, T, 2, dtype=DTYPE)
    y[:, :-1] = (obs[:, 1:] - obs[:, :-1]) / params.dt
    mask = torch.zeros(B, T, dtype=torch.bool)
    mask[:, :-1] = True
    model = kalman.velocity_model(params.sigma_x / params.dt, params.sigma_v, prior_vel_sd=V0_SCALE)
    mean = kalman.rts_smoother(model, y, mask).mean[..., 0]                   # [B, T, 2]
    C = random_walk_covariance(T, params.sigma_v, DTYPE)
    H = torch.eye(T, dtype=DTYPE)[:-1]
    prec = torch.linalg.inv(C) + H.T @ H / (params.sigma_x / params.dt) ** 2
    cov = torch.linalg.inv(prec)
    return mean, 0.5 * (cov + cov.T)


def decision_marginals(observed, vehicles, vehicle_velocities, vehicle_present, params: OSPParams,
                       n_samples: int = 400, seed: int = 0, v=None, keys: Tensor | None = None) -> DecisionMarginals:
    """Posterior P(r_t = i) and P(q_t = 0) at every observed step of one or more tracks (module docstring).

    ``observed`` [B, T, 2]; ``vehicles`` / ``vehicle_velocities`` [B, V, T, 2]; ``vehicle_present`` [B, V, T] bool
    (the vehicle exists; step t uses the mask at frame t-1). ``v`` [B, T, 2] or [B, T-1, 2]: condition on these
    desired velocities (the exact discrete posterior given v); None: integrate v out with ``n_samples``
    importance samples (seeded by ``seed``; with ``keys`` [B], each track's draws are rows of the keyed noise bank,
    so they do not depend on the batch: ``inference.util.noise``).

    Only the steps where some vehicle can be a candidate are evaluated (R_t's geometric part, which does not
    depend on v); at every other step R_t is empty for every v, so P(r_t = none) = 1, P(q_t = 0) = 0 and
    L_t / N_t = 1 exactly. Positions are taken relative to each track's last observation (precision at any
    coordinate offset)."""
    obs = torch.as_tensor(observed, dtype=DTYPE)
    origin = obs[:, -1:].clone()                                                     # [B, 1, 2]
    obs = obs - origin
    veh = torch.as_tensor(vehicles, dtype=DTYPE)[:, :, :obs.shape[1]] - origin[:, None]
    vvel = torch.as_tensor(vehicle_velocities, dtype=DTYPE)[:, :, :obs.shape[1]]
    present = torch.as_tensor(vehicle_present, dtype=torch.bool)[:, :, :obs.shape[1]]
    B, T, _ = obs.shape
    V, S, dt = veh.shape[1], T - 1, params.dt
    sampled = v is None
    if sampled:
        y = torch.zeros(B, T, 2, dtype=DTYPE)
        y[:, :-1] = (obs[:, 1:] - obs[:, :-1]) / dt
        mask = torch.zeros(B, T, dtype=torch.bool)
        mask[:, :-1] = True
        model = kalman.velocity_model(params.sigma_x / dt, params.sigma_v, prior_vel_sd=V0_SCALE)
        if keys is None:
            gen = torch.Generator().manual_seed(int(seed))
            v = kalman.sample_posterior(model, y, mask, n_samples, generator=gen)[..., 0]   # [K, B, T, 2]
        else:
            # FFBS draws = smoothed mean + backward deviations of keyed normals (the gains read the mask only)
            mean = kalman.rts_smoother(model, y, mask).mean[..., 0]                      # [B, T, 2]
            g = kalman.backward_gains(model, mask[:1])
            z, _ = NoiseBank.create(int(seed), T, 2).draw(keys, n_samples)                # [B, K, T, 2]
            dev = kalman.backward_deviations(kalman.BackwardGains(g.gain[0], g.cond_sd[0]), z.to(DTYPE))
            v = (mean[:, None] + dev).transpose(0, 1)                                    # [K, B, T, 2]
    else:
        v = torch.as_tensor(v, dtype=DTYPE)[None]                                    # [1, B, >= T-1, 2]
    K = v.shape[0]
    x_prev, x = obs[:, :-1], obs[:, 1:]                                              # [B, S, 2]
    yv = veh[:, :, :-1].permute(0, 2, 1, 3)                                          # [B, S, V, 2]
    yvv = vvel[:, :, :-1].permute(0, 2, 1, 3)
    m = present[:, :, :-1].permute(0, 2, 1)                                          # [B, S, V]
    # R_t's v-independent part: a moving vehicle with the pedestrian within l behind it and u_max beside its line.
    speed = yvv.norm(dim=-1)
    heading = yvv / speed.clamp_min(params.min_vehicle_speed)[..., None]
    rel = x_prev[:, :, None] - yv
    x_par = (rel * heading).sum(-1)
    lat = rel[..., 0] * heading[..., 1] - rel[..., 1] * heading[..., 0]
    maybe = m & (speed > params.min_vehicle_speed) & (x_par >= -params.l) & (lat.abs() <= params.u_max)
    b_idx, s_idx = maybe.any(-1).nonzero(as_tuple=True)
    # ... and some draw of v_{t-1} moves toward the vehicle's line (geometry.vehicle_frame's test), else R_t is
    # empty for every draw: the steps to evaluate.
    normal = torch.stack([-heading[b_idx, s_idx, ..., 1], heading[b_idx, s_idx, ..., 0]], -1)     # [n, V, 2]
    lateral = (rel[b_idx, s_idx] * normal).sum(-1)                                              # [n, V]
    vn = (v[:, b_idx, s_idx, None] * normal).sum(-1)                                            # [K, n, V]
    toward = ((lateral * vn < 0) | (lateral == 0)) & maybe[b_idx, s_idx]
    some = toward.any(-1).any(0)
    b_idx, s_idx = b_idx[some], s_idx[some]                                          # the steps to evaluate
    post = torch.zeros(B, S, V + 1, 2, dtype=DTYPE)
    post[..., V, 1] = 1.0                                                            # no candidate: none, continue
    log_w = torch.zeros(K, B, dtype=DTYPE)
    if len(b_idx):
        vp = v[:, b_idx, s_idx]                                                      # [K, n, 2]  v_{t-1}
        joint = step_log_joint(x_prev[b_idx, s_idx], x[b_idx, s_idx], vp, yv[b_idx, s_idx], yvv[b_idx, s_idx],
                               m[b_idx, s_idx], params)                              # [K, n, V+1, 2]
        log_l = torch.logsumexp(joint, (-2, -1))                                     # [K, n]  log L_t
        if sampled:
            # w ∝ p(v) prod_t L_t / q(v), q the q = 1 posterior ∝ p(v) prod_t N(xhat_t; xhat_{t-1} + v dt)
            log_n = Normal(x_prev[b_idx, s_idx] + vp * dt, params.sigma_x).log_prob(x[b_idx, s_idx]).sum(-1)
            log_w.index_add_(1, b_idx, log_l - log_n)
        w = torch.softmax(log_w, 0)                                                  # [K, B]
        resp = torch.exp(joint - log_l[..., None, None])                             # [K, n, V+1, 2]
        post[b_idx, s_idx] = (w[:, b_idx, None, None] * resp).sum(0)
    w = torch.softmax(log_w, 0)
    return DecisionMarginals(post[..., :-1, :].sum(-1), post[..., -1, :].sum(-1), post[..., 0].sum(-1),
                             1.0 / (w * w).sum(0))


def window_decisions(windows: Windows, params: OSPParams, n_samples: int = 100, seed: int = 0,
                     chunk_size: int = 1024) -> DecisionMarginals:
    """``decision_marginals`` of every pedestrian-window over its observed steps (the vehicles as recorded there),
    in chunks of windows, with keyed draws (a window's result does not depend on its batch)."""
    parts = []
    for c in windows.chunks(chunk_size):
        veh, mask = c.vehicle_tracks()                                              # [B, V, L, 2], [B, V]
        veh = veh[:, :, :c.n_obs]
        vel = vehicle_velocities(veh, c.dt)
        present = mask[:, :, None].expand(-1, -1, c.n_obs)
        parts.append(decision_marginals(c.observed, veh, vel, present, params, n_samples=n_samples, seed=seed,
                                        keys=window_keys(c.index)))
    return DecisionMarginals(*(torch.cat(f, 0) for f in zip(*parts)))


def _conditioned_model(data, params: OSPParams, v: Tensor | None):
    """``osp_model`` conditioned on v (default: the Kalman mean) for ``data`` = ``Windows`` or ``(observed [B, T, 2],
    vehicles [B, V, >= T, 2], vehicle_mask [B, V])``: (model, its arguments, T)."""
    if isinstance(data, Windows):
        veh, vmask = data.vehicle_tracks()
        observed, vehicles = data.observed.to(DTYPE), veh[:, :, :data.n_obs].to(DTYPE)
    else:
        observed, vehicles, vmask = data[:3]
        observed, vehicles = observed.to(DTYPE), vehicles[:, :, :observed.shape[1]].to(DTYPE)
    if v is None:
        v = kalman_velocity_posterior(observed, params)[0]
    T = observed.shape[1]
    model = poutine.condition(osp_model, data=velocity_data(v[:, :T - 1].to(DTYPE)))
    return model, (observed, vehicles, vmask, params), T


def sample_discrete(data, params: OSPParams, v: Tensor | None = None, *, temperature: int = 1,
                    num_samples: int | None = None, seed: int | None = None) -> tuple[Tensor, Tensor]:
    """Joint posterior draws (temperature 1) or the MAP path (0) of (r, q) via ``pyro.infer.infer_discrete``.

    ``data``, ``v``: as ``_conditioned_model``. Returns (r [*, B, T-1] long, q [*, B, T-1] long) with
    ``* = [num_samples]`` if given (independent draws).
    """
    model, args, T = _conditioned_model(data, params, v)
    kwargs = {"num_samples": num_samples} if num_samples else {}
    first = -3 if num_samples else -2
    inferred = infer_discrete(model, first_available_dim=first, temperature=temperature)
    ctx = torch.random.fork_rng(devices=[]) if seed is not None else contextlib.nullcontext()
    with ctx, torch.no_grad():
        if seed is not None:
            torch.manual_seed(seed)
        tr = poutine.trace(inferred).get_trace(*args, **kwargs)
    B = args[0].shape[0]
    lead = (num_samples, B) if num_samples else (B,)
    r = torch.stack([tr.nodes[f"r_{t}"]["value"].long().expand(lead) for t in range(1, T)], -1)
    q = torch.stack([tr.nodes[f"q_{t}"]["value"].long().expand(lead) for t in range(1, T)], -1)
    return r, q
