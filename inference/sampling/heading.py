"""The sampler in each window's heading frame, for the transient anisotropic there (``OSPParams.transient_along``).

With the transient's sd ``b_c scale`` along the observed heading and ``scale / b_c`` across it
(``osp_pyro.model.transient_frame``, ``transient_tril``), the q = 1 model is linear-Gaussian with independent axes in
the frame (along, across) of each window, but not in x / y. Everything else of the model -- the random walk's
isotropic innovations, risk, attention, yield, the candidate regions, the drift along the heading -- depends on
distances and dot products only, so it is the same in any rotated frame. So the sampler runs in the frame: the
observed positions, the vehicles and the drift rotated into it (``to_frame``, ``vehicles_to_frame``), the
transient's proposal and evidence per axis (``sampling.transient``), the samples rotated back (``from_frame``).
The noise bank's normals are iid on both axes, so a rotated draw has the same law (not the same numbers: the
isotropic model does not rotate, and stays bit-identical).
"""
from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from inference.sampling.vehicles import Vehicles
from osp_pyro.model import transient_frame
from osp_pyro.params import OSPParams


def heading_frame(observed: Tensor, params: OSPParams) -> Tensor | None:
    """[B, 2] float64 each window's along axis (``osp_pyro.model.transient_frame`` of ``observed`` [B, T_obs, 2]),
    or None: the parameters' transient is isotropic (no rotation)."""
    if not params.heading_transient:
        return None
    return transient_frame(observed.to(torch.float64), params)


def _axes(frame: Tensor, dims: int) -> tuple[Tensor, Tensor]:
    """(along, across) unit vectors [B, 1 x dims, 2] broadcasting over ``dims`` middle dims."""
    u = frame.view(frame.shape[0], *([1] * dims), 2)
    return u, torch.stack([-u[..., 1], u[..., 0]], -1)


def to_frame(a: Tensor, frame: Tensor | None) -> Tensor:
    """``a`` [B, ..., 2] in each window's (along, across) coordinates (``frame`` None: ``a``)."""
    if frame is None:
        return a
    u, n = _axes(frame.to(a.dtype), a.dim() - 2)
    return torch.stack([(a * u).sum(-1), (a * n).sum(-1)], -1)


def from_frame(a: Tensor, frame: Tensor | None) -> Tensor:
    """The inverse of ``to_frame``: (along, across) coordinates [B, ..., 2] back to x / y."""
    if frame is None:
        return a
    u, n = _axes(frame.to(a.dtype), a.dim() - 2)
    return a[..., :1] * u + a[..., 1:] * n


def vehicles_to_frame(veh: Vehicles, frame: Tensor | None) -> Vehicles:
    """``veh`` (relative to each window's origin) with positions, velocities, headings and normals in the frame."""
    if frame is None:
        return veh
    return replace(veh, pos=to_frame(veh.pos, frame), vel=to_frame(veh.vel, frame),
                   heading=to_frame(veh.heading, frame), normal=to_frame(veh.normal, frame))
