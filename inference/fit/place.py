"""The place level fitted: the population of places by Pyro SVI, and adaptation to a new place with the population fixed.

Both maximise the ELBO of one Pyro model, ``place_model``: site effects, clip effects around them (``osp_pyro.place``:
delta, eta, zeta, each in its plate, from ``place_sites``) with a mean-field normal guide (``AutoNormal``) over them,
and each window's composite predictive likelihood at 1..5 s under q = 1 (the likelihood ``inference.fit.scales``
fits the classes on) as a ``pyro.factor``, with its class prior and sds those of its clip. ``PlaceData`` rotates
each window's observed velocities once into the eigenbasis of the random walk's min(i, j) covariance, so that the
evidence, the predictive mean and variance of every class at every place are matrix products
(``PlaceData.observed_terms``); eta only adds ``(dt f_c exp(eta) sigma_v)^2 Q_h`` to a variance
(``Q_h = sum_{j<h} j^2``, or with damped free steps the damped deviation's ``osp_pyro.model.free_step_variance``:
free increments are independent of the observed steps).

``fit_population`` (the training clips, after the route's scale classes; ``fit_route(places=True)``, the default
``osp-pyro fit``):
the base logits and the clips' spread of each effect (delta, eta, zeta and xi, the log factor on sigma_x) are
``pyro.param`` (type-II maximum likelihood over the training clips: clips are the sub-places the data has many of); the
site effects have a weak N(0, SITE_EFFECT_PRIOR^2) prior. The sites' spread is then the posterior mean of tau_s^2
under tau_s ~ HalfNormal(the clips' spread) given the fitted site effects (``site_spread``), times (1 + 1/S) for a new
site's effect around S sites' mean: with one site (cv:scene) a new site is taken to differ from it as a clip does, the
only spread the training data shows; no spread is set by hand. A new site is centred on the sites' mean effect
(``Population.log_scale`` .., the base logits plus the sites' mean shift). The returned parameters keep the route's
own table (for the places they were fitted on) and hold the population with the sites' posteriors, from which
``osp_pyro.place.at_place`` gives an unseen place's table (``osp_pyro.place.for_sites`` picks which).

``adapt`` (a new place's tracks, one new site): by default (``ADAPT_REFIT``) the place's own class table, fitted
on its tracks by ``inference.fit.scales`` (``refit_place``: a place's sigma_x, walk sds and class prior all differ,
and a few minutes of tracks pin them down), u and beta the population's, the vehicle-ahead rule chosen on the
place's tracks as the file's fit chose its own (``fitted_rule_choice``, ``ADAPT_RULE_AS_FITTED``); with ``refit=False`` only the place's
effects (delta, eta, zeta, xi), the population fixed: its site effect and its clips' around it are fitted, and
the returned parameters hold that site's table for a new clip there. The refit's table is for a new clip there too:
its sigma_x is integrated over the clips' spread around the place's (``osp_pyro.place.new_clip_noise_sd``, the
sampler's mixture over sigma_x nodes), since clips of one place differ in sigma_x as much as places do. Either is an
ordinary parameter file.
A window's composite likelihood counts once (its H horizons share a weight 1/H).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyro
import pyro.distributions as dist
import torch
from pyro.infer import SVI, Trace_ELBO
from pyro.infer.autoguide import AutoNormal
from torch import Tensor

from inference.fit.scales import HORIZON_STEPS, RULE_CHOICES, displacement_map, window_data
from inference.kalman import class_covariance
from inference.util.threads import torch_threads
from osp_pyro.data import DataError, Windows, make_windows
from osp_pyro.geometry import vehicle_ahead
from osp_pyro.model import free_step_variance, transient_covariance
from osp_pyro.params import OSPParams
from osp_pyro.place import (
    NOISE_EVIDENCE,
    NOISE_NODES,
    PlaceEffect,
    Population,
    around_table,
    at_place,
    class_logits,
    new_clip_noise_sd,
    place_sites,
    population_of,
)

SITE_EFFECT_PRIOR = 3.0    # a weak N(0, 3^2) on each site's effects in the population fit: keeps them proper, no spread
POPULATION_ITERS = 200
ADAPT_ITERS = 120
# adapt's default: the place's own class table (True: ``refit_place``) or only its effect on the population's (False);
# under cv:scene-adapt on DUT the refit was measured the better calibrated of the two
ADAPT_REFIT = True
# the key of the adapt options a fit asks for (``clip_spread``, ``ahead_rule``: ``refit_place``'s): written to the
# file's ``extra`` only when some is on (a default fit's file is unchanged)
ADAPT_OPTIONS = "adapt_options"
PLACE_EVERY = 16           # every n-th window of the place for its clips' spread (as the population fit's default)
# adapt's refit chooses the place's vehicle-ahead rule as the file's fit chose its own (``fitted_rule_choice``: by the
# lower training loss, on the place's tracks) instead of keeping the rule chosen on the population's clips: the rule
# is part of the class prior table that the refit fits at the place (False: the file's rule kept, as before)
ADAPT_RULE_AS_FITTED = True


class PlaceData:
    """The windows' data for the composite likelihood (module docstring); ``place`` [B] long, ``ahead`` [B] bool."""

    def __init__(self, windows: Windows, params: OSPParams, pop: Population, place: Tensor,
                 horizons=HORIZON_STEPS):
        from osp_pyro.model import V0_SCALE
        from osp_pyro.place import pop_sigma_v, pop_sigma_x
        self.y, self.z = window_data(windows, horizons)                            # [B, m, 2], [B, H, 2]
        B, m = self.y.shape[:2]
        # K = V0^2 11' + s^2 M + r^2 I with M = min(i, j) = U diag(lam) U': rotate once, then every K^-1 is a
        # diagonal plus a rank-one (Sherman-Morrison) correction, for any s, in matrix products over the windows.
        i = torch.arange(m, dtype=torch.float64)
        self.lam, U = torch.linalg.eigh(torch.minimum(i[:, None], i[None, :]))
        yh = torch.einsum("mk,bmc->bkc", U, self.y)                                 # [B, m, 2] U'y per axis
        self.uh, self.ih = U.sum(0), U.T @ i                                        # U'1, U'i [m]
        self.yy = yh.square().sum(-1)                                               # [B, m]
        self.yu = yh * self.uh[:, None]                                             # [B, m, 2]
        self.yi = yh * self.ih[:, None]
        self.v0, self.m = V0_SCALE ** 2, m
        self.obs_var = (pop_sigma_x(params) / params.dt) ** 2
        self.h = torch.tensor(horizons, dtype=torch.float64) * params.dt              # [H] h dt
        h = torch.tensor(horizons, dtype=torch.float64)
        # the free steps' variance per unit sd: the walk's sum_{j<h} j^2, or the damped deviation's (OSPParams.free_rho)
        self.q = free_step_variance(tuple(horizons), params.free_rho, params.dt) if params.damped else \
            params.dt ** 2 * (h - 1) * h * (2 * h - 1) / 6                             # [H]
        sigma_v = pop_sigma_v(params)
        # the classes pair P observed-window sds with the free-step ones (inference.fit.scales): the observed terms
        # are computed once per distinct sd [U] and given to its classes by ``self.of_class`` [J]
        scales, self.of_class = torch.unique(torch.tensor(pop.velocity_scales, dtype=torch.float64),
                                             return_inverse=True)
        self.past = scales * sigma_v                                                   # [U]
        self.transient = self._transients(params, pop)
        if self.transient is not None:     # distinct (observed-window sd, transient) triples instead; and y y' [B, m^2]
            keys = torch.stack([torch.tensor(pop.velocity_scales, dtype=torch.float64), *self.transient], -1)
            keys, self.of_class = torch.unique(keys, dim=0, return_inverse=True)      # [U, 3]
            self.past, self.transient = keys[:, 0] * sigma_v, tuple(keys[:, k] for k in range(1, keys.shape[1]))
            # the windows in place order, so that each place's terms are one matrix product over its own windows
            order = torch.argsort(place, stable=True)
            self.unsort = torch.argsort(order)
            self.y_sorted = self.y[order]
            self.outer = torch.einsum("bic,bjc->bij", self.y_sorted, self.y_sorted).reshape(B, m * m)
            ends = torch.bincount(place).cumsum(0).tolist()
            self.segments = [(k, a, b) for k, (a, b) in enumerate(zip([0] + ends[:-1], ends)) if b > a]
            self.dt, self.steps = params.dt, tuple(horizons)
        self.free = torch.tensor(pop.future_scales, dtype=torch.float64) * sigma_v     # [J]
        self.place, self.pop = place, pop
        self.ahead = None
        if pop.ahead_logits:
            pos, _, mask = windows.scenario_vehicles("cv")
            self.ahead = vehicle_ahead(windows.observed.double(), pos[windows.scene].double(), mask[windows.scene],
                                       params)
        self.weight = 1.0 / len(horizons)

    @staticmethod
    def _transients(params: OSPParams, pop: Population) -> tuple[Tensor, Tensor] | None:
        """The classes' transients (scales [J], rhos [J]; None without): absolute (m/s and a decay), so the place
        effects move the walk around them. The place's likelihood must hold them, or eta takes up their variance
        and an unseen place's table (``at_place`` keeps each class's transient) counts it twice."""
        if not params.has_transient:
            return None
        scales, rhos = params.transients
        step = len(scales) // pop.n_classes          # parameters at a place: each class's transient at its nodes
        # with its own decay on the free steps, a third: (scales, rhos, free-step rhos)
        values = (scales, rhos, params.free_transient_rhos) if params.free_transient_decay else (scales, rhos)
        return tuple(torch.tensor(a[::step], dtype=torch.float64) for a in values)

    def __len__(self) -> int:
        return len(self.place)

    def observed_terms(self, zeta: Tensor, xi: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """(log evidence [B, J], squared distance of each horizon's truth from the class mean [B, J, H], predictive
        variance without the free steps [B, J, H]) with place k's observed-window sds s_c sigma_v exp(zeta_k) and
        observation noise sigma_x exp(xi_k) (``xi`` [P], default 0).

        Without free innovations z_h = h dt v_m (v_m one step past the last observed velocity), so with
        K = V0^2 + s^2 min(i, j) + r^2 I and c_i = V0^2 + s^2 i: mean h dt c' K^-1 y, variance (h dt)^2
        (V0^2 + s^2 m - c' K^-1 c); K^-1 = D^-1 - V0^2 D^-1 u u' D^-1 / (1 + V0^2 u' D^-1 u) in U's basis.
        With the classes' transients the same terms by dense Gaussian conditioning (``_transient_terms``)."""
        if self.transient is not None:
            return self._transient_terms(zeta, xi)
        s2 = (self.past * zeta.exp()[:, None]).square()                           # [P, U] (J below: of_class)
        r2 = self.obs_var * (torch.zeros_like(zeta) if xi is None else 2 * xi).exp()   # [P]
        inv = 1.0 / (s2[..., None] * self.lam + r2[:, None, None])                 # [P, U, m] D^-1
        a = 1.0 + self.v0 * (inv * self.uh.square()).sum(-1)                       # [P, U]
        logdet = -inv.log().sum(-1) + a.log()
        ci = (inv * self.uh * self.ih).sum(-1)                                     # u' D^-1 i
        ii = (inv * self.ih.square()).sum(-1)                                      # i' D^-1 i
        uu = (inv * self.uh.square()).sum(-1)
        # c' K^-1 c with c = V0^2 u + s^2 i (rotated)
        cc = (self.v0 ** 2 * uu + 2 * self.v0 * s2 * ci + s2.square() * ii
              - self.v0 * (self.v0 * uu + s2 * ci).square() / a)                  # [P, U]
        var_vm = self.v0 + s2 * self.m - cc                                        # [P, U]
        invw = inv[self.place]                                                     # [B, U, m]
        yu = torch.einsum("bmc,bjm->bjc", self.yu, invw)                          # [B, U, 2] u' D^-1 y
        yi = torch.einsum("bmc,bjm->bjc", self.yi, invw)                          # i' D^-1 y
        p = self.place
        quad = torch.einsum("bm,bjm->bj", self.yy, invw) - self.v0 * yu.square().sum(-1) / a[p]
        ev = -0.5 * quad - logdet[p] - self.m * math.log(2 * math.pi)
        cy = self.v0 * yu + s2[p][..., None] * yi                                  # c' D^-1 y
        mu = cy - self.v0 * (self.v0 * uu[p] + s2[p] * ci[p])[..., None] * yu / a[p][..., None]   # [B, U, 2]
        d2 = (self.z[:, None] - self.h[None, None, :, None] * mu[:, :, None]).square().sum(-1)
        var0 = self.h.square() * var_vm[p][..., None]                              # [B, U, H]
        c = self.of_class
        return ev[:, c], d2[:, c], var0[:, c]

    def _transient_terms(self, zeta: Tensor, xi: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """``observed_terms`` with the transients: their AR(1) covariance is not diagonal in the walk's eigenbasis,
        so each (place, triple) conditions on the m x m covariance of y (``inference.fit.scales.predictive``'s
        algebra without the free steps, whose innovations are independent of y and of the transient)."""
        m = self.m
        n_v = m + max(self.steps)
        A = displacement_map(m, self.steps, self.dt)                                  # [H, n_v]
        s = self.past * zeta.exp()[:, None]                                           # [P, U]
        r2 = self.obs_var * (torch.zeros_like(zeta) if xi is None else 2 * xi).exp()   # [P]
        C = (class_covariance(n_v, s[..., None, None], torch.zeros(()), switch=m)
             + transient_covariance(n_v, *(t[:, None, None] for t in self.transient[:2]), m,
                                    self.transient[2][:, None, None] if len(self.transient) > 2 else None))
        L = torch.linalg.cholesky(C[..., :m, :m] + r2[:, None, None, None] * torch.eye(m, dtype=torch.float64))
        Czy = A @ C[..., :m]                                                          # [P, U, H, m]
        G = torch.cholesky_solve(Czy.transpose(-1, -2), L).transpose(-1, -2)         # [P, U, H, m]
        var0 = torch.diagonal(A @ C @ A.T, dim1=-2, dim2=-1) - (G * Czy).sum(-1)     # [P, U, H]
        inv = torch.cholesky_inverse(L).flatten(-2)                                   # [P, U, m^2]
        logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)          # [P, U], per axis
        quad = torch.cat([self.outer[a:b] @ inv[k].T for k, a, b in self.segments])[self.unsort]       # [B, U]
        mean = torch.cat([torch.einsum("uhm,bmc->buhc", G[k], self.y_sorted[a:b])
                          for k, a, b in self.segments])[self.unsort]                  # [B, U, H, 2]
        p = self.place
        ev = -0.5 * quad - logdet[p] - m * math.log(2 * math.pi)
        d2 = (self.z[:, None] - mean).square().sum(-1)                                # [B, U, H]
        c = self.of_class
        return ev[:, c], d2[:, c], var0[p][:, c]

    def nll(self, logits: Tensor, ahead_logits: Tensor | None, delta: Tensor, eta: Tensor, zeta: Tensor,
            xi: Tensor | None = None) -> Tensor:
        """[B] -sum_h log p(z_h | y, place): ``delta`` [P, n_logits], ``eta``, ``zeta``, ``xi`` [P] of the places."""
        ev, d2, var0 = self.observed_terms(zeta, xi)
        log_pi = torch.log_softmax(class_logits(self.pop, delta[self.place], self.ahead, logits=logits,
                                                ahead_logits=ahead_logits), -1)    # [B, J]
        lpc = ev + log_pi
        lpc = lpc - lpc.logsumexp(-1, keepdim=True)
        free = self.free * eta[self.place, None].exp()                              # [B, J]
        var = var0 + free[..., None].square() * self.q                               # [B, J, H]
        lg = -0.5 * d2 / var - torch.log(2 * math.pi * var)
        return -torch.logsumexp(lpc[..., None] + lg, 1).sum(-1)


def place_model(data: PlaceData, pop: Population, n_sites: int, site_of_clip: Tensor, learn: bool) -> None:
    """Site effects, clip effects around them, and every window's composite likelihood (``osp_pyro.place``).
    ``learn``: the base logits and the clips' spread are ``pyro.param`` and the site effects have the weak prior
    N(0, SITE_EFFECT_PRIOR^2) (population fit; their spread follows by ``site_spread``); else all fixed at ``pop``
    (adaptation: the new site's prior is the population's, centred on the sites' mean)."""
    d = torch.float64
    positive = dist.constraints.positive
    full = lambda x: torch.full((n_sites,), float(x), dtype=d)               # noqa: E731
    if learn:
        clip_sd = tuple(pyro.param(f"clip_{k}_sd", torch.tensor(x, dtype=d), constraint=positive)
                        for k, x in (("logit", 0.2), ("scale", 0.1), ("past", 0.1), ("noise", 0.1)))
        site_sd = (torch.tensor(SITE_EFFECT_PRIOR, dtype=d),) * 4
        site_loc = (torch.zeros(n_sites, pop.n_logits, dtype=d), full(0.0), full(0.0), full(0.0))
        logits = pyro.param("logits", torch.tensor(pop.logits, dtype=d))
        ahead = pyro.param("ahead_logits", torch.tensor(pop.ahead_logits, dtype=d)) if pop.ahead_logits else None
    else:
        clip_sd = tuple(torch.tensor(x, dtype=d) for x in (pop.clip_logit_sd, pop.clip_scale_sd,
                                                            pop.clip_past_scale_sd, pop.clip_noise_sd))
        site_sd = tuple(torch.tensor(math.sqrt(max(t ** 2 - c ** 2, 0.0)), dtype=d) for t, c in
                        ((pop.logit_sd, pop.clip_logit_sd), (pop.scale_sd, pop.clip_scale_sd),
                         (pop.past_scale_sd, pop.clip_past_scale_sd), (pop.noise_sd, pop.clip_noise_sd)))
        site_loc = (torch.zeros(n_sites, pop.n_logits, dtype=d), full(pop.log_scale), full(pop.log_past_scale),
                    full(pop.log_noise))
        logits = torch.tensor(pop.logits, dtype=d)
        ahead = torch.tensor(pop.ahead_logits, dtype=d) if pop.ahead_logits else None
    d_s, e_s, z_s, x_s = place_sites(pop, n_sites, d, *site_sd[:3], loc=site_loc, name="site", noise_sd=site_sd[3])
    k = site_of_clip
    d_c, e_c, z_c, x_c = place_sites(pop, len(k), d, *clip_sd[:3], name="clip", noise_sd=clip_sd[3],
                                     loc=(d_s[..., k, :], e_s[..., k], z_s[..., k], x_s[..., k]))
    with pyro.plate("windows", len(data)):
        pyro.factor("composite", -data.weight * data.nll(logits, ahead, d_c, e_c, z_c, x_c))


def _svi(data: PlaceData, pop: Population, n_sites: int, site_of_clip: Tensor, learn: bool, iters: int, seed: int):
    """Run SVI; returns (guide, mean loss per window over the last 20 steps)."""
    pyro.clear_param_store()
    pyro.set_rng_seed(seed)
    model = lambda: place_model(data, pop, n_sites, site_of_clip, learn)        # noqa: E731
    guide = AutoNormal(model, init_scale=0.02)
    svi = SVI(model, guide, pyro.optim.ClippedAdam({"lr": 0.05, "lrd": 0.995}), Trace_ELBO())
    losses = []
    with torch_threads(1):      # small tensors: one thread measured 6x faster than two (bench adapt)
        for i in range(iters):
            try:
                losses.append(svi.step())
            except ValueError as e:      # Pyro's check of a distribution's arguments: the ELBO's steps diverged
                raise PlaceFitError(f"the place level's SVI diverged at step {i + 1} of {iters} on {len(data)} "
                                    f"windows ({str(e).splitlines()[0]})") from None
    return guide, float(np.mean(losses[-20:])) / len(data)


class PlaceFitError(ValueError):
    """The place level's SVI did not give finite values (e.g. a degenerate class table: noise-free tracks)."""


def _effect(guide, k: int, windows: int) -> PlaceEffect:
    """Site k's posterior (the guide's normal)."""
    loc, scale = guide.locs, guide.scales
    return PlaceEffect(tuple(float(x) for x in loc.site_logits[k].detach()),
                       tuple(float(x) for x in scale.site_logits[k].detach()),
                       float(loc.site_scale[k].detach()), float(scale.site_scale[k].detach()), int(windows),
                       float(loc.site_past[k].detach()), float(scale.site_past[k].detach()),
                       float(loc.site_noise[k].detach()), float(scale.site_noise[k].detach()))


def site_spread(effects: Tensor, prior_sd: float) -> float:
    """E[tau_s^2 | effects]: the sites' spread from their effects ``effects`` [S, D] (D per site), under
    tau_s ~ HalfNormal(prior_sd) and effects ~ N(mu, tau_s^2 I) around a free mean (the base is fitted: S - 1 sites'
    worth of spread), on a fine grid (exact up to the grid). One site: the prior, E = prior_sd^2."""
    S, D = effects.shape
    r2 = float((effects - effects.mean(0)).square().sum())
    tau = torch.linspace(1e-4, 6 * prior_sd, 6000, dtype=torch.float64)
    logp = -0.5 * (tau / prior_sd).square() - (S - 1) * D * tau.log() - r2 / (2 * tau.square())
    w = torch.softmax(logp, 0)
    return float((w * tau.square()).sum())


def _units(windows: Windows) -> tuple[np.ndarray, Tensor, Tensor]:
    """(site names, clip index of each window [B], site index of each clip [C])."""
    sites = windows.sites
    clips = windows.index["clip"].to_numpy().astype(str)
    names, site_idx = np.unique(sites, return_inverse=True)
    clip_names, clip_idx = np.unique(clips, return_inverse=True)
    site_of_clip = np.zeros(len(clip_names), dtype=np.int64)
    site_of_clip[clip_idx] = site_idx
    return names, torch.from_numpy(clip_idx.astype(np.int64)), torch.from_numpy(site_of_clip)


@dataclass
class PlaceFit:
    params: OSPParams      # with ``population``; class fields: the route's (fit_population) or the place's (adapt)
    seconds: float
    record: dict


def base_population(params: OSPParams) -> Population:
    """The population at zero spread around the route's fitted class table (the start of ``fit_population``)."""
    logit = lambda p: tuple(math.log(max(x, 1e-12)) for x in p)   # noqa: E731
    return Population(params.velocity_scales, params.free_scales, logit(params.scale_probs),
                      logit(params.ahead_scale_probs) if params.ahead_scale_probs else (), 0.0, 0.0)


def _windows(table: pd.DataFrame, params: OSPParams, every: int, what: str) -> Windows:
    try:
        windows = make_windows(table, min_vehicle_speed=params.min_vehicle_speed)
    except ValueError as e:
        raise DataError(f"{what}: {e}: no pedestrian track long enough (8 s) to learn a place from") from None
    params.check_dt(windows.dt, what)
    return windows.select(torch.arange(0, len(windows), max(1, int(every))))


def fit_population(table: pd.DataFrame, params: OSPParams, *, every: int = 16, iters: int = POPULATION_ITERS,
                   seed: int = 0) -> PlaceFit:
    """The population (base logits, the clips' spread, the sites' spread and effects) on the training ``table``;
    ``params``: the route's fit with its scale classes (J > 1). Returns ``params`` with the population (their own
    table kept: ``osp_pyro.place.for_sites`` picks an unseen place's)."""
    t0 = time.perf_counter()
    if params.n_scales < 2:
        raise ValueError("the place level acts on the scale classes: fit them first (scale_classes > 1)")
    if params.inline_scale_probs:   # the population has two prior tables (none / a vehicle ahead), not three
        raise PlaceFitError("the place level has no table for a vehicle along the walking line (inline_prior)")
    if params.heading_transient:    # its closed form (Places.observed_terms) has the isotropic transient only
        raise PlaceFitError("the place level has no heading-frame transient (transient_axes 'heading')")
    return population_of_windows(_windows(table, params, every, "the population's training data"), params,
                                 iters=iters, seed=seed, every=every, t0=t0)


def population_of_windows(windows: Windows, params: OSPParams, *, iters: int = POPULATION_ITERS, seed: int = 0,
                          every: int = 1, t0: float | None = None) -> PlaceFit:
    """``fit_population`` on evaluation windows (their ``sites`` and clips are the units)."""
    t0 = time.perf_counter() if t0 is None else t0
    start = base_population(params)
    names, clip, site_of_clip = _units(windows)
    data = PlaceData(windows, params, start, clip)
    guide, loss = _svi(data, start, len(names), site_of_clip, True, iters, seed)
    store = pyro.get_param_store()
    clip_sd = [float(store[f"clip_{k}_sd"].detach()) for k in ("logit", "scale", "past", "noise")]
    sites = windows.sites
    places = {str(n): _effect(guide, k, int((sites == n).sum())) for k, n in enumerate(names)}
    # A new site: its effect ~ N(mean, tau_s^2) around the sites' mean, which S sites know to tau_s^2 / S. tau_s's
    # prior scale is the clips' spread (a new site differs from those seen at least as their clips differ): with one
    # site that is all the data can say about how sites differ.
    grow = 1 + 1 / len(names)
    locs = guide.locs
    effects = (locs.site_logits.detach(), locs.site_scale.detach()[:, None], locs.site_past.detach()[:, None],
               locs.site_noise.detach()[:, None])
    total = [math.sqrt(site_spread(e, c) * grow + c ** 2) for e, c in zip(effects, clip_sd)]
    # the base logits carry the sites' mean shift (one site's shift and the base are the same thing)
    shift = effects[0].mean(0)
    base = torch.cat([store["logits"].detach()] + ([store["ahead_logits"].detach()] if start.ahead_logits else []))
    base = base + shift
    J = start.n_classes
    places = {n: PlaceEffect(**{**e.__dict__, "logits": tuple(x - float(m) for x, m in zip(e.logits, shift))})
              for n, e in places.items()}
    pop = Population(start.velocity_scales, start.future_scales, tuple(float(x) for x in base[:J]),
                     tuple(float(x) for x in base[J:]), total[0], total[1], clip_sd[0], clip_sd[1], places, total[2],
                     clip_sd[2], total[3], clip_sd[3], *(float(e.mean()) for e in effects[1:]))
    # the route's own table stays the file's (the places it was fitted on: osp_pyro.place.for_sites); the population
    # gives a new place's (at_place)
    fitted = params.replace(population=pop.to_dict(), place={})
    record = {"method": "Pyro SVI (AutoNormal over the site and clip effects and the sites' spread; base logits and "
                        "the clips' spread type-II ML)", "sites": len(names), "clips": len(site_of_clip),
              "windows": len(windows), "every": every, "iters": iters, "loss": loss,
              "logit_sd": pop.logit_sd, "scale_sd": pop.scale_sd, "past_scale_sd": pop.past_scale_sd,
              "noise_sd": pop.noise_sd, "clip_logit_sd": clip_sd[0], "clip_scale_sd": clip_sd[1],
              "clip_past_scale_sd": clip_sd[2], "clip_noise_sd": clip_sd[3], "log_scale": pop.log_scale,
              "log_past_scale": pop.log_past_scale, "log_noise": pop.log_noise,
              "seconds": round(time.perf_counter() - t0, 3)}
    return PlaceFit(fitted.replace(extra={**fitted.extra, "population_fit": record}), record["seconds"], record)


def adapt(params: OSPParams, table: pd.DataFrame, *, site: str | None = None, every: int = 8,
          iters: int = ADAPT_ITERS, seed: int = 0, refit: bool | None = None,
          clip_spread: bool | None = None, ahead_rule: str | None = None) -> PlaceFit:
    """``params`` at a new place learned from ``table`` (its tracks, all taken as one new site): the population
    fixed, only the place's posterior fitted (its effect and its clips' around it); ``site`` names it (default:
    the data's site if it has one, else "adapted"). ``refit`` (default ``ADAPT_REFIT``): the place's whole class
    table fitted on its tracks instead (``refit_place``); ``clip_spread`` (default: the file's fit option,
    ``adapt_clip_spread``, off unless fitted with it): the refitted table for a new clip there integrated over the
    spread of the place's clips around it (``refit_place``); ``ahead_rule`` (default: the file's fit option, else
    as the file's fit chose its rule, ``fitted_rule_choice`` with ``ADAPT_RULE_AS_FITTED``): the refit's vehicle
    context, e.g. ``"auto-scene"`` (``inference.fit.routes.class_step``: the rule of the lower training loss on the
    place's tracks)."""
    t0 = time.perf_counter()
    if population_of(params) is None:
        raise ValueError("adapt needs parameters with a population (the place level): these have none (an older "
                         "file, or fitted with --no-places); fit them again with `osp-pyro fit`")
    if ADAPT_REFIT if refit is None else refit:
        asked = dict(params.extra.get(ADAPT_OPTIONS, {}))         # the fit's adapt options (fit_route)
        spread = clip_spread if clip_spread is not None else bool(asked.pop("clip_spread", False))
        rule = ahead_rule if ahead_rule is not None else asked.pop(
            "ahead_rule", fitted_rule_choice(params) if ADAPT_RULE_AS_FITTED else None)
        return refit_place(params, table, site=site, every=every, t0=t0, clip_spread=spread, seed=seed,
                           ahead_rule=rule)
    return adapt_windows(_windows(table, params, every, "the adaptation data"), params, site=site, iters=iters,
                         seed=seed, every=every, t0=t0)


def fitted_rule_choice(params: OSPParams) -> str | None:
    """How the file's class step chose its vehicle-ahead rule (``inference.fit.scales.class_step``): ``"auto"`` or
    ``"auto-scene"`` when it fitted under every rule of that choice (``scales.RULE_CHOICES``) and kept the lower
    training loss (its record's ``ahead_rule_loss``), None when it was given one rule (kept at the place too)."""
    losses = set((params.extra.get("scale_classes") or {}).get("ahead_rule_loss") or ())
    return next((choice for choice, rules in RULE_CHOICES.items() if set(rules) == losses), None)


def adapt_windows(windows: Windows, params: OSPParams, *, site: str | None = None, iters: int = ADAPT_ITERS,
                  seed: int = 0, every: int = 1, t0: float | None = None) -> PlaceFit:
    """``adapt`` on evaluation windows."""
    t0 = time.perf_counter() if t0 is None else t0
    pop = population_of(params)
    sites = sorted(set(windows.sites))
    name = site or (sites[0] if len(sites) == 1 else "adapted")
    _, clip, site_of_clip = _units(windows)
    data = PlaceData(windows, params, pop, clip)
    guide, loss = _svi(data, pop, 1, torch.zeros_like(site_of_clip), False, iters, seed)
    pop = Population(**{**pop.__dict__, "places": {**pop.places, name: _effect(guide, 0, len(windows))}})
    out = at_place(params.replace(population=pop.to_dict()), name)
    record = {"site": name, "windows": len(windows), "every": every, "iters": iters, "loss": loss,
              "clips": sorted(set(windows.index["clip"])), "seconds": round(time.perf_counter() - t0, 3)}
    return PlaceFit(out.replace(extra={**out.extra, "adapt": record}), record["seconds"], record)


def refit_place(params: OSPParams, table: pd.DataFrame, *, site: str | None = None, every: int = 8,
                t0: float | None = None, clip_spread: bool = False, seed: int = 0,
                ahead_rule: str | None = None) -> PlaceFit:
    """The new place's own class table (sigma_v, sigma_x, s, f, pi, pi(ahead): ``inference.fit.scales``, the
    population's numbers of classes) fitted on its tracks alone, with the population's u and beta; the population
    kept, and the place's sigma_v, sigma_x recorded as its effect (``pop_sigma_v`` / ``pop_sigma_x`` find the
    population's again). ``clip_spread``: the table for a new clip there integrated over the spread of the place's
    clips around it (``place_clip_spread``; ``osp_pyro.place.around_table``): the refit is the place's clips'
    average, and a new clip differs from it as they differ from one another. ``ahead_rule`` (None: the file's): the
    class prior's vehicle context, chosen as the route's class step chooses it (``inference.fit.routes.class_step``;
    ``"auto-scene"``: the rule of the lower training loss on the place's own tracks, the scene rule among them)."""
    from inference.fit.scales import class_step
    from osp_pyro.place import pop_sigma_v, pop_sigma_x
    t0 = time.perf_counter() if t0 is None else t0
    pop = population_of(params)
    P = len(set(pop.velocity_scales))
    start = params.single_walk().replace(sigma_v=pop_sigma_v(params), sigma_x=pop_sigma_x(params))
    windows = _windows(table, params, 1, "the adaptation data")
    # the file's transient form (and its preferred-speed drift) is part of its class table: refitted at the place
    # too (else silently dropped, or kept unfitted)
    transient = "class" if params.class_transient_scales else params.transient_scale > 0
    with torch_threads(1):      # many small operations: one thread, as the route's scale step (fit.routes)
        sf = class_step(table, start, pop.n_classes // P, ahead_rule, every=every, past_classes=P,
                               ahead_prior=bool(pop.ahead_logits), transient=transient, damped=params.damped,
                               preferred=params.drifting, free_decay=params.free_transient_decay)
    sites = sorted(set(windows.sites))
    name = site or (sites[0] if len(sites) == 1 else "adapted")
    J = pop.n_logits
    effect = PlaceEffect((0.0,) * J, (0.0,) * J, 0.0, 0.0, sf.windows,
                         math.log(sf.params.sigma_v / start.sigma_v), 0.0, math.log(sf.params.sigma_x / start.sigma_x))
    # a new clip there: its sigma_x differs from the place's as clips differ (the population's spread), and the
    # place's is known from its clips only to their spread; the sampler integrates over it (sampling.noise)
    noise_sd = new_clip_noise_sd(pop, windows.index.groupby("clip").size().to_numpy())
    spread = None
    if clip_spread:
        spread = place_clip_spread(_windows(table, params, PLACE_EVERY, "the adaptation data"), sf.params, pop,
                                   seed=seed)
    out = sf.params.replace(population=params.population,
                            place={"site": name, "seen": True, "refit": True, "effect": effect.__dict__,
                                   "noise_nodes": NOISE_NODES, "noise_sd": noise_sd, "noise_evidence": NOISE_EVIDENCE})
    if spread is not None:
        out = around_table(out, *spread)
    record = {"site": name, "windows": sf.windows, "every": every, "iters": sf.record.get("iters"), "refit": True,
              **({"ahead_rule": sf.params.ahead_rule, "ahead_rule_loss": sf.record.get("ahead_rule_loss")}
                 if ahead_rule is not None else {}),
              **({"clip_logit_sd": spread[0], "clip_scale_sd": spread[1]} if spread is not None else {}),
              "loss": sf.loss, "clips": sorted(set(windows.index["clip"])),
              "seconds": round(time.perf_counter() - t0, 3)}
    return PlaceFit(out.replace(extra={**out.extra, "adapt": record}), record["seconds"], record)


def place_clip_spread(windows: Windows, table_params: OSPParams, pop: Population, *, iters: int = POPULATION_ITERS,
                      seed: int = 0) -> tuple[float, float]:
    """(logit sd, log scale sd) of a new clip's effects around a place's refitted table ``table_params`` (no place
    field: its sigma_v, sigma_x are the table's): the clips' spread of delta and eta fitted on the place's
    ``windows`` by the population fit's model (``place_model``, one site, its clips the sub-places, the spread
    type-II ML), times sqrt(1 + sum n_k^2 / (sum n_k)^2) as in ``new_clip_noise_sd`` (the table is the clips'
    window-weighted mean, known to their spread). With one clip no spread can be learned there: the population's
    (``pop.clip_logit_sd``, ``clip_scale_sd``), the spread of clips at the places it was fitted on."""
    names, clip, _ = _units(windows)
    n = np.bincount(clip.numpy())
    if int((n > 0).sum()) < 2:
        return pop.clip_logit_sd, pop.clip_scale_sd
    start = base_population(table_params)
    data = PlaceData(windows, table_params, start, clip)
    _svi(data, start, 1, torch.zeros(len(n), dtype=torch.long), True, iters, seed)
    store = pyro.get_param_store()
    grow = math.sqrt(1.0 + float((n.astype(float) ** 2).sum() / float(n.sum()) ** 2))
    return (float(store["clip_logit_sd"].detach()) * grow, float(store["clip_scale_sd"].detach()) * grow)
