"""The training data of both fits (block descent and SVI): whole tracks, estimated candidates, exclusions and the
Kalman-smoothed desired velocities (paper, Sec. III-C).

1. **Tracks.** Every pedestrian's whole track from the canonical table (not the
   evaluation windows), padded to ``[P, T, 2]`` with a mask, frame 0 = the
   pedestrian's first frame. Every vehicle of the same clip is paired with the
   pedestrian at the same frames (stored as (pedestrian, frame, vehicle) pairs, one per
   vehicle present; ``Tracks.dense_vehicles`` gives the padded ``[P, V, T, 2]`` view
   and its present-mask ``[P, V, T]``). Vehicle velocities are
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

   Every pedestrian excluded gets exactly one reason (checked in this order).

3. **Kalman smoothing (sigma_v by maximum likelihood, v_t for all t).** Our reading of
   the paper's L_Q: the velocity random walk runs over every step; a step ``s`` in Q
   obeys ``x_{s+1} = x_s + v_s dt`` with ``xhat = x + N(0, sigma_x^2)``; a step not in Q
   moves by an unknown amount (``g_s v_s dt`` with g unknown), so it says nothing
   about ``v_s`` and the position "re-anchors" at the observation after it (the
   paper: "x̂_t as an unbiased estimate of x_t for t not in Q"). Masking the
   non-Q frames of the plain position-velocity model would *not* do that: positions
   would have to integrate the desired velocity across every yielding stretch, which
   drags v down through a stop and pushes sigma_v up (``smoother="position-velocity"``
   keeps that literal variant for comparison). The exact
   likelihood of our reading is a linear-Gaussian model on the observed step
   velocities with state ``(v_s, e_s, e_{s+1})`` (``e`` the position noise)::

        y_s = v_s + (e_{s+1} - e_s) / dt        observed for s in Q, masked otherwise
        v_{s+1} = v_s + N(0, sigma_v^2),  e_{s+2} ~ N(0, sigma_x^2) fresh

   On a track entirely in Q its likelihood equals the position-velocity model's
   (``kalman.position_velocity_model``) up to the diffuse prior of the first position.
   It runs through ``inference.kalman`` (``LinearGaussianModel``,
   ``marginal_log_likelihood``, ``rts_smoother``); sigma_v maximises the summed
   marginal likelihood of all used pedestrians (Brent's method on log sigma_v,
   ``optim.maximise_1d``), then the RTS smoother gives ``v_s`` for every step (bridged by the
   random walk through the non-Q steps) and the smoothed positions
   ``xhat_s - E[e_s]`` for steps in Q.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from inference import kalman
from inference.optim import maximise_1d
from osp_pyro.data import index_tensor
from osp_pyro.geometry import candidates, vehicle_frame, vehicle_velocities
from osp_pyro.model import V0_SCALE
from osp_pyro.params import OSPParams

DTYPE = torch.float64
MA_SECONDS = 2.0            # moving average of observed velocities for R̂ (paper)

REASON_SINGLE = "single frame: no step"
REASON_MULTI = "more than one candidate vehicle at some step (|R̂_t| > 1)"
REASON_NO_FREE = "no interaction-free step (Q empty): desired velocity not identified"
REASONS = (REASON_SINGLE, REASON_MULTI, REASON_NO_FREE)


# --------------------------------------------------------------------------------------
# 1. Tracks
# --------------------------------------------------------------------------------------

@dataclass
class Tracks:
    """Whole pedestrian tracks, padded, with their clip's vehicles at the same frames.

    Vehicles are stored as (pedestrian, frame, vehicle slot) pairs, one per vehicle present at a frame of the
    pedestrian's track (a dense [P, V, T] array would be 95 % padding on DUT); ``dense_vehicles`` gives the
    padded view.
    """
    index: pd.DataFrame       # P rows: clip, agent_id, first_frame, length
    pos: Tensor               # [P, T, 2] observed positions (0 where padded)
    mask: Tensor              # [P, T] bool
    pair_ped: Tensor          # [N] long, pedestrian row
    pair_t: Tensor            # [N] long, frame index within the pedestrian's track
    pair_slot: Tensor         # [N] long, vehicle slot within the clip (0 .. V-1)
    pair_veh_id: Tensor       # [N] long, the vehicle's agent_id
    veh_pos: Tensor           # [N, 2] vehicle position at that frame
    veh_vel: Tensor           # [N, 2] vehicle velocity (geometry.vehicle_velocities on its own track)
    n_slots: int              # V, most vehicles in one clip
    dt: float

    def __len__(self) -> int:
        return self.pos.shape[0]

    def select(self, idx) -> Tracks:
        """The pedestrians ``idx`` (bool mask or indices), with their vehicle pairs."""
        idx = index_tensor(idx)
        new_row = torch.full((len(self),), -1, dtype=torch.long)
        new_row[idx] = torch.arange(len(idx))
        keep = new_row[self.pair_ped] >= 0
        T = max(int(self.mask[idx].sum(1).max()), 1) if len(idx) else 1
        return Tracks(self.index.iloc[idx.numpy()].reset_index(drop=True), self.pos[idx, :T], self.mask[idx, :T],
                      new_row[self.pair_ped[keep]], self.pair_t[keep], self.pair_slot[keep], self.pair_veh_id[keep],
                      self.veh_pos[keep], self.veh_vel[keep], self.n_slots, self.dt)

    def dense_vehicles(self) -> tuple[Tensor, Tensor, Tensor]:
        """(positions [P, V, T, 2], velocities [P, V, T, 2], present [P, V, T] bool)."""
        P, T = self.mask.shape
        pos = torch.zeros(P, self.n_slots, T, 2, dtype=DTYPE)
        vel = torch.zeros_like(pos)
        present = torch.zeros(P, self.n_slots, T, dtype=torch.bool)
        pos[self.pair_ped, self.pair_slot, self.pair_t] = self.veh_pos
        vel[self.pair_ped, self.pair_slot, self.pair_t] = self.veh_vel
        present[self.pair_ped, self.pair_slot, self.pair_t] = True
        return pos, vel, present


def make_tracks(table: pd.DataFrame, dt: float = 0.1) -> Tracks:
    """Pad every pedestrian track of a canonical table to [P, T, 2] with its clip's vehicles at the same frames.

    Vectorised (no loop over clips, pedestrians or vehicles).
    """
    table = table[table["agent_type"].isin(["pedestrian", "vehicle"])]
    cols = ["clip", "frame", "agent_id", "x", "y"]
    ped = table.loc[table["agent_type"] == "pedestrian", cols].sort_values(["clip", "agent_id", "frame"])
    veh = table.loc[table["agent_type"] == "vehicle", cols].sort_values(["clip", "agent_id", "frame"])
    if len(ped) == 0:
        raise ValueError("no pedestrian in the table: nothing to fit")

    # Vehicle velocities on each vehicle's own track, left-aligned so vehicle_velocities sees frame 0 first.
    vkey = np.array(veh.groupby(["clip", "agent_id"], sort=True).ngroup().to_numpy(), dtype=np.int64)
    vfirst = np.array(veh.groupby(["clip", "agent_id"], sort=True)["frame"].transform("min").to_numpy(), dtype=np.int64)
    vlen = np.bincount(vkey) if len(veh) else np.zeros(0, dtype=np.int64)
    vel = np.zeros((len(veh), 2))
    if len(veh):
        ki = torch.from_numpy(np.array(veh["frame"].to_numpy() - vfirst, dtype=np.int64))
        vi = torch.from_numpy(vkey)
        aligned = torch.zeros(len(vlen), int(vlen.max()), 2, dtype=DTYPE)
        aligned[vi, ki] = torch.from_numpy(veh[["x", "y"]].to_numpy(dtype=np.float64, copy=True))
        v = vehicle_velocities(aligned, dt)[vi, ki]
        v[torch.from_numpy(vlen[vkey] < 2)] = 0.0        # a one-frame track has no velocity (so no heading)
        vel = v.numpy()
    veh = veh.assign(vx=vel[:, 0], vy=vel[:, 1], key=vkey)
    first_key = veh.groupby("clip")["key"].transform("min").to_numpy() if len(veh) else np.zeros(0, dtype=np.int64)
    veh = veh.assign(slot=vkey - first_key)

    # Pedestrians [P, T, 2], frame 0 = first frame of the track (tracks have no gaps: validated on load).
    g = ped.groupby(["clip", "agent_id"], sort=True)
    pkey = np.array(g.ngroup().to_numpy(), dtype=np.int64)
    pfirst = np.array(g["frame"].transform("min").to_numpy(), dtype=np.int64)
    t = np.array(ped["frame"].to_numpy() - pfirst, dtype=np.int64)
    length = np.bincount(pkey)
    P, T = len(length), int(length.max())
    pos = torch.zeros(P, T, 2, dtype=DTYPE)
    mask = torch.zeros(P, T, dtype=torch.bool)
    pi_, ti_ = torch.from_numpy(pkey), torch.from_numpy(t)
    pos[pi_, ti_] = torch.from_numpy(ped[["x", "y"]].to_numpy(dtype=np.float64, copy=True))
    mask[pi_, ti_] = True
    heads = g.head(1)
    index = pd.DataFrame({"clip": heads["clip"].to_numpy(), "agent_id": heads["agent_id"].to_numpy(),
                          "first_frame": heads["frame"].to_numpy(), "length": length})

    # Every (pedestrian frame, vehicle present at that frame) pair of the same clip.
    pairs = pd.DataFrame({"clip": ped["clip"].to_numpy(), "frame": ped["frame"].to_numpy(), "p": pkey, "t": t})
    pairs = pairs.merge(veh[["clip", "frame", "slot", "agent_id", "x", "y", "vx", "vy"]], on=["clip", "frame"])
    as_long = lambda c: torch.tensor(pairs[c].to_numpy(np.int64))
    as_xy = lambda a, b: torch.tensor(pairs[[a, b]].to_numpy(np.float64))
    n_slots = int(veh["slot"].max()) + 1 if len(veh) else 1
    return Tracks(index, pos, mask, as_long("p"), as_long("t"), as_long("slot"), as_long("agent_id"),
                  as_xy("x", "y"), as_xy("vx", "vy"), n_slots, dt)


# --------------------------------------------------------------------------------------
# 2. Steps, R̂ and exclusions
# --------------------------------------------------------------------------------------

@dataclass
class Steps:
    """Per step s (frame s -> s + 1) of every track: observed velocity, 2 s average, estimated candidates."""
    y: Tensor                 # [P, S, 2] observed step velocities (0 where invalid)
    valid: Tensor             # [P, S] bool, both frames observed
    vbar: Tensor              # [P, S, 2] 2 s centred moving average of y
    n_cand: Tensor            # [P, S] |R̂_s|
    cand_pair: Tensor         # [P, S] long, the pair index of the candidate when |R̂_s| = 1, else -1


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
    """R̂_s from observed positions and 2 s moving-average observed velocities (paper, Sec. III-C)."""
    dt = tracks.dt
    valid = tracks.mask[:, 1:] & tracks.mask[:, :-1]
    y = torch.where(valid[..., None], (tracks.pos[:, 1:] - tracks.pos[:, :-1]) / dt, 0.0)
    vbar = moving_average(y, valid, round(MA_SECONDS / dt))
    P, S = valid.shape
    if S == 0:                                                     # every track is a single frame
        empty = torch.zeros(P, 0, dtype=torch.long)
        return Steps(y, valid, vbar, empty, empty.clone())
    p, t = tracks.pair_ped, tracks.pair_t
    in_step = t < S
    ps, ts = p.clamp_max(P - 1), t.clamp_max(S - 1)
    frame = vehicle_frame(tracks.pos[ps, ts], vbar[ps, ts], tracks.veh_pos, tracks.veh_vel,
                          min_speed=params.min_vehicle_speed)
    cand = candidates(frame, in_step & valid[ps, ts], l=params.l, u_max=params.u_max)     # [N]
    flat = ps * S + ts
    n_cand = torch.zeros(P * S, dtype=torch.long).index_add_(0, flat[cand], torch.ones_like(flat[cand]))
    cand_pair = torch.full((P * S,), -1, dtype=torch.long)
    cand_pair[flat[cand]] = cand.nonzero().squeeze(-1)
    n_cand = n_cand.view(P, S)
    cand_pair = torch.where(n_cand == 1, cand_pair.view(P, S), -1)
    return Steps(y, valid, vbar, n_cand, cand_pair)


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


# --------------------------------------------------------------------------------------
# 3. Kalman smoothing: sigma_v by maximum likelihood, v_s for every step
# --------------------------------------------------------------------------------------

def differenced_model(sigma_x: float, sigma_v: float, dt: float, prior_vel_sd: float = V0_SCALE) -> kalman.LinearGaussianModel:
    """The position-velocity model written on the observed step velocities, state ``(v_s, e_s, e_{s+1})``.

    ``y_s = (xhat_{s+1} - xhat_s) / dt = v_s + (e_{s+1} - e_s) / dt`` exactly (``e`` the position noise,
    iid N(0, sigma_x^2)); ``v_{s+1} = v_s + N(0, sigma_v^2)``. Masking ``y_s`` lets step s move by any amount
    (a yielding step) while v stays a random walk through it. ``R`` is a negligible jitter (1e-6 of the
    differencing noise variance) that keeps the filter's covariance updates away from exact singularity.
    """
    F = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]], dtype=DTYPE)
    Q = torch.diag(torch.tensor([sigma_v**2, 0.0, sigma_x**2], dtype=DTYPE))
    H = torch.tensor([[1.0, -1.0 / dt, 1.0 / dt]], dtype=DTYPE)
    R = torch.tensor(1e-6 * 2 * sigma_x**2 / dt**2, dtype=DTYPE)
    prior_cov = torch.diag(torch.tensor([prior_vel_sd**2, sigma_x**2, sigma_x**2], dtype=DTYPE))
    return kalman.LinearGaussianModel(F=F, Q=Q, H=H, R=R, prior_mean=torch.zeros(3, dtype=DTYPE),
                                      prior_cov=prior_cov, prior_obs_gain=torch.zeros(3, dtype=DTYPE))




@dataclass
class Smoothed:
    sigma_v: float
    log_likelihood: float
    n_eval: int
    converged: bool
    std_error: float
    v: Tensor                 # [P, S, 2] smoothed desired velocity at every step
    v_sd: Tensor              # [P, S] posterior sd of each velocity component
    x: Tensor                 # [P, T, 2] smoothed position at frames of steps in Q, observed elsewhere
    seconds: float
    method: str


def smooth(tracks: Tracks, steps: Steps, q_mask: Tensor, sigma_x: float, method: str = "differenced",
           tol: float = 1e-5) -> Smoothed:
    """sigma_v by maximum likelihood with only the steps in Q observed; smoothed v for all steps.

    ``method="differenced"`` (default): ``differenced_model`` (our reading, see the module docstring).
    ``method="position-velocity"``: the literal variant, ``kalman.position_velocity_model`` observing
    ``xhat_0`` and ``xhat_{s+1}`` for s in Q (every other frame masked); positions then integrate the desired
    velocity across yielding stretches, which inflates sigma_v. Kept for comparison.
    """
    t0 = time.perf_counter()
    dt = tracks.dt
    if method == "differenced":
        y = steps.y

        def loglik(log_sv: float) -> float:
            model = differenced_model(sigma_x, math.exp(log_sv), dt)
            return kalman.marginal_log_likelihood(model, y, q_mask).sum().item()

        log_sv, best, n, ok = maximise_1d(loglik, math.log(0.01), tol=tol)
        h = 1e-2
        curv = (loglik(log_sv + h) - 2 * best + loglik(log_sv - h)) / h**2
        sigma_v = math.exp(log_sv)
        sm = kalman.rts_smoother(differenced_model(sigma_x, sigma_v, dt), y, q_mask)
        v = sm.mean[..., 0].contiguous()                                    # [P, S, 2]
        v_sd = sm.cov[..., 0, 0, 0].clamp_min(0).sqrt()
        e = sm.mean[..., 1]                                                 # E[e_s], s = 0..S-1
        frame_q = torch.zeros_like(tracks.mask)
        frame_q[:, :-1] |= q_mask
        frame_q[:, 1:] |= q_mask
        e_full = torch.zeros_like(tracks.pos)
        e_full[:, :-1] = e
        e_full[:, -1] = sm.mean[:, -1, :, 2]
        x = torch.where(frame_q[..., None], tracks.pos - e_full, tracks.pos)
    elif method == "position-velocity":
        obs_mask = torch.zeros_like(tracks.mask)
        obs_mask[:, 0] = tracks.mask[:, 0]
        obs_mask[:, 1:] = q_mask
        fit = kalman.fit_sigma_v(tracks.pos, obs_mask, sigma_x, dt, method="ml", init=0.01, tol=tol)
        sigma_v, best, n, ok = fit.sigma_v, fit.log_likelihood, fit.n_iter, fit.converged
        sm = kalman.rts_smoother(kalman.position_velocity_model(sigma_x, sigma_v, dt), tracks.pos, obs_mask)
        v = sm.mean[:, :-1, :, 1].contiguous()
        v_sd = sm.cov[:, :-1, 0, 1, 1].clamp_min(0).sqrt()
        x = torch.where(obs_mask[..., None], sm.mean[..., 0], tracks.pos)
        curv = -(sigma_v / fit.std_error) ** 2 if math.isfinite(fit.std_error) else 0.0
    else:
        raise ValueError(f"unknown smoother {method!r}; expected 'differenced' or 'position-velocity'")
    std_error = sigma_v / math.sqrt(-curv) if curv < 0 else math.inf
    return Smoothed(sigma_v, best, n, ok, std_error, v, v_sd, x, time.perf_counter() - t0, method)
