"""The vehicles of each pedestrian-window, relative to its origin, and the candidate pairs of the observed steps.

Positions are relative to a per-window origin (``xhat_29``, the last observed position): the hot loops run
in float32, whose resolution at 1e9 m is 64 m but at the few metres of a window's extent is 1e-7 m.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from inference.util import kernels
from osp_pyro.data import Windows
from osp_pyro.geometry import candidates, dot2, possible_candidate, vehicle_frame

MARGIN = 1e-3                 # m (and m/s): slack on the bounds that rule candidates out, against rounding


class PairGeometry(NamedTuple):
    """Pedestrian x_t against vehicle y_t per (window, vehicle, frame), [B, V, T]: R_t's geometric part
    ``geo = geometry.possible_candidate`` (the sign condition needs a velocity)."""
    rel: Tensor          # [B, V, T, 2] x_t - y_t
    lat: Tensor          # [B, V, T] signed lateral coordinate (rel . normal)
    geo: Tensor          # [B, V, T] bool


@dataclass
class Vehicles:
    """Per pedestrian-window vehicle quantities at frames 0..L-1 (float64): [B, V, L, ...]."""
    pos: Tensor          # relative to the window's origin
    vel: Tensor
    heading: Tensor
    normal: Tensor
    ok: Tensor           # [B, V, L] mask & has_heading
    mask: Tensor         # [B, V] present in the scenario
    min_speed: float     # slower than this at a frame: no heading there

    def select(self, idx: Tensor) -> Vehicles:
        return Vehicles(self.pos[idx], self.vel[idx], self.heading[idx], self.normal[idx], self.ok[idx], self.mask[idx],
                        self.min_speed)

    @classmethod
    def of(cls, windows: Windows, scenario: str, min_speed: float, origin: Tensor) -> Vehicles:
        """``origin`` [B, 2] float64: subtracted from every position. ``min_speed``: a vehicle slower than this
        at a frame has no frame there (never a candidate)."""
        # only the scenes of these windows (a chunk shares the whole run's scene arrays): the same values, per scene
        scenes, s = torch.unique(windows.scene, return_inverse=True)
        pos, vel, mask = windows.scenario_vehicles(scenario, scenes)
        speed = vel.norm(dim=-1)
        heading = vel / speed.clamp_min(min_speed).unsqueeze(-1)      # as geometry.vehicle_frame's
        normal = torch.stack([-heading[..., 1], heading[..., 0]], -1)
        ok = mask[..., None] & (speed > min_speed)
        return cls(pos[s] - origin[:, None, None], vel[s], heading[s], normal[s], ok[s], mask[s], min_speed)

    def geometry(self, obs: Tensor, l: float, u_max: float) -> PairGeometry:
        """The pair geometry of positions ``obs`` [B, T, 2] (T <= L) against the vehicles at the same frames."""
        T = obs.shape[1]
        rel = obs[:, None] - self.pos[:, :, :T]                       # [B, V, T, 2]
        par = dot2(rel, self.heading[:, :, :T])
        lat = dot2(rel, self.normal[:, :, :T])
        return PairGeometry(rel, lat, possible_candidate(self.ok[:, :, :T], par, lat, l, u_max))

    def pair_tables(self, obs: Tensor, vmean: Tensor, max_dev: Tensor, l: float, u_max: float,
                    hot: torch.dtype) -> tuple[Tensor, ...]:
        """``weights.observed_log_ratio``'s pair-major tables of the observed steps of ``obs`` [B, n, 2]: (geo
        [B n, V] bool, R_t's geometric part and the sign condition of some draw ``vmean + dev``, |dev| <=
        ``max_dev`` [B, 1, n] or [n]; rel, vel, normal [B n, V, 2] and lat [B n, V] in ``hot``); the compiled
        kernel (steps.cpp: pair_tables) where built, the same values."""
        B, n = obs.shape[:2]
        kern = kernels.fused()
        if kern is not None and obs.dtype == vmean.dtype == self.pos.dtype == torch.float64:
            md = max_dev[..., :n].expand(B, 1, n)[:, 0].contiguous().to(torch.float64)
            return tuple(kern.pair_tables(obs.contiguous(), *(a.contiguous() for a in (
                self.pos, self.vel, self.heading, self.normal, self.ok)), vmean[:, :n].contiguous(), md, n, float(l),
                float(u_max), MARGIN, hot == torch.float32))
        rel, lat, geo = self.geometry(obs, l, u_max)                   # [B, V, n, ...] xhat_{t-1} - y_{t-1}
        nrm = self.normal[:, :, :n]
        # ... and some sample may move toward the line: v_k = E[v] + dev_k with |dev_k| <= max_dev.
        vn_mean = dot2(vmean[:, None, :n], nrm)
        geo &= (lat == 0) | (torch.sign(lat) * vn_mean < max_dev[..., :n] + MARGIN)
        # rounded to the hot dtype first, then permuted (the same values; the permuting copy moves half the bytes)
        return (pair_major(geo), *(pair_major(a.to(hot)) for a in (rel, self.vel[:, :, :n], nrm, lat)))

    def candidates(self, obs: Tensor, v: Tensor, l: float, u_max: float) -> Tensor:
        """[B, V, T] bool: R_t of positions ``obs`` and velocities ``v`` [B, T, 2] (``geometry.candidates``)."""
        T = obs.shape[1]
        frame = vehicle_frame(obs[:, None], v[:, None], self.pos[:, :, :T], self.vel[:, :, :T], self.min_speed)
        return candidates(frame, self.mask[:, :, None], l=l, u_max=u_max)


def pair_major(a: Tensor) -> Tensor:
    """[B, V, T, ...] -> [B T, V, ...]: one row per (window, step) pair."""
    B, V, T = a.shape[:3]
    return a.transpose(1, 2).reshape(B * T, V, *a.shape[3:])


def slots(cand: Tensor):
    """Group rows of ``cand`` [N, V] by their number g >= 1 of candidates: (g, rows, slot index [n, g])."""
    n = cand.sum(-1)
    V = cand.shape[-1]
    for g in range(1, V + 1):
        rows = (n == g).nonzero().squeeze(-1)
        if len(rows) == 0:
            continue
        if g == V:
            idx = torch.arange(V).expand(len(rows), V)
        elif g == 1:
            idx = cand[rows].to(torch.int8).argmax(-1, keepdim=True)
        else:
            idx = torch.sort((~cand[rows]).to(torch.int8), stable=True, dim=-1).indices[:, :g]
        yield g, rows, idx


def pair_candidates(pr: Tensor, sl: Tensor, rel: Tensor, vel: Tensor, nrm: Tensor, lat: Tensor,
                    vx: Tensor, vy: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The g vehicle slots ``sl`` [P, g] of pair rows ``pr`` [P] (pair-major tables ``rel, vel, nrm`` [., V, 2],
    ``lat`` [., V]) and R_t's per-sample sign condition (moving toward the vehicle's line, or on it) for
    velocities ``vx, vy`` [P, K, 1]: (rel [P, g, 2], vehicle velocity [P, g, 2], lateral [P, 1, g], cand [P, K, g])."""
    take = lambda a: a[pr[:, None], sl]
    prel, pvel, pnrm, lt = take(rel), take(vel), take(nrm), take(lat)[:, None]
    vn = vx * pnrm[:, None, :, 0] + vy * pnrm[:, None, :, 1]
    return prel, pvel, lt, (lt * vn < 0) | (lt == 0)
