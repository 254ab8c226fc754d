"""Synthetic shared-space scenes drawn from the OSP model with known parameters.

What is generated (per clip)
----------------------------
* **Vehicles** drive through the whole clip on straight or curved paths (constant
  speed 3-8 m/s, constant turn rate: straight for half of them, otherwise
  |omega| in [0.02, 0.08] rad/s, i.e. turning radii of roughly 40-400 m).
* **Pedestrians** are placed so that they *would* cross in front of one of the
  vehicles: each picks a vehicle, a crossing time ``t_c`` 3-6 s after its
  track starts and a gap ``delta`` in [-1.5, 3] s; the crossing point is where
  that vehicle will be at ``t_c + delta``, and the pedestrian starts at
  ``crossing point - v_0 t_c`` walking roughly across the vehicle's path
  (+-23 deg) at 0.9-1.7 m/s. So candidates occur for several seconds per track
  and the risk is often high enough for yielding.
* **Motion** is the model's: :func:`osp_pyro.model.sample_paths` runs
  :func:`osp_pyro.model.osp_model` forward from ``x_0`` with ``v_0`` conditioned
  on the designed velocity -- the desired-velocity random walk, ``r_t`` and
  ``q_t`` are sampled by the model's one ``transition`` (no re-implementation).
  Every step is a free step (``x_t = x_{t-1} + g_t v_{t-1} dt``, geometry at the
  true position), i.e. the paper's generative story (Sec. III-B).
* **Observations** ``xhat_t = x_t + N(0, sigma_x^2 I)``, independently per frame.
  (The Pyro model's anchored observation model is the paper's pseudo-likelihood
  for this process, not the process itself.)

Outputs
-------
:class:`SimulatedScene`: ``table`` is the canonical table (``data/table.py``:
pedestrians and vehicles, vehicles with heading and speed; passes ``validate``),
``latent`` has one row per pedestrian row of ``table`` (same order) with the
truth: ``x_true, y_true`` (x_t), ``v_x, v_y`` (v_t), ``r`` (agent_id of the
attended vehicle for the transition into this frame, -1 for "none", i.e. R_t
empty), ``q`` (1 continue, 0 yield) -- both -1 on a track's first frame, which
no transition enters -- and ``scale``, the track's scale class c of the
desired-velocity random walk (``params.velocity_scales``; always 0 when J = 1).

Everything is seeded and deterministic (numpy ``default_rng(seed)`` for the
layout, a forked torch RNG seeded with ``seed`` for the model's draws and the
noise; the global torch RNG is left untouched).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from .data.table import finish
from .model import sample_paths
from .params import OSPParams


def _simulation_beta() -> tuple[float, ...]:
    """``beta . z = -4 + 5 log10 d + 4 log10 tau``: yield when both the miss distance and the time are small.

    Linear in the log features, so the bilinear f_beta reproduces it exactly on the clipped grid:
    P(yield) = 0.98 at (d, tau) <= (1 m, 1 s), 0.60 at (2.5 m, 2.5 s), 0.04 at (6.3 m, 6.3 s), 3e-5 at
    (40 m, 40 s). In the embedded scene about 70 % of the steps with a candidate are yields.
    """
    nodes = np.linspace(0.0, 1.6, 5)
    grid = 5.0 * nodes[:, None] + 4.0 * nodes[None, :]            # rows log10 d, columns log10 tau
    return tuple([-4.0] + [float(g) for g in grid.ravel()])


# Ground truth of the synthetic scenes: a "curb-like" influence (stop at the vehicle's line, full
# speed 6 m away), the risk above, a visible but slow random walk of the desired velocity.
SIMULATION_PARAMS = OSPParams(u=(0.0, 0.2, 0.4, 0.6, 0.8, 0.95, 1.0), beta=_simulation_beta(), sigma_v=0.01,
                              sigma_x=0.05, source="osp_pyro.simulate: synthetic ground truth")


@dataclass(frozen=True)
class SimulatedScene:
    table: pd.DataFrame     # canonical table (pedestrians with noisy positions, vehicles exact)
    latent: pd.DataFrame    # per pedestrian row of table: clip, frame, agent_id, x_true, y_true, v_x, v_y, r, q
    params: OSPParams       # the parameters the scene was drawn with
    seed: int


@dataclass(frozen=True)
class _VehiclePath:
    """Constant speed and turn rate, through point ``c`` with heading ``theta_c`` at time ``tau_c``."""
    speed: float
    omega: float
    c: np.ndarray
    theta_c: float
    tau_c: float

    def heading(self, tau: np.ndarray) -> np.ndarray:
        return self.theta_c + self.omega * (tau - self.tau_c)

    def position(self, tau: np.ndarray) -> np.ndarray:
        """[..., 2] positions at times ``tau`` (s)."""
        tau = np.asarray(tau, dtype=float)
        th = self.heading(tau)
        if abs(self.omega) < 1e-12:
            d = self.speed * (tau - self.tau_c)
            off = np.stack([d * math.cos(self.theta_c), d * math.sin(self.theta_c)], -1)
        else:
            rad = self.speed / self.omega
            off = np.stack([rad * (np.sin(th) - math.sin(self.theta_c)),
                            -rad * (np.cos(th) - math.cos(self.theta_c))], -1)
        return self.c + off


@dataclass(frozen=True)
class _Pedestrian:
    """A designed pedestrian: clip index, id, first frame, track length (frames), start x_0 and v_0."""
    clip: int
    agent_id: int
    f0: int
    length: int
    x0: np.ndarray
    v0: np.ndarray


def simulate_scene(n_clips: int = 2, pedestrians_per_clip: int = 20, vehicles_per_clip: tuple[int, int] = (2, 3),
                   clip_seconds: float = 30.0, track_seconds: tuple[float, float] = (9.0, 12.0),
                   params: OSPParams = SIMULATION_PARAMS, seed: int = 0) -> SimulatedScene:
    """Draw ``n_clips`` clips (names ``sim_00``, ...) from the model with ``params``; see the module docstring.

    Three steps: lay the scene out (numpy), run the model forward for every pedestrian at once (torch),
    write the canonical table and the latent truth.
    """
    rng = np.random.default_rng(seed)
    dt = params.dt
    n_frames = int(round(clip_seconds / dt))
    lo, hi = (int(round(s / dt)) for s in track_seconds)
    if lo < 2 or hi > n_frames or lo > hi:
        raise ValueError(f"track_seconds {track_seconds} must lie within (0.2 s, clip_seconds={clip_seconds}]")
    clips, peds = [], []
    for c in range(n_clips):
        paths = _vehicle_paths(rng, vehicles_per_clip, clip_seconds)
        clips.append(paths)
        peds += [_crossing_pedestrian(rng, c, 1000 + i, paths, (lo, hi), n_frames, dt)
                 for i in range(pedestrians_per_clip)]
    sim = _run_model(clips, peds, params, seed)
    names = np.array([f"sim_{c:02d}" for c in range(n_clips)])
    ped_table, latent = _pedestrian_rows(peds, clips, sim, names, dt)
    vehicle_parts = [_vehicle_rows(names[c], k + 1, path, n_frames, dt)
                     for c, paths in enumerate(clips) for k, path in enumerate(paths)]
    table = finish([ped_table, *vehicle_parts], "simulated scene")
    peds_sorted = table.loc[table["agent_type"] == "pedestrian", ["clip", "frame", "agent_id"]]
    latent = peds_sorted.merge(latent, on=["clip", "frame", "agent_id"], how="left", validate="one_to_one")
    return SimulatedScene(table=table, latent=latent.reset_index(drop=True), params=params, seed=seed)


def _vehicle_paths(rng: np.random.Generator, vehicles_per_clip: tuple[int, int],
                   clip_seconds: float) -> list[_VehiclePath]:
    """One clip's vehicles: half straight, half turning at 0.02-0.08 rad/s, 3-8 m/s, mid-clip near the origin."""
    n_v = int(rng.integers(vehicles_per_clip[0], vehicles_per_clip[1] + 1))
    paths = []
    for _ in range(n_v):
        omega = 0.0 if rng.random() < 0.5 else float(rng.choice([-1, 1]) * rng.uniform(0.02, 0.08))
        paths.append(_VehiclePath(speed=float(rng.uniform(3.0, 8.0)), omega=omega,
                                  c=rng.uniform(-15.0, 15.0, 2), theta_c=float(rng.uniform(0, 2 * math.pi)),
                                  tau_c=float(rng.uniform(0.3, 0.7) * clip_seconds)))
    return paths


def _crossing_pedestrian(rng: np.random.Generator, clip: int, agent_id: int, paths: list[_VehiclePath],
                         length_range: tuple[int, int], n_frames: int, dt: float) -> _Pedestrian:
    """A pedestrian who would cross in front of one vehicle ``delta`` s after its crossing time ``t_c``."""
    length = int(rng.integers(length_range[0], length_range[1] + 1))
    f0 = int(rng.integers(0, n_frames - length + 1))
    j = int(rng.integers(len(paths)))
    t_c = float(rng.uniform(3.0, max(3.0, min(6.0, length * dt - 2.0))))
    delta = float(rng.uniform(-1.5, 3.0))
    tau = f0 * dt + t_c + delta
    crossing = paths[j].position(tau)
    direction = paths[j].heading(tau) + rng.choice([-1, 1]) * math.pi / 2 + rng.uniform(-0.4, 0.4)
    v0 = rng.uniform(0.9, 1.7) * np.array([math.cos(direction), math.sin(direction)])
    return _Pedestrian(clip=clip, agent_id=agent_id, f0=f0, length=length, x0=crossing - v0 * t_c, v0=v0)


def _run_model(clips: list[list[_VehiclePath]], peds: list[_Pedestrian], params: OSPParams, seed: int) -> dict:
    """Every pedestrian forward through the model in one batch, on a forked torch RNG seeded with ``seed``.

    Returns numpy arrays: ``x_true`` [B, l_max + 1, 2] (x_0 ..), ``xhat`` (x_true plus observation noise),
    ``v`` [B, l_max, 2], ``r``, ``q`` [B, l_max] (the transition into frame t + 1), ``scale`` [B].
    """
    B = len(peds)
    l_max = max(p.length for p in peds)
    v_max = max(len(p) for p in clips)
    frames = np.arange(l_max + 1)                                          # x_0 .. x_{l_max}
    vehicles = np.zeros((B, v_max, l_max + 1, 2))
    vmask = np.zeros((B, v_max), dtype=bool)
    for b, p in enumerate(peds):
        for k, path in enumerate(clips[p.clip]):
            vehicles[b, k] = path.position((p.f0 + frames) * params.dt)
            vmask[b, k] = True
    x0 = torch.tensor(np.stack([p.x0 for p in peds]))
    v0 = torch.tensor(np.stack([p.v0 for p in peds]))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        sim = sample_paths(None, torch.tensor(vehicles), torch.tensor(vmask), params, n_free=l_max, x0=x0,
                           data={"v_0": v0})
        x_true = torch.cat([x0.unsqueeze(1), sim.x], 1)                    # [B, l_max + 1, 2]
        noise = params.sigma_x * torch.randn(x_true.shape, dtype=x_true.dtype)
    # the track's scale class c (params.velocity_scales; 0 when J = 1)
    scale = np.zeros(B, dtype=np.int64) if sim.c is None else sim.c.numpy().astype(np.int64)
    return {"x_true": x_true.numpy(), "xhat": (x_true + noise).numpy(), "v": sim.v.numpy(), "r": sim.r.numpy(),
            "q": sim.q.numpy(), "scale": scale}


def _pedestrian_rows(peds: list[_Pedestrian], clips: list[list[_VehiclePath]], sim: dict, names: np.ndarray,
                     dt: float) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The pedestrians' table rows (noisy positions) and their latent truth, one row per track frame."""
    lengths = np.array([p.length for p in peds])
    b_of = np.repeat(np.arange(len(peds)), lengths)                        # pedestrian of each row
    t_of = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)   # step within track
    clip_of = np.array([p.clip for p in peds])[b_of]
    n_veh = np.array([len(clips[p.clip]) for p in peds])[b_of]
    frame = np.array([p.f0 for p in peds])[b_of] + t_of
    prev = np.maximum(t_of - 1, 0)                                         # index of the transition into t
    x_true, xhat, v, r, q = (sim[k] for k in ("x_true", "xhat", "v", "r", "q"))
    r_row = r[b_of, prev]
    ped_table = pd.DataFrame({"clip": names[clip_of], "frame": frame, "t": frame * dt,
                              "agent_id": np.array([p.agent_id for p in peds])[b_of], "agent_type": "pedestrian",
                              "x": xhat[b_of, t_of, 0], "y": xhat[b_of, t_of, 1]})
    latent = ped_table[["clip", "frame", "agent_id"]].assign(
        x_true=x_true[b_of, t_of, 0], y_true=x_true[b_of, t_of, 1], v_x=v[b_of, t_of, 0], v_y=v[b_of, t_of, 1],
        # vehicle k of a clip has agent_id k + 1; r = V (or beyond the clip's vehicles) is "none"
        r=np.where(t_of == 0, -1, np.where(r_row < n_veh, r_row + 1, -1)).astype(np.int64),
        q=np.where(t_of == 0, -1, q[b_of, prev]).astype(np.int64),
        scale=sim["scale"][b_of])
    return ped_table, latent


def _vehicle_rows(clip: str, agent_id: int, path: _VehiclePath, n_frames: int, dt: float) -> pd.DataFrame:
    """One vehicle's exact rows over the whole clip, with heading and speed."""
    frames = np.arange(n_frames)
    pos = path.position(frames * dt)
    return pd.DataFrame({"clip": clip, "frame": frames, "t": frames * dt, "agent_id": agent_id,
                         "agent_type": "vehicle", "x": pos[:, 0], "y": pos[:, 1],
                         "heading": np.angle(np.exp(1j * path.heading(frames * dt))), "speed": path.speed})


def embedded_scene(seed: int = 0) -> SimulatedScene:
    """The default small scene (no download): 2 clips of 30 s, 20 pedestrians each (tracks 9-12 s), 2-3 vehicles."""
    return simulate_scene(n_clips=2, pedestrians_per_clip=20, vehicles_per_clip=(2, 3), clip_seconds=30.0,
                          track_seconds=(9.0, 12.0), params=SIMULATION_PARAMS, seed=seed)
