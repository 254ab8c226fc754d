"""Observed steps packed for the time-plated model (``osp_pyro.model.osp_steps_model``): the SVI fit's segments
of whole tracks and the guide proposal's windows.

``prepare_data`` turns **the block descent's training data** (``inference.fit.tracks``: ``make_tracks``,
``estimate_candidates``, ``exclusions``; with ``use_all=False`` exactly the pedestrians the block descent uses;
``use_all=True`` also keeps those with several candidate vehicles at some step, which the pseudo-likelihood
must drop and enumeration over r handles; sigma_v and the desired velocities ``v_s`` from ``tracks.smooth``)
into dense rows of L steps, time-major ``[L, N, ...]``. Every observed step ``s -> s + 1`` of those tracks is a
factor ``xhat_{s+1} ~ N(xhat_s + g v_s dt, sigma_x^2 I)`` with ``(r, q)`` enumerated at ``(xhat_s, v_s)`` and
the vehicles at ``s``. The candidate set of a step is the *model's* R_t at the smoothed v (not the block
descent's R̂ from a 2 s moving average): SVI fits the model as written, the one the predictors use;
``counts`` reports both.

v fixed (the default): a row is L consecutive *candidate* steps of one pedestrian (given v the steps are
independent, and only steps with a candidate carry information about u and beta), vehicles compacted per step
to the candidates. Latent v: L consecutive steps of one pedestrian (whole tracks by default, the random walk
restarting at each row), vehicles compacted to those that are geometrically possible candidates.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import pandas as pd
import torch
from torch import Tensor

from inference.fit.tracks import DTYPE, Smoothed, Steps, Tracks, estimate_candidates, exclusions, make_tracks, smooth
from osp_pyro.geometry import candidates, possible_candidate, vehicle_frame, vehicle_velocities
from osp_pyro.model import osp_steps_model
from osp_pyro.params import OSPParams

SEGMENT_LENGTH = 16          # steps per row with v fixed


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

    def select(self, idx: Tensor | None) -> StepData:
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
    sigma_v: float                # Kalman ML (tracks.smooth)
    counts: dict
    tracks: Tracks                # the used pedestrians
    smoothed: Smoothed
    excluded: pd.DataFrame
    seconds: float
    training: TrainingTracks | None = None      # what it was prepared from (reusable at another sigma_x)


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


@dataclass
class TrainingTracks:
    """The block descent's pedestrians (``inference.fit.tracks``): what ``prepare_data`` starts from; it does not
    depend on sigma_x, so a fit at another sigma_x reuses it (``prepare_data(tracks=...)``)."""
    all_tracks: Tracks
    used: Tensor              # [P_all] bool
    excluded: pd.DataFrame
    tracks: Tracks            # the used pedestrians
    steps: Steps              # their steps (R̂)


def training_tracks(table: pd.DataFrame, params: OSPParams, use_all: bool = False,
                    latent_v: bool = False) -> TrainingTracks:
    """Tracks, R̂ and exclusions; ``use_all`` keeps |R̂| > 1 (a track needs a step, and with v fixed a Q step to
    identify v)."""
    all_tracks = make_tracks(table, params.dt)
    all_steps = estimate_candidates(all_tracks, params)
    used, excluded = exclusions(all_tracks, all_steps)
    if use_all:
        has_step = all_steps.valid.any(1)
        has_free = (all_steps.valid & (all_steps.n_cand == 0)).any(1)
        used = has_step & (has_free | latent_v)
        flags = all_tracks.index[["clip", "agent_id"]].assign(_used=used.numpy())
        excluded = excluded.merge(flags, on=["clip", "agent_id"], how="left")
        excluded = excluded[~excluded["_used"]].drop(columns="_used").reset_index(drop=True)
    if not used.any():
        raise ValueError("no pedestrian left to fit on")
    tracks = all_tracks.select(used)
    return TrainingTracks(all_tracks, used, excluded, tracks, estimate_candidates(tracks, params))


def prepare_data(table: pd.DataFrame, params: OSPParams | None = None, *, use_all: bool = False,
                 latent_v: bool = False, learn_sigma_v: bool = False, segment_length: int | None = None,
                 tracks: TrainingTracks | None = None) -> PreparedData:
    """The block descent's data (tracks, R̂, exclusions, sigma_v, smoothed v) as dense segments (module doc).

    ``segment_length``: steps per row; default 16 with v fixed, the longest track with latent v (whole tracks:
    segments shorter than a yielding stretch let v drop to the yielding speed). ``tracks``: a ``training_tracks``
    result of the same table and options to reuse.
    """
    t0 = time.perf_counter()
    params = params or OSPParams()
    tt = tracks or training_tracks(table, params, use_all, latent_v)
    st = tt.steps
    in_q = st.valid & (st.n_cand == 0)
    # (Q empty for a pedestrian: only possible with latent_v; its smoothed v is the prior's, a poor start only.)
    sm = smooth(tt.tracks, st, in_q, params.sigma_x)
    P, S = st.valid.shape
    L = int(segment_length or (S if latent_v else SEGMENT_LENGTH))
    pairs, n_model_steps = _candidate_pairs(tt.tracks, st, sm.v, params, latent_v)
    sp, stp, row, pos_in, N = _segment_layout(pairs, st.valid, L, latent_v, learn_sigma_v)
    data = _pack(tt.tracks, sm.v, pairs, sp, stp, row, pos_in, N, L, S, latent_v)
    counts = {
        "pedestrians_total": len(tt.all_tracks), "pedestrians_used": int(tt.used.sum()),
        "pedestrians_excluded": int((~tt.used).sum()),
        "excluded_by_reason": {r: int((tt.excluded["reason"] == r).sum()) for r in tt.excluded["reason"].unique()}
        if len(tt.excluded) else {},
        "pedestrians_with_candidate": int(torch.unique(pairs[0]).numel()),
        "frames_total": int(st.valid.sum()), "frames_in_Q": int(in_q.sum()),
        "frames_rhat_nonempty": int((st.valid & (st.n_cand > 0)).sum()),
        "frames_model_candidates": n_model_steps,
        "frames_in_segments": int(data.step_mask.sum()), "segments": N, "segment_length": L,
        "max_vehicles_per_step": data.veh_pos.shape[2],
        "padding_fraction": round(1 - float(data.step_mask.float().mean()), 4),
    }
    return PreparedData(data, sm.sigma_v, counts, tt.tracks, sm, tt.excluded, time.perf_counter() - t0, tt)


def _candidate_pairs(tracks: Tracks, st: Steps, v: Tensor, params: OSPParams, latent_v: bool):
    """((pedestrian, step, vehicle position, vehicle velocity) of the (step, vehicle) pairs that go into the
    segments, the number of steps with a model candidate): valid steps, the model's candidate rule at
    (xhat_s, v_s); with latent v the geometrically possible ones (the sign of v . normal is then latent)."""
    S = st.valid.shape[1]
    p, t = tracks.pair_ped, tracks.pair_t
    ok = t < S
    ok[ok.clone()] = st.valid[p[ok], t[ok]]
    p, t, yp, yv = p[ok], t[ok], tracks.veh_pos[ok], tracks.veh_vel[ok]
    frame = vehicle_frame(tracks.pos[p, t], v[p, t], yp, yv, min_speed=params.min_vehicle_speed)
    model_cand = candidates(frame, None, l=params.l, u_max=params.u_max)
    n_model_steps = int(torch.unique((p * S + t)[model_cand]).numel())
    if latent_v:       # geometrically possible (the sign of v . normal is decided by the latent v)
        sel = possible_candidate(frame.has_heading, frame.x_par, frame.x_perp, params.l, params.u_max)
    else:
        sel = model_cand
    return (p[sel], t[sel], yp[sel], yv[sel]), n_model_steps


def _segment_layout(pairs, valid: Tensor, L: int, latent_v: bool, learn_sigma_v: bool):
    """The steps that go into the segments and their place: (pedestrian [n], step [n], row [n], position in the
    row [n], number of rows N). v fixed: runs of L candidate steps of a pedestrian; latent v: L consecutive steps."""
    P, S = valid.shape
    flat_pair = pairs[0] * S + pairs[1]
    if latent_v:
        seg_of_step = torch.arange(P)[:, None] * ((S + L - 1) // L) + torch.arange(S)[None, :] // L   # [P, S]
        wanted = torch.zeros(P * ((S + L - 1) // L), dtype=torch.bool)
        if learn_sigma_v:
            wanted[seg_of_step[valid]] = True
        else:
            wanted[seg_of_step.reshape(-1)[flat_pair]] = True
        inc = valid & wanted[seg_of_step]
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
    if len(uniq) == 0:
        raise ValueError("no step with a candidate vehicle: u and beta are not identified by these data")
    return sp, stp, row, pos_in, len(uniq)


def _pack(tracks: Tracks, v_s: Tensor, pairs, sp, stp, row, pos_in, N: int, L: int, S: int,
          latent_v: bool) -> StepData:
    """The dense time-major StepData of the laid-out steps, vehicles compacted per step (``_rank_within``)."""
    p, t, yp, yv = pairs
    P = tracks.pos.shape[0]
    lookup = torch.full((P * S,), -1, dtype=torch.long)
    lookup[sp * S + stp] = row * L + pos_in
    anchor = torch.zeros(L, N, 2, dtype=DTYPE)
    obs, v = torch.zeros_like(anchor), torch.zeros_like(anchor)
    step_mask = torch.zeros(L, N, dtype=torch.bool)
    anchor[pos_in, row] = tracks.pos[sp, stp]
    obs[pos_in, row] = tracks.pos[sp, stp + 1]
    v[pos_in, row] = v_s[sp, stp]
    step_mask[pos_in, row] = True
    t_index = torch.full((L, N), -1, dtype=torch.long)
    t_index[pos_in, row] = stp
    loc = lookup[p * S + t]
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
    return StepData(anchor, obs, v, veh_pos, veh_vel, veh_mask, step_mask, seg_ped, seg_start, t_index)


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


def steps_model(data: StepData, params: OSPParams, **kwargs) -> None:
    """``osp_steps_model`` on ``data`` (v fixed at ``data.v`` unless ``v_mode`` makes it latent; ``kwargs``:
    ``v_mode``, ``sample_params``, ``subsample``, ``u``, ``beta``, ``sigma_v``, ``priors``, ``prior_scale_tril``)."""
    osp_steps_model(data.anchor, data.obs, data.veh_pos, data.veh_vel, data.veh_mask, params,
                    step_mask=data.step_mask, v=data.v, **kwargs)
