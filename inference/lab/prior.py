"""Windows drawn from the prior predictive of the Pyro model itself (``osp_pyro.model``), for calibration checks.

Simulation-based calibration needs data drawn from exactly the model the inference targets. That is
``osp_model`` with its anchored observation model (``docs/design.md``): observed steps
``xhat_t ~ N(xhat_{t-1} + g_t v_{t-1} dt, sigma_x^2 I)`` with the geometry at ``xhat_{t-1}``, free steps
``x_t = x_{t-1} + g_t v_{t-1} dt`` from ``x_29 = xhat_29``. ``osp_model`` conditions every observed step on its
data, so it cannot be run forward over the observed window as it stands; ``prior_windows`` runs the model's one
:func:`osp_pyro.model.transition` step by step instead, with every step free, and adds the observation noise to
each of the first ``n_obs - 1`` positions before the next step reads it as its anchor. The draws are the model's:
the sites ``scale``, ``v_0``, ``r_t``, ``q_t``, ``v_t`` are sampled by the same code and the same distributions
(``tests/test_lab_prior.py`` feeds a draw back into ``osp_model`` and recovers the noise exactly).

The scale-class prior may read ``geometry.vehicle_ahead`` of the observed positions, i.e. of the data. The
sampler's target is then ``pi_c(a) p(v | c) p(xhat | v)`` with ``a = a(xhat)`` fixed, which is the posterior of
the proper model "a given, xhat drawn conditionally on a(xhat) = a". So each window is drawn with an assumed
``a`` (half with, half without a vehicle ahead) and kept only if its own ``vehicle_ahead`` agrees (rejection).

The scenes (the model's covariates, not part of it): one or two vehicles at constant velocity on straight lanes
near the pedestrian's start, so that the constant-velocity extrapolation of the sampler is the vehicles' truth.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pandas as pd
import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from torch import Tensor

from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.geometry import vehicle_ahead, vehicle_velocities
from osp_pyro.model import ENUM, V0_SCALE, StepContext, sample_globals, transition
from osp_pyro.params import OSPParams

DTYPE = torch.float64
CLIP = "prior-predictive"


class Truth(NamedTuple):
    """The latent values behind each prior-predictive window (index k of r, q, v is step / frame k + 1 / k)."""
    v: Tensor        # [B, T-1, 2] v_0 .. v_{T-2}
    r: Tensor        # [B, T-1] long r_1 .. r_{T-1} (V = none)
    q: Tensor        # [B, T-1] long q_1 .. q_{T-1} (1 = continue, 0 = yield)
    scale: Tensor    # [B] long scale class (0 if J = 1)
    noise: Tensor    # [B, n_obs - 1, 2] xhat_t - (its mean), the observation noise of steps 1 .. n_obs - 1


def random_scenes(n: int, n_frames: int, dt: float, generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """(pedestrian starts [n, 2], vehicles [n, 2, n_frames, 2], mask [n, 2]): lanes along x at y = 0 and y = 3.5 m
    (opposite directions), speeds 3..10 m/s, passing the start at a random time in the window; the second vehicle is
    present in half the scenes, and a tenth of the scenes have none."""
    u = lambda *shape: torch.rand(*shape, generator=generator, dtype=DTYPE)
    start = torch.stack([u(n) * 20 - 10, u(n) * 14 - 5.25], -1)                # lanes at y = 0, 3.5
    speed = 3 + 7 * u(n, 2)
    sign = torch.tensor([1.0, -1.0], dtype=DTYPE)
    passing = u(n, 2) * n_frames * dt                                          # s after frame 0 they pass x_0
    x0 = start[:, :1] - sign * speed * passing
    lane = torch.tensor([0.0, 3.5], dtype=DTYPE)
    frames = torch.arange(n_frames, dtype=DTYPE) * dt
    vx = (sign * speed)[..., None]
    veh = torch.stack([x0[..., None] + vx * frames, lane[None, :, None].expand(n, 2, n_frames)], -1)
    draw = u(n)
    mask = torch.stack([draw >= 0.1, draw >= 0.55], -1)
    return start, veh, mask


def simulate_model(start: Tensor, vehicles: Tensor, mask: Tensor, params: OSPParams, n_obs: int, n_pred: int,
                   ahead: Tensor | None = None) -> tuple[Tensor, Tensor, Truth]:
    """One forward run of the model's transitions: (observed [B, n_obs, 2], future [B, n_pred, 2], truth).

    ``start`` [B, 2] is ``xhat_0``; ``ahead`` [B] bool the assumed vehicle-ahead flag of the scale prior (module
    docstring; None: the model's without it). Uses the global torch RNG (Pyro's)."""
    if params.damped:     # every step runs as free here (n_obs = 1 in the context): the damping's v_m would be v_0
        raise ValueError(f"simulate_model: the lab's simulation has the random walk's free steps, but the parameters "
                         f"damp them (free_rho = {params.free_rho})")
    B, T = len(start), n_obs + n_pred
    dt, sx = params.dt, params.sigma_x
    value = sample_globals(params, DTYPE)
    y = vehicles[:, :, :T - 1].permute(2, 0, 1, 3)                                 # [T-1, B, V, 2]
    y_v = vehicle_velocities(vehicles[:, :, :T], dt)[:, :, :T - 1].permute(2, 0, 1, 3)
    vmask = mask.bool().expand(T - 1, *mask.shape)
    noise = []

    def run():
        with pyro.plate("pedestrians", B, dim=-1):
            sd_obs = sd_free = value["sigma_v"]
            if params.n_scales > 1:
                c = pyro.sample("scale", dist.Categorical(params.scale_prior(ahead, DTYPE)), infer=ENUM)
                sd_obs = (value["sigma_v"] * torch.tensor(params.velocity_scales, dtype=DTYPE)[c]).unsqueeze(-1)
                sd_free = (value["sigma_v"] * torch.tensor(params.free_scales, dtype=DTYPE)[c]).unsqueeze(-1)
            # Every step free (n_obs = 1 in the context); the observed steps' v_t innovations have sd s_c sigma_v.
            free = StepContext(y, y_v, vmask, start.new_zeros(0, B, 2), None, params, value["u"], value["beta"],
                               sd_free, sd_free, 1, T)
            observed = free._replace(sigma_free=sd_obs)
            state = {"x": start, "v": pyro.sample("v_0", dist.Normal(start.new_zeros(()), V0_SCALE)
                                                  .expand([B, 2]).to_event(1))}
            xs = [start]
            for t in pyro.markov(range(1, T)):
                transition(observed if t < n_obs else free, t, state)
                if t < n_obs:                      # xhat_t = its mean + N(0, sigma_x^2 I): the next step's anchor
                    eps = sx * torch.randn(B, 2, dtype=DTYPE)
                    noise.append(eps)
                    state["x"] = state["x"] + eps
                xs.append(state["x"])
            return torch.stack(xs, 1)

    trace = poutine.trace(run).get_trace()
    x = trace.nodes["_RETURN"]["value"]                                            # [B, T, 2]
    nodes = trace.nodes
    v = torch.stack([nodes[f"v_{t}"]["value"] for t in range(T - 1)], 1)
    r = torch.stack([nodes[f"r_{t}"]["value"] for t in range(1, T)], 1).long()
    q = torch.stack([nodes[f"q_{t}"]["value"] for t in range(1, T)], 1).long()
    c = nodes["scale"]["value"].long() if "scale" in nodes else torch.zeros(B, dtype=torch.long)
    return x[:, :n_obs], x[:, n_obs:], Truth(v, r, q, c, torch.stack(noise, 1))


def prior_windows(params: OSPParams, n: int, seed: int = 0, n_obs: int = 30, n_pred: int = 50,
                  with_vehicles: bool = True) -> tuple[Windows, Truth]:
    """``n`` pedestrian-windows drawn from the model's prior predictive (module docstring), one scene each, and
    the latent values behind them. Reproducible from ``seed`` (drawn in rounds until ``n`` are kept).
    ``with_vehicles=False``: every vehicle masked (the model is then linear-Gaussian in v)."""
    if n < 1:
        raise ValueError(f"prior_windows: n must be >= 1, got {n}")
    T = n_obs + n_pred
    gen = torch.Generator().manual_seed(int(seed))
    parts = []
    kept = 0
    with torch.random.fork_rng(devices=[]), torch.no_grad(), torch_threads(1):
        torch.manual_seed(int(seed))
        while kept < n:
            m = max(2 * (n - kept), 8)
            start, veh, mask = random_scenes(m, T, params.dt, gen)
            mask &= with_vehicles
            assumed = (torch.rand(m, generator=gen) < 0.5) if params.ahead_scale_probs else None
            obs, fut, truth = simulate_model(start, veh, mask, params, n_obs, n_pred, assumed)
            keep = torch.ones(m, dtype=torch.bool)
            if assumed is not None:       # rejection: the window's own vehicle-ahead flag must be the assumed one
                keep = vehicle_ahead(obs, veh, mask, params) == assumed
            idx = keep.nonzero().squeeze(-1)[: n - kept]
            parts.append((obs[idx], fut[idx], veh[idx], mask[idx], Truth(*(a[idx] for a in truth))))
            kept += len(idx)
    obs, fut, veh, mask = (torch.cat([p[i] for p in parts]) for i in range(4))
    truth = Truth(*(torch.cat(f) for f in zip(*[p[4] for p in parts])))
    return windows_of(obs, fut, veh, mask, params.dt), truth


def windows_of(observed: Tensor, future: Tensor, vehicles: Tensor, mask: Tensor, dt: float) -> Windows:
    """A ``Windows`` of one scene per pedestrian-window (clip ``prior-predictive``, start frames 0, 1, ..: distinct
    keys, so every window draws its own rows of the sampler's noise bank)."""
    B = len(observed)
    frames = np.arange(B)
    index = pd.DataFrame({"clip": CLIP, "start_frame": frames, "agent_id": 0, "scene": frames})
    scenes = pd.DataFrame({"clip": CLIP, "start_frame": frames, "n_pedestrians": 1,
                           "n_vehicles": mask.sum(-1).numpy(), "n_vehicles_stationary": 0})
    return Windows(observed=observed, future=future, scene=torch.arange(B), vehicles=vehicles,
                   vehicle_mask=mask.bool(), index=index, scenes=scenes, dt=dt)


def yield_count(q: Tensor, n_obs: int) -> Tensor:
    """[...] the number of yielding steps (q_t = 0) among the observed steps t = 1 .. n_obs - 1 of ``q`` [..., T-1]."""
    return (q[..., : n_obs - 1] == 0).sum(-1)


__all__ = ["Truth", "prior_windows", "random_scenes", "simulate_model", "windows_of", "yield_count"]
