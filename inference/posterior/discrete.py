"""The posterior of the discrete decisions (attention r_t, yield q_t, the scale class c) given draws of v.

Under the anchored model (``docs/design.md``) the steps' decisions are conditionally independent given the
desired velocities v, so given v the posterior of step t is exact and cheap: the softmax of its ``(V + 1) x 2``
terms ``log p(r_t, q_t | xhat_{t-1}, v_{t-1}) + log N(xhat_t; xhat_{t-1} + g v_{t-1} dt, sigma_x^2 I)``
(``osp_pyro.interaction.step_log_joint``; their log-sum is the step's likelihood L_t); and the scale class's is
``P(c | v) ∝ pi_c(a) p(v | c)``.

* ``decisions_given_draws``: ``sum_k w_k P(r_t, q_t, c | v^k, data)`` for given weighted draws of v, written with
  the model's own functions: the decisions of ``osp-guide`` (its own draws), and the reference the sampler's fast
  path (``inference.sampling.decisions``) is tested against. The OSP sampler returns its decisions with its
  samples (``Prediction.p_attention`` ...; ``inference.sampling.decisions.window_decisions``).
* ``sample_discrete``: joint draws or the MAP path of (r, q) given v, by ``pyro.infer.infer_discrete`` on
  ``osp_model`` itself (``poutine.condition`` on v; temperature 1: joint posterior samples, 0: the MAP path).
* ``kalman_velocity_posterior``: the default v (the exact posterior of the q = 1 model, ``kalman.velocity_model``,
  as the importance sampler's proposal).
"""
from __future__ import annotations

import contextlib

import torch
from pyro import poutine
from pyro.infer import infer_discrete
from torch import Tensor

from inference import kalman
from inference.importance import DecisionMarginals, ess_of
from osp_pyro.data import Windows
from osp_pyro.geometry import possible_candidate
from osp_pyro.interaction import step_log_joint
from osp_pyro.model import osp_model, velocity_data
from osp_pyro.params import OSPParams

DTYPE = torch.float64


def kalman_velocity_posterior(observed: Tensor, params: OSPParams) -> tuple[Tensor, Tensor]:
    """Exact posterior of v_0..v_{T-1} in the q = 1 model (``kalman.velocity_posterior``: y_t = (xhat_{t+1} -
    xhat_t)/dt observes v_t with sd sigma_x / dt, t < T-1): (mean [B, T, 2], per-axis covariance [T, T], shared)."""
    obs = observed.to(DTYPE)
    post = kalman.velocity_posterior(obs.shape[1], float(params.sigma_v), float(params.sigma_x / params.dt))
    return post.mean((obs[:, 1:] - obs[:, :-1]) / params.dt), post.covariance


def decisions_given_draws(observed, vehicles, vehicle_velocities, vehicle_present, params: OSPParams, v,
                          log_weights: Tensor | None = None, log_prior: Tensor | None = None,
                          block: int = 256) -> DecisionMarginals:
    """The decisions ``sum_k w_k P(r_t, q_t | v^k, data)`` at every observed step of one or more tracks, exact per draw.

    ``observed`` [B, T, 2]; ``vehicles`` / ``vehicle_velocities`` [B, V, >= T, 2]; ``vehicle_present`` [B, V, >= T]
    bool (step t uses frame t-1); ``v`` [B, K, >= T-1, 2] draws of v_0.. (or [B, >= T-1, 2]: one draw);
    ``log_weights`` [B, K] their unnormalised log importance weights (None: equal). ``p_scale``: with J > 1 scale
    classes and v_0..v_{T-1} given, sum_k w_k P(c | v^k) with prior ``log_prior`` [B, J] (default: log pi, no
    vehicle-ahead covariate); else ones. Steps where ``geometry.possible_candidate`` fails for every vehicle have
    R_t empty for every draw: none, continue. Draws are evaluated ``block`` at a time."""
    obs = torch.as_tensor(observed, dtype=DTYPE)
    origin = obs[:, -1:].clone()                                                     # [B, 1, 2]
    obs = obs - origin                                       # relative to the last observation: any coordinates
    B, T, _ = obs.shape
    S = T - 1
    veh = torch.as_tensor(vehicles, dtype=DTYPE)[:, :, :S] - origin[:, None]         # [B, V, S, 2] frames t-1
    vvel = torch.as_tensor(vehicle_velocities, dtype=DTYPE)[:, :, :S]
    present = torch.as_tensor(vehicle_present, dtype=torch.bool)[:, :, :S]
    v = torch.as_tensor(v, dtype=DTYPE)
    if v.dim() == 3:
        v = v[:, None]
    K, V = v.shape[1], veh.shape[1]
    lw = torch.zeros(B, K, dtype=DTYPE) if log_weights is None else torch.as_tensor(log_weights, dtype=DTYPE)
    w = torch.softmax(lw, -1)                                                        # [B, K]
    x_prev, x = obs[:, :-1], obs[:, 1:]                                              # [B, S, 2]
    yv, yvv, m = veh.transpose(1, 2), vvel.transpose(1, 2), present.transpose(1, 2)  # [B, S, V, ...]
    speed = yvv.norm(dim=-1)
    heading = yvv / speed.clamp_min(params.min_vehicle_speed)[..., None]
    rel = x_prev[:, :, None] - yv
    x_par = (rel * heading).sum(-1)
    lat = rel[..., 0] * heading[..., 1] - rel[..., 1] * heading[..., 0]
    maybe = possible_candidate(m & (speed > params.min_vehicle_speed), x_par, lat, params.l, params.u_max)
    b_idx, s_idx = maybe.any(-1).nonzero(as_tuple=True)                              # the steps to evaluate
    post = torch.zeros(B, S, V + 1, 2, dtype=DTYPE)
    post[..., V, 1] = 1.0                                                            # no candidate: none, continue
    if len(b_idx):
        acc = torch.zeros(len(b_idx), V + 1, 2, dtype=DTYPE)
        for k0 in range(0, K, block):
            vp = v[b_idx, k0:k0 + block, s_idx].transpose(0, 1)                     # [k, n, 2] v_{t-1}
            joint = step_log_joint(x_prev[b_idx, s_idx], x[b_idx, s_idx], vp, yv[b_idx, s_idx], yvv[b_idx, s_idx],
                                   m[b_idx, s_idx], params)                          # [k, n, V+1, 2]
            resp = torch.softmax(joint.flatten(-2), -1).view_as(joint)
            acc += (w[b_idx, k0:k0 + block].T[..., None, None] * resp).sum(0)
        post[b_idx, s_idx] = acc
    p_scale = torch.ones(B, 1, dtype=DTYPE)
    if params.n_scales > 1 and v.shape[2] >= T:
        sig = torch.tensor(params.velocity_scales, dtype=DTYPE) * params.sigma_v
        d = v[:, :, 1:T] - v[:, :, :T - 1]
        ll = -0.5 * d.square().sum((-1, -2))[..., None] / sig.square() - d.shape[2] * d.shape[3] * sig.log()
        prior = params.scale_prior().log().expand(B, -1) if log_prior is None else log_prior
        p_scale = (w[..., None] * torch.softmax(ll + prior[:, None], -1)).sum(1)
    return DecisionMarginals(post[..., :-1, :].sum(-1), post[..., -1, :].sum(-1), post[..., 0].sum(-1), p_scale,
                             ess_of(w))


# The name notebooks/02_posterior_inspection.ipynb calls (given v: ``decision_marginals(..., v=v)``); the old
# second sampler behind its ``n_samples`` form is gone: the sampler's own decisions are ``window_decisions``.
decision_marginals = decisions_given_draws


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
