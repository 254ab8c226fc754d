"""Training the ``osp-csis`` network (``inference.sampling.csis``) by compiled inference (Le, Baydin and Wood 2017;
Pyro's ``CSIS``).

CSIS fits a guide q(v | data) by minimising ``E_{p(v, data)}[-log q(v | data)]``, the expected KL(p(v | data) || q)
up to a constant: mass-covering, which an importance proposal needs. Here the pairs (v, data) are drawn from the
prior predictive of ``osp_model`` (``inference.lab.prior.simulate_model``) with the pedestrians' starts and the
vehicles of the training clips' windows (the scenes' geometry; the clips' recorded pedestrian paths are not used),
and q (``proposal``) is the mixture of the q = 1 proposal, the whole-window
gain-h one and the network's per-step-gain Gaussian ``q_net(v | c, data)``, with the network's own share
``sampling.csis.net_share``, at the window's true scale class c (the proposal's classes are drawn from the q = 1
class posterior, so only q(v | c) is learnt). Training the mixture, not q_net alone, teaches the network how
much of the K draws its component deserves: a network trained for q_net alone may say "yield" wherever that
costs q_net nothing (f_u near 1), and then takes draws from a q_1 that was good. The route (``sampling.csis``) adds
q_net to osp's own mixture as a fourth component instead, where no share is the network's. ``csis_loss`` is that
objective written directly over a batch (``tests/test_csis.py`` checks it equals ``pyro.infer.CSIS``'s loss with
the same guide); Adam on it, features standardised by the training set's moments.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

from inference.lab.prior import Truth, simulate_model, windows_of
from inference.sampling.context import make_context
from inference.sampling.csis import (
    MIN_SHARE,
    StepFeatures,
    YieldNet,
    fingerprint,
    net_share,
    step_features,
    window_yield,
)
from inference.sampling.proposal import StepGainGaussian, step_gain_gaussian
from inference.sampling.sampler import relative_observations
from inference.sampling.stepgain import class_priors, window_inputs
from inference.sampling.vehicles import Vehicles
from inference.types import PredictConfig
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.params import OSPParams

DTYPE = torch.float64


class TrainingSet(NamedTuple):
    """What the loss reads of N simulated windows (those with some candidate step)."""
    features: StepFeatures
    y: Tensor            # [N, n_obs - 1, 2] observed velocities
    v: Tensor            # [N, n_obs, 2] the true v_0 .. v_29
    u: Tensor            # [N] long index of the true class's random-walk prior (``stepgain.class_priors``)
    prior: tuple         # the priors' tridiagonal precisions
    obs_sd: float
    gain: Tensor         # [N] the whole-window gain h of q_h (``stepgain.best_gains``, a function of the data)


def simulated_windows(geometry: Windows, params: OSPParams, seed: int = 0) -> tuple[Windows, Truth]:
    """One prior-predictive window per window of ``geometry``: its pedestrian's first observed position as xhat_0,
    its vehicles (``simulate_model``)."""
    veh, mask = geometry.vehicle_tracks()
    with torch.random.fork_rng(devices=[]), torch.no_grad(), torch_threads(1):
        torch.manual_seed(int(seed))
        obs, fut, truth = simulate_model(geometry.observed[:, 0].to(DTYPE), veh.to(DTYPE), mask, params,
                                         geometry.n_obs, geometry.n_pred)
    return windows_of(obs, fut, veh.to(DTYPE), mask, params.dt), truth


def training_set(windows: Windows, truth: Truth, params: OSPParams) -> TrainingSet:
    """The loss's inputs of simulated ``windows`` and their ``truth``, kept where some step has a candidate."""
    ctx = make_context(params, PredictConfig(), windows.n_obs, windows.n_pred)
    origin, obs = relative_observations(windows)
    veh = Vehicles.of(windows, "cv", params.min_vehicle_speed, origin)
    with torch.no_grad():
        f = step_features(ctx, obs, veh)
    keep = f.candidate.any(-1)
    prior, index = class_priors(ctx, windows.n_obs)
    idx = keep.nonzero().squeeze(-1)
    y, _, _, kept = window_inputs(ctx, obs, veh, idx)
    return TrainingSet(StepFeatures(*(a[idx] for a in f)), y, truth.v[idx, :windows.n_obs].to(DTYPE),
                       index[truth.scale[idx]], prior, ctx.obs_sd, kept)


def proposal(net: YieldNet, data: TrainingSet) -> tuple[list[StepGainGaussian], Tensor]:
    """The route's proposal for the windows of ``data``: its components (q_1, q_h, q_net) and their shares [N, 3],
    (1 - MIN_SHARE - a, MIN_SHARE, a) with ``a = net_share(P)`` the network's own share
    (``sampling.csis.mixture_sizes`` without its rounding)."""
    p_yield, g1, g2 = net.gains(data.features)
    a = net_share(window_yield(p_yield))                                                          # [N]
    ones, h = torch.ones_like(g1), data.gain[:, None].expand_as(g1)
    comps = [step_gain_gaussian(data.prior, data.y, e1, e2, data.obs_sd) for e1, e2 in ((ones, ones), (h, h * h),
                                                                                        (g1, g2))]
    return comps, torch.stack([1.0 - MIN_SHARE - a, torch.full_like(a, MIN_SHARE), a], -1)


def proposal_log_density(net: YieldNet, data: TrainingSet) -> Tensor:
    """[N] log q(v | data) of the true v under the route's proposal mixture (``proposal``)."""
    comps, shares = proposal(net, data)
    logs = torch.cat([q.log_prob(data.v[:, None], data.u[:, None]) for q in comps], -1)          # [N, 3]
    return torch.logsumexp(logs + shares.log(), -1)


def csis_loss(net: YieldNet, data: TrainingSet) -> Tensor:
    """[]: mean over the windows of -log q(v | data), v the true velocities, q the proposal the network makes
    (``proposal_log_density``): the CSIS objective, which also trains the mixture weight the network sets."""
    return -proposal_log_density(net, data).mean()


def standardise(net: YieldNet, f: StepFeatures) -> None:
    """The network's input shift and scale: the training features' mean and sd over candidate steps."""
    x = f.x[f.candidate]
    net.shift.copy_(x.mean(0))
    net.scale.copy_(x.std(0).clamp_min(1e-3))


def train_csis(data: TrainingSet, params: OSPParams, steps: int = 400, batch: int = 512, lr: float = 3e-3,
               seed: int = 0) -> tuple[YieldNet, dict]:
    """Adam on ``csis_loss`` over minibatches of ``data``; (network, info with the loss before and after)."""
    torch.manual_seed(int(seed))
    net = YieldNet()
    standardise(net, data.features)
    torch.nn.init.zeros_(net.mlp[-1].weight)
    torch.nn.init.constant_(net.mlp[-1].bias, -4.0)          # start near "no yield": q_net = the q = 1 proposal
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(int(seed))
    N = len(data.y)
    pick = lambda idx: TrainingSet(StepFeatures(*(a[idx] for a in data.features)), data.y[idx], data.v[idx],
                                   data.u[idx], data.prior, data.obs_sd, data.gain[idx])
    start = time.perf_counter()
    with torch.no_grad():
        before = float(csis_loss(net, data))
    with torch_threads(1):
        for _ in range(steps):
            idx = torch.randint(N, (min(batch, N),), generator=gen)
            loss = csis_loss(net, pick(idx))
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        after = float(csis_loss(net, data))
    info = {"windows": N, "steps": steps, "batch": batch, "lr": lr, "seed": seed, "loss_before": before,
            "loss_after": after, "seconds": round(time.perf_counter() - start, 1),
            "weights": sum(p.numel() for p in net.parameters()), "fingerprint": fingerprint(params)}
    return net.eval(), info


def train_and_save(name: str, every: int = 5, steps: int = 400, seed: int = 0) -> dict:
    """Train the network of the parameters ``name`` (a preset or a JSON file) on every ``every``-th DUT window with
    a vehicle (the training clips' geometry, ``simulated_windows``) and write it beside them (``net_path``,
    atomically); returns the training record."""
    from inference.sampling.csis import net_path
    from inference.util.atomic import atomic_path
    from osp_pyro.data import dut_10hz_path, load, make_windows
    from osp_pyro.params import get_params
    params = get_params(name)
    dut = make_windows(load(dut_10hz_path(), "tt"))
    geometry = dut.select(dut.with_vehicle.nonzero().squeeze(-1)[::every])
    sim, truth = simulated_windows(geometry, params, seed)
    net, info = train_csis(training_set(sim, truth, params), params, steps=steps, seed=seed)
    info = {**info, "params": str(name), "geometry": f"every {every}th DUT window with a vehicle",
            "geometry_windows": len(geometry)}
    path = net_path(str(name))
    with atomic_path(path) as tmp:
        Path(tmp).write_text(net.to_json(info["fingerprint"], info))
    return {**info, "path": str(path)}


__all__ = ["TrainingSet", "csis_loss", "proposal", "proposal_log_density", "simulated_windows", "standardise",
           "train_csis", "train_and_save", "training_set"]
