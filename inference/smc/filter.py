"""A Rao-Blackwellised particle filter for the anchored OSP model (``osp_pyro.model.transition``).

The model, observed step t: the decision d_t (yield to candidate i, factor g = f_u^i; or continue, g = 1) has
probability pi_t(d | v_{t-1}) (``osp_pyro.interaction.mixture``) and ``xhat_t - xhat_{t-1} ~ N(g v_{t-1} dt,
sigma_x^2 I)``; ``v_t ~ N(v_{t-1}, (s_c sigma_v)^2 I)``, ``v_0 ~ N(0, V0_SCALE^2 I)``, the class c static.

Given the decisions the model is linear-Gaussian in v, so each particle is a decision path d_1..d_t with its class
and the exact Kalman moments of v given them (isotropic: one variance per particle), not a draw of v (v moves by
sigma_v ~ 0.003 m/s a step while the data pin it to ~0.1 m/s: a filter over draws of a near-static v collapses
onto a few ancestors). The decision probabilities depend on v, which a particle does not hold: the filter reads
pi(d) at the particle's Kalman estimate of v_{t-1} given xhat_t under d, mixed with a defensive share over every
decision the geometry allows, and samples d_t with probability proportional to pi~(d) Z_d, Z_d the Kalman
predictive of the step under d (the locally optimal choice; incremental weight sum_d pi~(d) Z_d). Each scale
class is its own filter (a block of particles, resampled within itself: systematic, when a class's ESS falls
below half its particles, with keyed uniforms, ``smc.keyed``), so no class is ever lost.

The filter only finds the decision paths. ``finish`` resamples each class to equal weights, draws each
particle's whole v path from its Gaussian given its decisions (backward sampling along its ancestry), and
weighs every draw against the mixture of all the class's particles' Gaussians (deterministic-mixture importance
sampling, Owen and Zhou 2000) with the decisions summed out exactly in the target:

    w_k = pi_c prod_t L_t(v^k) / sum_{j in c} prod_t N_t(v^k; g^j_t) / Z_j,

L_t = sum_d pi_t(d | v_{t-1}) N(dxhat_t; g_d v_{t-1} dt, sigma_x^2 I), N_t(v; g) = N(dxhat_t; g v_{t-1} dt,
sigma_x^2 I), Z_j the exact linear-Gaussian evidence of particle j's decisions (the prior of v cancels). The
weights are exact importance weights of p(c, v | data) (the draws are independent of how the components were
chosen), their sum is an unbiased estimate of p(data), and without vehicles every draw has weight pi_c Z_c / n_c:
the Kalman filter of each class, exactly.

Rows are windows or pedestrians (``inference.stream``): one ``Particles`` steps every row at once, rows can be
added and dropped between steps, and every random number is keyed by the row's key and its own step count.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor

from inference.smc.keyed import normals, uniforms
from osp_pyro.geometry import possible_candidate
from osp_pyro.interaction import interaction, mixture
from osp_pyro.model import V0_SCALE
from osp_pyro.params import OSPParams

DTYPE = torch.float64
DEFENSIVE = 0.05          # share of pi~ spread evenly over the decisions the geometry allows
LOOKS = 4                 # draws of v behind each decision probability of the filter
RESAMPLE_ESS = 0.5        # resample a class when its ESS is below this fraction of its particles
HISTORY = ("mean", "var", "gain", "ancestor")
ROW_STATE = ("uid", "key", "mean", "var", "s2", "scale", "log_w", "log_lin", "start", "resamples", "counts")
PARTICLE_STATE = ("mean", "var", "log_lin")        # what resampling moves (the class of a block is fixed)


class StepInputs(NamedTuple):
    """One observed step t of P rows (positions relative to any per-row origin, the vehicles' too)."""
    x_prev: Tensor        # [P, 2] xhat_{t-1}
    dx: Tensor            # [P, 2] xhat_t - xhat_{t-1}
    y: Tensor             # [P, V, 2] vehicles at t-1
    y_v: Tensor           # [P, V, 2] their velocities (geometry.vehicle_velocities)
    present: Tensor       # [P, V] bool
    possible: Tensor      # [P, V] bool R_t's geometric part (geometry.possible_candidate): d = yield to i allowed

    def select(self, idx: Tensor) -> StepInputs:
        return StepInputs(*(a[idx] for a in self))


def step_inputs(x_prev: Tensor, x: Tensor, y: Tensor, y_next: Tensor, present: Tensor, params: OSPParams,
                l: float | None = None) -> StepInputs:
    """The inputs of one step from positions: the pedestrians at t-1 and t (``x_prev``, ``x`` [P, 2]), the vehicles
    at t-1 and t (``y``, ``y_next`` [P, V, 2], ``present`` [P, V]); vehicle velocities (y_t - y_{t-1}) / dt, as
    ``geometry.vehicle_velocities``; ``l``: R_t's half length (default ``params.l``)."""
    y_v = (y_next - y) / params.dt
    speed = y_v.norm(dim=-1)
    heading = y_v / speed.clamp_min(params.min_vehicle_speed)[..., None]
    rel = x_prev[:, None] - y
    lat = rel[..., 0] * heading[..., 1] - rel[..., 1] * heading[..., 0]
    moving = present & (speed > params.min_vehicle_speed)
    possible = possible_candidate(moving, (rel * heading).sum(-1), lat, params.l if l is None else l, params.u_max)
    return StepInputs(x_prev, x - x_prev, y, y_v, present, possible)


class Record(NamedTuple):
    """The inputs of a step of the rows ``uid`` that had a possible candidate, at ``column``: re-read by
    ``finish``, where the target's L_t and the components' factors differ."""
    uid: Tensor
    column: int
    inputs: StepInputs


class Draws(NamedTuple):
    """The filter's weighted draws of every row (K per row)."""
    log_weights: Tensor   # [P, K] normalised log importance weights
    v: Tensor             # [P, K, L + 1, 2] v over the columns (NaN before a row's first), then v_last
    scale: Tensor         # [P, K] long the scale class
    log_evidence: Tensor  # [P] log p(xhat_1.. | xhat_0, vehicles): the log of the weights' sum
    ess: Tensor           # [P] of the final weights
    resamples: Tensor     # [P] long how often each row was resampled during the filter

    @property
    def weights(self) -> Tensor:
        return self.log_weights.exp()


def allocate(log_prior: Tensor, K: int) -> tuple[Tensor, Tensor]:
    """(classes [P, K] long, sorted: one block per class; particles per class [P, J]): one particle per class,
    the other K - J stratified by the prior (u = (k + 1/2) / (K - J))."""
    P, J = log_prior.shape
    if J == 1:
        return torch.zeros(P, K, dtype=torch.long), torch.full((P, 1), K, dtype=torch.long)
    if K < 2 * J:
        raise ValueError(f"osp-smc: K = {K} particles for J = {J} scale classes: K must be at least 2 J")
    cdf = log_prior.exp().cumsum(-1).contiguous()
    cdf[:, -1] = 1.0 + 1e-12
    u = ((torch.arange(K - J, dtype=DTYPE) + 0.5) / (K - J)).expand(P, -1).contiguous()
    cls = torch.cat([torch.arange(J).expand(P, J), torch.searchsorted(cdf, u).clamp_max_(J - 1)], 1)
    cls = cls.sort(1).values
    return cls, torch.zeros(P, J, dtype=torch.long).scatter_add_(1, cls, torch.ones_like(cls))


def class_logsumexp(log_w: Tensor, cls: Tensor, J: int) -> Tensor:
    """[P, J] logsumexp of ``log_w`` [P, K] over each class's particles."""
    top = torch.full((len(log_w), J), -math.inf, dtype=DTYPE).scatter_reduce(1, cls, log_w, "amax")
    top = torch.where(torch.isfinite(top), top, 0.0)
    total = torch.zeros(len(log_w), J, dtype=DTYPE).scatter_add_(1, cls, (log_w - top.gather(1, cls)).exp())
    return total.log() + top


def class_systematic(log_w: Tensor, cls: Tensor, counts: Tensor, u: Tensor) -> Tensor:
    """[P, K] ancestors: systematic resampling within each class block of ``cls`` [P, K] (sorted; ``counts``
    [P, J] >= 1), one uniform ``u`` [P] per row. Block c's cumulative weights run from c to c + 1."""
    P, K = log_w.shape
    wn = (log_w - class_logsumexp(log_w, cls, counts.shape[1]).gather(1, cls)).exp()   # sums to 1 in each class
    first = (counts.cumsum(1) - counts).gather(1, cls)                                # [P, K] block starts
    cum = wn.cumsum(1)
    within = cum - (cum - wn).gather(1, first)
    last = torch.arange(K) == (first + counts.gather(1, cls) - 1)
    cdf = cls.to(DTYPE) + torch.where(last, 1.0, within.clamp_max(1.0))
    points = cls.to(DTYPE) + (u[:, None] + (torch.arange(K) - first)) / counts.gather(1, cls)
    return torch.searchsorted(cdf.contiguous(), points.contiguous()).clamp_max_(K - 1)


@dataclass
class Particles:
    """The filter's state of P rows x K particles (module docstring); ``new`` builds it, ``step`` advances it by
    one observed step, ``add`` / ``select`` change its rows, ``finish`` draws the weighted posterior."""
    params: OSPParams
    seed: int
    uid: Tensor          # [P] long the rows' identities (records refer to them)
    key: Tensor          # [P] long their noise keys
    mean: Tensor         # [P, K, 2] E[v_{t-1} | d, data so far], the next step's velocity
    var: Tensor          # [P, K] its variance per axis
    s2: Tensor           # [P, K] (s_c sigma_v)^2 of the particle's class
    scale: Tensor        # [P, K] long the class (sorted: one block per class)
    log_w: Tensor        # [P, K] the filter's weights
    log_lin: Tensor      # [P, K] log Z of the particle's decisions: the linear-Gaussian evidence so far
    start: Tensor        # [P] long the column of each row's first step
    resamples: Tensor    # [P] long
    counts: Tensor       # [P, J] long particles per class
    log_prior: Tensor    # [P, J] log pi_c
    hrow: Tensor         # [P] long each row's row of the history pool
    hnext: int = 0       # the pool's next free row
    history: dict = field(default_factory=dict)   # name -> [rows, K, columns] (mean: [.., 2]): the pool
    column: int = 0
    records: list = field(default_factory=list)

    # ---------------------------------------------------------------------------- rows
    @classmethod
    def new(cls, params: OSPParams, seed: int, uid: Tensor, key: Tensor, K: int, log_prior: Tensor,
            column: int = 0) -> Particles:
        """Rows ``uid`` with noise keys ``key`` [P], K particles each, starting at ``column`` with v_0 ~ N(0, V0^2 I)
        and classes allocated by ``log_prior`` [P, J] (``allocate``)."""
        P = len(uid)
        scale, counts = allocate(log_prior.to(DTYPE), K)
        sds = torch.tensor(params.velocity_scales, dtype=DTYPE) * params.sigma_v
        zeros = torch.zeros(P, K, dtype=DTYPE)
        return cls(params, int(seed), uid.long(), key.long(), torch.zeros(P, K, 2, dtype=DTYPE),
                   torch.full((P, K), V0_SCALE ** 2, dtype=DTYPE), sds[scale] ** 2, scale, zeros, zeros.clone(),
                   torch.full((P,), column, dtype=torch.long), torch.zeros(P, dtype=torch.long), counts,
                   log_prior.to(DTYPE), torch.arange(P), P, {}, column)

    def add(self, other: Particles) -> None:
        """Append the rows of ``other`` (a ``new`` at this state's column, other uids), in place; their history
        rows are the next free ones of the pool."""
        other.hrow = torch.arange(len(other.uid)) + self.hnext
        self.hnext += len(other.uid)
        for name in (*ROW_STATE, "log_prior", "hrow"):
            setattr(self, name, torch.cat([getattr(self, name), getattr(other, name)]))

    def select(self, rows: Tensor) -> Particles:
        """A new state of ``rows`` [P'] (indices) only. It shares the history pool and the records (``finish``
        reads those of its rows); the next growth of the pool drops what no row uses any more."""
        out = Particles(**{**self.__dict__, **{n: getattr(self, n)[rows] for n in (*ROW_STATE, "log_prior", "hrow")}})
        out.records = list(self.records)
        return out

    def _grow(self) -> None:
        """A new history pool: the live rows' columns from the earliest live row's first on, with room for as many
        again of both (columns are counted from there on: the noise keys count each row's own steps)."""
        P, K = self.log_w.shape
        c0 = int(self.start.min()) if P else self.column
        rows, cols = max(32, 2 * P), max(32, 2 * (self.column - c0 + 1))
        pool = {}
        for name in HISTORY:
            dtype = torch.long if name == "ancestor" else DTYPE
            h = torch.zeros((rows, K, cols, 2) if name == "mean" else (rows, K, cols), dtype=dtype)
            if name == "ancestor":
                h[:] = torch.arange(K).view(1, K, 1)
            if name in self.history:
                h[:P, :, :self.column - c0] = self.history[name][self.hrow, :, c0:self.column]
            pool[name] = h
        self.history, self.hrow, self.hnext = pool, torch.arange(P), P
        self.start, self.column = self.start - c0, self.column - c0
        self.records = [Record(r.uid, r.column - c0, r.inputs) for r in self.records if r.column >= c0]

    def _write(self, **values: Tensor) -> None:
        """History column ``self.column`` of every row := ``values`` (the pool grown when full)."""
        if not self.history or self.history["var"].shape[2] <= self.column or \
                self.history["var"].shape[0] < self.hnext:
            self._grow()
        for name, value in values.items():
            self.history[name][self.hrow, :, self.column] = value

    # ---------------------------------------------------------------------------- one step
    def decision_probabilities(self, inp: StepInputs) -> tuple[Tensor, Tensor]:
        """(log pi~ [P, K, V + 1], factors g [P, K, V + 1]): each decision's probability averaged over ``LOOKS``
        draws of v_{t-1} from the particle's Kalman posterior given xhat_t under that decision, defensively mixed;
        exactly (none..., continue = 1) where no vehicle is possible."""
        p, dt = self.params, self.params.dt
        P, K = self.log_w.shape
        V = inp.y.shape[1]
        log_pi = torch.full((P, K, V + 1), -math.inf, dtype=DTYPE)
        log_pi[..., V] = 0.0
        fac = torch.ones(P, K, V + 1, dtype=DTYPE)
        rows = inp.possible.any(-1).nonzero().squeeze(-1)
        if not len(rows):
            return log_pi, fac
        # only the vehicles some row may attend to: the others are outside every R_t, so the mixture is the same
        cols = inp.possible[rows].any(0).nonzero().squeeze(-1)
        sub = StepInputs(*(a[rows] for a in inp[:2]), *(a[rows][:, cols] for a in inp[2:]))
        R, Vr = len(rows), len(cols)
        m, var = self.mean[rows, :, None], self.var[rows, :, None]                       # [R, K, 1(, 2)]
        at = lambda v: mixture(interaction(sub.x_prev[:, None, None], v, sub.y[:, None, None],  # noqa: E731
                                           sub.y_v[:, None, None], sub.present[:, None, None], p))
        f = at(m)[1][:, :, 0]                                            # f_u(|x_perp|): independent of v
        z = normals(self.seed, self.key[rows], self.column - self.start[rows], K * LOOKS, "anchor").view(
            R, K, LOOKS, 2)
        allowed = torch.cat([sub.possible, torch.ones(R, 1, dtype=torch.bool)], -1)
        # every option o at once along dim 2: its Kalman posterior of v_{t-1} given xhat_t under g_o, LOOKS draws
        g = f[:, :, :, None]                                                             # [R, K, Vr + 1, 1]
        s = p.sigma_x ** 2 + (g * dt) ** 2 * var[..., None]
        post = m[:, :, None] + (var[..., None] * g * dt / s)[..., None] * (
            sub.dx[:, None, None, None] - (g * dt)[..., None] * m[:, :, None])          # [R, K, Vr + 1, 1, 2]
        looks = post + (var[..., None] * p.sigma_x ** 2 / s).sqrt()[..., None] * z[:, :, None]
        lw = mixture(interaction(sub.x_prev[:, None, None, None], looks, sub.y[:, None, None, None],
                                 sub.y_v[:, None, None, None], sub.present[:, None, None, None], p))[0]
        diag = torch.arange(Vr + 1)
        lp = torch.logsumexp(lw[:, :, diag, :, diag].permute(1, 2, 0, 3), -1) - math.log(LOOKS)   # [R, K, Vr + 1]
        even = (allowed / allowed.sum(-1, keepdim=True)).to(DTYPE)[:, None]             # [R, 1, Vr + 1]
        idx = torch.cat([cols, torch.tensor([V])])
        full = torch.full((R, K, V + 1), -math.inf, dtype=DTYPE)
        full[..., idx] = torch.log((1 - DEFENSIVE) * lp.exp() * allowed[:, None] + DEFENSIVE * even)
        log_pi[rows] = full
        full = torch.ones(R, K, V + 1, dtype=DTYPE)
        full[..., idx] = torch.where(allowed[:, None], f, 1.0)
        fac[rows] = full
        self.records.append(Record(self.uid[rows], self.column, sub))
        return log_pi, fac

    def step(self, inp: StepInputs) -> None:
        """One observed step of every row: choose each particle's decision with probability proportional to
        pi~(d) Z_d, weight it by sum_d pi~(d) Z_d, update its Kalman moments under d, predict, resample."""
        p, dt = self.params, self.params.dt
        P, K = self.log_w.shape
        sx2 = p.sigma_x ** 2
        cols = inp.possible.any(0).nonzero().squeeze(-1)     # a vehicle no row may attend to changes nothing
        inp = StepInputs(inp.x_prev, inp.dx, *(a[:, cols] for a in inp[2:]))
        log_pi, fac = self.decision_probabilities(inp)
        # Z_d = N(dx; g m dt, (sigma_x^2 + g^2 dt^2 var) I), both axes
        S = sx2 + (fac * dt) ** 2 * self.var[..., None]                                  # [P, K, V + 1]
        resid = inp.dx[:, None, None] - (fac * dt)[..., None] * self.mean[:, :, None]   # [P, K, V + 1, 2]
        log_z = -resid.square().sum(-1) / (2 * S) - torch.log(2 * math.pi * S)
        terms = log_pi + log_z
        steps = self.column - self.start
        u = uniforms(self.seed, self.key, steps, "decision", K)
        cdf = torch.softmax(terms, -1).cumsum(-1)
        option = (u[..., None] > cdf[..., :-1]).sum(-1, keepdim=True)                   # [P, K, 1] in 0..V
        g, s = fac.gather(-1, option)[..., 0], S.gather(-1, option)[..., 0]
        r = resid.gather(2, option[..., None].expand(P, K, 1, 2))[:, :, 0]
        mean = self.mean + (self.var * g * dt / s)[..., None] * r
        var = self.var * sx2 / s
        self._write(mean=mean, var=var, gain=g)
        self.log_lin = self.log_lin + log_z.gather(-1, option)[..., 0]
        self.mean, self.var = mean, var + self.s2
        self.log_w = self.log_w + torch.logsumexp(terms, -1)
        self._resample(steps)
        self.column += 1

    def _resample(self, steps: Tensor, every: bool = False) -> None:
        """Systematic resampling within each class of the rows (all with ``every``) where some class's ESS is
        below ``RESAMPLE_ESS`` of its particles; ancestors into the history column (when in the filter)."""
        P, K = self.log_w.shape
        J = self.counts.shape[1]
        lse = class_logsumexp(self.log_w, self.scale, J)
        wn = (self.log_w - lse.gather(1, self.scale)).exp()
        ess = 1.0 / torch.zeros(P, J, dtype=DTYPE).scatter_add_(1, self.scale, wn * wn)
        low = torch.ones(P, dtype=torch.bool) if every else (ess < RESAMPLE_ESS * self.counts).any(-1)
        low = low.nonzero().squeeze(-1)
        if not len(low):
            return None
        u = uniforms(self.seed, self.key[low], steps[low], "resample", 1)[:, 0]
        anc = class_systematic(self.log_w[low], self.scale[low], self.counts[low], u)
        for name in PARTICLE_STATE:
            a = getattr(self, name)
            a[low] = a[low].gather(1, anc.view(*anc.shape, *([1] * (a.dim() - 2))).expand(a[low].shape))
        self.log_w[low] = (lse[low] - torch.log(self.counts[low].to(DTYPE))).gather(1, self.scale[low])
        if not every:
            self.history["ancestor"][self.hrow[low], :, self.column] = anc
            self.resamples[low] += 1
        return anc

    # ---------------------------------------------------------------------------- the draws
    def traced(self, idx: Tensor) -> dict[str, Tensor]:
        """The history read along the ancestry of particles ``idx`` [P, K] (indices into the current order):
        name -> [P, K, L(, 2)]."""
        L = self.column
        out = {n: torch.empty(*idx.shape, L, *((2,) if n == "mean" else ()), dtype=DTYPE)
               for n in HISTORY if n != "ancestor"}
        for c in range(L - 1, -1, -1):
            idx = self.history["ancestor"][self.hrow, :, c].gather(1, idx)
            for n in out:
                h = self.history[n][self.hrow, :, c]
                out[n][:, :, c] = h.gather(1, idx[..., None].expand(h.shape)) if h.dim() == 3 else h.gather(1, idx)
        return out

    def backward(self, mean: Tensor, var: Tensor, tr: dict[str, Tensor]) -> Tensor:
        """[P, K, L + 1, 2]: each particle's v path drawn from its Gaussian posterior given its decisions, the
        last, v_L, from its prediction (``mean``, ``var``); NaN before a row's first column."""
        P, K = mean.shape[:2]
        L = self.column
        v = torch.full((P, K, L + 1, 2), math.nan, dtype=DTYPE)
        steps = lambda c: (c - self.start).clamp_min(0)                                 # noqa: E731
        v[:, :, L] = mean + var.sqrt()[..., None] * normals(self.seed, self.key, steps(L), K)
        for c in range(L - 1, -1, -1):
            mf, pf = tr["mean"][:, :, c], tr["var"][:, :, c]
            gain = pf / (pf + self.s2)
            draw = mf + gain[..., None] * (v[:, :, c + 1] - mf) + \
                (pf * (1 - gain)).sqrt()[..., None] * normals(self.seed, self.key, steps(c), K)
            v[:, :, c] = torch.where((c >= self.start)[:, None, None], draw, v[:, :, c])
        return v

    def mixture_terms(self, v: Tensor, gain: Tensor) -> tuple[Tensor, Tensor]:
        """(sum_t log L_t / N_t(1) at each draw [P, K]; sum_t log N_t(g^j) / N_t(1) at draw k for component j
        [P, K, K]) over the recorded steps (elsewhere every decision is continue: both terms 0)."""
        P, K = self.log_w.shape
        dt, sx2 = self.params.dt, self.params.sigma_x ** 2
        target = torch.zeros(P, K, dtype=DTYPE)
        comp = torch.zeros(P, K, K, dtype=DTYPE)
        order = torch.argsort(self.uid)
        # log N(dx; g v dt) - log N(dx; v dt) = a1(g) dx.v + a2(g) |v|^2
        a1 = lambda g: (g - 1) * dt / sx2                                                 # noqa: E731
        a2 = lambda g: (1 - g * g) * dt * dt / (2 * sx2)                                  # noqa: E731
        for rec in self.records:
            hit = torch.isin(rec.uid, self.uid)
            if not hit.any():
                continue
            rows = order[torch.searchsorted(self.uid[order], rec.uid[hit])]
            c, inp = rec.column, rec.inputs.select(hit)
            vk = v[rows, :, c]                                                           # [R, K, 2] v_{t-1}
            dv, vv = (vk * inp.dx[:, None]).sum(-1), vk.square().sum(-1)                 # [R, K]
            lw, f = mixture(interaction(inp.x_prev[:, None], vk, inp.y[:, None], inp.y_v[:, None],
                                        inp.present[:, None], self.params))
            target[rows] += torch.logsumexp(lw + a1(f) * dv[..., None] + a2(f) * vv[..., None], -1)
            g = gain[rows, :, c]                                                         # [R, K] component j's
            comp[rows] += a1(g)[:, None] * dv[..., None] + a2(g)[:, None] * vv[..., None]
        return target, comp

    def finish(self) -> Draws:
        """The weighted draws of every row (module docstring); the filter's state is not changed."""
        P, K = self.log_w.shape
        copy = Particles(**{**self.__dict__, "log_w": self.log_w.clone(),
                            **{n: getattr(self, n).clone() for n in PARTICLE_STATE}})
        anc = copy._resample(self.column - self.start, every=True)                        # equal weights per class
        tr = self.traced(anc)
        v = self.backward(copy.mean, copy.var, tr)
        target, comp = self.mixture_terms(v, tr["gain"])
        same = self.scale[:, :, None] == self.scale[:, None, :]                          # [P, K, K]
        log_q = torch.logsumexp(torch.where(same, comp - copy.log_lin[:, None, :], -math.inf), -1)
        log_w = self.log_prior.gather(1, self.scale) + target - log_q
        log_z = torch.logsumexp(log_w, -1)
        log_w = log_w - log_z[:, None]
        return Draws(log_w, v, self.scale.clone(), log_z, 1.0 / (2 * log_w).exp().sum(-1), self.resamples.clone())


__all__ = ["DEFENSIVE", "Draws", "LOOKS", "Particles", "RESAMPLE_ESS", "Record", "StepInputs", "allocate",
           "class_systematic", "step_inputs"]
