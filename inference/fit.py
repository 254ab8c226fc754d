"""The paper's pseudo-likelihood training (Sec. III-C), fast, exact and vectorised over pedestrians.

Pipeline (``fit``)
==================

1. **Tracks.** Every pedestrian's whole track from the canonical table (not the
   evaluation windows), padded to ``[P, T, 2]`` with a mask, frame 0 = the
   pedestrian's first frame. Every vehicle of the same clip is gathered at the
   same frames: ``[P, V, T, 2]``, present-mask ``[P, V, T]``. Vehicle velocities are
   ``geometry.vehicle_velocities`` on each vehicle's own track (backward one-step
   difference, the first frame repeats the second). A vehicle slower than
   ``params.min_vehicle_speed`` (0.5 m/s) *at a frame* has no heading at that frame
   and is never a candidate there (``geometry.vehicle_frame(min_speed=...)``, the
   model's own rule, ``interaction.py``); at other frames of its track it counts.
   Bicycles are neither pedestrians nor vehicles in OSP and are ignored.

2. **Steps and estimated candidate sets.** Step ``s`` is the transition from frame
   ``s`` to ``s + 1`` (``docs/design.md``: the transition into ``s + 1`` uses the state
   and the vehicles at ``s``). The observed velocity of the step is
   ``y_s = (xhat_{s+1} - xhat_s) / dt``. The estimated candidate set ``R̂_s`` is
   ``geometry.candidates`` (l = ``params.l`` = 2 m, u_max = 6 m) at the observed
   position ``xhat_s`` with the **2 s moving average** of the observed velocities
   (centred: steps ``s-10 .. s+9``, truncated at the track's ends) and the vehicles at
   ``s``. ``Q = {s : R̂_s empty}`` (interaction-free steps, q_s = 1); the other steps
   have exactly one candidate ``r_s`` once pedestrians are excluded:

   * ``multiple candidates``: some step with ``|R̂_s| > 1`` (the paper's rule);
   * ``no interaction-free step``: ``Q`` empty (the original code crashes on these). We
     exclude them: with no step known to be free of yielding, the desired velocity
     of the pedestrian is not identified by the pseudo-likelihood (the smoother
     would return its prior, v = 0), so its l_c terms would be meaningless;
   * ``single frame``: a track with no step at all.

   Every pedestrian excluded gets exactly one reason (checked in this order) and is
   counted in ``FitResult.counts`` and listed in ``FitResult.excluded``.

3. **Kalman smoothing (sigma_v by maximum likelihood, v_t for all t).** Our reading of
   the paper's L_Q: the velocity random walk runs over every step; a step ``s`` in Q
   obeys ``x_{s+1} = x_s + v_s dt`` with ``xhat = x + N(0, sigma_x^2)``; a step not in Q
   moves by an unknown amount (``g_s v_s dt`` with g unknown), so it says nothing
   about ``v_s`` and the position "re-anchors" at the observation after it (the
   paper: "x̂_t as an unbiased estimate of x_t for t not in Q"). Masking the
   non-Q frames of the plain position-velocity model would *not* do that: positions
   would have to integrate the desired velocity across every yielding stretch, and
   the pedestrian who stopped for 2 s forces a huge sigma_v (``smoother=
   "position-velocity"`` keeps that literal variant for comparison). The exact
   likelihood of our reading is a linear-Gaussian model on the observed step
   velocities with state ``(v_s, e_s, e_{s+1})`` (``e`` the position noise)::

        y_s = v_s + (e_{s+1} - e_s) / dt        observed for s in Q, masked otherwise
        v_{s+1} = v_s + N(0, sigma_v^2),  e_{s+2} ~ N(0, sigma_x^2) fresh

   On a track entirely in Q its likelihood equals the position-velocity model's
   (``kalman.position_velocity_model``) up to the diffuse prior of the first position.
   It runs through ``inference.kalman`` (``LinearGaussianModel``,
   ``marginal_log_likelihood``, ``rts_smoother``); sigma_v maximises the summed
   marginal likelihood of all used pedestrians (golden-section search on
   log sigma_v), then the RTS smoother gives ``v_s`` for every step (bridged by the
   random walk through the non-Q steps) and the smoothed positions
   ``xhat_s - E[e_s]`` for steps in Q. Positions in l_c are observed (all its steps
   are outside Q, where the paper uses ``xhat``).

4. **Block coordinate descent on l_c** (paper eq. nll_ubq), over the steps not in Q::

        l_c = sum_s  c |g_s v_s - y_s|^2 + softplus(-(2 q_s - 1) beta . z_s)
              + alpha_u |u|^2 + alpha_beta |beta|^2,     c = dt^2 / (2 sigma_x^2)

   with ``g_s = 1`` (q_s = 1) or ``f_u(x_perp_s) = A_s . u`` (q_s = 0, ``A_s`` the
   influence basis row at the lateral distance to ``r_s``) and ``z_s`` the risk basis
   at (``xhat_s``, ``v_s``, vehicle ``r_s`` at ``s``). Blocks: ``(u, beta)`` given q, both
   exact: u by box-constrained ([-1, 1]) ridge least squares (``box_ridge_ls``, a
   primal active-set solver on the n_u x n_u normal equations, exact KKT), beta by
   L2-regularised logistic regression (``logistic_ridge``, Newton with exact Hessian
   and backtracking); then q given (u, beta), the exact per-step argmin (ties go to
   q = 1). The objective never increases. Stop when q does not change and the
   relative change of the objective is below ``tol`` (or after ``max_iter`` sweeps).
   Initial q: random Bernoulli(1/2) (the paper), or ``init="speed"`` (the original
   code's rule for the first restart: q = 1 where the observed speed is at least
   0.2 x the smoothed desired speed; later restarts random), or ``init="params"``
   (the first restart starts from the q-step at the given parameters). ``restarts``
   seeded starts; the best final objective wins.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
from torch import Tensor
from torch.nn.functional import softplus

from osp_pyro.functions import influence_basis, risk_basis
from osp_pyro.geometry import candidates, risk_features, vehicle_frame, vehicle_velocities
from osp_pyro.params import OSPParams

from . import kalman

DTYPE = torch.float64
MA_SECONDS = 2.0            # moving average of observed velocities for R̂ (paper)
SPEED_RULE = 0.2            # init="speed": q = 1 where observed speed >= 0.2 x desired speed

REASON_SINGLE = "single frame: no step"
REASON_MULTI = "more than one candidate vehicle at some step (|R̂_t| > 1)"
REASON_NO_FREE = "no interaction-free step (Q empty): desired velocity not identified"
REASONS = (REASON_SINGLE, REASON_MULTI, REASON_NO_FREE)


# --------------------------------------------------------------------------------------
# 1. Tracks
# --------------------------------------------------------------------------------------

@dataclass
class Tracks:
    """Whole pedestrian tracks with their clip's vehicles at the same frames."""
    index: pd.DataFrame       # P rows: clip, agent_id, first_frame, length
    pos: Tensor               # [P, T, 2] observed positions (0 where padded)
    mask: Tensor              # [P, T] bool
    veh_pos: Tensor           # [P, V, T, 2]
    veh_vel: Tensor           # [P, V, T, 2]
    veh_mask: Tensor          # [P, V, T] bool, vehicle present at that frame
    dt: float

    def __len__(self) -> int:
        return self.pos.shape[0]

    def select(self, idx: Tensor) -> "Tracks":
        idx = torch.as_tensor(idx)
        if idx.dtype == torch.bool:
            idx = idx.nonzero().squeeze(-1)
        n = int(self.mask[idx].sum(1).max()) if len(idx) else 1
        return Tracks(self.index.iloc[idx.numpy()].reset_index(drop=True), self.pos[idx, :n], self.mask[idx, :n],
                      self.veh_pos[idx, :, :n], self.veh_vel[idx, :, :n], self.veh_mask[idx, :, :n], self.dt)


def _dense(rows: pd.DataFrame, n_agents: int, agent_row: np.ndarray, frame: np.ndarray, n_frames: int) -> np.ndarray:
    out = np.full((n_agents, n_frames, 2), np.nan)
    out[agent_row, frame] = rows[["x", "y"]].to_numpy()
    return out


def make_tracks(table: pd.DataFrame, dt: float = 0.1) -> Tracks:
    """Pad every pedestrian track of a canonical table to [P, T, 2] with its clip's vehicles at the same frames.

    Vectorised over pedestrians; the only loop is over clips (to build each clip's dense vehicle array).
    """
    table = table[table["agent_type"].isin(["pedestrian", "vehicle"])]
    clips = sorted(table["clip"].unique())
    clip_code = {c: i for i, c in enumerate(clips)}
    f0 = table.groupby("clip")["frame"].min()
    frame = (table["frame"] - table["clip"].map(f0)).to_numpy()
    n_frames = int(frame.max()) + 1 if len(table) else 1

    # Vehicles: [C, V, F, 2] positions and velocities, each track left-aligned for vehicle_velocities.
    is_veh = (table["agent_type"] == "vehicle").to_numpy()
    veh = table[is_veh]
    vframe = frame[is_veh]
    vkey = veh.groupby(["clip", "agent_id"], sort=True).ngroup().to_numpy()
    vclip = veh["clip"].map(clip_code).to_numpy()
    n_v = int(vkey.max()) + 1 if len(veh) else 0
    v_first = np.full(n_v, np.iinfo(np.int64).max)
    np.minimum.at(v_first, vkey, vframe)
    v_clip = np.zeros(n_v, dtype=np.int64)
    v_clip[vkey] = vclip
    slot = (np.arange(n_v) - np.searchsorted(v_clip, v_clip)) if n_v else np.zeros(0, dtype=np.int64)  # per clip
    V = int(slot.max()) + 1 if n_v else 1
    aligned = np.full((max(n_v, 1), n_frames, 2), np.nan)
    if n_v:
        aligned[vkey, vframe - v_first[vkey]] = veh[["x", "y"]].to_numpy()
    a = torch.from_numpy(aligned)
    present_a = ~torch.isnan(a[..., 0])
    vel_a = vehicle_velocities(torch.nan_to_num(a), dt)
    # Frame k uses frames k-1, k (k = 0: frames 0, 1); a one-frame track has no velocity (no heading).
    both = present_a.clone()
    both[:, 1:] &= present_a[:, :-1]
    both[:, 0] &= present_a[:, 1] if n_frames > 1 else False
    vel_a = torch.where(both[..., None], vel_a, 0.0)
    C = len(clips)
    G_pos = torch.zeros(C, V, n_frames, 2, dtype=DTYPE)
    G_vel = torch.zeros(C, V, n_frames, 2, dtype=DTYPE)
    G_mask = torch.zeros(C, V, n_frames, dtype=torch.bool)
    if n_v:
        t_abs = torch.arange(n_frames)[None, :] + torch.from_numpy(v_first)[:, None]   # [n_v, F] absolute frame
        ok = present_a & (t_abs < n_frames)
        vi, ti = ok.nonzero(as_tuple=True)
        ci, si, fi = torch.from_numpy(v_clip)[vi], torch.from_numpy(slot)[vi], t_abs[vi, ti]
        G_pos[ci, si, fi] = a[vi, ti]
        G_vel[ci, si, fi] = vel_a[vi, ti]
        G_mask[ci, si, fi] = True

    # Pedestrians: [P, T, 2], left-aligned at their first frame.
    is_ped = (table["agent_type"] == "pedestrian").to_numpy()
    ped = table[is_ped]
    pframe = frame[is_ped]
    pkey = ped.groupby(["clip", "agent_id"], sort=True).ngroup().to_numpy()
    P = int(pkey.max()) + 1 if len(ped) else 0
    p_first = np.full(P, np.iinfo(np.int64).max)
    np.minimum.at(p_first, pkey, pframe)
    length = np.bincount(pkey, minlength=P)
    T = int(length.max()) if P else 1
    pos = np.zeros((P, T, 2))
    mask = np.zeros((P, T), dtype=bool)
    pos[pkey, pframe - p_first[pkey]] = ped[["x", "y"]].to_numpy()
    mask[pkey, pframe - p_first[pkey]] = True
    first_rows = ped.groupby(["clip", "agent_id"], sort=True).head(1).sort_values(["clip", "agent_id"])
    index = pd.DataFrame({"clip": first_rows["clip"].to_numpy(), "agent_id": first_rows["agent_id"].to_numpy(),
                          "first_frame": p_first + first_rows["clip"].map(f0).to_numpy(), "length": length})
    p_clip = torch.from_numpy(first_rows["clip"].map(clip_code).to_numpy())
    f_abs = torch.from_numpy(p_first)[:, None] + torch.arange(T)[None, :]         # [P, T]
    inside = f_abs < n_frames
    f_idx = f_abs.clamp_max(n_frames - 1)
    ci = p_clip[:, None, None]
    vi = torch.arange(V)[None, :, None]
    ti = f_idx[:, None, :]
    veh_mask = G_mask[ci, vi, ti] & inside[:, None, :] & torch.from_numpy(mask)[:, None, :]
    veh_pos = torch.where(veh_mask[..., None], G_pos[ci, vi, ti], 0.0)
    veh_vel = torch.where(veh_mask[..., None], G_vel[ci, vi, ti], 0.0)
    return Tracks(index, torch.from_numpy(pos), torch.from_numpy(mask), veh_pos, veh_vel, veh_mask, dt)


# --------------------------------------------------------------------------------------
# 2. Steps, R̂ and exclusions
# --------------------------------------------------------------------------------------

@dataclass
class Steps:
    y: Tensor                 # [P, S, 2] observed step velocities (0 where invalid)
    valid: Tensor             # [P, S] bool, both frames observed
    vbar: Tensor              # [P, S, 2] 2 s centred moving average of y
    n_cand: Tensor            # [P, S] |R̂_s|
    cand: Tensor              # [P, V, S] bool


def moving_average(y: Tensor, valid: Tensor, window: int) -> Tensor:
    """Centred moving average over steps ``s - window//2 .. s + window - window//2 - 1``, truncated at the ends."""
    P, S, _ = y.shape
    w = valid.to(y.dtype)
    cs = torch.cat([torch.zeros(P, 1, 2, dtype=y.dtype), torch.cumsum(y * w[..., None], 1)], 1)
    cn = torch.cat([torch.zeros(P, 1, dtype=y.dtype), torch.cumsum(w, 1)], 1)
    s = torch.arange(S)
    lo = (s - window // 2).clamp(0, S)
    hi = (s + window - window // 2).clamp(0, S)
    num = cs[:, hi] - cs[:, lo]
    den = (cn[:, hi] - cn[:, lo]).clamp_min(1.0)
    return num / den[..., None]


def estimate_candidates(tracks: Tracks, params: OSPParams) -> Steps:
    dt = tracks.dt
    valid = tracks.mask[:, 1:] & tracks.mask[:, :-1]
    y = torch.where(valid[..., None], (tracks.pos[:, 1:] - tracks.pos[:, :-1]) / dt, 0.0)
    vbar = moving_average(y, valid, round(MA_SECONDS / dt))
    x = tracks.pos[:, None, :-1]                                   # [P, 1, S, 2]
    frame = vehicle_frame(x, vbar[:, None], tracks.veh_pos[:, :, :-1], tracks.veh_vel[:, :, :-1],
                          min_speed=params.min_vehicle_speed)
    cand = candidates(frame, tracks.veh_mask[:, :, :-1] & valid[:, None], l=params.l, u_max=params.u_max)
    return Steps(y, valid, vbar, cand.sum(1), cand)


def exclusions(tracks: Tracks, steps: Steps) -> tuple[Tensor, pd.DataFrame]:
    """(used [P] bool, excluded table clip, agent_id, reason): one reason per excluded pedestrian."""
    single = ~steps.valid.any(1)
    multi = ~single & (steps.n_cand > 1).any(1)
    no_free = ~single & ~multi & ~(steps.valid & (steps.n_cand == 0)).any(1)
    reason = np.full(len(tracks), "", dtype=object)
    reason[single.numpy()] = REASON_SINGLE
    reason[multi.numpy()] = REASON_MULTI
    reason[no_free.numpy()] = REASON_NO_FREE
    used = ~(single | multi | no_free)
    ex = tracks.index.loc[~used.numpy(), ["clip", "agent_id", "length"]].copy()
    ex["reason"] = reason[~used.numpy()]
    return used, ex.reset_index(drop=True)
