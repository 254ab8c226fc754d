"""``osp-csis``: an amortised proposal, one small network for all windows (compiled importance sampling, issue 28).

The proposal is ``osp``'s with a network's per-step-gain component added where osp mixes. Per observed step t, features of the window at xhat_{t-1} (the most yield-prone candidate vehicle's prior
yield logit ``-beta . z`` at the q = 1 posterior mean velocity, its f_u and lateral distance, the step's progress
against that velocity and its 5-step average, the speed, whether any vehicle can be a candidate) go through a
two-layer perceptron (``YieldNet``, about 1,400 weights) to ``P(q_t = 0)``, hence ``E[g_t] = 1 - P (1 - f_u)``,
``E[g_t^2] = 1 - P (1 - f_u^2)`` and the per-step-gain Gaussian ``q_net``. The proposal is ``osp``'s exactly
(``stepgain.step_gain_weights``: its q = 1 pass, its trigger, its gain-h refinement), except that on the windows
osp's own trigger takes, ``q_net`` joins the last round's balance-heuristic mixture as a fourth component beside
q_1, the best whole-window gain q_h and osp's EM-derived per-step-gain q_g, a quarter of the K draws each. A
defensive mixture cannot beat a proposal that is already near exact, so the network is not let to flag windows
of its own: on the windows osp does not trigger the weights are osp's, and on the ones it does the network's
information is added to osp's two EM rounds. The shares are constants, so the estimator is consistent whatever
the network says.

Training (``inference.lab.csis``) minimises Pyro ``CSIS``'s objective ``E_{p(v, data)}[-log q(v | data)]`` for
the mixture {q_1, q_h, q_net} with the network's own share (``net_share``; so the network learns how sure to be),
not for the four-component mixture the route draws from (q_g needs osp's EM rounds inside the training loop),
over windows drawn from the model's prior predictive at the training clips' geometries; the network is saved as JSON beside the parameters (``net_path``)
with a fingerprint of them, and ``predict_osp_csis`` finds it there. The route's form (q_net joining
osp's mixture, against it replacing q_g or the network flagging windows itself) was chosen on held-out
prior-predictive windows, never on the DUT windows it is scored on.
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
from inference.sampling.stepgain import DTYPE, MixedDraws, step_gain_weights
from inference.sampling.vehicles import Vehicles
from inference.sampling.weights import ObservedWeights
from inference.types import PredictConfig, Prediction, check_prediction
from inference.util.threads import torch_threads
from osp_pyro.data import Windows
from osp_pyro.interaction import interaction
from osp_pyro.params import OSPParams

FEATURES = ("yield_logit", "influence", "lateral", "progress", "progress_5", "speed", "candidate")
HIDDEN = 32
NET_SHARE = 0.8          # training's q_net share: NET_SHARE x the network's P(some step yielded), at least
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


def window_yield(p_yield: Tensor) -> Tensor:
    """[W] the network's P(some observed step yielded): its largest per-step P(q_t = 0)."""
    return p_yield.amax(-1)


def csis_weights(ctx: Context, obs: Tensor, veh: Vehicles, rows: Tensor, net: YieldNet) -> tuple[ObservedWeights,
                                                                                                 MixedDraws | None]:
    """``osp``'s importance step (``stepgain.step_gain_weights``) with the network's per-step-gain Gaussian
    ``q_net`` joining the last round's mixture of the windows osp's own trigger takes (module docstring)."""
    def net_gains(trig: Tensor) -> tuple[Tensor, Tensor]:
        with torch.no_grad():
            _, g1, g2 = net.gains(step_features(ctx, obs[trig], veh.select(trig)))
        return g1, g2
    return step_gain_weights(ctx, obs, veh, rows, extra=net_gains)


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


__all__ = ["FEATURES", "MIN_SHARE", "NET_SHARE", "StepFeatures", "YieldNet", "csis_weights", "find_net",
           "fingerprint", "net_path", "net_share", "predict_osp_csis", "step_features", "window_yield"]
