"""Pedestrian-vehicle geometry: the vehicle frame, the candidate set R_t, the risk features (tau, d),
constant-velocity extrapolation (vehicles, and the pedestrians' CV baseline), and whether a path meets a vehicle
(the "interacting" subset on the true future, the ``vehicle_ahead`` covariate on the constant-velocity path).

Everything broadcasts: pedestrian tensors ``[..., 2]`` against vehicle tensors
``[..., 2]`` (typically pedestrians x samples x vehicles x time), with a
vehicle ``mask`` for padded or dropped vehicles.

Conventions (the original code's):

* vehicle frame: ``x_par`` along the vehicle velocity, ``x_perp`` across it,
  signed so that ``x_perp <= 0`` means the pedestrian's desired velocity points
  toward the vehicle's line (the paper's ``v^T z < 0``);
* candidates: ``x_par >= -l`` (l = 2 m in fitting; 0 in the original
  predictor), ``-u_max <= x_perp <= 0``, and a moving vehicle;
* tau = -p.w / max(|w|^2, eps_v) with p = x_ped - x_veh, w = v_ped - v_veh;
  d^2 = |p|^2 - (p.w)^2 / max(|w|^2, eps_v); if tau < 0 (moving apart)
  tau = d = 100; both floored at 1e-5 before log10.

Degenerate cases give finite, documented values, never NaN:

* a vehicle slower than ``min_speed`` has no heading: never a candidate, and
  its frame is (x_par, x_perp) = (0, ``FAR``); the model passes
  ``OSPParams.min_vehicle_speed`` = 0.5 m/s (a stopped car has no path to cross);
* a pedestrian exactly on the vehicle's line (x_perp = 0) is a candidate if
  in front, whatever its velocity (it is in the vehicle's path);
* a stationary pedestrian (v = 0) off the line is not moving toward it: not a
  candidate;
* zero relative velocity: |w|^2 is floored at eps_v = 1e-3, so tau = 0 and
  d = |p| (then clipped to the grid).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

FAR = 100.0          # tau and d of vehicles moving apart, and x_perp of vehicles with no heading
EPS_V = 1e-3         # floor on |relative velocity|^2, (m/s)^2
FLOOR = 1e-5         # floor on tau and d before log10


class VehicleFrame(NamedTuple):
    x_par: Tensor     # [...] longitudinal coordinate, m (>= 0 in front of the vehicle)
    x_perp: Tensor    # [...] signed lateral coordinate, m (<= 0: moving toward the vehicle's line)
    has_heading: Tensor  # [...] bool, vehicle moving fast enough to define its frame


def dot2(a: Tensor, b: Tensor) -> Tensor:
    """a . b over a last dimension of 2 (broadcasting): ``a_x b_x + a_y b_y``, the same numbers as
    ``(a * b).sum(-1)`` and several times faster (a reduction over a dimension of 2 is slow in torch)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def vehicle_frame(x: Tensor, v: Tensor, y: Tensor, y_v: Tensor, min_speed: float = 1e-6) -> VehicleFrame:
    """Pedestrian position ``x`` and desired velocity ``v`` in the frame of vehicle (``y``, ``y_v``)."""
    speed = y_v.norm(dim=-1)
    has_heading = speed > min_speed
    heading = y_v / speed.clamp_min(min_speed).unsqueeze(-1)
    normal = torch.stack([-heading[..., 1], heading[..., 0]], -1)
    p = x - y
    x_par = dot2(p, heading)
    lateral = dot2(p, normal)
    # Moving toward the line: lateral offset and lateral velocity of opposite signs (or on the line).
    toward = (lateral * dot2(v, normal)) < 0
    x_perp = torch.where(toward | (lateral == 0), -lateral.abs(), lateral.abs())
    x_perp = torch.where(has_heading, x_perp, torch.full_like(x_perp, FAR))
    return VehicleFrame(torch.where(has_heading, x_par, torch.zeros_like(x_par)), x_perp, has_heading)


def possible_candidate(moving: Tensor, x_par: Tensor, lateral: Tensor, l: float = 2.0, u_max: float = 6.0) -> Tensor:
    """R_t's part that does not depend on the desired velocity: a moving vehicle (``moving``: has a heading, and
    present), the pedestrian at most l behind it (x_par >= -l) and at most u_max beside its line (|lateral| <=
    u_max, ``lateral`` signed or not). The one pre-test of the fit, the samplers, the guide and the decisions:
    where it fails, R_t excludes the vehicle for every v."""
    return moving & (x_par >= -l) & (lateral.abs() <= u_max)


def candidates(frame: VehicleFrame, mask: Tensor | None = None, l: float = 2.0, u_max: float = 6.0) -> Tensor:
    """The candidate set R_t as a boolean tensor over vehicles: [...] (``possible_candidate`` and moving toward
    the vehicle's line, x_perp <= 0)."""
    in_set = possible_candidate(frame.has_heading, frame.x_par, frame.x_perp, l, u_max) & (frame.x_perp <= 0)
    return in_set if mask is None else in_set & mask


class RiskFeatures(NamedTuple):
    log_tau: Tensor   # [...] log10 time to closest approach, s (not yet clipped to the grid)
    log_d: Tensor     # [...] log10 distance at closest approach, m


def risk_features(x: Tensor, v: Tensor, y: Tensor, y_v: Tensor) -> RiskFeatures:
    """log10 of the time ``tau`` and distance ``d`` of closest approach under constant velocities."""
    p = x - y
    w = v - y_v
    w2 = (w * w).sum(-1).clamp_min(EPS_V)
    pw = (p * w).sum(-1)
    tau = -pw / w2
    d2 = ((p * p).sum(-1) - pw * pw / w2).clamp_min(0.0)
    apart = tau < 0
    tau = torch.where(apart, torch.full_like(tau, FAR), tau)
    d = torch.where(apart, torch.full_like(d2, FAR), d2.sqrt())
    return RiskFeatures(tau.clamp_min(FLOOR).log10(), d.clamp_min(FLOOR).log10())


def vehicle_velocities(positions: Tensor, dt: float) -> Tensor:
    """One-step velocities of vehicle tracks [..., T, 2]; the first frame repeats the second's."""
    vel = (positions[..., 1:, :] - positions[..., :-1, :]) / dt
    return torch.cat([vel[..., :1, :], vel], -2)


def extrapolate_vehicles(positions: Tensor, n_obs: int, dt: float) -> Tensor:
    """Constant-velocity future of vehicles from the last observed one-step difference (the paper's default).

    ``positions`` [..., T, 2] with T >= n_obs; returns [..., T, 2] with the observed part kept.
    """
    last = positions[..., n_obs - 1, :]
    vel = (last - positions[..., n_obs - 2, :]) / dt
    steps = torch.arange(1, positions.shape[-2] - n_obs + 1, dtype=positions.dtype, device=positions.device)
    future = last.unsqueeze(-2) + steps.unsqueeze(-1) * (vel * dt).unsqueeze(-2)
    return torch.cat([positions[..., :n_obs, :], future], -2)


def constant_velocity(observed: Tensor, n_pred: int, m: int | None = None) -> Tensor:
    """[B, n_obs, 2] -> [B, n_pred, 2]: extrapolate the mean of the last ``m`` one-step displacements."""
    steps = observed[:, 1:] - observed[:, :-1]
    if m is not None:
        steps = steps[:, -m:]
    k = torch.arange(1, n_pred + 1, dtype=observed.dtype)
    return observed[:, -1:] + k[None, :, None] * steps.mean(1, keepdim=True)


AHEAD_STEPS = 10     # vehicle_ahead extrapolates the mean of the last 10 observed steps (1 s at 10 Hz)


def meets_vehicles(path: Tensor, vehicles: Tensor, vehicle_mask: Tensor, first: int, dt: float, l: float,
                   u_max: float, min_speed: float, toward: bool = True) -> Tensor:
    """[B] bool: some moving vehicle has the pedestrian in its candidate set R_t at some step of ``path``.

    ``path`` [B, 1 + n, 2]: positions at frames ``first`` .. ``first + n``; step t goes from frame t to t + 1, with
    its one-step velocity, against the vehicle at frame t (``vehicles`` [B, V, >= first + n, 2], ``vehicle_mask``
    [B, V]). ``toward=False``: ``possible_candidate`` alone (in the candidate region whichever way the step goes)."""
    n = path.shape[1] - 1
    if n < 1:
        return torch.zeros(len(path), dtype=torch.bool)
    x, v = path[:, None, :-1], (path[:, None, 1:] - path[:, None, :-1]) / dt              # [B, 1, n, 2]
    y = vehicles[:, :, first:first + n]                                                   # [B, V, n, 2]
    y_v = vehicle_velocities(vehicles, dt)[:, :, first:first + n]
    frame = vehicle_frame(x, v, y, y_v, min_speed=min_speed)
    if not toward:
        near = possible_candidate(frame.has_heading, frame.x_par, frame.x_perp, l, u_max) & vehicle_mask[..., None]
        return near.flatten(1).any(-1)
    return candidates(frame, vehicle_mask[..., None], l=l, u_max=u_max).flatten(1).any(-1)


def _meets_ahead(observed: Tensor, vehicles: Tensor, vehicle_mask: Tensor, params) -> Tensor:
    """[B] bool, a window's vehicle context: ``meets_vehicles`` on the pedestrian's constant-velocity path (the mean
    of the last ``AHEAD_STEPS`` observed steps) over every frame ``vehicles`` [B, V, L, 2] holds after the last of
    ``observed`` [B, T_obs, 2]. Inputs only, so it can set a prior (``OSPParams.scale_prior``); ``params`` gives
    dt, l, u_max, min_vehicle_speed and ``ahead_rule`` (``"near"``: the region entered whichever way the pedestrian
    walks, ``meets_vehicles(toward=False)``; ``"scene"``: some vehicle of the mask moving at ``min_vehicle_speed``
    or faster at the last observed frame, wherever it is). No velocity (T_obs < 2) or no later frame: False."""
    n_obs = observed.shape[1]
    n = vehicles.shape[2] - n_obs            # steps from frame T_obs - 1 to the vehicles' last frame
    if n_obs < 2 or n < 1:
        return torch.zeros(len(observed), dtype=torch.bool)
    if params.ahead_rule == "scene":
        speed = (vehicles[:, :, n_obs - 1] - vehicles[:, :, n_obs - 2]).norm(dim=-1) / params.dt    # [B, V]
        return (vehicle_mask.bool() & (speed >= params.min_vehicle_speed)).any(-1)
    path = torch.cat([observed[:, -1:], constant_velocity(observed, n, AHEAD_STEPS)], 1)   # [B, 1 + n, 2]
    return meets_vehicles(path.to(vehicles.dtype), vehicles, vehicle_mask.bool(), n_obs - 1, params.dt, params.l,
                          params.u_max, params.min_vehicle_speed,
                          toward=params.ahead_rule == "toward")


def vehicle_ahead(observed: Tensor, vehicles: Tensor, vehicle_mask: Tensor, params) -> Tensor:
    """[B] a window's vehicle context for the scale classes' prior (``OSPParams.scale_prior``): bool, some vehicle
    ahead (``_meets_ahead``); with ``params.inline_scale_probs`` the levels of ``vehicle_context``."""
    if getattr(params, "inline_scale_probs", ()):
        return vehicle_context(observed, vehicles, vehicle_mask, params)
    return _meets_ahead(observed, vehicles, vehicle_mask, params)


INLINE_COS = 0.7071      # |cos| of the angle between a vehicle's heading and the walking line: within 45 degrees


def vehicle_context(observed: Tensor, vehicles: Tensor, vehicle_mask: Tensor, params) -> Tensor:
    """[B] long: 0 no vehicle ahead, 1 one ahead crossing the pedestrian's line, 2 one ahead moving along it (from
    behind or head-on: ``|cos(heading, vbar)| >= INLINE_COS``, the vehicle's velocity at the last observed frame and
    the pedestrian's mean velocity over the last ``AHEAD_STEPS`` observed steps). Inputs only, as ``vehicle_ahead``."""
    mask = vehicle_mask.bool()
    per = torch.stack([_meets_ahead(observed, vehicles[:, i:i + 1], mask[:, i:i + 1], params)
                       for i in range(vehicles.shape[1])], -1) if vehicles.shape[1] else mask   # [B, V]
    n_obs = observed.shape[1]
    m = min(AHEAD_STEPS, n_obs - 1)
    vbar = (observed[:, -1] - observed[:, -1 - m]).to(vehicles.dtype)                         # [B, 2]
    hv = vehicle_velocities(vehicles, params.dt)[:, :, n_obs - 1]                               # [B, V, 2]
    dot = (hv * vbar[:, None]).sum(-1).abs()
    inline = per & (dot >= INLINE_COS * hv.norm(dim=-1) * vbar.norm(dim=-1)[:, None]) & (dot > 0)
    return per.any(-1).long() + inline.any(-1).long()
