"""Pyro SVI for OSP: r_t and q_t summed out by ``TraceEnum_ELBO``, exact discrete posteriors, guide-based prediction.

What is fitted (``fit_svi``)
============================
The globals ``u`` (f_u nodes, prior: the model's truncated normal on [-1, 1]) and ``beta`` (risk grid, Normal
prior) -- optionally ``sigma_v`` -- of the anchored OSP model (``docs/design.md``), on **the block descent's
training data** (``inference.fit``'s data preparation, imported, not re-implemented):

* the pedestrians' whole tracks (``fit.make_tracks``), the estimated candidate sets and the paper's exclusions
  (``fit.estimate_candidates``, ``fit.exclusions``: with ``use_all=False`` exactly the pedestrians the block
  descent uses; ``use_all=True`` also keeps those with several candidate vehicles at some step, which the
  pseudo-likelihood must drop and enumeration over r handles);
* sigma_v by maximum likelihood and the desired velocities ``v_s`` from ``fit.smooth`` (the Kalman smoother on
  the interaction-free steps, bridged by the random walk through the others);
* every observed step ``s -> s + 1`` of those tracks: ``xhat_{s+1} ~ N(xhat_s + g v_s dt, sigma_x^2 I)`` with
  ``(r, q)`` enumerated and the attention / yield tables of ``osp_pyro.interaction`` at ``(xhat_s, v_s)`` and the
  vehicles at ``s`` (``osp_pyro.model.attention_logits`` / ``continue_logits`` / ``velocity_factors``: the same
  three tables as ``osp_model``'s transition). The candidate set of a step is the *model's* R_t at the smoothed
  v (not the block descent's R̂ from a 2 s moving average): SVI fits the model as written, the one the
  predictors use. ``record["counts"]`` reports both.

**Default: v fixed (conditioned) at the Kalman-smoothed estimates**, as in the paper. Why: (1) it is the paper's
estimator with the hard per-step q replaced by the exact sum over (r, q), so the two fits differ only in that
(the comparison is clean); (2) given v the steps are conditionally independent (anchored observations), so the
objective is an exact marginal likelihood of (u, beta), deterministic up to mini-batching, and only steps with a
candidate carry information: ~25 k dense steps on DUT instead of 160 k; (3) measured: it recovers simulated
truths better than the latent-v option below. Its cost: v is estimated as if nobody yielded outside Q and is not
refined by the fit (with the true v instead, P(continue) errors drop by ~1/4 on simulated scenes).
``latent_v=True`` makes v latent with an ``AutoNormal`` local guide on the non-centred increments ``(v0, dv)``:
``v_0 ~ N(0, 2^2 I)``, ``dv ~ N(0, sigma_v^2 I)``, initialised at the smoothed v, whole tracks per row by default
(segments shorter than a yielding stretch let v drop to the yielding speed: with 1.6 s segments f_u came out
0.2-0.3 too low); ``learn_sigma_v=True`` then also fits sigma_v (with v fixed at a *smoothed* path sigma_v would be
biased low, so it is not offered there). Measured on simulated scenes it is *worse* than v fixed (f_u 0.05-0.1
too low at 4-6 m, P(continue) rms ~0.1 against 0.07, sigma_v 2-3x too large when learned): the mean-field guide
on a random walk is a poor posterior. It is an option, not a recommendation.

``obs_noise="differenced"`` (not the default, which is the model as designed): the anchored likelihood says
``xhat_{s+1} - xhat_s ~ N(g v dt, sigma_x^2)``, but when both positions carry independent noise the difference has
variance ``2 sigma_x^2``; with the model's ``sigma_x`` the mixture mistakes position noise for yielding. Using
``sqrt(2) sigma_x`` in the SVI likelihood halves the P(continue) error on simulated scenes at sigma_x = 1 cm and
turns a failed recovery into a good one at the paper's 5 cm (the numbers are in the report of this module's
author; ``tests/test_guides.py`` checks the direction). The predictor's weights use the same anchored model, so
the change belongs in the model (``docs/design.md``), not only here.

Shapes and speed. Exactly because the steps are conditionally independent given v, time is a vectorised
``pyro.plate("steps", L, dim=-2)`` (exact, no ``pyro.markov`` loop) inside ``pyro.plate("segments", N, dim=-1,
subsample=...)``: the tracks are cut into dense segments of ``segment_length`` steps (v fixed: a segment is L
consecutive *candidate* steps of one pedestrian; latent v: L consecutive steps of one pedestrian, the random walk
restarting at each segment), vehicles compacted per step to the candidates (v fixed) or to the vehicles that
are geometrically possible candidates (latent v). No Python loop over pedestrians or time; one ``r``, one ``q``
and one observation site per model call, ``TraceEnum_ELBO(max_plate_nesting=2)``. Mini-batches are segments
(chunks of pedestrians' tracks): ``pyro.plate(subsample=...)`` with a fresh permutation every epoch.

Guides: ``svi-map`` = ``AutoDelta`` (MAP in the constrained space: u lives on the prior's support
``interval(-1, 1)``, a sigmoid bijection, so it stays strictly inside [-1, 1]); ``svi-normal`` = ``AutoNormal``
(mean field; the params written are the posterior medians, 5/50/95 % quantiles go to ``extra``). Note that with
v fixed this posterior ignores the uncertainty of v and of sigma_v (it is narrower than the truth).

Posterior inspection
====================
``discrete_marginals`` runs ``osp_model`` itself (``poutine.condition`` on v) under
``TraceEnum_ELBO.compute_marginals``; ``sample_discrete`` wraps it in ``infer_discrete`` (temperature 1: joint
posterior samples; 0: the MAP path). v defaults to the Kalman-smoothed mean of the q = 1 model
(``kalman.velocity_model``, as the importance sampler's proposal) or is given.

Prediction from a guide (``predict_guide``, method ``osp-guide``)
================================================================
Proposal: per window a Gaussian over ``v_0 .. v_29``, ``q(v) = N(mu_b, Sigma)`` with ``Sigma`` the exact
posterior covariance of the q = 1 (no-yield) model (shared by all windows: same model, same mask) and ``mu_b``
fitted by SVI (``TraceEnum_ELBO``, r/q enumerated, vectorised reparameterised particles, ClippedAdam with a
decaying rate, on all windows at once -- the loss is a sum of per-window terms, so the fits are independent),
starting from the Kalman mean and parameterised in whitened coordinates ``mu_b = m_b + chol(Sigma) eta_b``.
With ``guide_steps=0`` it *is* the default sampler's proposal (the Kalman posterior): the honest baseline for the
diagnostics. Fitting per-frame scales as well is an option; measured worse (the ELBO shrinks the proposal and
the weights get heavier tails), so only the mean is fitted by default. Windows with no geometrically possible
candidate in the observed frames have the Kalman posterior as exact posterior: they are not fitted (equal
weights, Pareto-k NaN). Weights ``log p(v) + sum_t log sum_{r,q} p(r, q, xhat_t | v_{t-1}) - log q(v)``
(``step_log_likelihood``, the enumerated sum, checked against ``TraceEnum_ELBO``), self-normalised over the K
samples; ``Prediction.info`` has the ESS counts and the PSIS Pareto-k (``pareto_k``, pyro's
``psis_diagnostic`` recipe vectorised over windows; it needs K >= 50). The futures: ``osp_model`` forward
(``sample_paths``) from ``xhat_29``, the model's own transition (vehicles ``config.vehicles`` as in
``importance.py``), with the same two readings of the desired velocity as ``osp`` (``options["forward"]``):
``"posterior-mean"`` (default) conditions every sample on the importance estimate of ``E[v_29 | data]``, held
constant, so the samples differ in their attention / yield decisions only and are equally weighted;
``"sample"`` conditions ``v_28, v_29`` on each sample and continues the random walk (weighted samples).
Randomness: only the keyed bank of ``inference.noise`` (``window_keys``, ``config.seed``), as the default
sampler: a window's bank rows give its proposal normals, its forward innovations, its forward (r, q) uniforms (inverse CDF inside ``osp_model``'s own transition,
``_InverseCDF``) and, in rows disjoint from those, the particles of its guide fit (reparameterised by hand). The
fit's loss is a sum of per-window terms and ClippedAdam acts per coordinate, so a window's result does not
depend on the batch, the chunking or the order (up to floating-point summation order; tested). Cost: ~100 SVI
steps per chunk of windows; several times slower than ``osp``.
"""
from __future__ import annotations

import contextlib
import importlib
import math
import time
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np
import pandas as pd
import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from pyro.infer import SVI, TraceEnum_ELBO, infer_discrete
from pyro.infer.autoguide import AutoDelta, AutoGuideList, AutoNormal, init_to_value
from pyro.poutine.messenger import Messenger
from pyro.ops.indexing import Vindex
from torch import Tensor
from torch.nn.functional import logsigmoid

from osp_pyro.data import Windows
from osp_pyro.geometry import candidates, vehicle_frame, vehicle_velocities
from osp_pyro.interaction import interaction
from osp_pyro.model import (V0_SCALE, attention_logits, continue_logits, default_priors, osp_model, sample_paths,
                            velocity_data, velocity_factors)
from osp_pyro.params import OSPParams

from inference import kalman
from inference.tracks import estimate_candidates, exclusions, make_tracks, smooth
from inference.util.noise import NoiseBank, window_keys
from inference.types import Prediction, PredictConfig
from inference.util.threads import torch_threads

DTYPE = torch.float64
METHODS = ("svi-map", "svi-normal")
DEFAULTS = {"epochs": 60, "batch_size": 256, "lr": 0.2, "lr_final": 0.05, "segment_length": 16}
ENUM = {"enumerate": "parallel"}

__all__ = ["StepData", "SVIResult", "Marginals", "prepare_data", "step_data_from_windows", "svi_model",
           "step_log_likelihood", "fit_svi", "discrete_marginals", "sample_discrete", "kalman_velocity_posterior",
           "predict_guide", "pareto_k", "bench"]


# --------------------------------------------------------------------------------------------------
# Dense step data (time-major: [L, N, ...], L steps per row, N rows = segments or windows)
# --------------------------------------------------------------------------------------------------
@dataclass
class StepData:
    """Observed steps ``s -> s + 1`` packed into N rows of L steps, time-major (the model's plate layout)."""
    anchor: Tensor            # [L, N, 2] xhat_s (geometry and anchor of the step)
    obs: Tensor               # [L, N, 2] xhat_{s+1}
    v: Tensor | None          # [L, N, 2] desired velocity v_s (fixed data, or the initial value when latent)
    veh_pos: Tensor           # [L, N, V, 2] vehicles at frame s
    veh_vel: Tensor           # [L, N, V, 2]
    veh_mask: Tensor          # [L, N, V] bool (vehicle usable at this step)
    step_mask: Tensor         # [L, N] bool (real step, not padding)
    ped: Tensor | None = None     # [N] pedestrian row (of the used tracks) of each segment
    start: Tensor | None = None   # [N] first step index of the segment (latent v: contiguous steps)
    t_index: Tensor | None = None  # [L, N] step index s within the pedestrian's track (-1: padding)

    def __len__(self) -> int:
        return self.anchor.shape[1]

    @property
    def length(self) -> int:
        return self.anchor.shape[0]

    def select(self, idx: Tensor | None) -> "StepData":
        if idx is None:
            return self
        take = lambda a: None if a is None else a[:, idx]  # noqa: E731
        return StepData(take(self.anchor), take(self.obs), take(self.v), take(self.veh_pos), take(self.veh_vel),
                        take(self.veh_mask), take(self.step_mask),
                        None if self.ped is None else self.ped[idx], None if self.start is None else self.start[idx],
                        take(self.t_index))


@dataclass
class PreparedData:
    steps: StepData
    sigma_v: float                # Kalman ML (fit.smooth)
    counts: dict
    tracks: object                # fit.Tracks of the used pedestrians
    smoothed: object              # fit.Smoothed
    excluded: pd.DataFrame
    seconds: float


def _rank_within(key: Tensor) -> tuple[Tensor, Tensor]:
    """(order, rank): ``order`` sorts ``key`` stably; ``rank[i]``: position of ``key[order[i]]`` among equal keys."""
    order = torch.argsort(key, stable=True)
    ks = key[order]
    if len(ks) == 0:
        return order, ks.clone()
    new = torch.ones_like(ks, dtype=torch.bool)
    new[1:] = ks[1:] != ks[:-1]
    first = torch.cummax(torch.where(new, torch.arange(len(ks)), 0), 0).values
    return order, torch.arange(len(ks)) - first


def prepare_data(table: pd.DataFrame, params: OSPParams | None = None, *, use_all: bool = False,
                 latent_v: bool = False, learn_sigma_v: bool = False,
                 segment_length: int | None = None) -> PreparedData:
    """The block descent's data (tracks, R̂, exclusions, sigma_v, smoothed v) as dense SVI segments (module doc).

    ``segment_length``: steps per row; default 16 with v fixed, the longest track with latent v (whole tracks:
    shorter segments restart the random walk of v, see the module docstring).
    """
    t0 = time.perf_counter()
    params = params or OSPParams()
    all_tracks = make_tracks(table, params.dt)
    all_steps = estimate_candidates(all_tracks, params)
    used, excluded = exclusions(all_tracks, all_steps)
    if use_all:        # keep |R̂| > 1; a track needs a step, and (v fixed) a Q step to identify v
        has_step = all_steps.valid.any(1)
        has_free = (all_steps.valid & (all_steps.n_cand == 0)).any(1)
        used = has_step & (has_free | latent_v)
        flags = all_tracks.index[["clip", "agent_id"]].assign(_used=used.numpy())
        excluded = excluded.merge(flags, on=["clip", "agent_id"], how="left")
        excluded = excluded[~excluded["_used"]].drop(columns="_used").reset_index(drop=True)
    if not used.any():
        raise ValueError("no pedestrian left to fit on")
    tracks = all_tracks.select(used)
    st = estimate_candidates(tracks, params)
    in_q = st.valid & (st.n_cand == 0)
    # (Q empty for a pedestrian: only possible with latent_v; its smoothed v is the prior's, a poor start only.)
    sm = smooth(tracks, st, in_q, params.sigma_x)
    P, S = st.valid.shape
    L = int(segment_length or (S if latent_v else DEFAULTS["segment_length"]))

    # (pedestrian, step, vehicle) pairs of valid steps, with the model's candidate rule at (xhat_s, v_s)
    p, t = tracks.pair_ped, tracks.pair_t
    ok = t < S
    ok[ok.clone()] = st.valid[p[ok], t[ok]]
    p, t, yp, yv = p[ok], t[ok], tracks.veh_pos[ok], tracks.veh_vel[ok]
    frame = vehicle_frame(tracks.pos[p, t], sm.v[p, t], yp, yv, min_speed=params.min_vehicle_speed)
    model_cand = candidates(frame, None, l=params.l, u_max=params.u_max)
    n_model_steps = int(torch.unique((p * S + t)[model_cand]).numel())
    if latent_v:       # geometrically possible (the sign of v . normal is decided by the latent v)
        sel = frame.has_heading & (frame.x_par >= -params.l) & (frame.x_perp.abs() <= params.u_max)
    else:
        sel = model_cand
    p, t, yp, yv = p[sel], t[sel], yp[sel], yv[sel]
    flat_pair = p * S + t

    # the steps that go into the segments, and their (row, position)
    if latent_v:
        seg_of_step = torch.arange(P)[:, None] * ((S + L - 1) // L) + torch.arange(S)[None, :] // L   # [P, S]
        wanted = torch.zeros(P * ((S + L - 1) // L), dtype=torch.bool)
        if learn_sigma_v:
            wanted[seg_of_step[st.valid]] = True
        else:
            wanted[seg_of_step.reshape(-1)[flat_pair]] = True
        inc = st.valid & wanted[seg_of_step]
        sp, stp = inc.nonzero(as_tuple=True)
        seg_key = seg_of_step[sp, stp]
        pos_in = stp % L
    else:
        step_flat = torch.unique(flat_pair)                         # sorted by (p, t)
        sp, stp = step_flat // S, step_flat % S
        _, rank = _rank_within(sp)                                  # sp already sorted: order is the identity
        seg_key = sp * (S + 1) + rank // L
        pos_in = rank % L
    uniq, row = torch.unique(seg_key, return_inverse=True)
    N = len(uniq)
    if N == 0:
        raise ValueError("no step with a candidate vehicle: u and beta are not identified by these data")
    lookup = torch.full((P * S,), -1, dtype=torch.long)
    lookup[sp * S + stp] = row * L + pos_in

    anchor = torch.zeros(L, N, 2, dtype=DTYPE)
    obs = torch.zeros_like(anchor)
    v = torch.zeros_like(anchor)
    step_mask = torch.zeros(L, N, dtype=torch.bool)
    anchor[pos_in, row] = tracks.pos[sp, stp]
    obs[pos_in, row] = tracks.pos[sp, stp + 1]
    v[pos_in, row] = sm.v[sp, stp]
    step_mask[pos_in, row] = True
    t_index = torch.full((L, N), -1, dtype=torch.long)
    t_index[pos_in, row] = stp
    loc = lookup[flat_pair]
    keep_pair = loc >= 0
    loc, yp, yv = loc[keep_pair], yp[keep_pair], yv[keep_pair]
    order, slot = _rank_within(loc)
    V = max(1, int(slot.max()) + 1 if len(slot) else 1)
    veh_pos = torch.zeros(L, N, V, 2, dtype=DTYPE)
    veh_vel = torch.zeros_like(veh_pos)
    veh_mask = torch.zeros(L, N, V, dtype=torch.bool)
    lr_, lp_ = loc[order] // L, loc[order] % L
    veh_pos[lp_, lr_, slot] = yp[order]
    veh_vel[lp_, lr_, slot] = yv[order]
    veh_mask[lp_, lr_, slot] = True
    seg_ped = torch.zeros(N, dtype=torch.long)
    seg_start = torch.full((N,), S, dtype=torch.long)
    seg_ped[row] = sp
    seg_start.scatter_reduce_(0, row, stp, reduce="amin")
    if latent_v:       # fill the padding with the last position of the segment, v with the last v
        last = torch.zeros(N, dtype=torch.long).scatter_reduce_(0, row, pos_in, reduce="amax")
        idx = torch.arange(L)[:, None].minimum(last[None, :])                     # [L, N]
        cols = torch.arange(N)[None, :].expand(L, N)
        anchor, obs, v = anchor[idx, cols], obs[idx, cols], v[idx, cols]
        obs = torch.where(step_mask[..., None], obs, anchor)

    counts = {
        "pedestrians_total": len(all_tracks), "pedestrians_used": int(used.sum()),
        "pedestrians_excluded": int((~used).sum()),
        "excluded_by_reason": {r: int((excluded["reason"] == r).sum()) for r in excluded["reason"].unique()}
        if len(excluded) else {},
        "pedestrians_with_candidate": int(torch.unique(p).numel()),
        "frames_total": int(st.valid.sum()), "frames_in_Q": int(in_q.sum()),
        "frames_rhat_nonempty": int((st.valid & (st.n_cand > 0)).sum()),
        "frames_model_candidates": n_model_steps,
        "frames_in_segments": int(step_mask.sum()), "segments": N, "segment_length": L, "max_vehicles_per_step": V,
        "padding_fraction": round(1 - float(step_mask.float().mean()), 4),
    }
    data = StepData(anchor, obs, v, veh_pos, veh_vel, veh_mask, step_mask, seg_ped, seg_start, t_index)
    return PreparedData(data, sm.sigma_v, counts, tracks, sm, excluded, time.perf_counter() - t0)


def step_data_from_windows(observed: Tensor, vehicles: Tensor, vehicle_mask: Tensor, params: OSPParams,
                           v: Tensor | None = None) -> StepData:
    """The T-1 observed steps of B windows as StepData (vehicle velocities by the model's rule,
    ``geometry.vehicle_velocities`` on the window's vehicle tracks). ``v``: [B, >= T-1, 2] or None."""
    obs = observed.to(DTYPE)
    B, T, _ = obs.shape
    veh = vehicles[:, :, :T].to(DTYPE)
    vel = vehicle_velocities(veh, params.dt)
    L = T - 1
    tm = lambda a: a.transpose(0, 1).contiguous()                         # noqa: E731  [B, L, ...] -> [L, B, ...]
    return StepData(tm(obs[:, :-1]), tm(obs[:, 1:]), None if v is None else tm(v[:, :L].to(DTYPE)),
                    veh[:, :, :L].permute(2, 0, 1, 3).contiguous(), vel[:, :, :L].permute(2, 0, 1, 3).contiguous(),
                    vehicle_mask.bool()[None].expand(L, B, vehicle_mask.shape[-1]).contiguous(),
                    torch.ones(L, B, dtype=torch.bool))


# --------------------------------------------------------------------------------------------------
# The time-vectorised model (exact: the discrete sites of different steps are independent given v)
# --------------------------------------------------------------------------------------------------
def random_walk_scale_tril(T: int, sigma_v: float, dtype=DTYPE) -> Tensor:
    """Cholesky factor of the prior covariance of v_0..v_{T-1} per axis: ``4 + sigma_v^2 min(i, j)``."""
    i = torch.arange(T, dtype=dtype)
    C = V0_SCALE**2 + sigma_v**2 * torch.minimum(i[:, None], i[None, :])
    return torch.linalg.cholesky(C)


def _steps_layout(v: Tensor) -> Tensor:
    """[..., b, L, 2] -> [..., L, b, 2] (a singleton left of ``b`` -- the steps dim of a site outside the
    steps plate, under vectorised particles -- is dropped)."""
    if v.dim() > 3 and v.shape[-4] == 1:
        v = v.squeeze(-4)
    return v.transpose(-3, -2)


def svi_model(data: StepData, params: OSPParams, *, sample_params=("u", "beta"), v_mode: str = "data",
              subsample: Tensor | None = None, u: Tensor | None = None, beta: Tensor | None = None,
              sigma_v: float | Tensor | None = None, priors=None, prior_scale_tril: Tensor | None = None) -> None:
    """OSP's observed steps with time as a plate (``docs/design.md``'s anchored model), r/q enumerable.

    ``v_mode``: ``"data"`` (v fixed at ``data.v``), ``"increments"`` (latent: sites ``v0`` [b, 2] ~ N(0, 2^2 I)
    and ``dv`` [b, L-1, 2] ~ N(0, sigma_v^2 I), v = v0 + cumsum dv), ``"joint"`` (latent: one site ``v``
    [b, 2, T] with the random-walk prior as a per-axis MultivariateNormal, T = L + 1: the last velocity is that of
    the first free step, used by the predictor). Sites: globals as in ``osp_model``; ``r`` [L, b], ``q`` [L, b],
    ``xhat`` [L, b, 2] observed, in ``plate("segments", dim=-1)`` x ``plate("steps", dim=-2)``.
    """
    dtype = data.anchor.dtype
    prior = {**default_priors(params, dtype), **(priors or {})}
    fixed = {"u": u, "beta": beta, "sigma_v": sigma_v}
    default = {"u": params.u, "beta": params.beta, "sigma_v": params.sigma_v}
    value = {}
    for name in ("u", "beta", "sigma_v"):
        if name in sample_params:
            value[name] = pyro.sample(name, prior[name])
        else:
            value[name] = torch.as_tensor(default[name] if fixed[name] is None else fixed[name], dtype=dtype)
    N, L = len(data), data.length
    with pyro.plate("segments", N, dim=-1, subsample=subsample) as idx:
        d = data.select(None if subsample is None else idx)
        b = d.anchor.shape[1]
        if v_mode == "data":
            v = d.v
        elif v_mode == "increments":
            v0 = pyro.sample("v0", dist.Normal(d.anchor.new_zeros(()), V0_SCALE).expand([b, 2]).to_event(1))
            dv = pyro.sample("dv", dist.Normal(d.anchor.new_zeros(()), value["sigma_v"]).expand([b, L - 1, 2])
                             .to_event(2))
            v = _steps_layout(torch.cat([v0.unsqueeze(-2), v0.unsqueeze(-2) + dv.cumsum(-2)], -2))
        elif v_mode == "joint":
            tril = random_walk_scale_tril(L + 1, float(value["sigma_v"]), dtype) if prior_scale_tril is None \
                else prior_scale_tril
            vj = pyro.sample("v", dist.MultivariateNormal(d.anchor.new_zeros(L + 1), scale_tril=tril)
                             .expand([b, 2]).to_event(1))                               # [*, b, 2, L + 1]
            v = _steps_layout(vj.transpose(-1, -2)[..., :L, :])
        else:
            raise ValueError(f"v_mode must be 'data', 'increments' or 'joint', got {v_mode!r}")
        with pyro.plate("steps", L, dim=-2):
            inter = interaction(d.anchor, v, d.veh_pos, d.veh_vel, d.veh_mask, params, u=value["u"],
                                beta=value["beta"])                                     # [*, L, b, V]
            r = pyro.sample("r", dist.Categorical(logits=attention_logits(inter)), infer=ENUM)
            q = pyro.sample("q", dist.Bernoulli(logits=Vindex(continue_logits(inter))[..., r]), infer=ENUM)
            g = torch.where(q > 0.5, 1.0, Vindex(velocity_factors(inter))[..., r])
            mean = d.anchor + g.unsqueeze(-1) * v * params.dt
            with poutine.mask(mask=d.step_mask):
                pyro.sample("xhat", dist.Normal(mean, params.sigma_x).to_event(1), obs=d.obs)


def step_log_likelihood(data: StepData, v: Tensor, params: OSPParams, u: Tensor | None = None,
                        beta: Tensor | None = None) -> Tensor:
    """``log sum_{r, q} p(r, q | xhat_s, v_s) N(xhat_{s+1}; xhat_s + g v_s dt, sigma_x^2 I)`` per step: [*, L, N].

    ``v`` [*, L, N, 2]. The same three tables as the enumerated model (the sum ``TraceEnum_ELBO`` computes),
    written out for per-sample importance weights; padded steps give 0.
    """
    p = params
    inter = interaction(data.anchor, v, data.veh_pos, data.veh_vel, data.veh_mask, p, u=u, beta=beta)
    log_r = attention_logits(inter)                                           # [*, L, N, V+1]
    cont = continue_logits(inter)
    g0 = velocity_factors(inter)                                              # yield factor (1 for none)
    dx = (data.obs - data.anchor).unsqueeze(-2)                               # [L, N, 1, 2]
    vdt = (v * p.dt).unsqueeze(-2)                                            # [*, L, N, 1, 2]
    const = -2 * math.log(p.sigma_x * math.sqrt(2 * math.pi))

    def log_obs(g):
        return const - 0.5 * ((dx - g.unsqueeze(-1) * vdt) ** 2).sum(-1) / p.sigma_x**2

    lp = torch.logsumexp(torch.stack([logsigmoid(-cont) + log_obs(g0), logsigmoid(cont) + log_obs(torch.ones_like(g0))],
                                     -1), -1)
    out = torch.logsumexp(log_r + lp, -1)
    return torch.where(data.step_mask, out, torch.zeros_like(out))


# --------------------------------------------------------------------------------------------------
# fit_svi
# --------------------------------------------------------------------------------------------------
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
            svi_model(sd, model_params, sample_params=sample_params, v_mode=v_mode, subsample=subsample)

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
        "sigma_v_source": "SVI" if learn_sigma_v else "Kalman ML (inference.fit.smooth)",
    }
    if posterior:
        extra["posterior_quantiles_5_50_95"] = posterior
    fitted = params.replace(u=tuple(u.tolist()), beta=tuple(beta.tolist()), sigma_v=fitted_sigma_v,
                            source=f"fitted by osp-pyro {method} on {data.tracks.index['clip'].nunique()} clip(s)",
                            extra=extra)
    return SVIResult(fitted, record, guide, data, posterior)


# --------------------------------------------------------------------------------------------------
# Posterior inspection: exact marginals and infer_discrete on osp_model itself
# --------------------------------------------------------------------------------------------------
class Marginals(tuple):
    """(r [B, T-1, V+1] = P(r_t = i | data), q0 [B, T-1] = P(q_t = 0 | data)); step k is t = k + 1."""

    def __new__(cls, r, q0):
        return super().__new__(cls, (r, q0))

    @property
    def r(self) -> Tensor:
        return self[0]

    @property
    def q0(self) -> Tensor:
        return self[1]


def kalman_velocity_posterior(observed: Tensor, params: OSPParams,
                              prior_vel_sd: float = V0_SCALE) -> tuple[Tensor, Tensor]:
    """Exact posterior of v_0..v_{T-1} in the q = 1 model (``kalman.velocity_model``: y_t = (xhat_{t+1} - xhat_t)/dt
    observes v_t with sd sigma_x / dt, t < T-1): (mean [B, T, 2], per-axis covariance [T, T], shared)."""
    obs = observed.to(DTYPE)
    B, T, _ = obs.shape
    y = torch.zeros(B, T, 2, dtype=DTYPE)
    y[:, :-1] = (obs[:, 1:] - obs[:, :-1]) / params.dt
    mask = torch.zeros(B, T, dtype=torch.bool)
    mask[:, :-1] = True
    model = kalman.velocity_model(params.sigma_x / params.dt, params.sigma_v, prior_vel_sd=prior_vel_sd)
    mean = kalman.rts_smoother(model, y, mask).mean[..., 0]                   # [B, T, 2]
    i = torch.arange(T, dtype=DTYPE)
    C = prior_vel_sd**2 + params.sigma_v**2 * torch.minimum(i[:, None], i[None, :])
    H = torch.eye(T, dtype=DTYPE)[:-1]
    prec = torch.linalg.inv(C) + H.T @ H / (params.sigma_x / params.dt) ** 2
    cov = torch.linalg.inv(prec)
    return mean, 0.5 * (cov + cov.T)


def _window_inputs(data, params: OSPParams):
    if isinstance(data, Windows):
        veh, vmask = data.vehicle_tracks()
        return data.observed.to(DTYPE), veh[:, :, :data.n_obs].to(DTYPE), vmask
    observed, vehicles, vehicle_mask = data[:3]
    return observed.to(DTYPE), vehicles[:, :, :observed.shape[1]].to(DTYPE), vehicle_mask


def _conditioned_model(data, params: OSPParams, v: Tensor | None):
    observed, vehicles, vmask = _window_inputs(data, params)
    if v is None:
        v = kalman_velocity_posterior(observed, params)[0]
    T = observed.shape[1]
    model = poutine.condition(osp_model, data=velocity_data(v[:, :T - 1].to(DTYPE)))
    return model, (observed, vehicles, vmask, params), T


def _empty_guide(*args, **kwargs):
    pass


def discrete_marginals(data, params: OSPParams, v: Tensor | None = None) -> Marginals:
    """Exact ``P(r_t = i | xhat, v)`` [B, T-1, V+1] (i = V: "none") and ``P(q_t = 0 | xhat, v)`` [B, T-1].

    ``data``: ``Windows`` or ``(observed [B, T, 2], vehicles [B, V, >= T, 2], vehicle_mask [B, V])``; ``v``
    [B, >= T-1, 2] or None (Kalman-smoothed mean of the q = 1 model). ``TraceEnum_ELBO.compute_marginals`` on
    ``osp_model`` conditioned on v.
    """
    model, args, T = _conditioned_model(data, params, v)
    with torch.no_grad():
        marg = TraceEnum_ELBO(max_plate_nesting=1).compute_marginals(model, _empty_guide, *args)
    r = torch.stack([marg[f"r_{t}"].probs for t in range(1, T)], 1)
    q0 = torch.stack([1 - marg[f"q_{t}"].probs for t in range(1, T)], 1)
    return Marginals(r, q0)


def sample_discrete(data, params: OSPParams, v: Tensor | None = None, *, temperature: int = 1,
                    num_samples: int | None = None, seed: int | None = None) -> tuple[Tensor, Tensor]:
    """Joint posterior draws (temperature 1) or the MAP path (0) of (r, q) via ``pyro.infer.infer_discrete``.

    Returns (r [*, B, T-1] long, q [*, B, T-1] long) with ``* = [num_samples]`` if given (independent draws).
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


# --------------------------------------------------------------------------------------------------
# Prediction with a fitted Gaussian guide over v as the importance proposal
# --------------------------------------------------------------------------------------------------
def pareto_k(log_weights: Tensor) -> Tensor:
    """PSIS tail index k per row of ``log_weights`` [B, K] (``pyro.infer.importance.psis_diagnostic`` with
    ``pyro.ops.stats.fit_generalized_pareto``, vectorised over rows). NaN where the tail is degenerate
    (e.g. all weights equal: an exact proposal)."""
    lw = log_weights.to(DTYPE)
    B, K = lw.shape
    lw = torch.sort(lw - lw.max(-1, keepdim=True).values, -1).values
    M = int(math.ceil(min(0.2 * K, 3.0 * math.sqrt(K))))
    cutoff = lw[:, -M - 1].clamp_min(math.log(1e-15))
    tail = lw[:, -M:]                                                        # [B, M] ascending
    X = tail.exp() - cutoff.exp()[:, None]
    valid = (tail > cutoff[:, None]).all(-1) & (M >= 10)
    X = torch.where(valid[:, None], X, torch.ones_like(X))
    N = M
    Mg = 30 + int(math.sqrt(N))
    bs = 1.0 - math.sqrt(Mg) / (torch.arange(1, Mg + 1, dtype=DTYPE) - 0.5).sqrt()   # [Mg]
    bs = bs[None, :] / (3.0 * X[:, int(N / 4 - 0.5)])[:, None] + (1 / X[:, -1])[:, None]   # [B, Mg]
    ks = torch.log1p(-bs.unsqueeze(-1) * X.unsqueeze(-2)).mean(-1)          # [B, Mg]
    Ls = N * (torch.log(-bs / ks) - (ks + 1.0))
    w = 1.0 / torch.exp(Ls.unsqueeze(-2) - Ls.unsqueeze(-1)).sum(-1)         # [B, Mg]
    w = torch.where(w > 1e-30, w, torch.zeros_like(w))
    w = w / w.sum(-1, keepdim=True)
    b = (bs * w).sum(-1)
    k = torch.log1p(-b[:, None] * X).mean(-1)
    k = k * N / (N + 10.0) + 5.0 / (N + 10.0)
    return torch.where(valid, k, torch.full_like(k, math.nan))


def _window_vehicles(windows: Windows, mode: str) -> tuple[Tensor, Tensor]:
    """Per pedestrian-window vehicle positions [B, V, L, 2] and mask [B, V] of a scenario (cv / true / none)."""
    pos, _, mask = windows.scenario_vehicles(mode)
    return pos[windows.scene].to(DTYPE), mask[windows.scene].bool()


def fit_window_guide(sd: StepData, mean: Tensor, tril: Tensor, params: OSPParams, *, steps: int = 100,
                     lr: float = 0.05, particles: int = 4, learn_scale: bool = False,
                     lr_final: float = 0.1, noise=None) -> tuple[Tensor, Tensor]:
    """Fit the per-window Gaussian guide ``v_b ~ N(mu_b, S_b S_b')`` per axis, ``S_b = diag(exp(d_b)) tril``, by
    SVI (TraceEnum_ELBO: r, q enumerated; vectorised reparameterised particles; ClippedAdam, the learning rate
    decaying from ``lr`` to ``lr * lr_final``, so that the SGD noise of the final mean is small), from
    ``mu = mean`` [B, 2, T] and ``d = 0`` (the q = 1 Kalman posterior when ``tril`` is its Cholesky factor).
    ``noise(step)``: the standard normals of the particles of SVI step ``step``, [particles, B, 2, T] (default:
    the global torch RNG). Returns (mu, d) [B, 2, T]."""
    d0 = torch.zeros_like(mean)
    if steps <= 0 or len(sd) == 0:
        return mean, d0
    T = mean.shape[-1]
    prior_tril = random_walk_scale_tril(T, params.sigma_v)
    if noise is None:
        def noise(_step):
            return torch.randn(particles, *mean.shape, dtype=mean.dtype)

    def model():
        svi_model(sd, params, sample_params=(), v_mode="joint", prior_scale_tril=prior_tril)

    # The mean is parameterised in whitened coordinates, mu = mean + tril eta: Adam's per-coordinate steps are
    # then in units of posterior sd along the Kalman factor (steps on mu itself would zig-zag the random walk).
    def shift(eta):
        return (tril @ eta.unsqueeze(-1)).squeeze(-1)

    current = {}

    # The particles are reparameterised by hand from the given normals (a Delta carrying the Gaussian's log
    # density: the same pathwise estimator as an rsample), so that a window's fit depends on its own noise only.
    def guide():
        eta = pyro.param("osp_guide_eta", d0.clone())
        d = pyro.param("osp_guide_log_scale", d0.clone()) if learn_scale else d0
        loc, scale = mean + shift(eta), d.exp().unsqueeze(-1) * tril                   # [B, 2, T], [B, 2, T, T]
        z = current["z"].unsqueeze(1)                                                   # [P, 1, B, 2, T]
        value = loc + (scale @ z.unsqueeze(-1)).squeeze(-1)
        if value.requires_grad:
            # geometry.risk_features takes sqrt(clamp_min(d2, 0)): where rounding makes d2 <= 0 (relative
            # position parallel to the relative velocity) its backward is 0 * inf = NaN; the clamp's gradient
            # there is 0, so NaN entries are zeroed (per particle, window and frame: nothing else is touched)
            value.register_hook(_finite_gradient)
        log_q = dist.MultivariateNormal(loc, scale_tril=scale).log_prob(value).sum(-1)  # [P, 1, B]
        with pyro.plate("segments", len(sd), dim=-1):
            pyro.sample("v", dist.Delta(value, log_density=log_q, event_dim=2))

    names = ("osp_guide_eta", "osp_guide_log_scale")
    store = pyro.get_param_store()
    for name in names:
        if name in store:
            del store[name]
    optim = pyro.optim.ClippedAdam({"lr": lr, "lrd": lr_final ** (1.0 / steps), "clip_norm": 1e3})
    svi = SVI(model, guide, optim, TraceEnum_ELBO(num_particles=particles, vectorize_particles=True,
                                                  max_plate_nesting=2))
    for step in range(steps):
        current["z"] = noise(step)
        svi.step()
    mu = mean + shift(pyro.param("osp_guide_eta").detach())
    d = pyro.param("osp_guide_log_scale").detach().clone() if learn_scale else d0
    for name in names:
        if name in store:
            del store[name]
    return mu, d


def _compact_vehicles(sd: StepData, keep: Tensor) -> StepData:
    """Keep per row only the vehicles with ``keep`` [N, V] (moved to the first slots): fewer enumerated values."""
    order = torch.argsort((~keep).to(torch.int8), dim=-1, stable=True)                # kept vehicles first
    V = max(1, int(keep.sum(-1).max()))
    order = order[:, :V]                                                              # [N, V']
    kept = torch.gather(keep, 1, order)                                               # [N, V']
    idx = order[None].expand(sd.length, -1, -1)                                       # [L, N, V']
    take = lambda a: torch.gather(a, 2, idx.unsqueeze(-1).expand(-1, -1, -1, 2))     # noqa: E731
    return replace(sd, veh_pos=take(sd.veh_pos), veh_vel=take(sd.veh_vel),
                   veh_mask=torch.gather(sd.veh_mask, 2, idx) & kept[None])


def _finite_gradient(g: Tensor) -> Tensor:
    return torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0)


class _InverseCDF(Messenger):
    """Draw the named Categorical / Bernoulli sites by inverse CDF from given uniforms (shaped like the site's
    batch) instead of the global RNG: keyed noise for the model's own forward transition."""

    def __init__(self, uniforms: dict[str, Tensor]):
        super().__init__()
        self.uniforms = uniforms

    def _pyro_sample(self, msg):
        u = self.uniforms.get(msg["name"])
        if u is None or msg["is_observed"] or msg["value"] is not None:
            return
        fn = msg["fn"]
        if isinstance(fn, dist.Bernoulli):
            value = (u < fn.probs).to(fn.probs.dtype)
        elif isinstance(fn, dist.Categorical):
            cdf = fn.probs.cumsum(-1)
            # u scaled by the total: the draw is the first category whose cdf exceeds it, never a zero-mass one
            value = (cdf <= (u * cdf[..., -1]).unsqueeze(-1)).sum(-1).clamp_max(cdf.shape[-1] - 1)
        else:
            raise TypeError(f"_InverseCDF: site {msg['name']} is a {type(fn).__name__}")
        msg["value"] = value
        msg["done"] = True


@lru_cache(maxsize=4)
def _noise_bank(seed: int, steps: int) -> NoiseBank:
    return NoiseBank.create(seed, steps, 2)


def predict_guide(windows: Windows, params: OSPParams, config: PredictConfig) -> Prediction:
    """Importance sampling with a per-window SVI-fitted Gaussian guide over v as the proposal (module doc).

    Options (``config.options``): ``guide_steps`` (100; 0 = the Kalman posterior itself), ``guide_lr`` (0.05),
    ``guide_particles`` (4), ``guide_learn_scale`` (False; True also fits per-window, per-axis, per-frame log
    scales of the Kalman factor -- measured worse: the ELBO shrinks the proposal, heavier weight tails),
    ``guide_scale`` (1.0: a final inflation of the proposal's factor), ``forward`` (``"posterior-mean"``, the
    default as for ``osp``: every sample moves with the importance estimate of E[v_{T-1} | data], decisions
    sampled, equal weights; ``"sample"``: the full posterior predictive, each sample its own v and random walk,
    its importance weight), ``collapse_fraction`` (0.05). ``Prediction.ess`` is the importance weights' ESS.
    """
    if params is None:
        raise ValueError("osp-guide needs parameters")
    opt = config.options
    K = config.n_samples
    steps, lr = int(opt.get("guide_steps", 100)), float(opt.get("guide_lr", 0.05))
    particles, scale = int(opt.get("guide_particles", 4)), float(opt.get("guide_scale", 1.0))
    learn_scale = bool(opt.get("guide_learn_scale", False))
    forward = str(opt.get("forward", "posterior-mean"))
    if forward not in ("posterior-mean", "sample"):
        raise ValueError(f"options['forward'] must be 'posterior-mean' or 'sample', got {forward!r}")
    obs = windows.observed.to(DTYPE)
    B, T, _ = obs.shape
    n_pred = windows.n_pred
    veh, vmask = _window_vehicles(windows, config.vehicles)
    # Keyed noise (inference.noise): bank step s holds the draws that enter frame s. Rows key .. key+K-1: the
    # proposal normals (steps 0..T-1), forward innovations (T..T+n_pred-2) and forward (r, q) uniforms
    # (T-1..T+n_pred-1); the next steps * particles rows: the guide fit's particles (disjoint from the proposal's
    # rows within a window, so the proposal's draws are independent of how its mean was fitted).
    bank = _noise_bank(int(config.seed), T + n_pred)
    M = bank.normal.shape[0]
    if K + max(steps, 0) * particles > M:
        raise ValueError(f"osp-guide: n_samples + guide_steps * guide_particles must be at most {M}")
    keys = window_keys(windows.index)                                         # [B]
    rows = bank.rows(keys, K)                                                 # [B, K]
    t0 = time.perf_counter()
    kmean, cov = kalman_velocity_posterior(obs, params)                       # [B, T, 2], [T, T]
    tril = torch.linalg.cholesky(cov)
    mean = kmean.transpose(1, 2).contiguous()                                 # [B, 2, T]
    sd_all = step_data_from_windows(obs, veh, vmask, params)
    # windows where some vehicle is a geometrically possible candidate at some observed step
    fr = vehicle_frame(sd_all.anchor.unsqueeze(-2), torch.zeros_like(sd_all.anchor).unsqueeze(-2),
                       sd_all.veh_pos, sd_all.veh_vel, min_speed=params.min_vehicle_speed)
    geo = sd_all.veh_mask & fr.has_heading & (fr.x_par >= -params.l) & (fr.x_perp.abs() <= params.u_max)
    active = geo.any(-1).any(0).nonzero().squeeze(-1)                         # [A]
    mu, logd = mean.clone(), torch.zeros_like(mean)
    sd = _compact_vehicles(sd_all.select(active), geo.any(0)[active]) if len(active) else None
    if len(active):
        fit_rows = (keys[active, None] + K + torch.arange(particles)) % M    # [A, P] rows of SVI step 0

        def fit_noise(step: int) -> Tensor:                                   # [P, A, 2, T]
            return bank.normal[(fit_rows + step * particles) % M, :T].permute(1, 0, 3, 2)

        mu[active], logd[active] = fit_window_guide(sd, mean[active], tril, params, steps=steps, lr=lr,
                                                    particles=particles, learn_scale=learn_scale, noise=fit_noise)
    t_fit = time.perf_counter() - t0
    with torch.no_grad():
        S = (logd.exp().unsqueeze(-1) * tril) * scale                         # [B, 2, T, T] proposal factors
        z = bank.normal[rows, :T].permute(1, 0, 3, 2).unsqueeze(-1)           # [K, B, 2, T, 1]
        v = mu + (S @ z).squeeze(-1)                                          # [K, B, 2, T]
        log_w = torch.zeros(K, B, dtype=DTYPE)
        if len(active):
            q = dist.MultivariateNormal(mu[active], scale_tril=S[active])
            prior = dist.MultivariateNormal(torch.zeros(T, dtype=DTYPE),
                                            scale_tril=random_walk_scale_tril(T, params.sigma_v))
            va = v[:, active]                                                 # [K, A, 2, T]
            ll = step_log_likelihood(sd, va.permute(0, 3, 1, 2)[:, :T - 1], params).sum(-2)   # [K, A]
            log_w[:, active] = ll + prior.log_prob(va).sum(-1) - q.log_prob(va).sum(-1)
        log_w = log_w.T                                                       # [B, K]
        weights = torch.softmax(log_w, -1)
        ess = 1.0 / (weights * weights).sum(-1)
        k_hat = torch.full((B,), math.nan, dtype=DTYPE)
        if len(active):
            k_hat[active] = pareto_k(log_w[active])
        # futures: osp_model forward from xhat_{T-1} (a call with the last two frames observed, so its site t is
        # frame T-2+t), (r_t, q_t) by inverse CDF from the bank's uniforms. "sample": v_0, v_1 = the sampled
        # v_{T-2}, v_{T-1}, later v by the random walk on the bank's innovations. "posterior-mean": every v is the
        # importance estimate of E[v_{T-1} | data] (as osp's: E_q[v] + sum_k (w_k - 1/K) dev_k, exact for equal
        # weights), so the samples differ in their decisions only and are equally weighted.
        vt = v.transpose(-1, -2)                                              # [K, B, T, 2]
        if forward == "sample":
            innov = bank.normal[rows, T:T + n_pred - 1].transpose(0, 1)       # [K, B, n_pred - 1, 2]
            v_free = vt[:, :, T - 1:T] + params.sigma_v * innov.cumsum(-2)
        else:
            dev = vt[:, :, T - 1] - mu[:, :, T - 1]                           # [K, B, 2]
            vc = mu[:, :, T - 1] + ((weights.T - 1.0 / K)[..., None] * dev).sum(0)   # [B, 2]
            vt = vc[None, :, None].expand(K, B, T, 2)
            v_free = vc[None, :, None].expand(K, B, n_pred - 1, 2)
        u = bank.uniform[rows, T - 1:T + n_pred].transpose(0, 1)              # [K, B, n_pred + 1, 2]
        draws = {}
        for t in range(1, n_pred + 2):
            draws[f"r_{t}"], draws[f"q_{t}"] = u[:, :, t - 1, 0], u[:, :, t - 1, 1]
        with _InverseCDF(draws):
            paths = sample_paths(obs[:, T - 2:], veh[:, :, T - 2:], vmask, params, n_free=n_pred, num_samples=K,
                                 data=velocity_data(torch.cat([vt[:, :, T - 2:], v_free], -2)))
        samples = paths.x.transpose(0, 1).to(windows.observed.dtype)         # [B, K, n_pred, 2]
    if forward != "sample":
        weights = torch.full_like(weights, 1.0 / K)
    frac = float(opt.get("collapse_fraction", 0.05))
    finite = torch.isfinite(k_hat)
    info = {"n_windows": B, "guide_windows": int(len(active)), "collapsed": int((ess < frac * K).sum()),
            "pareto_k_gt_0.5": int((k_hat[finite] > 0.5).sum()), "pareto_k_gt_0.7": int((k_hat[finite] > 0.7).sum()),
            "pareto_k_sum": float(k_hat[finite].sum()), "pareto_k_n": int(finite.sum()),
            "ess_sum": float(ess.sum()), "guide_seconds": round(t_fit, 3),
            "pareto_k": k_hat, "log_weights": log_w}
    return Prediction(samples=samples, weights=weights.to(windows.observed.dtype), ess=ess, info=info)
