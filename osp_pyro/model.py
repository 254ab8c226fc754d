"""The OSP generative model (Anderson et al. 2020, Sec. III-B) as a Pyro model over a batch of pedestrian-windows.

Per window: a scale class ``c ~ Cat(pi(a))`` (J > 1), ``v_0 ~ N(0, 2^2 I)``, then per step the attention
``r_t`` (softmax over the candidates' risk), the yield ``q_t`` (sigmoid of the risk), ``x_t = x_{t-1} + g_t v_{t-1}
dt`` (``g_t = f_u(x_perp)`` when yielding, else 1) and the desired-velocity random walk ``v_t ~ N(v_{t-1}, (s_c
sigma_v)^2 I)`` (``f_c`` on the free steps); observed frames ``xhat_t ~ N(xhat_{t-1} + g_t v_{t-1} dt, sigma_x^2 I)``
(the paper's anchored form). With ``OSPParams.transient_scale`` > 0 the pedestrian moves at ``v_t + e_t``: the
transient ``e_t = rho e_{t-1} + N(0, transient_scale^2 I)`` (sites ``e_t``, stationary from ``e_0``) while observed,
``e_t = rho e_{t-1}`` once the forecast starts (a sway or step aside that fades; ``transient_covariance``); the
yield factor ``g_t`` scales ``v_t + e_t``. With ``OSPParams.free_rho`` < 1 the free steps' deviation from the last
observed-window velocity is damped, ``v_t = v_m + rho (v_{t-1} - v_m) + N(0, (f_c sigma_v)^2 I)`` (``m = T_obs - 1``;
``free_step_covariance``); 1 is the walk. With ``OSPParams.preferred_speed`` the free steps' velocity gains
``(1 - rho^j) d`` at free step j, a drift toward a preferred speed along the observed heading (``osp_pyro.drift``).
With ``OSPParams.transient_along`` the transient's innovations are anisotropic in the observed heading's frame
(sd ``b_c scale`` along, ``scale / b_c`` across: ``transient_frame``, ``transient_tril``).
With ``place``, a ``places`` plate draws each place's effect on the classes
from the population (``osp_pyro.place``). One step is :func:`transition` (the decision model is
``osp_pyro.interaction``), run by :func:`osp_model` (sequential, ``pyro.markov``; r, q, c enumerable over the
observed steps) and :func:`osp_steps_model` (time as a plate, observed steps only: what SVI fits). The full story,
the site table and the numerical conventions are in ``docs/model.md``.
"""
from __future__ import annotations

import contextlib
import math
import numbers
from collections.abc import Iterable, Mapping
from typing import NamedTuple

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from pyro.distributions import TorchDistribution, constraints
from pyro.ops.indexing import Vindex
from torch import Tensor
from torch.distributions.utils import broadcast_all

from .drift import observed_heading, preferred_drift
from .geometry import vehicle_ahead, vehicle_velocities
from .interaction import attention_logits, continue_logits, interaction, step_mean, velocity_factors
from .params import OSPParams
from .place import Population, class_logits, place_sites, population_of

V0_SCALE = 2.0           # m/s, sd of the broad prior on the first desired velocity
GLOBALS = ("u", "beta", "sigma_v")
ENUM = {"enumerate": "parallel"}

__all__ = ["GLOBALS", "Paths", "V0_SCALE", "TruncatedNormal", "default_priors", "osp_model", "osp_steps_model",
           "free_step_covariance", "free_step_variance", "random_walk_covariance", "sample_globals", "sample_paths",
           "transient_covariance", "transient_frame", "transient_tril", "transition",
           "velocity_data"]


# --------------------------------------------------------------------------------------------------
# The bounded prior of u
# --------------------------------------------------------------------------------------------------
class TruncatedNormal(TorchDistribution):
    """Normal(loc, scale) restricted to ``[low, high]`` and renormalised (reparameterised sampling).

    ``log p(x) = log N(x; loc, scale) - log(Phi(b) - Phi(a))`` on the interval, with
    ``a, b = (low - loc) / scale, (high - loc) / scale``; sampling by the inverse CDF.
    Meant for the weak prior on ``u`` (scale ~14, interval [-1, 1]); far tails
    (``a`` beyond ~ 8 sd) lose precision.
    """

    arg_constraints = {"loc": constraints.real, "scale": constraints.positive}
    has_rsample = True

    def __init__(self, loc, scale, low: float = -1.0, high: float = 1.0, validate_args=None):
        self.loc, self.scale = broadcast_all(loc, scale)
        self.low, self.high = float(low), float(high)
        super().__init__(self.loc.shape, validate_args=validate_args)

    @constraints.dependent_property(is_discrete=False, event_dim=0)
    def support(self):
        return constraints.interval(self.low, self.high)

    def _cdf_bounds(self) -> tuple[Tensor, Tensor]:
        a = torch.special.ndtr((self.low - self.loc) / self.scale)
        b = torch.special.ndtr((self.high - self.loc) / self.scale)
        return a, b

    def expand(self, batch_shape, _instance=None):
        new = self._get_checked_instance(TruncatedNormal, _instance)
        batch_shape = torch.Size(batch_shape)
        new.loc, new.scale = self.loc.expand(batch_shape), self.scale.expand(batch_shape)
        new.low, new.high = self.low, self.high
        super(TruncatedNormal, new).__init__(batch_shape, validate_args=False)
        new._validate_args = self._validate_args
        return new

    def log_prob(self, value: Tensor) -> Tensor:
        if self._validate_args:
            self._validate_sample(value)
        a, b = self._cdf_bounds()
        z = (value - self.loc) / self.scale
        lp = -0.5 * z * z - self.scale.log() - 0.5 * math.log(2 * math.pi) - (b - a).log()
        inside = (value >= self.low) & (value <= self.high)
        return torch.where(inside, lp, torch.full_like(lp, -math.inf))

    def rsample(self, sample_shape=torch.Size()) -> Tensor:
        shape = self._extended_shape(sample_shape)
        a, b = self._cdf_bounds()
        p = a + torch.rand(shape, dtype=self.loc.dtype, device=self.loc.device) * (b - a)
        return (self.loc + self.scale * torch.special.ndtri(p)).clamp(self.low, self.high)

    @property
    def mean(self) -> Tensor:
        a, b = self._cdf_bounds()
        za, zb = (self.low - self.loc) / self.scale, (self.high - self.loc) / self.scale
        phi = lambda z: torch.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)  # noqa: E731
        return self.loc + self.scale * (phi(za) - phi(zb)) / (b - a)


def default_priors(params: OSPParams, dtype=torch.float64) -> dict[str, dist.Distribution]:
    """The paper's priors on ``u`` and ``beta`` and our weak prior on ``sigma_v`` (module docstring)."""
    zero = torch.zeros((), dtype=dtype)
    return {
        "u": TruncatedNormal(zero, 1 / math.sqrt(2 * params.alpha_u), -1.0, 1.0).expand([params.n_u]).to_event(1),
        "beta": dist.Normal(zero, 1 / math.sqrt(2 * params.alpha_beta)).expand([len(params.beta)]).to_event(1),
        "sigma_v": dist.LogNormal(zero + math.log(params.sigma_v), 1.0),
    }


def sample_globals(params: OSPParams, dtype, sample_params: Iterable[str] = (),
                   priors: Mapping[str, dist.Distribution] | None = None, **fixed) -> dict[str, Tensor]:
    """The globals ``u``, ``beta``, ``sigma_v``: sample sites (outside all plates, shared by every pedestrian and
    sample) for those in ``sample_params``, else the ``fixed`` value (``u=``, ``beta=``, ``sigma_v=``) or the
    one of ``params``."""
    sample_params = tuple(sample_params)
    unknown = set(sample_params) - set(GLOBALS)
    if unknown:
        raise ValueError(f"sample_params must be among {GLOBALS}, got {sorted(unknown)}")
    prior = {**default_priors(params, dtype), **(priors or {})}
    defaults = {"u": params.u, "beta": params.beta, "sigma_v": params.sigma_v}
    value = {}
    for name in GLOBALS:
        if name in sample_params:
            value[name] = pyro.sample(name, prior[name])
        else:
            given = defaults[name] if fixed.get(name) is None else fixed[name]
            value[name] = torch.as_tensor(given, dtype=dtype)
    return value


def random_walk_covariance(T: int, sigma_v: float, dtype=torch.float64) -> Tensor:
    """Prior covariance of v_0 .. v_{T-1} per axis: ``V0_SCALE^2 + sigma_v^2 min(i, j)`` [T, T]."""
    i = torch.arange(T, dtype=dtype)
    return V0_SCALE**2 + sigma_v**2 * torch.minimum(i[:, None], i[None, :])


def transient_covariance(n_v: int, scale, rho, switch: int, free_rho=None) -> Tensor:
    """[n_v, n_v] covariance of the transient e_0..e_{n_v-1} per axis: stationary AR(1) while observed (k <= switch),
    ``Cov = scale^2 rho^|i-j| / (1 - rho^2)``, then a deterministic decay ``e_k = rho e_{k-1}`` (k > switch), so
    ``Cov = scale^2 rho^(|i-j| + 2 max(0, min(i, j) - switch)) / (1 - rho^2)``; ``scale``, ``rho`` numbers or
    0-d tensors (for gradients). ``free_rho`` (None: ``rho``): the decay after the switch, ``e_k = free_rho e_{k-1}``,
    so ``Cov = scale^2 rho^|i' - j'| free_rho^((i - switch)+ + (j - switch)+) / (1 - rho^2)``, i' = min(i, switch)."""
    i = torch.arange(n_v, dtype=torch.float64)
    rho = torch.as_tensor(rho, dtype=torch.float64)
    if free_rho is not None:
        ic, ex = i.clamp_max(switch), (i - switch).clamp_min(0)
        decay = torch.as_tensor(free_rho, dtype=torch.float64) ** (ex[:, None] + ex[None, :])
        return torch.as_tensor(scale, dtype=torch.float64) ** 2 * rho ** (ic[:, None] - ic[None, :]).abs() * decay \
            / (1 - rho ** 2)
    lo = torch.minimum(i[:, None], i[None, :])
    power = (i[:, None] - i[None, :]).abs() + 2 * (lo - switch).clamp_min(0)
    return torch.as_tensor(scale, dtype=torch.float64) ** 2 * rho ** power / (1 - rho ** 2)


def free_step_covariance(n: int, rho) -> Tensor:
    """[n, n] covariance per axis and unit innovation sd of the free steps' deviation ``w_0 = 0``,
    ``w_j = rho w_{j-1} + eps_j``: ``sum_{i=1}^{min(j,k)} rho^(j-i) rho^(k-i)`` (rho = 1: ``min(j, k)``, the walk);
    ``rho`` a number or a 0-d tensor (for gradients)."""
    j = torch.arange(n, dtype=torch.float64)
    power = j[:, None] - j[None, 1:]                                   # [n, n - 1]: w_j's weight on eps_i, i >= 1
    rho = torch.as_tensor(rho, dtype=torch.float64)
    P = torch.where(power >= 0, rho ** power.clamp_min(0), torch.zeros((), dtype=torch.float64))
    return P @ P.T


def free_step_variance(horizons, rho, dt: float) -> Tensor:
    """[H] ``dt^2 Var(w_0 + .. + w_{h-1})`` per axis and unit innovation sd (``free_step_covariance``): the free steps'
    share of the displacement's variance at each horizon h (rho = 1: ``dt^2 (h - 1) h (2h - 1) / 6``)."""
    cs = free_step_covariance(max(horizons), rho).cumsum(0).cumsum(1)
    idx = torch.tensor(horizons) - 1
    return dt ** 2 * cs[idx, idx]


# --------------------------------------------------------------------------------------------------
# One transition, written once
# --------------------------------------------------------------------------------------------------
class StepContext(NamedTuple):
    """Per-step data, time-major (index k is step t = k + 1, frame k -> k + 1), and the globals."""
    y: Tensor                 # [S, b, V, 2] vehicle positions at the step's first frame
    y_v: Tensor               # [S, b, V, 2] vehicle velocities (geometry.vehicle_velocities)
    vehicle_mask: Tensor      # [S, b, V] bool
    target: Tensor            # [S_obs, b, 2] xhat_t, the observation of each observed step
    step_mask: Tensor | None  # [S_obs, b] bool (observation factors kept), or None (all)
    params: OSPParams
    u: Tensor                 # [n_u]
    beta: Tensor              # [1 + n_b^2]
    sigma_v: Tensor           # [] or [*, b, 1]: sd of the v_t innovations, s_c sigma_v (per scale class c)
    sigma_free: Tensor        # the same on the free steps t >= T_obs, f_c sigma_v
    n_obs: int                # T_obs: steps t < T_obs are observed
    n_total: int              # T = T_obs + n_free
    e_scale: Tensor | None = None   # [*, b, 1] the transient's scale of each window's class (None: params')
    e_rho: Tensor | None = None     # [*, b, 1] its rho (OSPParams.class_transient)
    drift: Tensor | None = None     # [b, 2] the free steps' preferred-speed drift d (osp_pyro.drift; None: none)
    e_frame: Tensor | None = None   # [b, 2] the transient's along axis (transient_frame; None: isotropic)
    e_along: Tensor | None = None   # [*, b, 1] b_c of each window's class (OSPParams.transient_along)
    e_free_rho: Tensor | None = None   # [*, b, 1] its decay on the free steps (OSPParams.class_transient_free_rhos)


def _batch_dims() -> int:
    """Number of (vectorised) plate dims currently active: values with more dims are enumerated."""
    dims = [-f.dim for f in poutine.runtime.get_plates() if f.vectorized and f.dim is not None]
    return max(dims, default=0)


def _site(name: str, t: int | slice) -> str:
    """``r_3`` for step 3 of the sequential model; ``r`` for all steps at once (time as a plate)."""
    return name if isinstance(t, slice) else f"{name}_{t}"


def transition(ctx: StepContext, t: int | slice, state: dict[str, Tensor]) -> None:
    """Frame t-1 -> t for every pedestrian (and sample): sample ``r_t``, ``q_t``, observe or move, then ``v_t``.

    ``r_t ~ Categorical(softmax_{R_t} risk)`` (all mass on "none" = V if R_t is empty);
    ``q_t | r_t = i ~ Bernoulli(sigmoid(beta . z^i))`` (forced to 1 for "none");
    mean ``x_{t-1} + g_t v_{t-1} dt`` with ``g_t = 1`` or ``f_u(x_perp^i)``; then
    ``xhat_t ~ N(mean, sigma_x^2 I)`` on observed steps or ``x_t = mean`` on free ones;
    ``v_t ~ N(v_{t-1}, (s_c sigma_v)^2 I)`` (``ctx.sigma_v`` holds s_c sigma_v); on the free steps with
    ``free_rho`` < 1, ``v_t ~ N(v_m + rho (v_{t-1} - v_m), (f_c sigma_v)^2 I)``, ``v_m`` the last observed-window one.

    ``t`` is a step (``osp_model``: ``state = {"x": x_{t-1}, "v": v_{t-1}}``, both ``[*, b, 2]``, updated in
    place to ``x_t``, ``v_t``) or a ``slice`` of observed steps inside a time plate (``osp_steps_model``:
    ``state`` holds every step's anchor and velocity, ``[*, L, b, 2]``; the velocities are a whole path
    drawn beforehand, so no ``v_t`` site). Shapes below are for plain sampling; under enumeration ``r``
    has shape ``[V+1, 1.., 1]`` and ``q`` ``[2, 1.., 1]`` to the left of the batch dims, and everything
    downstream of them broadcasts accordingly.
    """
    p = ctx.params
    k = slice(t.start - 1, t.stop - 1) if isinstance(t, slice) else t - 1   # the steps' first frames
    x = state["x"]                                                   # [*, b, 2]
    v = state["v"] + state["e"] if "e" in state else state["v"]      # the transient moves the pedestrian too
    if ctx.drift is not None and not isinstance(t, slice) and t >= ctx.n_obs:   # free step j = t - T_obs gains
        v = v + (1 - p.preferred_rho ** (t - ctx.n_obs)) * ctx.drift              # (1 - rho^j) d (osp_pyro.drift)
    inter = interaction(x, v, ctx.y[k], ctx.y_v[k], ctx.vehicle_mask[k], p, u=ctx.u, beta=ctx.beta)  # [*, b, V]

    r = pyro.sample(_site("r", t), dist.Categorical(logits=attention_logits(inter)), infer=ENUM)   # [*, b], V = none
    q = pyro.sample(_site("q", t), dist.Bernoulli(logits=Vindex(continue_logits(inter))[..., r]),
                    infer=ENUM)                                      # [*, b], 1 = continue
    g = torch.where(q > 0.5, 1.0, Vindex(velocity_factors(inter))[..., r])   # [*, b]
    mean = step_mean(x, g, v, p.dt)                                  # [*, b, 2]

    if isinstance(t, slice) or t < ctx.n_obs:
        # Anchored observation: xhat_t ~ N(xhat_{t-1} + g v dt, sigma_x^2 I); the next anchor is xhat_t.
        with poutine.mask(mask=True if ctx.step_mask is None else ctx.step_mask[k]):
            pyro.sample(_site("xhat", t), dist.Normal(mean, p.sigma_x).to_event(1), obs=ctx.target[k])
        state["x"] = ctx.target[k]
    else:
        if r.dim() > _batch_dims():
            raise NotImplementedError(
                f"r_{t} is enumerated on a free step: positions of free steps depend on the whole discrete "
                "history, so enumeration is exact over observed steps only; sample free steps instead")
        state["x"] = pyro.deterministic(f"x_{t}", mean, event_dim=1)

    if not isinstance(t, slice) and t < ctx.n_total - 1:            # v_{T-1} would never be used
        sd = ctx.sigma_v if t < ctx.n_obs else ctx.sigma_free        # s_c sigma_v while observed, f_c sigma_v after
        loc = state["v"]
        if t >= ctx.n_obs and p.damped:          # the deviation from v_m = v_{T_obs-1} (the first free step's v) decays
            anchor = state.setdefault("v_m", loc)
            loc = anchor + p.free_rho * (loc - anchor)
        state["v"] = pyro.sample(f"v_{t}", dist.Normal(loc, sd).to_event(1))
        if "e" in state:                                             # the transient: AR(1) observed, decays after
            rho, scale = (p.transient_rho, p.transient_scale) if ctx.e_rho is None else (ctx.e_rho, ctx.e_scale)
            if t >= ctx.n_obs and ctx.e_free_rho is not None:      # its own decay once the forecast starts
                rho = ctx.e_free_rho
            e = rho * state["e"]
            state["e"] = pyro.sample(f"e_{t}", transient_law(e, scale, ctx)) if t < ctx.n_obs \
                else pyro.deterministic(f"e_{t}", e, event_dim=1)


def transient_law(loc: Tensor, scale, ctx: StepContext) -> dist.Distribution:
    """The law of ``e_t`` given its mean ``loc`` [*, b, 2] and the innovations' sd ``scale``: isotropic, or (with
    ``ctx.e_frame``) sd ``b_c scale`` along the observed heading and ``scale / b_c`` across it."""
    if ctx.e_frame is None:
        return dist.Normal(loc, scale).to_event(1)
    tril = transient_tril(ctx.e_frame, torch.as_tensor(scale, dtype=loc.dtype), ctx.e_along)
    return dist.MultivariateNormal(loc, scale_tril=tril)


def transient_frame(observed: Tensor, params: OSPParams) -> Tensor:
    """[B, 2] the unit along axis of each window's transient: the observed heading of the last second
    (``osp_pyro.drift.observed_heading``), the x axis for a window with no heading."""
    _, unit = observed_heading(observed, params.dt)
    still = unit.norm(dim=-1, keepdim=True) == 0
    return torch.where(still, torch.tensor([1.0, 0.0], dtype=unit.dtype), unit)


def transient_tril(frame: Tensor, scale: Tensor, along: Tensor) -> Tensor:
    """[*, b, 2, 2] Cholesky factor of ``scale^2 (b^2 a a' + b^-2 n n')``, a = ``frame`` [b, 2], n its normal,
    ``scale`` and b (``along``) broadcasting to [*, b, 1]: the anisotropic transient's innovation covariance."""
    n = torch.stack([-frame[..., 1], frame[..., 0]], -1)
    sa, sn = (scale * along)[..., None], (scale / along)[..., None]                       # [*, b, 1, 1]
    cov = sa.square() * frame[..., :, None] * frame[..., None, :] + sn.square() * n[..., :, None] * n[..., None, :]
    return torch.linalg.cholesky(cov)


# --------------------------------------------------------------------------------------------------
# The model, sequential: one transition per step under pyro.markov
# --------------------------------------------------------------------------------------------------
def osp_model(observed: Tensor | None, vehicles: Tensor, vehicle_mask: Tensor, params: OSPParams, *,
              n_free: int = 0, x0: Tensor | None = None, mask: Tensor | None = None,
              sample_params: Iterable[str] = (), u: Tensor | None = None, beta: Tensor | None = None,
              sigma_v: Tensor | float | None = None, priors: Mapping[str, dist.Distribution] | None = None,
              num_samples: int | None = None, subsample_size: int | None = None,
              subsample: Tensor | None = None, place: Tensor | None = None) -> Tensor | None:
    """The OSP model over ``B`` pedestrian-windows; returns the free positions ``[*, b, n_free, 2]`` (or None).

    Args:
        observed: ``[B, T_obs, 2]`` observed positions ``xhat_0 .. xhat_{T_obs-1}`` (any ``T_obs >= 1``;
            ``T_obs = 1`` is pure forward simulation from ``xhat_0``). None: start at ``x0``.
        vehicles: ``[B, V, T', 2]`` vehicle positions with ``T' >= T_obs + n_free`` (frame 0 aligned with
            ``xhat_0``); velocities come from ``geometry.vehicle_velocities``. ``V`` may be 0.
        vehicle_mask: ``[B, V]`` bool, vehicles that exist (padding and dropped vehicles are False).
        params: ``OSPParams`` (``sigma_x``, ``dt``, grids, priors, and ``u``/``beta``/``sigma_v`` defaults).
        n_free: number of free (unobserved, simulated) steps after the last observation.
        x0: ``[B, 2]`` start positions when ``observed`` is None.
        mask: ``[B]`` or ``[B, T_obs]`` bool; observation factors of masked pedestrians / frames are dropped
            (``xhat_t`` needs frames t-1 and t; a masked frame still holds a finite position: the next anchor).
        sample_params: any of ``"u"``, ``"beta"``, ``"sigma_v"``: sample sites with priors
            (``default_priors`` or ``priors``); the others are fixed.
        u, beta, sigma_v: fixed values overriding ``params`` (e.g. ``pyro.param`` tensors).
        num_samples: ``K`` independent futures per pedestrian in a ``pyro.plate("samples", K, dim=-2)``.
        subsample_size, subsample: mini-batching of the ``"pedestrians"`` plate (log densities scaled by
            ``B / b``; conditioned values must match the subsample).
        place: ``[B]`` long, each window's place 0..P-1: the place effects are sample sites of a ``places``
            plate from ``params.population`` (``osp_pyro.place``; per sample under ``num_samples``). None: the
            class fields of ``params`` (the table at one place).

    Use ``TraceEnum_ELBO(max_plate_nesting=1)`` (2 with ``num_samples``) to sum out ``r``, ``q``.
    """
    observed, n_obs, n_total = _check_inputs(observed, x0, vehicles, vehicle_mask, mask, params, n_free, num_samples)
    B, dtype = len(observed), observed.dtype
    value = sample_globals(params, dtype, sample_params, priors, u=u, beta=beta, sigma_v=sigma_v)
    ahead = vehicle_ahead(observed, vehicles.to(dtype), vehicle_mask, params) if (
        params.ahead_scale_probs or place is not None) else None
    vehicles = vehicles[:, :, :n_total].to(dtype)
    samples = pyro.plate("samples", num_samples, dim=-2) if num_samples else contextlib.nullcontext()
    with samples:
        effects = None if place is None else place_effects(params, place, dtype)
        with pyro.plate("pedestrians", B, dim=-1, subsample_size=subsample_size, subsample=subsample) as idx:
            if subsample_size is not None or subsample is not None:       # index the data of the mini-batch
                observed, vehicles, vehicle_mask = observed[idx], vehicles[idx], vehicle_mask[idx]
                mask, ahead, place = (None if a is None else a[idx] for a in (mask, ahead, place))
            b = len(observed)
            step_mask = None
            if mask is not None:
                obs_mask = mask.bool().reshape(b, -1).expand(b, n_obs)                         # [b, T_obs]
                step_mask = (obs_mask[:, 1:] & obs_mask[:, :-1]).T                             # [T_obs-1, b]
            frames = lambda a: a[:, :, :n_total - 1].permute(2, 0, 1, 3)   # noqa: E731  [b, V, T, 2] -> [T-1, b, V, 2]
            innovation_sd, free_sd, c = scale_class(params, value["sigma_v"], ahead, dtype, effects, place)
            e_scale, e_rho = class_transients(params, c, dtype)
            e_frame, e_along = None, None
            e_free = None if not params.free_transient_decay else (
                torch.tensor(params.class_transient_free_rhos, dtype=dtype)[c].unsqueeze(-1) if c is not None
                else torch.tensor(params.class_transient_free_rhos[0], dtype=dtype))
            if params.heading_transient:      # the transient's axes: the observed heading's frame
                e_frame = transient_frame(observed, params)
                e_along = torch.tensor(params.transient_along, dtype=dtype)[c].unsqueeze(-1) if c is not None \
                    else torch.tensor(params.transient_along[0], dtype=dtype)
            drift = preferred_drift(observed, params) if params.drifting and n_total > n_obs else None
            ctx = StepContext(frames(vehicles), frames(vehicle_velocities(vehicles, params.dt)),
                              vehicle_mask.bool().expand(n_total - 1, b, vehicle_mask.shape[-1]),
                              observed[:, 1:].transpose(0, 1), step_mask, params, value["u"], value["beta"],
                              innovation_sd, free_sd, n_obs, n_total, e_scale, e_rho, drift, e_frame, e_along, e_free)
            state = {"x": observed[:, 0],                                                     # [b, 2]
                     "v": pyro.sample("v_0", dist.Normal(observed.new_zeros(()), V0_SCALE)
                                      .expand([b, 2]).to_event(1))}                            # [*, b, 2]
            if params.has_transient:                         # e_0 from the transient's stationary law
                sd0 = params.transient_scale / math.sqrt(1 - params.transient_rho ** 2) if e_rho is None \
                    else e_scale / (1 - e_rho ** 2).sqrt()
                state["e"] = pyro.sample("e_0", dist.Normal(observed.new_zeros(()), sd0).expand(
                    torch.broadcast_shapes(torch.Size([b, 2]), torch.as_tensor(sd0).shape)).to_event(1)) \
                    if e_frame is None else pyro.sample("e_0", transient_law(observed.new_zeros(b, 2), sd0, ctx))
            free = []
            for t in pyro.markov(range(1, n_total)):
                transition(ctx, t, state)
                if t >= n_obs:
                    free.append(state["x"])
    return torch.stack(torch.broadcast_tensors(*free), -2) if free else None


def place_effects(params: OSPParams, place: Tensor, dtype) -> tuple[Population, Tensor, Tensor, Tensor]:
    """(population, delta [*, P, n_logits], eta [*, P], zeta [*, P]): the place effects of ``place`` [B] long,
    sampled from the population prior (``osp_pyro.place.place_sites``)."""
    pop = population_of(params)
    if pop is None:
        raise ValueError("osp_model: place needs parameters with a population (osp_pyro.place)")
    return (pop, *place_sites(pop, int(place.max()) + 1, dtype))


def class_transients(params: OSPParams, c: Tensor | None, dtype) -> tuple[Tensor | None, Tensor | None]:
    """(scale, rho) ``[*, b, 1]`` of the transient of each window's scale class ``c`` (``OSPParams.class_transient``),
    or (None, None): every class has the shared one (or none)."""
    if not params.class_transient_scales:
        return None, None
    if c is None:                                                    # J = 1: the one class's
        return tuple(torch.tensor(vals[0], dtype=dtype) for vals in (params.class_transient_scales,
                                                                      params.class_transient_rhos))
    return tuple(torch.tensor(vals, dtype=dtype)[c].unsqueeze(-1)
                 for vals in (params.class_transient_scales, params.class_transient_rhos))


def scale_class(params: OSPParams, sigma_v: Tensor, ahead: Tensor | None, dtype, effects=None,
                place: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
    """The window's scale class c (site ``scale``; J > 1): the sds (s_c sigma_v, f_c sigma_v) of its observed-window
    and free-step innovations, ``[*, b, 1]`` (or ``sigma_v`` twice with J = 1), and c (None with J = 1). With ``effects``
    (``place_effects``) the class prior and sds are those of each window's place: logit pi(a) + delta_p,
    s_c exp(zeta_p), f_c exp(eta_p) (the population's sigma_v: ``osp_pyro.place.pop_sigma_v``)."""
    if effects is not None:
        pop, delta, eta, zeta = effects
        sigma_v = sigma_v / math.exp((params.place.get("effect") or {}).get("log_past_scale", 0.0))
        logits = class_logits(pop, delta[..., place, :], ahead, dtype)                      # [*, b, J]
        c = pyro.sample("scale", dist.Categorical(logits=logits), infer=ENUM)
        s = torch.tensor(pop.velocity_scales, dtype=dtype)[c] * zeta[..., place].exp()
        f = torch.tensor(pop.future_scales, dtype=dtype)[c] * eta[..., place].exp()
        return (sigma_v * s).unsqueeze(-1), (sigma_v * f).unsqueeze(-1), c
    if params.n_scales == 1:
        return sigma_v, sigma_v, None
    c = pyro.sample("scale", dist.Categorical(params.scale_prior(ahead, dtype)), infer=ENUM)
    return ((sigma_v * torch.tensor(params.velocity_scales, dtype=dtype)[c]).unsqueeze(-1),
            (sigma_v * torch.tensor(params.free_scales, dtype=dtype)[c]).unsqueeze(-1), c)


def _check_inputs(observed, x0, vehicles, vehicle_mask, mask, params, n_free, num_samples):
    """``osp_model``'s entry checks, shapes only (no pass over the values, so that the model stays cheap to call
    in a loop); returns (observed [B, T_obs, 2], T_obs, T)."""
    if not isinstance(params, OSPParams):
        raise TypeError(f"osp_model: params must be an OSPParams, got {type(params).__name__}")
    for name, value, low in (("n_free", n_free, 0), ("num_samples", num_samples, 1)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low):
            raise ValueError(f"osp_model: {name} must be a whole number >= {low}, got {value!r}")
    if observed is None:
        if x0 is None:
            raise ValueError("osp_model needs observed positions [B, T_obs, 2] or start positions x0 [B, 2]")
        _check_tensor("x0", x0, "[B, 2] (float)", isinstance(x0, Tensor) and x0.dim() == 2 and x0.shape[1] == 2)
        observed = x0.unsqueeze(-2)
    _check_tensor("observed", observed, "[B, T_obs >= 1, 2] (float)", isinstance(observed, Tensor) and
                  observed.dim() == 3 and observed.shape[1] >= 1 and observed.shape[2] == 2
                  and observed.is_floating_point())
    B, n_obs = observed.shape[:2]
    n_total = n_obs + int(n_free)
    _check_tensor("vehicles", vehicles, f"[B={B}, V, T >= T_obs + n_free = {n_total}, 2]",
                  isinstance(vehicles, Tensor) and vehicles.dim() == 4 and vehicles.shape[0] == B
                  and vehicles.shape[2] >= n_total and vehicles.shape[3] == 2)
    V = vehicles.shape[1]
    _check_tensor("vehicle_mask", vehicle_mask, f"[B={B}, V={V}] (bool)",
                  isinstance(vehicle_mask, Tensor) and tuple(vehicle_mask.shape) == (B, V))
    if mask is not None:
        _check_tensor("mask", mask, f"[B={B}] or [B={B}, T_obs={n_obs}] (bool)",
                      isinstance(mask, Tensor) and tuple(mask.shape) in ((B,), (B, n_obs)))
    return observed, n_obs, n_total


def _check_tensor(name: str, value, expected: str, ok: bool) -> None:
    """Raise naming the argument, the expected shape and what was given, unless ``ok``."""
    if ok:
        return
    got = f"shape {tuple(value.shape)}, {value.dtype}" if isinstance(value, Tensor) else type(value).__name__
    error = ValueError if isinstance(value, Tensor) else TypeError
    raise error(f"osp_model: {name} must be a tensor {expected}, got {got}")


# --------------------------------------------------------------------------------------------------
# The same transition with time as a plate: observed steps only, exact given v
# --------------------------------------------------------------------------------------------------
def _steps_layout(v: Tensor) -> Tensor:
    """[..., b, L, 2] -> [..., L, b, 2] (a singleton left of ``b`` -- the steps dim of a site outside the
    steps plate, under vectorised particles -- is dropped)."""
    if v.dim() > 3 and v.shape[-4] == 1:
        v = v.squeeze(-4)
    return v.transpose(-3, -2)


def osp_steps_model(anchor: Tensor, observed: Tensor, vehicles: Tensor, vehicle_vel: Tensor,
                    vehicle_mask: Tensor, params: OSPParams, *, step_mask: Tensor | None = None,
                    v: Tensor | None = None, v_mode: str = "data", sample_params: Iterable[str] = (),
                    subsample: Tensor | None = None, u: Tensor | None = None, beta: Tensor | None = None,
                    sigma_v: Tensor | float | None = None, priors: Mapping[str, dist.Distribution] | None = None,
                    prior_scale_tril: Tensor | None = None) -> None:
    """OSP's observed steps with time as a plate: ``transition`` once, for ``t = slice(1, L + 1)``.

    Because every observed step is anchored at ``xhat_{t-1}``, the discrete sites of different steps are
    independent given v, so the steps need no ``pyro.markov`` order: N rows of L steps (segments of tracks or
    windows), time-major: ``anchor`` xhat_{t-1} and ``observed`` xhat_t [L, N, 2], vehicles at t-1 and their
    velocities [L, N, V, 2], ``vehicle_mask`` [L, N, V], ``step_mask`` [L, N] (padding steps False).

    ``v_mode``: ``"data"`` (v fixed at ``v`` [L, N, 2]), ``"increments"`` (latent: sites ``v0`` [b, 2] ~
    N(0, V0_SCALE^2 I) and ``dv`` [b, L-1, 2] ~ N(0, sigma_v^2 I), v = v0 + cumsum dv), ``"joint"`` (latent: one
    site ``v`` [b, 2, L + 1] with the random-walk prior as a per-axis MultivariateNormal; the last velocity is
    that of the first free step). Sites: the globals as in ``osp_model``; ``r`` [L, b], ``q`` [L, b], ``xhat``
    [L, b, 2] observed, in ``plate("segments", dim=-1)`` x ``plate("steps", dim=-2)``;
    ``TraceEnum_ELBO(max_plate_nesting=2)``.
    """
    dtype = anchor.dtype
    if params.n_scales > 1 and v_mode != "data":
        raise NotImplementedError(f"osp_steps_model: v_mode {v_mode!r} has no scale class; with "
                                  f"J = {params.n_scales} velocity scales use v_mode='data' or osp_model")
    if params.has_transient and v_mode != "data":
        raise NotImplementedError(f"osp_steps_model: v_mode {v_mode!r} has no transient; with transient_scale = "
                                  f"{params.transient_scale} use v_mode='data' (the velocities that move x) "
                                  "or osp_model")
    value = sample_globals(params, dtype, sample_params, priors, u=u, beta=beta, sigma_v=sigma_v)
    L, N = anchor.shape[:2]
    with pyro.plate("segments", N, dim=-1, subsample=subsample) as idx:
        if subsample is not None:
            anchor, observed, vehicles, vehicle_vel, vehicle_mask = (
                a[:, idx] for a in (anchor, observed, vehicles, vehicle_vel, vehicle_mask))
            step_mask = None if step_mask is None else step_mask[:, idx]
            v = None if v is None else v[:, idx]
        b = anchor.shape[1]
        if v_mode == "data":
            pass
        elif v_mode == "increments":
            v0 = pyro.sample("v0", dist.Normal(anchor.new_zeros(()), V0_SCALE).expand([b, 2]).to_event(1))
            dv = pyro.sample("dv", dist.Normal(anchor.new_zeros(()), value["sigma_v"]).expand([b, L - 1, 2])
                             .to_event(2))
            v = _steps_layout(torch.cat([v0.unsqueeze(-2), v0.unsqueeze(-2) + dv.cumsum(-2)], -2))
        elif v_mode == "joint":
            tril = prior_scale_tril if prior_scale_tril is not None else torch.linalg.cholesky(
                random_walk_covariance(L + 1, float(value["sigma_v"]), dtype))
            vj = pyro.sample("v", dist.MultivariateNormal(anchor.new_zeros(L + 1), scale_tril=tril)
                             .expand([b, 2]).to_event(1))                                 # [*, b, 2, L + 1]
            v = _steps_layout(vj.transpose(-1, -2)[..., :L, :])
        else:
            raise ValueError(f"v_mode must be 'data', 'increments' or 'joint', got {v_mode!r}")
        ctx = StepContext(vehicles, vehicle_vel, vehicle_mask, observed, step_mask, params, value["u"],
                          value["beta"], value["sigma_v"], value["sigma_v"], L + 1, L + 1)
        with pyro.plate("steps", L, dim=-2):
            transition(ctx, slice(1, L + 1), {"x": anchor, "v": v})


# --------------------------------------------------------------------------------------------------
# Conveniences: conditioning data and sampled paths
# --------------------------------------------------------------------------------------------------
def velocity_data(v: Tensor, start: int = 0) -> dict[str, Tensor]:
    """``{"v_{start+k}": v[..., k, :]}`` for ``poutine.condition``; ``v`` is ``[*, B, n, 2]``."""
    return {f"v_{start + k}": v[..., k, :] for k in range(v.shape[-2])}


class Paths(NamedTuple):
    """Sampled latent paths of one model run, time along dim -2 (or -1 for r, q)."""
    x: Tensor   # [*, B, n_free, 2]  free positions x_{T_obs} .. x_{T-1}
    v: Tensor   # [*, B, T-1, 2]     desired velocities v_0 .. v_{T-2}
    r: Tensor   # [*, B, T-1] long   attention r_1 .. r_{T-1} (V = none)
    q: Tensor   # [*, B, T-1] long   yield decisions q_1 .. q_{T-1} (1 = continue)
    c: Tensor | None = None   # [*, B] long  scale class of each window (0 if J = 1: no ``scale`` site)
    e: Tensor | None = None   # [*, B, T-1, 2]  the transient e_0 .. e_{T-2} (zeros without one); v + e moves x


def sample_paths(observed: Tensor | None, vehicles: Tensor, vehicle_mask: Tensor, params: OSPParams, *,
                 n_free: int, data: Mapping[str, Tensor] | None = None, **kwargs) -> Paths:
    """Run :func:`osp_model` forward (optionally ``poutine.condition``-ed on ``data``) and stack its sites.

    ``kwargs`` go to the model (``num_samples``, ``x0``, ``u``, ``beta``, ...). Uses the global torch RNG
    (seed it, e.g. ``pyro.set_rng_seed``, for reproducible draws). Conditioned values that lack the
    sample dim are broadcast.
    """
    model = poutine.condition(osp_model, data=dict(data)) if data else osp_model
    trace = poutine.trace(model).get_trace(observed, vehicles, vehicle_mask, params, n_free=n_free, **kwargs)
    n_obs = 1 if observed is None else observed.shape[1]
    n_total = n_obs + n_free
    nodes = trace.nodes

    def stack(names, dim):
        values = torch.broadcast_tensors(*[nodes[n]["value"] for n in names])
        return torch.stack(values, dim)

    T = range(1, n_total)
    x = stack([f"x_{t}" for t in range(n_obs, n_total)], -2) if n_free else None
    v = stack([f"v_{t}" for t in range(n_total - 1)], -2) if n_total > 1 else None
    r = stack([f"r_{t}" for t in T], -1).long() if n_total > 1 else None
    q = stack([f"q_{t}" for t in T], -1).long() if n_total > 1 else None
    if x is not None:                                   # give every field the same leading (sample) shape
        # (torch.broadcast_tensors, not torch.broadcast_shapes: the latter's first call imports sympy, ~3 s)
        lead = torch.broadcast_tensors(x[..., 0, 0], v[..., 0, 0], r[..., 0])[0].shape
        x, v = x.expand(*lead, *x.shape[-2:]), v.expand(*lead, *v.shape[-2:])
        r, q = r.expand(*lead, r.shape[-1]), q.expand(*lead, q.shape[-1])
    c = nodes["scale"]["value"].long() if "scale" in nodes else None
    e = stack([f"e_{t}" for t in range(n_total - 1)], -2) if "e_0" in nodes and n_total > 1 else (
        None if v is None else torch.zeros_like(v))                  # the paper's form: no transient, e = 0
    if x is not None:
        c = torch.zeros(lead, dtype=torch.long) if c is None else c.expand(*lead)
        e = None if e is None else e.expand(*lead, *e.shape[-2:])
    return Paths(x, v, r, q, c, e)
