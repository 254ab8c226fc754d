"""The place level: what a place changes in the model, the population prior over places, and the class table at a place.

A place (a site: ``Windows.sites``) shifts the scale classes of the desired-velocity random walk, which is what
differs between places in DUT (the spread of the futures; docs/results, new places). Sites hold clips (sub-places):

    delta_s ~ N(0, tau_s^2 I_J),  eta_s ~ N(0, omega_s^2)        site s's effect (tau_s, omega_s ~ HalfNormal)
    delta_k ~ N(delta_s, tau^2 I_J),  eta_k ~ N(eta_s, omega^2)   clip k at site s
    c | k   ~ Cat(softmax(logit pi_c(a) + delta_k)),   free steps v_t ~ N(v_{t-1}, (f_c exp(eta_k) sigma_v)^2 I)

delta shifts the classes' prior logits (one shift per class and table: [pi, pi(ahead)]); eta is a log factor on
the free-step sds; zeta (``{name}_past``, the same two levels) a log factor on the observed-window sds s_c sigma_v,
which tells the classes apart in a place's observed steps; xi (``{name}_noise``, in the fit's model) a log factor on
the observation noise sigma_x, which differs between recordings more than the walk does and sets how closely the
velocity estimate follows a window's last steps.
A parameter file with a population and no place (the default ``osp-pyro fit``) keeps the fit's own table for the
places it was fitted on; ``for_sites`` gives windows at sites the population never saw ``at_place``'s table.
``Population`` holds the population mean (the base table: s, f, logit pi, logit pi(ahead)), the spread of a new
clip's effect at a new site (``logit_sd``, ``scale_sd``: tau_s and tau combined, omega_s and omega), the spread of
clips within a site (``clip_logit_sd`` tau, ``clip_scale_sd`` omega), and the posteriors of the sites it has seen
(``PlaceEffect``, clip spread not included). ``place_sites`` draws the effects as Pyro
sample sites in a ``places`` plate (``osp_model(place=...)``, ``inference.fit.place``). ``at_place`` gives the
model's own class table at one place as ordinary ``OSPParams`` fields, integrating over the place effect: at an
unseen place over the population (so the table is wider where places differ), at a seen one over its posterior.
An unseen place is centred on the sites' mean effect (``Population.log_scale``, ``log_past_scale``, ``log_noise``; the
base logits carry delta's). The logit shift is integrated exactly per window (the class prior of one window is E[softmax(logit pi + delta)],
by a fixed-seed antithetic Monte Carlo average), the scale effect by Gauss-Hermite quadrature (``NODES`` points): class
(c, k) has free-step sd f_c exp(m + sqrt(2) s x_k) and prior weight w_k / sqrt(pi). A place's zeta enters at its
posterior mean (``sigma_v exp(zeta)``; an unseen place's at the sites' mean: integrating it would triple the classes
again, so its spread does not widen the predictive). xi's table is at its mean (``sigma_x exp(xi)``), and the place
records xi's spread (``noise_sd``: an unseen place's the population's, a seen one's its posterior and the clips'
spread) with ``NOISE_NODES``: ``noise_nodes`` gives the Gauss-Hermite nodes of sigma_x over it, which the sampler
mixes (``inference.sampling.noise``; sigma_x is one number of a parameter set) with the population's weights, or
(``NOISE_EVIDENCE``) each window's posterior weights by its observed evidence.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np
import pyro
import pyro.distributions as dist
import torch
from torch import Tensor

from .params import OSPParams

NODES = 3                 # Gauss-Hermite points over a place's log scale effect
NOISE_NODES = 5           # Gauss-Hermite points over its log noise effect xi (the sampler's mixture over sigma_x)
# The mixture's node weights: the population's (False: xi's likelihood from the observed window is cut, Plummer 2015)
# or each window's posterior by its observed evidence (True). On the training clips themselves the observed
# evidence puts sigma_x at 0.5-0.7 x the fitted one (the composite predictive likelihood fits it; DUT's tracks are
# smoother at 0.1 s than iid noise): weighted by it, the predictive there was far too wide.
NOISE_EVIDENCE = False
DRAWS = 1 << 15           # Monte Carlo draws of the logit shift, in antithetic pairs (fixed seed: the table is a
                          # function of its inputs)


@dataclass(frozen=True)
class PlaceEffect:
    """The posterior of one place's effect (mean-field normal: ``inference.fit.place``)."""
    logits: tuple[float, ...]         # posterior mean of delta [J]
    logits_sd: tuple[float, ...]      # posterior sd of delta [J]
    log_scale: float                  # posterior mean of eta
    log_scale_sd: float               # posterior sd of eta
    windows: int = 0                  # pedestrian-windows it was fitted on
    log_past_scale: float = 0.0       # posterior mean of zeta (the observed-window sds' log factor)
    log_past_scale_sd: float = 0.0
    log_noise: float = 0.0            # posterior mean of xi (the observation noise sigma_x's log factor)
    log_noise_sd: float = 0.0


@dataclass(frozen=True)
class Population:
    """The population of places: the base class table, the spread of the place effects and the places seen."""
    velocity_scales: tuple[float, ...]    # s_c (observed window), as OSPParams.velocity_scales
    future_scales: tuple[float, ...]      # f_c (free steps) at eta = 0
    logits: tuple[float, ...]             # logit pi_c at delta = 0 (no vehicle ahead)
    ahead_logits: tuple[float, ...]       # logit pi_c(ahead) at delta = 0 (empty: one table)
    logit_sd: float                       # sd of a new clip's delta at a new site: sqrt(E tau_s^2 + tau^2)
    scale_sd: float                       # sd of its eta: sqrt(E omega_s^2 + omega^2)
    clip_logit_sd: float = 0.0            # tau: clips around their site
    clip_scale_sd: float = 0.0            # omega
    places: dict = field(default_factory=dict)   # site -> PlaceEffect of the sites seen
    past_scale_sd: float = 0.0            # sd of a new clip's zeta at a new site (site and clip spread combined)
    clip_past_scale_sd: float = 0.0       # its clips' spread
    noise_sd: float = 0.0                 # sd of a new clip's xi at a new site
    clip_noise_sd: float = 0.0            # its clips' spread
    # the sites' mean effect (eta, zeta, xi): where a new site is centred (the base logits carry delta's mean)
    log_scale: float = 0.0
    log_past_scale: float = 0.0
    log_noise: float = 0.0

    @property
    def n_classes(self) -> int:
        return len(self.logits)

    @property
    def n_logits(self) -> int:
        """Entries of delta: one shift per class of each prior table (pi, and pi(ahead) if there is one)."""
        return self.n_classes * (2 if self.ahead_logits else 1)

    def to_dict(self) -> dict:
        """The JSON form (lists, not tuples: a file read back compares equal)."""
        d = asdict(self)
        d["places"] = {k: asdict(v) if isinstance(v, PlaceEffect) else dict(v) for k, v in self.places.items()}
        return json.loads(json.dumps(d))

    @classmethod
    def from_dict(cls, d: dict) -> Population:
        d = dict(d)
        try:
            places = {str(k): PlaceEffect(**{**v, "logits": tuple(v["logits"]), "logits_sd": tuple(v["logits_sd"])})
                      for k, v in dict(d.pop("places", {})).items()}
            pop = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}, places=places)
        except (TypeError, KeyError) as e:
            raise ValueError(f"invalid population in the parameters ({e}); expected the fields of "
                             f"osp_pyro.place.Population") from None
        J = pop.n_classes
        if J < 1 or len(pop.velocity_scales) != J or len(pop.future_scales) != J or len(pop.ahead_logits) not in (0, J):
            raise ValueError(f"invalid population: velocity_scales, future_scales, logits (and ahead_logits) need one "
                             f"entry per scale class, got {len(pop.velocity_scales)}, {len(pop.future_scales)}, {J}, "
                             f"{len(pop.ahead_logits)}")
        sds = (pop.logit_sd, pop.scale_sd, pop.clip_logit_sd, pop.clip_scale_sd, pop.past_scale_sd,
               pop.clip_past_scale_sd, pop.noise_sd, pop.clip_noise_sd)
        if not all(isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in sds):
            raise ValueError(f"invalid population: the spreads (logit_sd, scale_sd, past_scale_sd, noise_sd and their "
                             f"clip_ forms) must be finite and >= 0, got {sds}")
        return pop


def population_of(params: OSPParams) -> Population | None:
    """The parameters' population (None for a file fitted without the place level)."""
    return Population.from_dict(params.population) if params.population else None


def place_sites(pop: Population, n_places: int, dtype=torch.float64, logit_sd: Tensor | None = None,
                scale_sd: Tensor | None = None, past_sd: Tensor | None = None,
                loc: tuple[Tensor, ...] | None = None, name: str = "place",
                noise_sd: Tensor | None = None) -> tuple[Tensor, ...]:
    """Sample sites ``{name}_logits`` [*, P, n_logits] (delta), ``{name}_scale`` [*, P] (eta) and ``{name}_past``
    [*, P] (zeta) in a ``{name}s`` plate: N(loc, sd^2) with ``loc`` (default 0) and the sds ``logit_sd``,
    ``scale_sd``, ``past_sd`` (tensors, e.g. ``pyro.param``; default the population's: a new clip at a new site).
    With ``noise_sd`` also ``{name}_noise`` [*, P] (xi, the log factor on sigma_x; ``loc[3]``), returned fourth."""
    sd = lambda given, default: torch.as_tensor(default if given is None else given, dtype=dtype).clamp_min(1e-6)  # noqa: E731
    zero = torch.zeros(n_places, dtype=dtype)
    if loc is None:
        loc = (torch.zeros(n_places, pop.n_logits, dtype=dtype), zero, zero, zero)
    with pyro.plate(f"{name}s", n_places, dim=-1):
        delta = pyro.sample(f"{name}_logits", dist.Normal(loc[0], sd(logit_sd, pop.logit_sd)).to_event(1))
        eta = pyro.sample(f"{name}_scale", dist.Normal(loc[1], sd(scale_sd, pop.scale_sd)))
        zeta = pyro.sample(f"{name}_past", dist.Normal(loc[2], sd(past_sd, pop.past_scale_sd)))
        if noise_sd is None:
            return delta, eta, zeta
        xi = pyro.sample(f"{name}_noise", dist.Normal(loc[3] if len(loc) > 3 else zero, sd(noise_sd, pop.noise_sd)))
    return delta, eta, zeta, xi


def class_logits(pop: Population, delta: Tensor, ahead: Tensor | None = None, dtype=torch.float64,
                 logits: Tensor | None = None, ahead_logits: Tensor | None = None) -> Tensor:
    """[*, B, J] logits of p(c | window, place): logit pi(a) + delta(a) (``delta`` [*, B, n_logits], ``ahead`` [B]
    bool; ``logits``, ``ahead_logits``: tensors overriding the population's base, e.g. ``pyro.param``)."""
    J = pop.n_classes
    base = torch.tensor(pop.logits, dtype=dtype) if logits is None else logits
    out = base + delta[..., :J]
    if pop.ahead_logits:
        ahead_base = torch.tensor(pop.ahead_logits, dtype=dtype) if ahead_logits is None else ahead_logits
        if ahead is not None:
            out = torch.where(ahead[..., None], ahead_base + delta[..., J:], out)
    return out


def _mean_softmax(logits: tuple[float, ...], sd) -> tuple[float, ...]:
    """E[softmax(logits + delta)], delta ~ N(0, diag sd^2): a fixed-seed Monte Carlo average over ``DRAWS`` draws."""
    g = torch.Generator().manual_seed(0)
    z = torch.randn(DRAWS // 2, len(logits), generator=g, dtype=torch.float64)
    z = torch.cat([z, -z])
    p = torch.softmax(torch.tensor(logits, dtype=torch.float64) + z * torch.as_tensor(sd, dtype=torch.float64), -1)
    p = p.mean(0)
    return tuple(float(x) for x in p / p.sum())


def pop_sigma_v(params: OSPParams) -> float:
    """The population's sigma_v (the parameters' own, unless ``at_place`` moved it by a place's zeta)."""
    eff = (params.place or {}).get("effect") or {}
    return params.sigma_v / math.exp(eff.get("log_past_scale", 0.0))


def pop_sigma_x(params: OSPParams) -> float:
    """The population's sigma_x (the parameters' own, unless ``at_place`` moved it by a place's xi)."""
    eff = (params.place or {}).get("effect") or {}
    return params.sigma_x / math.exp(eff.get("log_noise", 0.0))


def at_place(params: OSPParams, site: str | None = None, effect: PlaceEffect | None = None) -> OSPParams:
    """``params`` with the class table (s, f, pi, pi(ahead)) of a new clip at one place, integrated over its effect:
    around ``effect`` (a site's posterior) if given, else the posterior of ``site`` if the population has seen it
    (with the clips' spread around it), else the population prior (an unseen place). ``params.place`` records which."""
    pop = population_of(params)
    if pop is None:
        raise ValueError("these parameters have no population (fitted without the place level, or an older file): "
                         "fit them again with `osp-pyro fit`")
    if effect is None and site is not None:
        effect = pop.places.get(site)
    seen = effect is not None
    if effect is None:      # a new site: around the sites' mean effect, with the population's spread
        effect = PlaceEffect((0.0,) * pop.n_logits, (pop.logit_sd,) * pop.n_logits, pop.log_scale, pop.scale_sd, 0,
                             pop.log_past_scale, pop.past_scale_sd, pop.log_noise, pop.noise_sd)
        logit_sd, s, noise_sd = effect.logits_sd, effect.log_scale_sd, effect.log_noise_sd
    else:                   # a new clip at a seen site: its posterior and the clips' spread around it
        logit_sd = tuple(math.hypot(x, pop.clip_logit_sd) for x in effect.logits_sd)
        s = math.hypot(effect.log_scale_sd, pop.clip_scale_sd)
        noise_sd = math.hypot(effect.log_noise_sd, pop.clip_noise_sd)
    J = pop.n_classes
    mean_logits, m, zeta, xi = effect.logits, effect.log_scale, effect.log_past_scale, effect.log_noise
    x, w = np.polynomial.hermite.hermgauss(NODES)
    w = w / w.sum()
    factors = [math.exp(m + math.sqrt(2.0) * s * xk) for xk in x]
    shifted = lambda base, k: _mean_softmax(tuple(b + d for b, d in zip(base, mean_logits[k * J:(k + 1) * J])),  # noqa: E731
                                            logit_sd[k * J:(k + 1) * J])
    expand = lambda probs: tuple(float(p * wk) for p in probs for wk in w)                          # noqa: E731
    # s_c sigma_v exp(zeta) while observed: sigma_v carries exp(zeta), so the free-step factors divide it out
    sigma_v = pop_sigma_v(params) * math.exp(zeta)
    # each class's transient (an absolute m/s scale and a decay, not a factor of sigma_v) holds at all its nodes
    per_node = lambda values: tuple(v for v in values for _ in w) if len(values) == J else values  # noqa: E731
    return params.replace(
        class_transient_scales=per_node(params.class_transient_scales),
        class_transient_rhos=per_node(params.class_transient_rhos),
        class_transient_free_rhos=per_node(params.class_transient_free_rhos),
        sigma_v=sigma_v, sigma_x=pop_sigma_x(params) * math.exp(xi),
        velocity_scales=tuple(s_c for s_c in pop.velocity_scales for _ in w),
        future_scales=tuple(f_c * fk / math.exp(zeta) for f_c in pop.future_scales for fk in factors),
        scale_probs=expand(shifted(pop.logits, 0)),
        ahead_scale_probs=expand(shifted(pop.ahead_logits, 1)) if pop.ahead_logits else (),
        place=json.loads(json.dumps({"site": site, "seen": seen, "nodes": NODES, "effect": asdict(effect),
                                     "noise_nodes": NOISE_NODES, "noise_sd": noise_sd,
                                     "noise_evidence": NOISE_EVIDENCE})))


def for_sites(params: OSPParams, sites) -> OSPParams:
    """The parameters that predict windows at ``sites`` (their ``Windows.sites``): ``params`` themselves unless they
    hold a population and are at no place (the default fit's file), and then their own table where the population
    has seen every site (the places they were fitted on) and ``at_place``'s unseen-place table where it has seen
    none (named by the site if there is one); windows at both kinds of site at once are an error (predict them
    apart). A file already at a place (adapted, or an unseen place's) is its place's table everywhere."""
    pop = population_of(params)
    if pop is None or params.place:
        return params
    names = sorted({str(s) for s in sites})
    unseen = [s for s in names if s not in pop.places]
    if not unseen:
        return params
    if len(unseen) < len(names):
        raise ValueError(f"the data's sites {[s for s in names if s in pop.places]} were seen by the parameters' "
                         f"population and {unseen} were not: predict the two kinds of place separately")
    return at_place(params, unseen[0] if len(unseen) == 1 else None)


def around_table(params: OSPParams, logit_sd: float, scale_sd: float) -> OSPParams:
    """``params`` with the class table of a new clip whose effects are N(0, ``logit_sd``^2) on every class logit
    (both prior tables) and N(0, ``scale_sd``^2) on the log free-step sds around ``params``' own table (a place's
    refitted table: ``inference.fit.place.refit_place``), integrated as ``at_place`` integrates a place's effect:
    the logits by ``_mean_softmax``, the scale by Gauss-Hermite (``NODES`` points, each class's transient at all its
    nodes). ``params.place`` records the spreads (``clip_logit_sd``, ``clip_scale_sd``, ``clip_nodes``)."""
    J = len(params.velocity_scales)
    x, w = np.polynomial.hermite.hermgauss(NODES)
    w = w / w.sum()
    factors = [math.exp(math.sqrt(2.0) * scale_sd * xk) for xk in x]
    logit = lambda probs: tuple(math.log(max(p, 1e-300)) for p in probs)                      # noqa: E731
    mixed = lambda probs: _mean_softmax(logit(probs), (logit_sd,) * J) if logit_sd > 0 else probs  # noqa: E731
    expand = lambda probs: tuple(float(p * wk) for p in probs for wk in w)                      # noqa: E731
    per_node = lambda values: tuple(v for v in values for _ in w) if len(values) == J else values  # noqa: E731
    free = params.future_scales or params.velocity_scales     # tied classes: the free-step sd is the observed one
    return params.replace(
        class_transient_scales=per_node(params.class_transient_scales),
        class_transient_rhos=per_node(params.class_transient_rhos),
        class_transient_free_rhos=per_node(params.class_transient_free_rhos),
        transient_along=per_node(params.transient_along),
        velocity_scales=tuple(s_c for s_c in params.velocity_scales for _ in w),
        future_scales=tuple(f_c * fk for f_c in free for fk in factors),
        scale_probs=expand(mixed(params.scale_probs)),
        ahead_scale_probs=expand(mixed(params.ahead_scale_probs)) if params.ahead_scale_probs else (),
        place={**(params.place or {}), "clip_nodes": NODES, "clip_logit_sd": float(logit_sd),
               "clip_scale_sd": float(scale_sd)})


def new_clip_noise_sd(pop: Population, clip_windows) -> float:
    """sd of a new clip's xi at a place whose sigma_x was fitted on clips with ``clip_windows`` windows each:
    sqrt(omega_x^2 + omega_x^2 sum_k n_k^2 / (sum_k n_k)^2), omega_x the clips' spread (``clip_noise_sd``). The
    fit weighs every window alike, so the place's sigma_x is the window-weighted mean of its clips' (each the place's
    plus a clip effect), known to that second term; the new clip adds its own effect."""
    n = np.asarray([float(k) for k in clip_windows if k > 0])
    if len(n) == 0:
        raise ValueError("new_clip_noise_sd: no clip with a window")
    return pop.clip_noise_sd * math.sqrt(1.0 + float((n ** 2).sum() / n.sum() ** 2))


def noise_nodes(params: OSPParams) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(sigma_x of each node, its prior weight): Gauss-Hermite nodes of ``sigma_x exp(x)``, x ~ N(0, noise_sd^2),
    over the place's xi spread (``params.place``: ``noise_nodes`` points, ``noise_sd``; ``at_place``); one node,
    ``params.sigma_x`` itself, without a spread or for parameters not at a place."""
    place = params.place or {}
    n, sd = int(place.get("noise_nodes", 1)), float(place.get("noise_sd", 0.0))
    if n <= 1 or not sd > 0:
        return (params.sigma_x,), (1.0,)
    x, w = np.polynomial.hermite.hermgauss(n)
    return (tuple(params.sigma_x * math.exp(math.sqrt(2.0) * sd * float(xk)) for xk in x),
            tuple(float(wk) for wk in w / w.sum()))


def at_noise_node(params: OSPParams, sigma_x: float) -> OSPParams:
    """``params`` at one node of ``noise_nodes``: observation noise ``sigma_x``, a place of one node (so that
    ``pop_sigma_x`` still finds the population's)."""
    place = dict(params.place or {})
    eff = dict(place.get("effect") or {})
    eff["log_noise"] = eff.get("log_noise", 0.0) + math.log(sigma_x / params.sigma_x)
    return params.replace(sigma_x=sigma_x, place={**place, "effect": eff, "noise_nodes": 1})
