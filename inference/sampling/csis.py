"""``osp-csis``: an amortised proposal, one small network for all windows (compiled importance sampling, issue 28).

The proposal is ``osp``'s (``stepgain.step_gain_weights``) with a network's mixture in the place of the windows it
flags. Per observed step t, features of the window at xhat_{t-1} (the most yield-prone candidate vehicle's prior
yield logit ``-beta . z`` at the q = 1 posterior mean velocity, its f_u and lateral distance, the step's progress
against that velocity and its 5-step average, the speed, whether any vehicle can be a candidate) go through a
two-layer perceptron (``YieldNet``, about 1,400 weights) to ``P(q_t = 0)``, hence ``E[g_t] = 1 - P (1 - f_u)``,
``E[g_t^2] = 1 - P (1 - f_u^2)`` and the per-step-gain Gaussian ``q_net``. A window where the network gives some
observed step ``P(q_t = 0) > NET_TRIGGER`` draws from the balance-heuristic mixture of q = 1, the best
whole-window gain and ``q_net`` (``stepgain.mixture_weights``), q_net's share of the K draws set by the network
itself (``net_share``: ``NET_SHARE`` x its P(some step yielded), rounded to a tenth, between a tenth and 0.8; q_h a
tenth), so a window the network is sure of spends most draws on q_net and one it doubts few. Every share is a
function of the data only, so the estimator is consistent whatever the network says. The other windows keep
``osp``'s own step (its q = 1 pass, its decisions-triggered mixture, its gain-h refinement).

Training (``inference.lab.csis``) minimises Pyro ``CSIS``'s objective ``E_{p(v, data)}[-log q(v | data)]`` for
that mixture (so the network learns its share as well as its gains) over windows drawn from the model's prior
predictive at the training clips' geometries; the network is saved as JSON beside the parameters (``net_path``)
with a fingerprint of them, and ``predict_osp_csis`` finds it there. ``NET_SHARE`` and the mixture's form were
chosen on held-out prior-predictive windows, never on the DUT windows it is scored on.
"""
from __future__ import annotations

import hashlib
import json
from functools import partial
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

from inference.sampling.context import Context, make_context, read_options
from inference.sampling.sampler import check_observed, predict_chunk, run_chunks
from inference.sampling.stepgain import (
    DTYPE,
    MixedDraws,
    exact_context,
    merge,
    mixture_weights,
    step_gain_weights,
    window_inputs,
)
from inference.sampling.vehicles import Vehicles
from inference.sampling.weights import ObservedWeights
from inference.types import PredictConfig, Prediction, check_prediction
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.interaction import interaction
from osp_pyro.params import OSPParams

FEATURES = ("yield_logit", "influence", "lateral", "progress", "progress_5", "speed", "candidate")
HIDDEN = 32
NET_TRIGGER = 0.3        # a window takes the mixture if the network gives some observed step P(q_t = 0) above this
NET_SHARE = 0.8          # q_net's share of the draws: NET_SHARE x the network's P(some step yielded), at least
MIN_SHARE = 0.1          # MIN_SHARE (and q_h's share, and q_1's at least)
PRESETS = Path(__file__).resolve().parents[2] / "osp_pyro" / "presets"


class StepFeatures(NamedTuple):
    """The network's inputs per observed step and what turns its output into gain moments."""
    x: Tensor            # [W, n, F] float64 (FEATURES)
    influence: Tensor    # [W, n] f_u of the step's most yield-prone candidate (1: none)
    candidate: Tensor    # [W, n] bool: some vehicle can be a candidate at the step


class YieldNet(torch.nn.Module):
    """Per-step logits of P(q_t = 0) from ``StepFeatures.x`` (standardised by the training set's moments)."""

    def __init__(self, hidden: int = HIDDEN):
        super().__init__()
        F = len(FEATURES)
        self.mlp = torch.nn.Sequential(torch.nn.Linear(F, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, hidden),
                                       torch.nn.Tanh(), torch.nn.Linear(hidden, 1)).double()
        self.register_buffer("shift", torch.zeros(F, dtype=DTYPE))
        self.register_buffer("scale", torch.ones(F, dtype=DTYPE))

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp((x - self.shift) / self.scale)[..., 0]

    def gains(self, f: StepFeatures) -> tuple[Tensor, Tensor, Tensor]:
        """(P(q_t = 0), E[g_t], E[g_t^2]) [W, n]: 0, 1, 1 at steps without a candidate."""
        p = torch.sigmoid(self(f.x)) * f.candidate
        return p, 1.0 - p * (1.0 - f.influence), 1.0 - p * (1.0 - f.influence ** 2)

    def to_json(self, fingerprint: str, info: dict) -> str:
        state = {k: v.tolist() for k, v in self.state_dict().items()}
        return json.dumps({"fingerprint": fingerprint, "features": FEATURES, "hidden": self.mlp[0].out_features,
                           "state": state, "info": info})

    @classmethod
    def from_json(cls, text: str) -> tuple[YieldNet, dict]:
        d = json.loads(text)
        if tuple(d["features"]) != FEATURES:
            raise ValueError(f"osp-csis network: features {d['features']} are not this version's {FEATURES}")
        net = cls(int(d["hidden"]))
        net.load_state_dict({k: torch.tensor(v, dtype=DTYPE) for k, v in d["state"].items()})
        return net, d


def fingerprint(params: OSPParams) -> str:
    """A short hash of the parameters' JSON: the network is trained for one parameter set."""
    return hashlib.sha256(params.to_json().encode()).hexdigest()[:16]


def net_path(name: str) -> Path:
    """Where the network of the parameters ``name`` lives: beside a JSON file, or in the presets folder."""
    p = Path(name)
    return p.with_suffix(".csis.json") if p.suffix == ".json" else PRESETS / f"{name}.csis.json"


def find_net(params: OSPParams) -> YieldNet:
    """The network trained for ``params`` (matched by fingerprint among the presets' and the working folder's)."""
    fp = fingerprint(params)
    for path in sorted(PRESETS.glob("*.csis.json")) + sorted(Path.cwd().glob("*.csis.json")):
        net, d = YieldNet.from_json(path.read_text())
        if d["fingerprint"] == fp:
            return net.eval()
    raise ValueError("osp-csis: no network trained for these parameters; train one with "
                     "`osp-pyro validate csis-train --params P` (it is saved beside them)")


def step_features(ctx: Context, obs: Tensor, veh: Vehicles) -> StepFeatures:
    """The network's inputs (module docstring) of windows ``obs`` [W, n_obs, 2] (relative to xhat_29)."""
    p, n = ctx.params, obs.shape[1] - 1
    y = (obs[:, 1:] - obs[:, :-1]) / p.dt                                       # [W, n, 2]
    m = ctx.proposal(1.0).mean(y)[:, :n]                                        # q = 1 mean of v_{t-1}
    geo = veh.geometry(obs[:, :n], ctx.kernel.l, p.u_max)
    pos, vel = (a[:, :, :n].transpose(1, 2) for a in (veh.pos, veh.vel))        # [W, n, V, 2]
    inter = interaction(obs[:, :n], m, pos, vel, veh.ok[:, :, :n].transpose(1, 2), p, l=ctx.kernel.l)
    cand = geo.geo.transpose(1, 2)                                              # [W, n, V]
    logit = torch.where(cand, (inter.log_yield - inter.log_continue).clamp(-12, 12), -1e9)
    best = logit.argmax(-1, keepdim=True)
    some = cand.any(-1)
    pick = lambda a, empty: torch.where(some, a.gather(-1, best)[..., 0], empty)
    f = pick(inter.influence, 1.0)
    speed = m.norm(dim=-1)
    progress = ((y * m).sum(-1) / (speed * speed).clamp_min(0.01) - 1.0).clamp(-3, 3)
    smooth = torch.nn.functional.avg_pool1d(progress[:, None], 5, 1, 2, count_include_pad=False)[:, 0]
    x = torch.stack([pick(logit, -12.0), f, pick(geo.lat.transpose(1, 2).abs(), p.u_max) / p.u_max, progress, smooth,
                     speed, some.double()], -1)
    return StepFeatures(x.to(DTYPE), f.to(DTYPE), some)


def net_share(p_window: Tensor) -> Tensor:
    """q_net's share of the mixture from the network's P(some observed step yielded) ``p_window``: ``NET_SHARE`` x
    P, between ``MIN_SHARE`` and ``1 - 2 MIN_SHARE`` (q_h keeps ``MIN_SHARE``, q_1 the rest)."""
    return (NET_SHARE * p_window).clamp(MIN_SHARE, 1.0 - 2 * MIN_SHARE)


def mixture_sizes(p_window: Tensor, K: int) -> Tensor:
    """[W, 3] long: the draws of (q_1, q_h, q_net) of each window, ``net_share`` at P rounded to a tenth (a few
    distinct mixtures per chunk); a function of the data only, so the mixture stays consistent."""
    n_h = max(1, round(K * MIN_SHARE))
    n_net = (K * net_share((p_window * 10).round() / 10)).round().long().clamp(n_h, K - 2 * n_h)
    return torch.stack([K - n_h - n_net, torch.full_like(n_net, n_h), n_net], -1)


def window_yield(p_yield: Tensor) -> Tensor:
    """[W] the network's P(some observed step yielded): its largest per-step P(q_t = 0)."""
    return p_yield.amax(-1)


def csis_weights(ctx: Context, obs: Tensor, veh: Vehicles, rows: Tensor, net: YieldNet) -> tuple[ObservedWeights,
                                                                                                 MixedDraws | None]:
    """``osp``'s importance step (``stepgain.step_gain_weights``), then for the windows the network flags the
    mixture {q_1, q_h, q_net} of ``mixture_sizes`` in its place (module docstring)."""
    w, mixed = step_gain_weights(ctx, obs, veh, rows)
    with torch.no_grad():
        p_yield, g1, g2 = net.gains(step_features(ctx, obs, veh))
    p_window = window_yield(p_yield)
    flag = p_window > NET_TRIGGER
    if not flag.any():
        return w, mixed
    sizes = mixture_sizes(p_window, rows.shape[1])
    parts = []
    if mixed is not None:                         # osp's mixture windows that the network does not take
        keep = ~flag[mixed.idx]
        parts.append(MixedDraws(*(a[keep] for a in mixed)))
    for size in sizes[flag].unique(dim=0):
        idx = (flag & (sizes == size).all(-1)).nonzero().squeeze(-1)
        y, sub, log_prior, kept = window_inputs(ctx, obs, veh, idx)
        m, draws = mixture_weights(exact_context(ctx), obs[idx], y, sub, rows[idx], log_prior, (g1[idx], g2[idx]),
                                   kept, size.tolist())
        w, draws = merge(w, idx, m, draws)
        parts.append(draws)
    return w, MixedDraws(*(torch.cat(f) for f in zip(*parts)))


def predict_osp_csis(windows: Windows, params: OSPParams, config: PredictConfig) -> Prediction:
    """``osp``'s sampler with the amortised proposal (``csis_weights``) for the observed window."""
    check_observed(windows, params)
    net = find_net(params)
    opts = read_options(config)
    with torch_threads(opts.threads):
        ctx = make_context(params, config, windows.n_obs, windows.n_pred, options=opts)
        weigh = lambda c, o, v, r: csis_weights(c, o, v, r, net)
        pred, _ = run_chunks(windows, params, config, ctx, opts.chunk_size, opts.workers,
                             chunk_fn=partial(predict_chunk, weights_fn=weigh))
    return check_prediction(windows, pred)


__all__ = ["FEATURES", "MIN_SHARE", "NET_SHARE", "NET_TRIGGER", "StepFeatures", "YieldNet", "csis_weights", "find_net",
           "fingerprint", "mixture_sizes", "net_path", "net_share", "predict_osp_csis", "step_features", "window_yield"]
