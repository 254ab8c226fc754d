"""The importance weights of the observed window (the anchored model of ``docs/design.md``).

Target. With ``dxhat_t = xhat_t - xhat_{t-1}`` and ``(r_t, q_t)`` summed out, observed step t = 1..29 contributes

    L_t(v_{t-1}) = sum_j pi_tj N(dxhat_t; g_tj v_{t-1} dt, sigma_x^2 I),

``(pi_tj, g_tj)`` the step's mixture at ``(xhat_{t-1}, v_{t-1})`` (V yield components ``g = f_u^i``, one continue
component ``g = 1``); the target is ``pi(v) = p(v) prod_t L_t(v_{t-1}) / Z``.

Claim. Against the q = 1 proposal ``q(v) = p(v) prod_t N_t(v_{t-1}) / Z_q``, ``N_t(v) = N(dxhat_t; v dt, sigma_x^2 I)``
(``proposal.py``), ``pi / q`` is proportional to ``prod_t L_t / N_t``: the prior cancels, the constants vanish
under self-normalisation, and

    log L_t / N_t = logsumexp_j (log pi_tj + delta_tj),
    delta_tj = [|dxhat_t - v dt|^2 - |dxhat_t - g_tj v dt|^2] / (2 sigma_x^2)
             = [2 (g - 1) dt dxhat_t . v + (1 - g^2) dt^2 |v|^2] / (2 sigma_x^2),

0 for the continue component, so a step with R_t empty has ratio exactly 1 and every log weight is finite.

Weak windows. Where a pedestrian yields while observed, the q = 1 proposal sits at the slow observed velocity
and the weights collapse. A window whose ESS is below ``refine_fraction`` x K also tries the gain-h proposals
(``proposal.GAINS``, in order, while its ESS stays low), weighted by the same argument with
``pi / q_h`` proportional to ``prod_t (N_t / N^h_t)(L_t / N_t)``, and keeps the proposal with the largest ESS
(h = 1 included). The choice, made on the same samples, adds a bias of order 1/K, as self-normalisation does.

One importance step per proposal (``inference.importance``): its particles, the log ratio above, the
normalised weights, and the functional the prediction carries besides its samples: the decisions
(``sampling.decisions``), from the responsibilities of the same mixture terms, ``exp(log pi_tj + delta_tj -
log L_t / N_t)``, that the log ratio sums (``Context.decisions``; a window keeps the decisions of the proposal it
keeps).

How it is fast (exact shortcuts). R_t's geometric part depends on ``xhat_{t-1}`` only, and the sign condition
``v . z < 0`` is excluded for all samples at once with the bound ``|A z| <= max over bank rows``; only the
remaining (window, step) pairs are evaluated per sample, grouped by their number of candidate vehicles.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from inference.importance import DecisionMarginals, Step, importance_step
from inference.sampling.context import Context
from inference.sampling.decisions import Responsibilities, reduce_decisions, scale_posterior
from inference.sampling.kernel import softplus
from inference.sampling.proposal import GAINS, Bank, Proposal, smooth
from inference.sampling.transient import transient_log_evidence, transient_mean
from inference.sampling.vehicles import Vehicles, pair_candidates, slots
from inference.util import kernels
from osp_pyro.functions import influence
from osp_pyro.geometry import vehicle_ahead
from osp_pyro.interaction import mixture


class LogRatio(NamedTuple):
    """``log_ratio`` [B, K] = sum_t log L_t / N_t (v^k_{t-1}) per window and sample (hot dtype), counts, and (with
    ``ctx.decisions``) the evaluated steps' decision responsibilities given each draw."""
    log_ratio: Tensor
    stats: dict
    blocks: list


class ObservedWeights(NamedTuple):
    """The chosen proposal of each window and its weights ``w_k = softmax_k(log_ratio)``, ESS = 1 / sum_k w_k^2."""
    log_ratio: Tensor    # [B, K] float64
    ess: Tensor          # [B]
    vmean: Tensor        # [B, n_obs, 2] E_q[v_t | y] of the chosen proposal
    dev29: Tensor        # [B, K, 2] its deviations of v_29 (mean 0 under q)
    refined: int         # windows that changed proposal
    stats: dict
    scale: Tensor | None = None   # [B, K] f_c of each sample's scale class, the free steps' (None: J = 1)
    decisions: DecisionMarginals | None = None   # the functional of the chosen proposal's draws (ctx.decisions)
    transient: Tensor | None = None  # [B, K, 2] e_29 of each sample (``sampling.transient``; None: no transient)
    e_rho: Tensor | None = None      # [B, K] the transient's rho of each sample's class (None: one for all classes)


class BankDraws(NamedTuple):
    """The K draws ``vmean + dev[rows]`` of a gain-h Kalman proposal ``prop`` (the bank's rows ``rows`` [B, K]), read
    per (window, step) pair by ``observed_log_ratio``."""
    prop: Proposal
    rows: Tensor

    @property
    def max_dev(self) -> Tensor:
        """[n_obs] float64: |dev_k| at step t is at most this for every draw (the max over all bank rows)."""
        return self.prop.max_dev

    def at(self, b: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """(dev_x, dev_y) [P, K] hot dtype of windows ``b`` [P] at steps ``t`` [P]."""
        key, K = self.rows[b, 0], self.rows.shape[1]
        return Bank.take(self.prop.dev_x, t, key, K), Bank.take(self.prop.dev_y, t, key, K)


def observed_log_ratio(ctx: Context, draws: BankDraws | ClassDraws, obs: Tensor, veh: Vehicles,
                       vmean: Tensor) -> LogRatio:
    """sum_t log L_t / N_t for the samples ``vmean + dev`` of the proposal's ``draws`` (zeros where no step has
    a candidate); ``obs`` [B, n_obs, 2] relative to the window's origin, as ``veh``."""
    B, K = draws.rows.shape
    p, hot, kn = ctx.params, ctx.dtype, ctx.kernel
    n = obs.shape[1] - 1                                          # observed steps t = 1..n use frames 0..n-1
    logr = torch.zeros(B, K, dtype=hot)
    stats = {"obs_pairs": 0, "obs_elements": 0}
    blocks: list[Responsibilities] = []
    # [B n, V, ...] pair-major: xhat_{t-1} - y_{t-1}, R_t's geometric part and some draw's sign condition
    geo, rel, vel, nrm, lat = veh.pair_tables(obs[:, :n], vmean, draws.max_dev, kn.l, p.u_max, hot)
    if not geo.any():
        return LogRatio(logr, stats, blocks)
    dx = (obs[:, 1:] - obs[:, :-1]).reshape(B * n, 2).to(hot)
    vm = vmean[:, :n].reshape(B * n, 2).to(hot)
    dt, sx2 = p.dt, p.sigma_x ** 2
    fused = fused_single(ctx, draws, n, rel, vel, nrm, lat, dx, vm, logr)
    for g, pairs, sls in slots(geo):
        block = max(1, ctx.max_elems // (K * g))
        for start in range(0, len(pairs), block):
            pr = pairs[start:start + block]
            sl = sls[start:start + block]
            b, t = pr // n, pr % n
            stats["obs_pairs"] += len(pr)
            stats["obs_elements"] += len(pr) * K * g
            if g == 1 and fused is not None:         # the same as the branch below, logr accumulated in C++
                att, yld = fused(pr, sl[:, 0])
                if ctx.decisions:
                    blocks.append(Responsibilities(b, t, sl, att, yld))
                continue
            vm_p = vm[pr]
            vx, vy = draws.at(b, t)
            vx, vy = vx.add_(vm_p[:, :1]), vy.add_(vm_p[:, 1:])        # [P, K] sample velocities v_{t-1}
            d = dx[pr]
            if g == 1 and ctx.fast:
                lr, att, yld = _single_log_ratio(ctx, pr, sl[:, 0], rel, vel, nrm, lat, vx, vy, d)
            else:
                vxe, vye = vx[..., None], vy[..., None]              # [P, K, 1]
                prel, pvel, lt, cand = pair_candidates(pr, sl, rel, vel, nrm, lat, vxe, vye)
                inter = ctx.interaction(kn, cand, prel[:, None, :, 0], prel[:, None, :, 1], vxe, vye,
                                        pvel[:, None, :, 0], pvel[:, None, :, 1], lt)
                log_w, fac = mixture(inter)
                dv = (vx * d[:, None, 0] + vy * d[:, None, 1])[..., None]       # [P, K, 1]
                v2 = (vx * vx + vy * vy)[..., None]
                delta = (2 * dt * (fac - 1) * dv + dt * dt * (1 - fac * fac) * v2) / (2 * sx2)
                terms = log_w + delta                                # [P, K, g + 1]: yield to each slot, continue
                lr = torch.logsumexp(terms, -1)                      # [P, K]
                if ctx.decisions:                                    # P(r = i, q = 0 | v), P(r = i, q = 1 | v)
                    held = (terms[..., :-1] - lr[..., None]).exp_()
                    att = (inter.log_attention + inter.log_continue - lr[..., None]).exp_().add_(held)
                    yld = held.sum(-1)
            logr.index_add_(0, b, lr)
            if ctx.decisions:
                blocks.append(Responsibilities(b, t, sl, att, yld))
    return LogRatio(logr, stats, blocks)


ROWS: dict[int, tuple] = {}            # draw_major of the class tables in use, by id (with the tables, kept alive)


def draw_major(tables: ClassTables) -> Tensor:
    """[J M, n_obs, 2]: ``tables``' deviations with draw c M + r's steps and axes in one row (the same values),
    built on first use by the fused kernel, once per process and gain."""
    if id(tables.dev_x) not in ROWS:
        while len(ROWS) >= MAX_TABLES:
            ROWS.pop(next(iter(ROWS)))
        ROWS[id(tables.dev_x)] = (tables.dev_x, torch.stack([tables.dev_x.T, tables.dev_y.T], -1).contiguous())
    return ROWS[id(tables.dev_x)][1]


def fused_single(ctx: Context, draws: BankDraws | ClassDraws, n: int, rel: Tensor, vel: Tensor, nrm: Tensor,
                 lat: Tensor, dx: Tensor, vm: Tensor, logr: Tensor):
    """``_single_log_ratio`` of a block and its ``logr.index_add_`` in one compiled call (``inference.util.kernels``:
    the same arithmetic, the draws gathered in it): a function of the block's pairs ``pr`` [P] and slots [P] giving
    (P(r = i | v) [P, K, 1], P(q = 0 | v) [P, K]) or (None, None); None where the kernel is not the same function
    (not built, not the fast kernel, not float32)."""
    kern = kernels.fused()
    if kern is None or not ctx.fast or ctx.dtype != torch.float32:
        return None
    p, kn, K = ctx.params, ctx.kernel, logr.shape[1]
    if isinstance(draws, ClassDraws):
        # the deviations draw-major, (step, axis) in a row (``draw_major``): a window's consecutive steps share
        # cache lines, where the step-major tables cost a cache miss per draw and step
        rows = draw_major(draws.tables)
        gather = (rows[..., 0], rows[..., 1], 2, 2 * rows.shape[1], draws.dev_row.contiguous(), draws.rel_x,
                  draws.rel_y, draws.rel_x.shape[1], draws.mean_row.contiguous())
    else:                                  # Bank.take: row t of the doubled tables, columns key .. key + K - 1
        dev = draws.prop
        empty = torch.empty(0, dtype=ctx.dtype)
        gather = (dev.dev_x, dev.dev_y, dev.dev_x.shape[1], 1, draws.rows[:, :1] + torch.arange(K), empty, empty, 0,
                  torch.empty(0, dtype=torch.long))
    c = [p.dt, p.sigma_x ** 2, p.u_max, *kn.risk.constants()]
    tables = (rel.contiguous(), vel.contiguous(), nrm.contiguous(), lat.contiguous(), dx.contiguous(), vm.contiguous())
    grid, u = kn.risk.grid.reshape(-1).contiguous(), kn.u.contiguous()

    def run(pr: Tensor, slot: Tensor):
        att, yld = kern.single_log_ratio(pr, slot.contiguous(), n, *tables, *gather, logr, grid, u, c, ctx.decisions)
        return (att, yld) if ctx.decisions else (None, None)
    return run


def _single_log_ratio(ctx: Context, pr, i, rel, vel, nrm, lat, vx, vy, d) -> tuple[Tensor, Tensor | None,
                                                                                  Tensor | None]:
    """[P, K] log L_t / N_t of pairs with one candidate vehicle (slot ``i``) in closed form:
    log(sigma(z) + sigma(-z) e^delta) = softplus(delta - z) - softplus(-z), delta -> 0 off R_t; with
    ``ctx.decisions`` also P(r = i | v) [P, K, 1] (the candidate indicator) and P(q = 0 | v) = sigmoid(delta - z)
    on R_t [P, K] (else None, None)."""
    p, kn = ctx.params, ctx.kernel
    dt, sx2 = p.dt, p.sigma_x ** 2
    q = lambda a: a[pr, i][:, None]                                  # [P, 1] pair quantities
    px, py = q(rel[..., 0]), q(rel[..., 1])
    la = lat[pr, i]
    sgn = torch.sign(la)[:, None]
    on_line = (1.0 - sgn.abs())
    fu = influence(la, kn.u, p.u_max)[:, None]
    a1 = dt * (fu - 1) / sx2                                         # delta = a1 dxhat.v + a2 |v|^2
    a2 = dt * dt * (1 - fu * fu) / (2 * sx2)
    vn = torch.addcmul(vx * q(nrm[..., 0]), vy, q(nrm[..., 1]))
    cand = vn.mul_(sgn).neg_().sign_().add_(on_line).clamp_(0.0, 1.0)   # v . z < 0, or on the line
    z = kn.risk.logit(px, py, px * px + py * py, vx - q(vel[..., 0]), vy - q(vel[..., 1]))
    delta = torch.addcmul(vx * d[:, :1], vy, d[:, 1:]).mul_(a1).addcmul_(torch.addcmul(vx * vx, vy, vy), a2)
    z.neg_()
    x = delta.mul_(cand).add_(z)
    lr = softplus(x).sub_(softplus(z))
    if not ctx.decisions:
        return lr, None, None
    return lr, cand[..., None], torch.sigmoid(x).mul_(cand)


def gain_log_ratio(ctx: Context, prop: Proposal, obs: Tensor, vmean: Tensor, rows: Tensor) -> Tensor:
    """[B, K]: sum_t log N_t / N^h_t = sum_t [|dxhat_t - h v_{t-1} dt|^2 - |dxhat_t - v_{t-1} dt|^2] / (2 sigma_x^2)
    for the samples ``v = vmean + dev`` of proposal ``prop`` (gain h), up to a constant per window.

    In v = vmean + dev the part that varies with the sample is sum_t c_t . dev_{t-1} + (h^2 - 1) dt^2 sum_t |dev_{t-1}|^2
    with c_t = 2 (h^2 - 1) dt^2 vmean_{t-1} - 2 (h - 1) dt dxhat_t.
    """
    h, dt, K = prop.gain, ctx.params.dt, rows.shape[1]
    a = (h * h - 1) * dt * dt
    c = (2 * a * vmean[:, :-1] - 2 * (h - 1) * dt * (obs[:, 1:] - obs[:, :-1])).to(ctx.dtype)   # [B, n, 2]
    key = rows[:, 0]
    out = ctx.bank.take(prop.sq, 0, key, K).mul_(a)                               # [B, K]
    for t in range(c.shape[1]):
        out.addcmul_(ctx.bank.take(prop.dev_x, t, key, K), c[:, t, :1])
        out.addcmul_(ctx.bank.take(prop.dev_y, t, key, K), c[:, t, 1:])
    return out.div_(2 * ctx.params.sigma_x ** 2)


def decisions(ctx: Context, lr: LogRatio, weights: Tensor, n_vehicles: int, n_obs: int,
              p_scale: Tensor | None = None) -> DecisionMarginals | None:
    """The functional of one importance step: the decisions of its draws (``sampling.decisions``), or None
    without ``ctx.decisions``."""
    if not ctx.decisions:
        return None
    return reduce_decisions(lr.blocks, weights, n_obs - 1, n_vehicles, p_scale)


def kalman_step(ctx: Context, prop: Proposal, obs: Tensor, y: Tensor, veh: Vehicles, rows: Tensor) -> Step:
    """The importance step of the gain-h Kalman proposal ``prop`` (h = 1: the q = 1 proposal): particles
    ``vmean + dev[rows]`` (the bank's), log ratio ``sum_t log L_t / N_t`` (+ ``gain_log_ratio`` for h != 1),
    normalise, the decisions."""
    n_obs, V = obs.shape[1], veh.pos.shape[1]

    def log_ratio(vmean: Tensor):
        lr = observed_log_ratio(ctx, BankDraws(prop, rows), obs, veh, vmean)
        if prop.gain == 1.0:
            return lr.log_ratio.to(torch.float64), lr
        return (lr.log_ratio + gain_log_ratio(ctx, prop, obs, vmean, rows)).to(torch.float64), lr

    return importance_step(lambda: prop.mean(y), log_ratio, lambda _, lr, w: decisions(ctx, lr, w, V, n_obs))


def keep_better(w: ObservedWeights, idx: Tensor, step: Step, vmean: Tensor, dev29: Tensor,
                scale: Tensor | None = None, transient: Tensor | None = None, e_rho: Tensor | None = None) -> Tensor:
    """Where ``step`` (the windows ``idx`` [W]) has a larger ESS than ``w``'s proposal, make it theirs, in place
    (weights, particles' centre and v_29 deviations ``vmean`` [W, n_obs, 2], ``dev29`` [W, K, 2], classes'
    ``scale``, decisions); returns the [W] bool of the windows that changed."""
    better = step.weighted.ess > w.ess[idx]
    b = idx[better]
    w.log_ratio[b], w.ess[b], w.vmean[b], w.dev29[b] = (step.weighted.log_ratio[better], step.weighted.ess[better],
                                                        vmean[better], dev29[better])
    if scale is not None:
        w.scale[b] = scale[better]
    if transient is not None:
        w.transient[b] = transient[better]
    if e_rho is not None:
        w.e_rho[b] = e_rho[better]
    if w.decisions is not None:
        w.decisions.put(b, step.functionals.select(better))
    return better


def refine(ctx: Context, obs: Tensor, y: Tensor, veh: Vehicles, rows: Tensor, weak: Tensor, w: ObservedWeights) -> int:
    """The windows ``weak`` [W] (their ``obs``, ``y``, ``veh``, ``rows``) through the gain-h proposals, same bank
    rows: while a window's ESS stays below ``refine_fraction`` x K it tries the next gain and keeps the proposal
    with the largest ESS so far, written into ``w``'s tensors at its row. Returns how many changed proposal."""
    K, n_obs = rows.shape[1], obs.shape[1]
    changed = torch.zeros(len(weak), dtype=torch.bool)
    todo = torch.arange(len(weak))                                           # positions in ``weak`` still weak
    for gain in GAINS:
        prop = ctx.proposal(gain)
        r = rows[todo]
        step = kalman_step(ctx, prop, obs[todo], y[todo], veh.select(todo), r)
        changed[todo[keep_better(w, weak[todo], step, step.particles, prop.dev[r, n_obs - 1])]] = True
        todo = todo[w.ess[weak[todo]] < ctx.options.refine_fraction * K]
        if not len(todo):
            break
    return int(changed.sum())


def observed_weights(ctx: Context, obs: Tensor, veh: Vehicles, rows: Tensor) -> ObservedWeights:
    """The q = 1 proposal's weights, then the gain-h proposals for the weak windows (``refine``); with J > 1
    scale classes, ``class_weights``."""
    K, n_obs = rows.shape[1], obs.shape[1]
    y = (obs[:, 1:] - obs[:, :-1]) / ctx.params.dt                  # [B, n_obs - 1, 2]
    if ctx.params.n_scales > 1 or ctx.params.has_transient:
        return class_weights(ctx, obs, y, veh, rows)
    prop = ctx.proposal(1.0)
    step = kalman_step(ctx, prop, obs, y, veh, rows)
    wt = step.weighted
    w = ObservedWeights(wt.log_ratio, wt.ess, step.particles, prop.dev[rows, n_obs - 1], 0, step.aux.stats, None,
                        step.functionals)
    weak = (w.ess < ctx.options.refine_fraction * K).nonzero().squeeze(-1)
    if len(weak):
        w = w._replace(refined=refine(ctx, obs[weak], y[weak], veh.select(weak), rows[weak], weak, w))
    return w


# --------------------------------------------------------------------------------------------------
# J > 1 scale classes (osp_pyro.model's ``scale`` site)
# --------------------------------------------------------------------------------------------------
# Proposal q_h(c, v) = p_h(c | y) q_h(v | c, y), q_h(v | c, y) the gain-h Kalman posterior of class c (random-walk
# sd s_c sigma_v) and p_h(c | y) ∝ pi_c(a) Z_{h,c}(y) its closed-form evidence (``kalman.class_log_evidence``). Since
# q_h(v | c, y) = p(v | c) prod_t N^h_t / Z_{h,c}(y), q_h(c, v) = p(c) p(v | c) prod_t N^h_t / Z_h(y): the ratio to
# the target p(c) p(v | c) prod_t L_t is prod_t L_t / N^h_t up to a window constant -- today's weights. The K
# samples are allocated to the classes by stratified inverse CDF of p_h(c | y) (u_k = (k + 1/2) / K: deterministic
# given the window's data, so independent of batching); sample k then takes the class's FFBS deviation of its
# own bank row.
def class_log_posterior(ctx: Context, y: Tensor, gain: float, log_prior: Tensor) -> Tensor:
    """[B, J] log p_h(c | y): the gain-h model observes y / h with noise sd obs_sd / h; ``log_prior`` [B, J]."""
    ll = class_evidence(ctx, y, gain) + log_prior
    return ll - ll.logsumexp(-1, keepdim=True)


def class_evidence(ctx: Context, y: Tensor, gain: float = 1.0) -> Tensor:
    """[B, J] log Z_{h,c}(y): each scale class's closed-form evidence of y / h at noise sd obs_sd / h (the q = 1
    model at h = 1), with the classes' transients if the model has them (``sampling.transient``)."""
    from inference.kalman import class_log_evidence
    p = ctx.params
    sigmas = torch.tensor(p.velocity_scales, dtype=torch.float64) * p.sigma_v
    if p.has_transient:
        return transient_log_evidence(y / gain, sigmas, ctx.obs_sd / gain, *p.transients, p.transient_along or None)
    return class_log_evidence(y / gain, sigmas, ctx.obs_sd / gain)


def allocate(log_post: Tensor, K: int) -> Tensor:
    """[B, K] long: the classes of the K samples, stratified by p(c | y) (classes in order along k)."""
    cdf = log_post.exp().cumsum(-1)
    cdf[:, -1] = 1.0 + 1e-9
    u = (torch.arange(K, dtype=torch.float64) + 0.5) / K
    return torch.searchsorted(cdf.contiguous(), u.expand(len(cdf), K).contiguous()).clamp_max_(cdf.shape[1] - 1)


def class_fractions(cls: Tensor, J: int) -> Tensor:
    """[B, J] float64: the fraction of each window's K draws in each class (``cls`` [B, K] long), counted by one
    scatter (count / K is exactly the mean of the K indicators)."""
    counts = torch.zeros(cls.shape[0], J, dtype=torch.float64)
    return counts.scatter_add_(1, cls, torch.ones(cls.shape, dtype=torch.float64)).div_(cls.shape[1])


class ClassTables(NamedTuple):
    """The classes' FFBS deviations of one gain, step-major (hot dtype): class c, bank row r at column c M + r."""
    dev_x: Tensor        # [n_obs, J M]
    dev_y: Tensor
    diff: Tensor         # [J M, 2 (n_obs - 1)] the increments dev_t - dev_{t-1}, (t, axis) per row
    max_dev: Tensor      # [J, n_obs] float64 max over rows of |dev_c[r, t]|
    smoother: Tensor     # [J, n_obs, n_obs - 1] float64: E_q[v | y, c] = S_c y / h (``Proposal.mean``)


TABLES: dict[tuple, ClassTables] = {}      # class_tables of this process, by the classes' proposal arguments
MAX_TABLES = len(GAINS) + 1                # one parameter set's gains (about 60 MB each with 8 classes)


def class_tables(ctx: Context, gain: float) -> ClassTables:
    """The gain's ``ClassTables``, built once per process and parameter set (every batch's context reuses them;
    forked workers inherit them)."""
    p = ctx.params
    # the transient's class proposals differ from the random walk's at the same arguments (``Context.class_proposal``)
    key = (tuple(ctx.proposal_args(gain, float(p.sigma_v * s)) for s in ctx.scales), p.transients)
    if key not in TABLES:
        props = [ctx.class_proposal(gain, c) for c in range(p.n_scales)]
        cat = torch.cat([q.dev for q in props], 0)                                   # [J M, n_obs, 2] float64
        inc = torch.diff(cat, dim=1).reshape(len(cat), -1)
        while len(TABLES) >= MAX_TABLES:
            TABLES.pop(next(iter(TABLES)))
        TABLES[key] = ClassTables(cat[..., 0].T.to(ctx.dtype).contiguous(), cat[..., 1].T.to(ctx.dtype).contiguous(),
                                  inc.to(ctx.dtype).contiguous(), torch.stack([q.max_dev for q in props]),
                                  torch.stack([q.smoother for q in props]))
    return TABLES[key]


class ClassDraws(NamedTuple):
    """The K draws of B windows from the scale-class mixture proposal, ``centre + rel_c + dev_c[r]`` (class c, bank
    row r of each draw), read where they are needed rather than written out: ``at`` the (window, step) pairs that
    ``observed_log_ratio`` evaluates, ``column`` for v_29, ``sum_sq_increments`` for the scale posterior."""
    tables: ClassTables
    rel_x: Tensor        # [n_obs, J B] hot: mean of class c minus centre, window b at column c B + b
    rel_y: Tensor
    rel_diff: Tensor     # [J B, 2 (n_obs - 1)] hot: the class means' increments
    dev_row: Tensor      # [B, K] c M + r of each draw
    mean_row: Tensor     # [B, K] c B + b
    cls: Tensor          # [B, K] the draws' classes
    centre: Tensor       # [B, n_obs, 2] float64
    max_dev: Tensor      # [B, 1, n_obs] float64: |v_t - centre_t| of every draw of the window is at most this

    @property
    def rows(self) -> Tensor:
        return self.dev_row

    def at(self, b: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """(v_x, v_y) - centre, [P, K] hot dtype, of windows ``b`` [P] at steps ``t`` [P]."""
        JM, JB = self.tables.dev_x.shape[1], self.rel_x.shape[1]
        dev, rel = self.dev_row[b].add_(t[:, None] * JM).view(-1), self.mean_row[b].add_(t[:, None] * JB).view(-1)
        shape = (len(b), self.dev_row.shape[1])
        return tuple(d.view(-1).index_select(0, dev).view(shape).add_(r.view(-1).index_select(0, rel).view(shape))
                     for d, r in ((self.tables.dev_x, self.rel_x), (self.tables.dev_y, self.rel_y)))

    def column(self, t: int) -> Tensor:
        """[B, K, 2] float64: v_t - centre_t of every draw."""
        d, r = self.dev_row.view(-1), self.mean_row.view(-1)
        return torch.stack([a[t].index_select(0, d).add_(c[t].index_select(0, r))
                            for a, c in ((self.tables.dev_x, self.rel_x), (self.tables.dev_y, self.rel_y))],
                           -1).to(torch.float64).view(*self.dev_row.shape, 2)

    def dense(self) -> tuple[Tensor, Tensor]:
        """(vx, vy) [B K, n_obs] hot dtype: every draw relative to the centre, written out."""
        d, r = self.dev_row.view(-1), self.mean_row.view(-1)
        return tuple(a.index_select(1, d).add_(c.index_select(1, r)).T.contiguous()
                     for a, c in ((self.tables.dev_x, self.rel_x), (self.tables.dev_y, self.rel_y)))

    def sum_sq_increments(self, block: int = 2048) -> Tensor:
        """[B, K] float64: sum_t |v_t - v_{t-1}|^2 of every draw (the increments of its class mean plus those of
        its deviation), computed ``block`` draws at a time so that the temporaries stay in cache."""
        d, r = self.dev_row.view(-1), self.mean_row.view(-1)
        kern = kernels.fused() if self.rel_diff.dtype == torch.float32 else None
        if kern is not None and 32 <= self.rel_diff.shape[1] < 64:     # steps.cpp: the same sums (torch's order)
            out = kern.sum_sq_increments(self.tables.diff.contiguous(), self.rel_diff.contiguous(), d.contiguous(),
                                         r.contiguous())
            return out.to(torch.float64).view(self.dev_row.shape)
        out = torch.empty(len(d), dtype=self.rel_diff.dtype)
        for a in range(0, len(d), block):
            inc = self.tables.diff.index_select(0, d[a:a + block]).add_(self.rel_diff.index_select(0, r[a:a + block]))
            torch.sum(inc.square_(), -1, out=out[a:a + block])
        return out.to(torch.float64).view(self.dev_row.shape)


def mixture_draws(ctx: Context, y: Tensor, rows: Tensor, gain: float, log_prior: Tensor) -> ClassDraws:
    """The ``ClassDraws`` of the gain-h mixture proposal for observed velocities ``y`` [B, n_obs - 1, 2], bank rows
    ``rows`` [B, K]: classes by ``allocate``, centre the allocation-weighted mean of the classes' proposal means
    (E_q[v | allocation])."""
    B, K = rows.shape
    J, M = ctx.params.n_scales, ctx.bank.rows
    cls = allocate(class_log_posterior(ctx, y, gain, log_prior), K)
    frac = class_fractions(cls, J).T.contiguous()                                    # [J, B]
    tables = class_tables(ctx, gain)
    means = torch.stack([smooth(sm, y) for sm in tables.smoother], 0)                # [J, B, n_obs, 2]
    centre = (frac[..., None, None] * means).sum(0)
    kern = kernels.fused() if ctx.dtype == torch.float32 else None
    if kern is not None:             # steps.cpp: the code below in one pass (the same roundings)
        rel, bound, inc = kern.class_offsets(means, centre, frac, tables.max_dev.contiguous())
    else:
        rel, bound, inc = class_offsets(means, centre, frac, tables.max_dev, ctx.dtype)
    mean_row = cls * B + torch.arange(B)[:, None]
    return ClassDraws(tables, rel[0], rel[1], inc, cls * M + rows, mean_row, cls, centre, bound[:, None])


def class_offsets(means: Tensor, centre: Tensor, frac: Tensor, max_dev: Tensor,
                  dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """(rel [2, n_obs, J B] hot: the class means [J, B, n_obs, 2] minus the centre [B, n_obs, 2], axis- and
    step-major, window b of class c at column c B + b; the bound [B, n_obs] of |v - centre| over the classes of
    ``frac`` [J, B] > 0, ``max_dev`` [J, n_obs] each class's largest deviation; the means' increments [J B,
    2 (n_obs - 1)] hot)."""
    J, B, T = means.shape[:3]
    rel64 = means - centre
    rel = torch.empty(2, T, J, B, dtype=dtype).copy_(rel64.permute(3, 2, 0, 1)).view(2, T, J * B)   # one rounding copy
    # |v - centre| <= |rel_c| + max_r |dev_c[r]| over the classes the window's draws have
    bound = torch.where(frac[..., None] > 0, torch.linalg.vector_norm(rel64, dim=-1) + max_dev[:, None], 0.0)
    return rel, bound.amax(0), torch.diff(means, dim=2).reshape(J * B, -1).to(dtype)


def prepare(ctx: Context) -> None:
    """Build what the context's predictions build on first use, once per process: the gain-h proposals and, with
    scale classes, their ``class_tables`` (``bench predict`` before its clock, as a long-running predictor has)."""
    for gain in (1.0, *GAINS):
        ctx.proposal(gain)
        if ctx.params.n_scales > 1:
            class_tables(ctx, gain)


def class_draws(ctx: Context, y: Tensor, rows: Tensor, gain: float,
                log_prior: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``mixture_draws`` written out: (vx, vy [B K, n_obs] hot dtype, every draw relative to the centre; classes
    [B, K]; centre [B, n_obs, 2] float64)."""
    d = mixture_draws(ctx, y, rows, gain, log_prior)
    return (*d.dense(), d.cls, d.centre)


def transient_draws(ctx: Context, y: Tensor, rows: Tensor, gain: float, cls: Tensor) -> Tensor | None:
    """[B, K, 2] float64: e_29 of each sample of ``class_draws`` (its class ``cls`` [B, K] and bank row),
    ``e_gain_c . (mean_c + dev_c[row]) + sd z`` (``sampling.transient``); None without the transient."""
    if not ctx.params.has_transient:
        return None
    B, K = rows.shape
    J, M = ctx.params.n_scales, ctx.bank.rows
    tp = [ctx.transient(gain, c) for c in range(J)]
    em = torch.stack([transient_mean(t.e_gain, t.proposal.mean(y)) for t in tp], 0)                # [J, B, 2]
    ed = torch.cat([t.e_dev for t in tp], 0)                                                       # [J M, 2]
    return em[cls, torch.arange(B)[:, None]] + ed[cls * M + rows]


def class_step(ctx: Context, obs: Tensor, y: Tensor, veh: Vehicles, rows: Tensor, gain: float,
               log_prior: Tensor) -> Step:
    """The importance step of the gain-h mixture proposal: particles ``mixture_draws``, log ratio
    ``sum_t log L_t / N^h_t`` float64, normalise, the decisions with the scale class's posterior."""
    B, K = rows.shape
    n_obs, V, p = obs.shape[1], veh.pos.shape[1], ctx.params

    def log_ratio(draws: ClassDraws):
        lr = observed_log_ratio(ctx, draws, obs, veh, draws.centre)
        logr = lr.log_ratio.to(torch.float64)
        if gain != 1.0:          # sum_t log N_t / N^h_t = sum_t [|dx - h v dt|^2 - |dx - v dt|^2] / (2 sigma_x^2)
            dt, sx2 = p.dt, p.sigma_x ** 2
            dx = (obs[:, 1:] - obs[:, :-1])[:, None]
            vx, vy = draws.dense()
            v = torch.stack([vx, vy], -1).to(torch.float64).view(B, K, -1, 2)[:, :, :-1] + draws.centre[:, None, :-1]
            logr = logr + ((dx - gain * dt * v).square() - (dx - dt * v).square()).sum((-1, -2)) / (2 * sx2)
        return logr, lr

    def functionals(draws: ClassDraws, lr: LogRatio, w: Tensor):
        if not ctx.decisions:
            return None
        sigmas = torch.tensor(p.velocity_scales, dtype=torch.float64) * p.sigma_v
        return decisions(ctx, lr, w, V, n_obs, scale_posterior(draws.sum_sq_increments(), 2 * (n_obs - 1), sigmas,
                                                               log_prior, w))

    return importance_step(lambda: mixture_draws(ctx, y, rows, gain, log_prior), log_ratio, functionals)


def class_weights(ctx: Context, obs: Tensor, y: Tensor, veh: Vehicles, rows: Tensor) -> ObservedWeights:
    """``observed_weights`` with the scale-class mixture proposals (q = 1, then gain h for weak windows)."""
    B, K = rows.shape
    p = ctx.params
    scales = torch.tensor(p.free_scales, dtype=torch.float64)                   # f_c: the free steps' sd factor
    ahead = vehicle_ahead(obs, veh.pos, veh.mask, p) if p.ahead_scale_probs else None
    log_prior = p.scale_prior(ahead).log().expand(len(obs), p.n_scales)         # [B, J] log pi_c(a)
    # the forward's decay of each sample's e_29: its class's rate on the free steps (OSPParams.free_transient_rhos)
    rhos = torch.tensor(p.free_transient_rhos, dtype=torch.float64) if p.class_transient_scales else None

    def v29(step: Step) -> Tensor:                                              # [W, K, 2] v_29 - centre
        return step.particles.column(-1)

    step = class_step(ctx, obs, y, veh, rows, 1.0, log_prior)
    cls, centre = step.particles.cls, step.particles.centre
    e29 = transient_draws(ctx, y, rows, 1.0, cls)
    w = ObservedWeights(step.weighted.log_ratio, step.weighted.ess, centre, v29(step), 0, step.aux.stats, scales[cls],
                        step.functionals, e29, None if rhos is None else rhos[cls])
    todo = (w.ess < ctx.options.refine_fraction * K).nonzero().squeeze(-1)
    changed = torch.zeros(B, dtype=torch.bool)
    for gain in GAINS if len(todo) else ():
        step = class_step(ctx, obs[todo], y[todo], veh.select(todo), rows[todo], gain, log_prior[todo])
        cls, centre = step.particles.cls, step.particles.centre
        e29 = transient_draws(ctx, y[todo], rows[todo], gain, cls)
        changed[todo[keep_better(w, todo, step, centre, v29(step), scales[cls], e29,
                                 None if rhos is None else rhos[cls])]] = True
        todo = todo[w.ess[todo] < ctx.options.refine_fraction * K]
        if not len(todo):
            break
    return w._replace(refined=int(changed.sum()))
