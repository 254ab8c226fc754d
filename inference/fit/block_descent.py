"""The paper's pseudo-likelihood training (Sec. III-C), fast, exact and vectorised over pedestrians.

Pipeline (``fit``)
==================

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

   Every pedestrian excluded gets exactly one reason (checked in this order) and is
   counted in ``FitResult.counts`` and listed in ``FitResult.excluded``.

3. **Kalman smoothing (sigma_v by maximum likelihood, v_t for all t).** Our reading of
   the paper's L_Q: the velocity random walk runs over every step; a step ``s`` in Q
   obeys ``x_{s+1} = x_s + v_s dt`` with ``xhat = x + N(0, sigma_x^2)``; a step not in Q
   moves by an unknown amount (``g_s v_s dt`` with g unknown), so it says nothing
   about ``v_s`` and the position "re-anchors" at the observation after it (the
   paper: "x̂_t as an unbiased estimate of x_t for t not in Q"). Masking the
   non-Q frames of the plain position-velocity model would *not* do that: positions
   would have to integrate the desired velocity across every yielding stretch, which
   drags v down through a stop and pushes sigma_v up (on DUT 0.0454 against 0.0434;
   ``smoother="position-velocity"`` keeps that literal variant for comparison). The exact
   likelihood of our reading is a linear-Gaussian model on the observed step
   velocities with state ``(v_s, e_s, e_{s+1})`` (``e`` the position noise)::

        y_s = v_s + (e_{s+1} - e_s) / dt        observed for s in Q, masked otherwise
        v_{s+1} = v_s + N(0, sigma_v^2),  e_{s+2} ~ N(0, sigma_x^2) fresh

   On a track entirely in Q its likelihood equals the position-velocity model's
   (``kalman.position_velocity_model``) up to the diffuse prior of the first position.
   It runs through ``inference.kalman`` (``LinearGaussianModel``,
   ``marginal_log_likelihood``, ``rts_smoother``); sigma_v maximises the summed
   marginal likelihood of all used pedestrians (Brent's method on log sigma_v,
   ``maximise_1d``), then the RTS smoother gives ``v_s`` for every step (bridged by the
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
   Initial q: random, independently per step (the paper). The paper does not say
   with which probability; the descent has distinct basins depending on the initial
   fraction of yielding steps (on simulated scenes where ~90 % of the interacting
   steps yield, fair coins often end in a basin with u ~ 0.1 while starts with most
   steps yielding reach the one near the truth), so restart r of R draws q_s = 0 with probability
   (r + 1/2) / R (R = 5: 0.1, 0.3, 0.5, 0.7, 0.9; R = 1: the fair coin);
   ``init="coin"``: a fair coin for every restart.
   ``init="speed"``: the first restart uses the original code's rule (q = 1 where
   the observed speed is at least 0.2 x the smoothed desired speed), the others are
   random as above; ``init="params"``: the first restart starts from the q-step at
   the given parameters. Restarts are seeded; the best final objective wins.

What l_c rewards (measured, not a bug): with q a free label per step, the logistic part
costs ~0 when every interacting step has the same label, so a "one class" solution (all
steps yield, f_u ~ the average speed ratio ~0.95, P(continue) ~ 0) competes with any
genuine split. On the 10 Hz DUT copy with the paper's sigma_x = 5 cm it is the lowest l_c
found (5691.6 against 5929-6464 for split solutions); with sigma_x at the tracks' own
jitter (0.5-1 cm, which weights the velocity evidence 25-100x more) the fit is a split
with ~10 % of the interacting steps yielding and restarts agree. On simulated scenes the
hard per-step choice also biases f_beta toward P = 0 / 1 where most steps yield and f_u
down near u_max, by amounts that do not shrink with more data (tests/test_fit.py).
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

from osp_pyro.data import select_clips
from osp_pyro.functions import influence_basis, risk_basis
from osp_pyro.geometry import candidates, risk_features, vehicle_frame, vehicle_velocities
from osp_pyro.params import OSPParams

from inference import kalman
from inference.util.threads import torch_threads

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

    def select(self, idx) -> "Tracks":
        """The pedestrians ``idx`` (bool mask or indices), with their vehicle pairs."""
        idx = torch.as_tensor(idx)
        if idx.dtype == torch.bool:
            idx = idx.nonzero().squeeze(-1)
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

def differenced_model(sigma_x: float, sigma_v: float, dt: float, prior_vel_sd: float = 2.0) -> kalman.LinearGaussianModel:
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


def maximise_1d(f, x0: float, step: float = 1.0, tol: float = 1e-5, max_eval: int = 200,
                lo: float = -30.0, hi: float = 10.0) -> tuple[float, float, int, bool]:
    """Maximise a unimodal f on [lo, hi] from x0: bracket by growing steps, then Brent's method
    (golden section with parabolic interpolation) until the bracket is narrower than ~2 tol.

    Returns (x, f(x), evaluations, converged); converged is False if the maximum is on a bound.
    """
    phi = (1 + 5 ** 0.5) / 2
    cache = {}

    def g(x: float) -> float:                       # minimise -f
        if x not in cache:
            cache[x] = -f(x)
        return cache[x]

    a, b = x0, min(max(x0 + step, lo), hi)
    if g(b) > g(a):
        a, b = b, a
    while True:
        c = min(max(b + phi * (b - a), lo), hi)
        if g(c) >= g(b):
            break
        if c in (lo, hi):
            return c, -g(c), len(cache), False
        a, b = b, c
    a, c = min(a, c), max(a, c)
    # Brent (after Numerical Recipes' brent / scipy's _minimize_scalar_brent)
    cg = 2 - phi
    x = w = v = b
    fx = fw = fv = g(b)
    d = e = 0.0
    while len(cache) < max_eval:
        xm = 0.5 * (a + c)
        tol1 = tol * abs(x) * 1e-3 + tol / 2
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (c - a):
            return x, -fx, len(cache), True
        if abs(e) > tol1:
            r = (x - w) * (fx - fv)
            qq = (x - v) * (fx - fw)
            pp = (x - v) * qq - (x - w) * r
            qq = 2.0 * (qq - r)
            if qq > 0:
                pp = -pp
            qq = abs(qq)
            e_old, e = e, d
            if abs(pp) >= abs(0.5 * qq * e_old) or pp <= qq * (a - x) or pp >= qq * (c - x):
                e = (a - x) if x >= xm else (c - x)
                d = cg * e
            else:
                d = pp / qq
                if (x + d) - a < tol2 or c - (x + d) < tol2:
                    d = tol1 if xm >= x else -tol1
        else:
            e = (a - x) if x >= xm else (c - x)
            d = cg * e
        u = x + d if abs(d) >= tol1 else x + (tol1 if d >= 0 else -tol1)
        fu = g(u)
        if fu <= fx:
            if u >= x:
                a = x
            else:
                c = x
            v, w, x = w, x, u
            fv, fw, fx = fw, fx, fu
        else:
            if u < x:
                a = u
            else:
                c = u
            if fu <= fw or w == x:
                v, w = w, u
                fv, fw = fw, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu
    return x, -fx, len(cache), False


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


# --------------------------------------------------------------------------------------
# 4. The two exact convex sub-solvers
# --------------------------------------------------------------------------------------

@dataclass
class QPInfo:
    iterations: int
    kkt_residual: float       # max violation of the KKT conditions, relative to max(1, |g|_inf)
    n_lower: int              # active at the lower bound
    n_upper: int


def box_qp(H: Tensor, g: Tensor, lo: float = -1.0, hi: float = 1.0, x0: Tensor | None = None,
           max_iter: int | None = None) -> tuple[Tensor, QPInfo]:
    """min_x 1/2 x'Hx + g'x  s.t. lo <= x <= hi, H symmetric positive definite (primal active set).

    Each iteration solves the equality-constrained problem on the free variables (bounded ones held at
    their bound); if that point leaves the box, step to the first bound hit and fix that variable; otherwise
    release the fixed variable whose multiplier has the wrong sign (the largest), or stop: the KKT
    conditions hold (free: gradient 0; at lo: gradient >= 0; at hi: gradient <= 0). Finite for strictly
    convex problems; active variables are exactly ``lo`` or ``hi``.
    """
    n = g.shape[0]
    max_iter = max_iter or 20 * n + 20
    x = torch.zeros(n, dtype=g.dtype) if x0 is None else x0.clone().clamp(lo, hi)
    at_lo, at_hi = x <= lo, x >= hi
    x[at_lo], x[at_hi] = lo, hi
    it = 0
    for it in range(1, max_iter + 1):
        free = ~(at_lo | at_hi)
        target = x.clone()
        if free.any():
            fixed = ~free
            rhs = -(g[free] + H[free][:, fixed] @ x[fixed])
            target[free] = torch.linalg.solve(H[free][:, free], rhs)
        p = target - x
        leaves = free & ((target < lo) | (target > hi))
        if leaves.any():
            alpha = torch.full((n,), math.inf, dtype=g.dtype)
            down, up = leaves & (p < 0), leaves & (p > 0)
            alpha[down] = (lo - x[down]) / p[down]
            alpha[up] = (hi - x[up]) / p[up]
            j = int(alpha.argmin())
            x = x + alpha[j].clamp(0.0, 1.0) * p
            x = x.clamp(lo, hi)
            if p[j] < 0:
                at_lo[j] = True
                x[j] = lo
            else:
                at_hi[j] = True
                x[j] = hi
            continue
        x = target
        grad = H @ x + g
        wrong = torch.where(at_lo, -grad, torch.where(at_hi, grad, torch.zeros_like(grad)))
        j = int(wrong.argmax())
        if wrong[j] <= 0:
            break
        at_lo[j] = at_hi[j] = False
    grad = H @ x + g
    free = ~(at_lo | at_hi)
    viol = torch.cat([grad[free].abs(), (-grad[at_lo]).clamp_min(0), grad[at_hi].clamp_min(0),
                      (x - hi).clamp_min(0), (lo - x).clamp_min(0)])
    scale = max(1.0, float(g.abs().max()) if n else 1.0)
    return x, QPInfo(it, float(viol.max()) / scale if len(viol) else 0.0, int(at_lo.sum()), int(at_hi.sum()))


def box_ridge_ls(A: Tensor, b: Tensor, alpha: float, lo: float = -1.0, hi: float = 1.0, weights: Tensor | None = None,
                 x0: Tensor | None = None) -> tuple[Tensor, QPInfo]:
    """min_x sum_i w_i (A_i x - b_i)^2 + alpha |x|^2  s.t. lo <= x <= hi  (exact, ``box_qp`` on the normal equations)."""
    w = torch.ones(A.shape[0], dtype=A.dtype) if weights is None else weights
    H = 2 * (A * w[:, None]).T @ A + 2 * alpha * torch.eye(A.shape[1], dtype=A.dtype)
    g = -2 * A.T @ (w * b)
    return box_qp(H, g, lo, hi, x0)


@dataclass
class NewtonInfo:
    iterations: int
    grad_norm: float
    converged: bool


def logistic_objective(Z: Tensor, q: Tensor, beta: Tensor, alpha: float, weights: Tensor | None = None) -> Tensor:
    """sum_i w_i [-q_i log sigmoid(z_i . beta) - (1 - q_i) log sigmoid(-z_i . beta)] + alpha |beta|^2.

    ``q`` bool (hard labels, 1 = continue) or float in [0, 1] (soft labels).
    """
    m = Z @ beta
    t = q.to(Z.dtype)
    nll = t * softplus(-m) + (1.0 - t) * softplus(m)
    if weights is not None:
        nll = nll * weights
    return nll.sum() + alpha * (beta * beta).sum()


def logistic_ridge(Z: Tensor, q: Tensor, alpha: float, beta0: Tensor | None = None, weights: Tensor | None = None,
                   max_iter: int = 100) -> tuple[Tensor, NewtonInfo]:
    """L2-regularised logistic regression: Newton's method with the exact Hessian and Armijo backtracking.

    Minimises ``logistic_objective``; P(q = 1) = sigmoid(z . beta). Strictly convex (alpha > 0), so the
    minimiser is unique. Gradient ``Z'(w (sigmoid(m) - q)) + 2 alpha beta``, Hessian
    ``Z' diag(w sigmoid(m) sigmoid(-m)) Z + 2 alpha I``. Once the Newton decrement lambda^2 = -g'd falls below
    1e-12 max(1, |f|) the full step is taken and the iteration stops: Newton converges quadratically there, so
    the error after that step is far below 1e-6 (``grad_norm`` is computed at the returned point).
    """
    n = Z.shape[1]
    beta = torch.zeros(n, dtype=Z.dtype) if beta0 is None else beta0.clone()
    t = q.to(Z.dtype)
    w = torch.ones(Z.shape[0], dtype=Z.dtype) if weights is None else weights
    Zt = Z.T.contiguous()
    reg = 2 * alpha * torch.eye(n, dtype=Z.dtype)

    def gradient(b: Tensor) -> tuple[Tensor, Tensor]:
        m = Z @ b
        # sigmoid(m) - t written so that neither term loses precision when sigmoid(m) is near 1
        resid = torch.where(t > 0.5, (1.0 - t) - torch.sigmoid(-m), torch.sigmoid(m) - t)
        return Zt @ (w * resid) + 2 * alpha * b, m

    f = logistic_objective(Z, t, beta, alpha, w)
    converged, it = False, 0
    for it in range(1, max_iter + 1):
        grad, m = gradient(beta)
        H = (Zt * (w * torch.sigmoid(m) * torch.sigmoid(-m))) @ Z + reg
        L = torch.linalg.cholesky(H)
        d = -torch.cholesky_solve(grad[:, None], L)[:, 0]
        dec = float(-(grad @ d))                          # Newton decrement squared
        if dec <= 1e-12 * max(1.0, abs(float(f))):        # quadratic region: a last full step, then stop
            beta = beta + d
            converged = True
            break
        step = 1.0
        while True:                                       # Armijo backtracking
            f_new = logistic_objective(Z, t, beta + step * d, alpha, w)
            if f_new <= f - 1e-4 * step * dec or step < 1e-12:
                break
            step *= 0.5
        beta = beta + step * d
        f = f_new
    grad, _ = gradient(beta)
    return beta, NewtonInfo(it, float(grad.norm()), converged)


# --------------------------------------------------------------------------------------
# 5. Block coordinate descent on l_c
# --------------------------------------------------------------------------------------

@dataclass
class Design:
    """The steps not in Q of the used pedestrians, as design matrices of l_c (N rows)."""
    ped: Tensor               # [N] pedestrian row (in the used tracks)
    step: Tensor              # [N] step index s
    A: Tensor                 # [N, n_u] influence basis at |x_perp| to r_s (f_u(x_perp) = A . u)
    Z: Tensor                 # [N, 1 + n_b^2] risk basis at (xhat_s, v_s, vehicle r_s) (beta . z = logit P(q=1))
    v: Tensor                 # [N, 2] smoothed desired velocity v_s
    y: Tensor                 # [N, 2] observed velocity (xhat_{s+1} - xhat_s) / dt
    c: float                  # dt^2 / (2 sigma_x^2)
    log_tau: Tensor           # [N] risk features (unclipped), for diagnostics
    log_d: Tensor
    x_perp: Tensor            # [N]

    def __len__(self) -> int:
        return self.A.shape[0]


def make_design(tracks: Tracks, steps: Steps, v: Tensor, params: OSPParams) -> Design:
    nonq = steps.valid & (steps.n_cand == 1)
    ped, step = nonq.nonzero(as_tuple=True)
    k = steps.cand_pair[ped, step]
    x, vs = tracks.pos[ped, step], v[ped, step]
    yv, yvel = tracks.veh_pos[k], tracks.veh_vel[k]
    frame = vehicle_frame(x, vs, yv, yvel, min_speed=params.min_vehicle_speed)
    feats = risk_features(x, vs, yv, yvel)
    A = influence_basis(frame.x_perp, params.u_max, params.n_u)
    Z = risk_basis(feats.log_tau, feats.log_d, params.grid_lo, params.grid_hi, params.n_b)
    c = tracks.dt**2 / (2 * params.sigma_x**2)
    return Design(ped, step, A, Z, vs, steps.y[ped, step], c, feats.log_tau, feats.log_d, frame.x_perp)


def step_costs(d: Design, u: Tensor, beta: Tensor) -> tuple[Tensor, Tensor]:
    """Per-step l_c terms for q = 1 and q = 0: ([N], [N])."""
    logit = d.Z @ beta
    g = d.A @ u
    cost1 = d.c * ((d.v - d.y) ** 2).sum(-1) + softplus(-logit)
    cost0 = d.c * ((g[:, None] * d.v - d.y) ** 2).sum(-1) + softplus(logit)
    return cost1, cost0


def objective(d: Design, q: Tensor, u: Tensor, beta: Tensor, alpha_u: float, alpha_beta: float) -> float:
    """l_c (paper eq. nll_ubq) at (q, u, beta)."""
    cost1, cost0 = step_costs(d, u, beta)
    return float(torch.where(q, cost1, cost0).sum() + alpha_u * (u * u).sum() + alpha_beta * (beta * beta).sum())


def solve_u(d: Design, yield_weight: Tensor, alpha_u: float, u0: Tensor | None = None) -> tuple[Tensor, QPInfo]:
    """u given q: min c sum_s w_s |(A_s u) v_s - y_s|^2 + alpha_u |u|^2 on [-1, 1]^n_u.

    ``w_s = 1 - q_s`` (block descent: the yielding steps; soft weights in [0, 1] are accepted too).
    """
    w = yield_weight.to(d.A.dtype) * d.c
    vv = (d.v * d.v).sum(-1)
    vy = (d.v * d.y).sum(-1)
    H = 2 * (d.A * (w * vv)[:, None]).T @ d.A + 2 * alpha_u * torch.eye(d.A.shape[1], dtype=d.A.dtype)
    g = -2 * d.A.T @ (w * vy)
    return box_qp(H, g, -1.0, 1.0, u0)


def solve_q(d: Design, u: Tensor, beta: Tensor) -> Tensor:
    """The exact per-step choice (ties: continue, q = 1)."""
    cost1, cost0 = step_costs(d, u, beta)
    return cost1 <= cost0


@dataclass
class DescentResult:
    u: Tensor
    beta: Tensor
    q: Tensor
    objective: float
    history: list             # objective after every block update ((u, beta), then q), in order
    n_iter: int               # sweeps ((u, beta) then q)
    converged: bool
    init: str
    seconds: float
    qp: QPInfo | None = None
    newton: NewtonInfo | None = None


def block_descent(d: Design, q0: Tensor, alpha_u: float, alpha_beta: float, tol: float = 1e-9, max_iter: int = 100,
                  init: str = "") -> DescentResult:
    """Alternate the exact (u, beta) solve given q and the exact q choice, from q0, until q is fixed."""
    t0 = time.perf_counter()
    q = q0.clone()
    u = beta = None
    history, converged, it = [], False, 0
    qp = newton = None
    for it in range(1, max_iter + 1):
        u, qp = solve_u(d, (~q).to(d.A.dtype), alpha_u, u)
        beta, newton = logistic_ridge(d.Z, q, alpha_beta, beta)
        history.append(objective(d, q, u, beta, alpha_u, alpha_beta))
        q_new = solve_q(d, u, beta)
        history.append(objective(d, q_new, u, beta, alpha_u, alpha_beta))
        unchanged = bool((q_new == q).all())
        rel = abs(history[-3] - history[-1]) / max(1.0, abs(history[-1])) if len(history) >= 3 else math.inf
        q = q_new
        if unchanged and rel < tol:
            converged = True
            break
    return DescentResult(u, beta, q, history[-1], history, it, converged, init, time.perf_counter() - t0, qp, newton)


# --------------------------------------------------------------------------------------
# 6. fit
# --------------------------------------------------------------------------------------

@dataclass
class FitResult:
    params: OSPParams
    objective_history: list           # l_c after every block update of the best restart
    n_iter: int                       # sweeps of the best restart
    converged: bool
    counts: dict
    timings: dict
    restarts: list                    # one dict per restart: init, objective, n_iter, converged, seconds
    excluded: pd.DataFrame = field(default_factory=pd.DataFrame)   # clip, agent_id, length, reason
    diagnostics: dict = field(default_factory=dict)
    design: Design | None = None      # the l_c data (steps not in Q) of the fit
    q: Tensor | None = None           # the fitted q on those steps
    smoothed: Smoothed | None = None
    tracks: Tracks | None = None      # the used pedestrians


def fit(table: pd.DataFrame, params: OSPParams | None = None, *, restarts: int = 5, seed: int = 0,
        init: str = "random", tol: float = 1e-9, max_iter: int = 100, clips=None, progress: bool = True,
        smoother: str = "differenced", threads: int | None = 1) -> FitResult:
    """Fit sigma_v, u and beta to whole pedestrian tracks by the paper's pseudo-likelihood (module docstring).

    ``params`` supplies the fixed settings (sigma_x, dt, l, u_max, grids, priors; default ``OSPParams()``) and,
    with ``init="params"``, the starting point. ``clips``: clip names to fit on (default all). ``threads``:
    torch threads during the fit (1 is fastest here: the work is many small operations; None keeps torch's).
    """
    from tqdm.auto import tqdm

    if init not in ("random", "coin", "speed", "params"):
        raise ValueError(f"init must be 'random', 'coin', 'speed' or 'params', got {init!r}")
    if restarts < 1:
        raise ValueError("restarts must be >= 1")
    params = params or OSPParams()
    t_start = time.perf_counter()
    timings = {}
    with torch_threads(threads):
        table = select_clips(table, clips)
        t0 = time.perf_counter()
        all_tracks = make_tracks(table, params.dt)
        all_steps = estimate_candidates(all_tracks, params)
        used, excluded = exclusions(all_tracks, all_steps)
        if not used.any():
            raise ValueError(f"no pedestrian left to fit on: {excluded['reason'].value_counts().to_dict()}")
        tracks = all_tracks.select(used)
        steps = estimate_candidates(tracks, params)
        in_q = steps.valid & (steps.n_cand == 0)
        not_q = steps.valid & (steps.n_cand == 1)
        timings["tracks_and_candidates"] = time.perf_counter() - t0

        sm = smooth(tracks, steps, in_q, params.sigma_x, smoother)
        timings["kalman"] = sm.seconds

        t0 = time.perf_counter()
        design = make_design(tracks, steps, sm.v, params)
        timings["design"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        gen = torch.Generator().manual_seed(int(seed))
        runs = []
        bar = tqdm(range(restarts), desc="block descent", disable=not progress, leave=False)
        for r in bar:
            if r == 0 and init == "speed":
                q0, how = design.y.norm(dim=-1) >= SPEED_RULE * design.v.norm(dim=-1), "speed"
            elif r == 0 and init == "params":
                u0, b0 = params.tensors(DTYPE)
                q0, how = solve_q(design, u0, b0), "params"
            elif init == "coin":
                q0, how = torch.rand(len(design), generator=gen, dtype=DTYPE) >= 0.5, "random (P(yield) = 0.50)"
            else:
                p_yield = (r + 0.5) / restarts
                q0 = torch.rand(len(design), generator=gen, dtype=DTYPE) >= p_yield
                how = f"random (P(yield) = {p_yield:.2f})"
            res = block_descent(design, q0, params.alpha_u, params.alpha_beta, tol, max_iter, how)
            runs.append(res)
            bar.set_postfix(objective=f"{min(x.objective for x in runs):.3f}")
        timings["block_descent"] = time.perf_counter() - t0
        best = min(runs, key=lambda x: x.objective)

    timings["total"] = time.perf_counter() - t_start
    n_nonq_ped = int(torch.zeros(len(tracks), dtype=torch.long).index_add_(
        0, design.ped, torch.ones_like(design.ped)).gt(0).sum())
    by_reason = {reason: int((excluded["reason"] == reason).sum()) for reason in REASONS}
    counts = {
        "pedestrians_total": len(all_tracks),
        "pedestrians_used": int(used.sum()),
        "pedestrians_excluded": int((~used).sum()),
        "excluded_by_reason": by_reason,
        "excluded_no_free_step": [f"{c}:{a}" for c, a in
                                  excluded.loc[excluded["reason"] == REASON_NO_FREE, ["clip", "agent_id"]].itertuples(
                                      index=False)],
        "pedestrians_with_interaction": n_nonq_ped,
        "frames_total": int(steps.valid.sum()),
        "frames_in_Q": int(in_q.sum()),
        "frames_not_in_Q": int(not_q.sum()),
        "frames_yielding": int((~best.q).sum()),
        "clips": int(tracks.index["clip"].nunique()),
    }
    u = best.u.clamp(-1.0, 1.0)
    diagnostics = {
        "estimator": "block coordinate descent", "objective": best.objective,
        "sigma_v_std_error": sm.std_error, "sigma_v_log_likelihood": sm.log_likelihood,
        "sigma_v_evaluations": sm.n_eval, "sigma_v_converged": sm.converged, "smoother": smoother,
        "u_kkt_residual": best.qp.kkt_residual if best.qp else 0.0,
        "u_active_lower": best.qp.n_lower if best.qp else 0, "u_active_upper": best.qp.n_upper if best.qp else 0,
        "beta_grad_norm": best.newton.grad_norm if best.newton else 0.0,
        "beta_newton_converged": best.newton.converged if best.newton else True,
    }
    restart_info = [{"restart": i, "init": r.init, "objective": r.objective, "n_iter": r.n_iter,
                     "converged": r.converged, "seconds": round(r.seconds, 3)} for i, r in enumerate(runs)]
    extra = {
        "method": "block-descent (paper Sec. III-C pseudo-likelihood)",
        "data": {"clips": sorted(tracks.index["clip"].unique().tolist()), "rows": int(len(table))},
        "counts": counts, "objective": best.objective, "n_iter": best.n_iter, "converged": best.converged,
        "restarts": restart_info, "seed": seed, "init": init, "smoother": smoother,
        "sigma_v_std_error": sm.std_error, "seconds": round(timings["total"], 3),
    }
    fitted = params.replace(u=tuple(u.tolist()), beta=tuple(best.beta.tolist()), sigma_v=sm.sigma_v,
                            source=f"fitted by osp-pyro block descent on {counts['clips']} clip(s)", extra=extra)
    return FitResult(fitted, best.history, best.n_iter, best.converged, counts, timings, restart_info, excluded,
                     diagnostics, design, best.q, sm, tracks)
