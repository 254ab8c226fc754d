"""The 50 free steps of every sample (t = 30..79), from ``x_29 = xhat_29``.

At step t the mixture at the *simulated* state ``(x_{t-1}, v_{t-1})`` and the vehicles at t-1 is sampled with the
step's bank uniform and ``x_t = x_{t-1} + g v_{t-1} dt``. The desired velocity has two readings
(``options["forward"]``):

* ``"posterior-mean"``: every sample starts from the importance estimate of ``E[v_29 | data]`` and
  keeps it; the K samples differ in their attention / yield decisions only and are equally weighted (the
  observed-window weights went into the velocity). The paper's E[d] / RMSE reward sharpness, and the random
  walk's spread at 5 s scores worse than its mean on them.
* ``"sample"`` (default): the model's posterior predictive, as the paper samples it: sample k continues from its
  own ``v_29`` with ``v_t = v_{t-1} + N(0, (f_c sigma_v)^2 I)`` (``f_c`` its scale class's free-step factor, 1
  when J = 1) and keeps its weight ``w_k``; with ``OSPParams.free_rho`` < 1 the deviation from v_29 is damped,
  ``v_t = v_29 + rho (v_{t-1} - v_29) + N(..)`` (the bank's damped sums, ``proposal.noise_bank``: the same code).

How it is fast (exact shortcuts). The free random walk and positions are prefix sums of bank noise
(``proposal.Bank``); interaction only adds a correction ``dt (g - 1) v_{t-1}`` at the steps where a sample
yields, applied at the end. A window is skipped at a step when a ball that provably contains every sample's
position (and one for the velocities) cannot meet any vehicle's candidate region (``Forward.possible``); the
others are evaluated per sample with a one- or two-vehicle closed form of the mixture, or the general kernel.
"""
from __future__ import annotations

import torch
from torch import Tensor

from inference.sampling.context import Context
from inference.sampling.proposal import Bank
from inference.sampling.vehicles import MARGIN, Vehicles, slots
from inference.util import kernels
from osp_pyro.drift import decay_tables
from osp_pyro.functions import influence
from osp_pyro.geometry import dot2, possible_candidate
from osp_pyro.interaction import mixture

OUT_DTYPE = torch.float64     # absolute positions (float32's resolution is 0.5 m at 5e6 m)


NORMS: dict[int, tuple] = {}       # norm_tables of the banks of this process, by id (with the bank, kept alive)


def norm_tables(bank: Bank) -> tuple[Tensor, Tensor]:
    """(|cz[s, r]|, |ccz[s, r]|) as [2M, n_pred] tables, bank row r's steps s < n_pred in its row (hot dtype,
    doubled as ``Bank``'s tables: the K rows key .. key + K - 1 of a window are one contiguous block), once per
    bank."""
    if id(bank) not in NORMS:
        while len(NORMS) >= 4:
            NORMS.pop(next(iter(NORMS)))
        n_pred = bank.cz_x.shape[0]
        NORMS[id(bank)] = (bank, torch.hypot(bank.cz_x, bank.cz_y).T.contiguous(),
                           torch.hypot(bank.ccz_x[:n_pred], bank.ccz_y[:n_pred]).T.contiguous())
    return NORMS[id(bank)][1:]


def radii(ctx: Context, dv: Tensor, key: Tensor, scale: Tensor | None, n_pred: int,
          block: int = 64) -> tuple[Tensor, Tensor]:
    """[n_pred, Bw] each: radii of balls around the centre dt j E[v_29] (relative to x_29) and E[v_29] that hold
    every sample's free x_{29+j} and v_{29+j}: the max over the window's own samples k (rows ``key + k``, v_29
    deviations ``dv`` [Bw, K] from E[v_29], class factors ``scale`` [Bw, K] or None) of dt j dv_k + dt sigma_v
    s_k |ccz_j| and dv_k + sigma_v s_k |cz_j|, plus ``MARGIN`` against rounding; ``block`` windows at a time
    (the [block, K, n_pred] temporaries stay in cache), each window's K rows of the tables one block copy."""
    dt, sv = ctx.params.dt, ctx.sigma_fwd
    Bw, K = dv.shape
    ncz_t, nccz_t = norm_tables(ctx.bank)
    s = torch.full_like(dv, sv) if scale is None else scale * sv
    jdt = torch.arange(n_pred, dtype=dv.dtype) * dt
    kern = kernels.fused() if dv.dtype == torch.float32 else None
    if kern is not None:                  # the same maxima in one pass per window (fused.cpp's radii)
        R0, Rv = kern.radii(ncz_t, nccz_t, key.contiguous(), dv.contiguous(), s.contiguous(), jdt, dt, MARGIN)
        return R0, Rv.T
    windows = lambda t: t.as_strided((t.shape[0] - K + 1, K * n_pred), (n_pred, 1))   # row key: rows key .. + K
    R0, Rv = torch.empty(Bw, n_pred, dtype=dv.dtype), torch.empty(Bw, n_pred, dtype=dv.dtype)
    for a in range(0, Bw, block):
        b = min(a + block, Bw)
        ncz, nccz = (windows(t).index_select(0, key[a:b]).view(b - a, K, n_pred) for t in (ncz_t, nccz_t))
        d, sk = dv[a:b, :, None], s[a:b, :, None]
        torch.amax(torch.addcmul(nccz.mul_(sk).mul_(dt), d, jdt), 1, out=R0[a:b])
        torch.amax(ncz.mul_(sk).add_(d), 1, out=Rv[a:b])
    return R0.T.contiguous().add_(MARGIN), Rv.T.add_(MARGIN)


def in_region(par: Tensor, lat: Tensor, vn: Tensor, l: float, u_max: float) -> Tensor:
    """bool R_t of each sample (``geometry.candidates`` of the vehicle frame ``par``, ``lat``, the velocity's
    normal part ``vn``): x_par >= -l, |x_perp| <= u_max, moving toward the line or on it, by comparisons (half
    the passes of float 0 / 1 indicators built from signs, and the same set: a difference of nearby floats is
    exact, so ``a - b > 0`` exactly when ``a > b``)."""
    m = par >= -l
    m &= lat.abs() <= u_max
    m &= (lat * vn < 0) | (lat == 0)
    return m


def thresholds(ctx: Context, y: Tensor, h: Tensor, n: Tensor, vc: Tensor, ok: Tensor, Rv: Tensor,
               n_pred: int) -> Tensor:
    """[n_pred, Bw, V] the skip test's thresholds (``Forward.possible``) of the vehicles at ``y`` (headings ``h``,
    normals ``n``) [Bw, V, n_pred, 2] (``ok`` [Bw, V, n_pred]) against the balls of centres dt j E[v_29] (``vc``
    [Bw, 2]) and velocity radii ``Rv`` [Bw, 1, n_pred] (hot dtype; steps.cpp's ``thresholds`` the same, fused)."""
    p, hot = ctx.params, y.dtype
    jj = torch.arange(n_pred, dtype=hot)
    cxx = (p.dt * jj)[None, None] * vc[:, None, None, 0] - y[..., 0]    # centre - vehicle, [Bw, V, n_pred]
    cxy = (p.dt * jj)[None, None] * vc[:, None, None, 1] - y[..., 1]
    hx, hy, nx, ny = h[..., 0], h[..., 1], n[..., 0], n[..., 1]
    par_c = cxx * hx + cxy * hy
    lat_c = cxx * nx + cxy * ny
    vn_c = vc[:, None, None, 0] * nx + vc[:, None, None, 1] * ny
    alat = lat_c.abs()
    need = torch.maximum(-ctx.kernel.l - par_c, alat - p.u_max)
    tw = torch.where(torch.sign(lat_c) * vn_c < Rv, float("-inf"), alat)
    thresh = torch.where(ok, torch.maximum(need, tw), float("inf"))
    return thresh.permute(2, 0, 1).contiguous()


class Forward:
    """The free steps of the windows that can meet a vehicle; see ``forward``."""

    def __init__(self, ctx: Context, v29: Tensor, vcenter: Tensor, veh: Vehicles, rows: Tensor, wins: Tensor,
                 n_obs: int, n_pred: int, scale: Tensor | None = None, e29: Tensor | None = None,
                 e_rho: Tensor | None = None, drift: Tensor | None = None):
        hot = ctx.dtype
        self.scale = None if scale is None else scale[wins].to(hot)               # [Bw, K] s_c per sample
        self.ctx, self.wins, self.K = ctx, wins, rows.shape[1]
        self.key = rows[wins, 0]
        v = v29[wins]
        self.v29x, self.v29y = v[..., 0].to(hot), v[..., 1].to(hot)
        self.vc = vcenter[wins]                                             # [Bw, 2] float64
        dv = (v - self.vc[:, None]).norm(dim=-1)                             # [Bw, K] |v_29 - E[v_29]|
        self.e29 = None
        if e29 is not None:
            # The transient's decay moves a velocity by (1 - rho^j) |e_29| <= |e_29| and its position by
            # xlost_j |e_29| <= dt j |e_29|: each sample's ball grows by |e_29|.
            e = e29[wins]
            self.e29 = (e[..., 0].to(hot), e[..., 1].to(hot))
            dv = dv + e.norm(dim=-1)
            if e_rho is None:
                lost, xlost = decay_tables(ctx.params.transient_rho, n_pred, ctx.params.dt)
                self.lost, self.xlost = lost.tolist(), xlost.tolist()
            else:                      # each sample's class decays at its own rate: [n_pred + 1] tables of [Bw, K]
                lost, xlost = decay_tables(e_rho[wins], n_pred, ctx.params.dt)
                self.lost, self.xlost = lost.to(hot).unbind(-1), xlost.to(hot).unbind(-1)
        self.drift = None
        if drift is not None:
            # The preferred-speed drift (osp_pyro.drift) moves every sample of a window by (1 - rho^j) d in velocity
            # and by at most dt j |d| in position: each sample's ball grows by |d|, as for the transient.
            d = drift[wins]                                                   # [Bw, 2]
            self.drift = (d[:, :1].to(hot), d[:, 1:].to(hot))                 # [Bw, 1] each
            dv = dv + d.norm(dim=-1, keepdim=True)
            gain, xgain = decay_tables(ctx.params.preferred_rho, n_pred, ctx.params.dt)
            self.gain, self.xgain = gain.tolist(), xgain.tolist()
        Bw = len(wins)
        self.cx = torch.zeros(Bw, self.K, dtype=hot)                         # accumulated dt (g - 1) v
        self.cy = torch.zeros(Bw, self.K, dtype=hot)
        self.rcorr = torch.zeros(Bw, dtype=torch.float64)
        f0 = n_obs - 1
        sl = slice(f0, f0 + n_pred)
        # the prediction's frames, rounded to the hot dtype, then the windows (the same values as selecting first:
        # a contiguous gather of half the bytes)
        sub = lambda a, dtype=None: a[:, :, sl].to(dtype or a.dtype).index_select(0, wins)
        self.ok = sub(veh.ok)                                                   # [Bw, V, n_pred]
        self.y = sub(veh.pos, hot)                                              # [Bw, V, n_pred, 2] relative to x_29
        self.yv, self.h, self.n = sub(veh.vel, hot), sub(veh.heading, hot), sub(veh.normal, hot)
        # The skip test of every step at once (see ``possible``): vehicle i can be a candidate of some
        # sample at step j only if R_j + rcorr >= thresh[j, b, i], R_j the radius of the x ball without
        # the yield corrections, rcorr a running bound on them (hot dtype: the margin covers rounding).
        p = ctx.params
        dt = p.dt
        vc = self.vc.to(hot)
        R0, Rv = radii(ctx, dv.to(hot), self.key, self.scale, n_pred)
        self.R0 = R0                                                        # [n_pred, Bw]
        kern = kernels.fused() if hot == torch.float32 else None
        # with the thresholds, one row per (window, step, vehicle): y, y_v, heading, normal (8 numbers), for
        # one-gather lookups
        if kern is not None:          # steps.cpp's thresholds: ``thresholds`` and the table in one pass
            self.thresh, self.table = kern.thresholds(self.y, self.yv, self.h, self.n, vc.contiguous(), self.ok,
                                                      Rv.T.contiguous(), dt, ctx.kernel.l, p.u_max)
        else:
            self.thresh = thresholds(ctx, self.y, self.h, self.n, vc, self.ok, Rv.T[:, None], n_pred)
            self.table = torch.cat([self.y, self.yv, self.h, self.n], -1).transpose(1, 2).reshape(-1, 8).contiguous()
        self.rcorr = torch.zeros(Bw, dtype=hot)
        self.V = self.y.shape[1]
        self.deltas: list[tuple[Tensor, Tensor, Tensor]] = []
        self.stats = {"fwd_window_steps": 0, "fwd_samples": 0, "fwd_yields": 0}

    def possible(self, j: int) -> Tensor:
        """[Bw, V]: could some sample have vehicle i in R_t at this step? (False only if provably not.)

        Every sample's x_{t-1} lies in the ball of centre dt j E[v_29] (relative to x_29) and radius
        R0_j + rcorr (``radii``; rcorr: a bound on the yield corrections so far), and v_{t-1} in the ball of
        centre E[v_29] and radius Rv_j; the step's test (x_par >= -l, |x_perp| <= u_max, moving toward the
        line) is impossible for the whole balls iff R < thresh (precomputed in ``__init__``).
        """
        return (self.R0[j] + self.rcorr)[:, None] >= self.thresh[j]

    def state(self, act: Tensor, j: int):
        """x_{t-1} (relative to x_29) and v_{t-1} of every sample of windows ``act``: four [a, K] tensors."""
        p, bank, K = self.ctx.params, self.ctx.bank, self.K
        dt, sv = p.dt, self.ctx.sigma_fwd
        key = self.key.index_select(0, act)
        g = lambda a: bank.take(a, j, key, K)
        r = lambda a: a.index_select(0, act)
        v29x, v29y = r(self.v29x), r(self.v29y)
        cx, cy = r(self.cx), r(self.cy)                     # the yield corrections so far
        ux, uy = v29x, v29y                                 # the velocity of this step without innovations
        if self.e29 is not None:       # the transient decays: v_29 - (1 - rho^j) e_29, and x loses dt sum of it
            ex, ey = r(self.e29[0]), r(self.e29[1])
            if isinstance(self.xlost, list):
                cx, cy = cx.add_(ex, alpha=-self.xlost[j]), cy.add_(ey, alpha=-self.xlost[j])
                ux, uy = v29x.add(ex, alpha=-self.lost[j]), v29y.add(ey, alpha=-self.lost[j])
            else:
                xl, lo = r(self.xlost[j]), r(self.lost[j])
                cx, cy = cx.sub_(ex * xl), cy.sub_(ey * xl)
                ux, uy = v29x - ex * lo, v29y - ey * lo
        if self.drift is not None:     # the drift toward the preferred speed: v_29 + (1 - rho^j) d, x gains dt sum
            dx, dy = r(self.drift[0]), r(self.drift[1])
            cx, cy = cx + dx * self.xgain[j], cy + dy * self.xgain[j]
            ux, uy = ux + dx * self.gain[j], uy + dy * self.gain[j]
        if sv == 0.0:                  # velocity held constant (forward = "posterior-mean"): no innovations
            return key, cx.add_(v29x, alpha=dt * j), cy.add_(v29y, alpha=dt * j), ux, uy
        cx_, cy_, zx, zy = g(bank.ccz_x), g(bank.ccz_y), g(bank.cz_x), g(bank.cz_y)
        if self.scale is not None:                  # innovations of sd s_c sigma_v
            s = r(self.scale)
            cx_, cy_, zx, zy = cx_.mul_(s), cy_.mul_(s), zx.mul_(s), zy.mul_(s)
        xx = cx_.mul_(dt * sv).add_(v29x, alpha=dt * j).add_(cx)
        xy = cy_.mul_(dt * sv).add_(v29y, alpha=dt * j).add_(cy)
        vx = zx.mul_(sv).add_(ux)
        vy = zy.mul_(sv).add_(uy)
        return key, xx, xy, vx, vy

    def vehicle(self, act: Tensor, slot: Tensor, j: int) -> list[Tensor]:
        """[a, 1] columns y_x, y_y, v_x, v_y, h_x, h_y, n_x, n_y of vehicle ``slot`` of windows ``act``."""
        rows = self.table.index_select(0, (act * self.table.shape[0] // len(self.key)) + j * self.V + slot)
        return [c[:, None] for c in rows.unbind(1)]

    def apply(self, act: Tensor, k: Tensor, j: int, gx: Tensor, vx: Tensor, vy: Tensor) -> None:
        """Samples (act, k) yield with factor gx at this step: x_t gets dt (g - 1) v_{t-1} less than free."""
        dt = self.ctx.params.dt
        ddx, ddy = dt * (gx - 1) * vx, dt * (gx - 1) * vy
        self.cx.index_put_((act, k), ddx, accumulate=True)
        self.cy.index_put_((act, k), ddy, accumulate=True)
        # |corr_new| <= |corr_old| + |delta|: keep rcorr an upper bound of max_k |corr| per window.
        step_max = torch.zeros_like(self.rcorr).scatter_reduce_(0, act, torch.hypot(ddx, ddy).to(self.rcorr.dtype), "amax")
        self.rcorr += step_max
        self.deltas.append((self.wins[act] * self.K + k, torch.full_like(k, j), torch.stack([ddx, ddy], -1)))
        self.stats["fwd_yields"] += len(k)

    def _one_vehicle(self, act: Tensor, slot: Tensor, j: int, xx, xy, vx, vy):
        """(candidate indicator, beta.z, lateral) [a, K] of vehicle ``slot`` for every sample of ``act``."""
        ctx, p = self.ctx, self.ctx.params
        risk, l = ctx.kernel.risk, ctx.kernel.l
        y_x, y_y, yv_x, yv_y, h_x, h_y, nx, ny = self.vehicle(act, slot, j)
        relx, rely = xx - y_x, xy - y_y
        par = torch.addcmul(relx * h_x, rely, h_y)
        lat = torch.addcmul(relx * nx, rely, ny)
        vn = torch.addcmul(vx * nx, vy, ny)
        z = risk.logit(relx, rely, torch.addcmul(relx * relx, rely, rely), vx - yv_x, vy - yv_y)
        return in_region(par, lat, vn, l, p.u_max).to(z.dtype), z, lat

    def _yielders(self, act: Tensor, yld: Tensor, j: int, lat: Tensor, vx: Tensor, vy: Tensor) -> None:
        """Apply the yields marked by the bool ``yld`` [a, K] (factor f_u of ``lat``)."""
        hit = yld.any(1).nonzero().squeeze(-1)                             # windows with a yield
        if len(hit) == 0:
            return
        a_h, k = yld.index_select(0, hit).nonzero(as_tuple=True)
        a_i = hit[a_h]
        gx = influence(lat[a_i, k], self.ctx.kernel.u, self.ctx.params.u_max)
        self.apply(act[a_i], k, j, gx, vx[a_i, k], vy[a_i, k])

    def step_single(self, act: Tensor, slot: Tensor, j: int) -> None:
        """Windows with exactly one possibly-candidate vehicle: a single-candidate mixture per sample.

        Yield iff the vehicle is in R_t and u < P(yield) = sigmoid(-z), i.e. z < log((1 - u) / u).
        """
        ctx, p, K = self.ctx, self.ctx.params, self.K
        key, xx, xy, vx, vy = self.state(act, j)
        y_x, y_y, yv_x, yv_y, h_x, h_y, nx, ny = self.vehicle(act, slot, j)
        relx, rely = xx - y_x, xy - y_y
        lat = torch.addcmul(relx * nx, rely, ny)
        cand = in_region(torch.addcmul(relx * h_x, rely, h_y), lat, torch.addcmul(vx * nx, vy, ny), ctx.kernel.l,
                         p.u_max)
        self.stats["fwd_samples"] += xx.numel()
        # beta.z only where the vehicle is in R_t (fewer than half the samples evaluated): elsewhere no yield
        at = cand.view(-1).nonzero().squeeze(-1)                             # flat a K + k
        if len(at) == 0:
            return
        row = at // K
        g = lambda a: a.reshape(-1).index_select(0, at)                      # noqa: E731
        px, py = g(relx), g(rely)
        z = ctx.kernel.risk.logit(px, py, torch.addcmul(px * px, py, py), g(vx) - yv_x.view(-1).index_select(0, row),
                                  g(vy) - yv_y.view(-1).index_select(0, row))
        thr = ctx.bank.thr[j].index_select(0, key.index_select(0, row).add_(at - row * K))    # the samples' thresholds
        yes = at[(thr > z).nonzero().squeeze(-1)]                   # thr - z > 0 exactly when thr > z (Sterbenz)
        if len(yes):
            a_i, k = yes // K, yes % K
            gx = influence(lat[a_i, k], ctx.kernel.u, p.u_max)
            self.apply(act[a_i], k, j, gx, vx[a_i, k], vy[a_i, k])

    def step_pair(self, act: Tensor, j: int) -> None:
        """Windows whose two vehicles may both be candidates (V = 2): the mixture of ``mixture()``,
        components (yield to 0, yield to 1, continue), sampled by inverse CDF with the step's uniform:
        w_i = p(r = i) P(q = 0 | i), p(r = i) the softmax of -z over the candidates."""
        key, xx, xy, vx, vy = self.state(act, j)
        zero = torch.zeros_like(act)
        c0, z0, lat0 = self._one_vehicle(act, zero, j, xx, xy, vx, vy)
        c1, z1, lat1 = self._one_vehicle(act, zero + 1, j, xx, xy, vx, vy)
        m = torch.minimum(z0, z1)                                           # stable softmax of -z
        e0, e1 = (m - z0).exp_().mul_(c0), (m - z1).exp_().mul_(c1)
        tot = (e0 + e1).clamp_min_(1e-30)
        w0 = e0.div_(tot).mul_(torch.sigmoid(-z0))                          # 0 when vehicle 0 is not in R_t
        w1 = e1.div_(tot).mul_(torch.sigmoid(-z1))
        u = self.ctx.bank.take(self.ctx.bank.uniform, j, key, self.K)
        y0 = w0 > u                                                         # u < w0
        y1 = (w0 + w1 > u) & ~y0                                            # w0 <= u < w0 + w1
        self.stats["fwd_samples"] += xx.numel()
        self._yielders(act, y0, j, lat0, vx, vy)
        self._yielders(act, y1, j, lat1, vx, vy)

    def step_general(self, act: Tensor, j: int) -> None:
        """Any number of candidates: the per-sample R_t, then the full mixture by inverse CDF."""
        ctx, p, bank = self.ctx, self.ctx.params, self.ctx.bank
        K = self.K
        idx, xx, xy, vx, vy = self.state(act, j)
        x = torch.stack([xx, xy], -1)                                        # [a, K, 2]
        v = torch.stack([vx, vy], -1)
        rel = x[:, :, None] - self.y[act, :, j][:, None]                     # [a, K, V, 2]
        h_, n_ = self.h[act, :, j][:, None], self.n[act, :, j][:, None]
        par = dot2(rel, h_)
        lat = dot2(rel, n_)
        vn = dot2(v[:, :, None], n_)
        cand = possible_candidate(self.ok[act, :, j][:, None], par, lat, ctx.kernel.l, p.u_max) & \
            ((lat * vn < 0) | (lat == 0))
        cand = cand.reshape(-1, cand.shape[-1])                              # [a K, V]
        self.stats["fwd_samples"] += cand.shape[0]
        anyc = cand.any(-1).nonzero().squeeze(-1)
        if len(anyc) == 0:
            return
        rel, lat = rel.reshape(-1, *rel.shape[2:]), lat.reshape(-1, lat.shape[-1])
        vf = v.reshape(-1, 2)
        uf = bank.take(bank.uniform, j, idx, K).reshape(-1)
        for g, rr, sl in slots(cand[anyc]):
            r = anyc[rr]                                                     # flat rows (a K)
            wa = act[r // K]
            prel, plat = rel[r[:, None], sl], lat[r[:, None], sl]            # [n, g, 2], [n, g]
            pvel = self.yv[wa[:, None], sl, j]
            vv = vf[r]
            cg = torch.ones_like(plat, dtype=torch.bool)
            log_w, fac = mixture(ctx.interaction(ctx.kernel, cg, prel[..., 0], prel[..., 1], vv[:, None, 0],
                                                 vv[:, None, 1], pvel[..., 0], pvel[..., 1], plat))
            cdf = log_w.exp().cumsum(-1)
            comp = (uf[r][:, None] >= cdf[:, :-1]).sum(-1)                   # chosen component (continue = g)
            yld = (comp < g).nonzero().squeeze(-1)
            if len(yld):
                ry = r[yld]
                gx = fac[yld].gather(-1, comp[yld, None])[:, 0]
                self.apply(act[ry // K], ry % K, j, gx, vv[yld, 0], vv[yld, 1])

    def run(self, n_pred: int) -> None:
        kern = fused_kernel(self)
        if kern is not None:
            run_fused(self, kern, n_pred)
            return
        for j in range(n_pred):                        # step s = j + 1: state at frame 29 + j, x_{30 + j}
            poss = self.possible(j)
            npos = poss.sum(-1)
            if not bool((npos > 0).any()):
                continue
            self.stats["fwd_window_steps"] += int((npos > 0).sum())
            if self.ctx.fast:
                single = (npos == 1).nonzero().squeeze(-1)
                if len(single):
                    self.step_single(single, poss[single].to(torch.int8).argmax(-1), j)
                multi = (npos > 1).nonzero().squeeze(-1)
                if len(multi) and self.V == 2:
                    self.step_pair(multi, j)
                    multi = multi[:0]
            else:
                multi = (npos > 0).nonzero().squeeze(-1)
            if len(multi):
                self.step_general(multi, j)


def fused_kernel(fw: Forward):
    """The compiled ``forward_step`` (``inference.util.kernels``) where it is the same function as ``run``'s torch
    path: the fast kernel in float32 with the random walk, without transient or drift; else None."""
    ctx = fw.ctx
    if not (ctx.fast and ctx.dtype == torch.float32 and ctx.sigma_fwd != 0.0 and fw.e29 is None
            and fw.drift is None):
        return None
    return kernels.fused()


def run_fused(fw: Forward, kern, n_pred: int) -> None:
    """``Forward.run`` with each step's skip test, single- and two-vehicle draws and yields in one compiled call
    (``fused.cpp``'s ``forward_step``, the same arithmetic); windows with more possible vehicles (V > 2) still go
    through ``step_general``."""
    ctx, p, kn, bank, K = fw.ctx, fw.ctx.params, fw.ctx.kernel, fw.ctx.bank, fw.K
    c = lambda t: t.contiguous()                                             # noqa: E731
    scale = torch.empty(0, dtype=ctx.dtype) if fw.scale is None else c(fw.scale)
    risk = kn.risk
    consts = [p.dt, ctx.sigma_fwd, kn.l, p.u_max, *risk.constants()]
    args = (c(fw.key), c(fw.v29x), c(fw.v29y), fw.cx, fw.cy, scale, c(bank.ccz_x), c(bank.ccz_y),
            c(bank.cz_x), c(bank.cz_y), c(bank.thr), c(bank.uniform), fw.table, n_pred, c(risk.grid.reshape(-1)),
            c(kn.u), consts, fw.V == 2)
    for j in range(n_pred):
        multi, yw, yk, dd, counts = kern.forward_step(j, fw.R0[j], fw.rcorr, fw.thresh[j], *args)
        steps, samples = counts.tolist()
        fw.stats["fwd_window_steps"] += steps
        fw.stats["fwd_samples"] += samples
        if len(yw):
            fw.deltas.append((fw.wins[yw] * K + yk, torch.full_like(yk, j), dd))
            fw.stats["fwd_yields"] += len(yw)
        if len(multi):
            fw.step_general(multi, j)


def forward(ctx: Context, origin: Tensor, v29: Tensor, veh: Vehicles, rows: Tensor, n_obs: int,
             n_pred: int, vcenter: Tensor, out: Tensor | None = None,
             scale: Tensor | None = None, e29: Tensor | None = None,
             e_rho: Tensor | None = None, drift: Tensor | None = None) -> tuple[Tensor, dict]:
    """Free steps from x_29 = xhat_29: absolute samples [B, K, n_pred, 2], float64 (``e29`` [B, K, 2] the transient,
    decaying at ``e_rho`` [B, K], each sample's class's rate, or None: ``transient_rho``; ``drift`` [B, 2] each
    window's preferred-speed drift ``osp_pyro.drift.preferred_drift``, closing at ``preferred_rho``, or None).

    Every sample follows its free (q = 1) path ``x_29 + dt s v_29 + dt sigma_v ccz[s]`` plus the
    corrections ``dt (g - 1) v_{t-1}`` of the steps where it yielded. Only windows where a vehicle can
    be a candidate are stepped (``Forward``, relative to x_29: ``veh`` is relative to the same ``origin``
    [B, 2] = x_29); the others are the free path exactly. The output is the float64 origin plus the
    displacement from it computed in the hot dtype (exact to float32 relative + float64 origin). ``out``: an
    optional preallocated [>= B, K, n_pred, 2] buffer to write into (fresh pages cost more than the arithmetic on
    this machine; ``bench`` reuses one buffer for all chunks), float64, or float32: the same float64 samples
    rounded once to float32 (what a float32 store of them holds; half the bytes written).
    """
    B, K = rows.shape
    has_veh = veh.ok[:, :, n_obs - 1:n_obs - 1 + n_pred].flatten(1).any(-1)
    wins = has_veh.nonzero().squeeze(-1)
    stats = {"fwd_window_steps": 0, "fwd_samples": 0, "fwd_yields": 0}
    deltas = []
    if len(wins):
        fw = Forward(ctx, v29, vcenter, veh, rows, wins, n_obs, n_pred, scale, e29, e_rho, drift)
        fw.run(n_pred)
        stats, deltas = fw.stats, fw.deltas
    # samples = origin + rel, rel = dt s v_29 + dt sigma_v ccz[s] (bank rows) + yield corrections, rel in the
    # hot dtype: a displacement it cannot hold is inf, which ``types.check_prediction`` reports.
    hot = ctx.dtype
    samples = torch.empty(B, K, n_pred, 2, dtype=OUT_DTYPE) if out is None else out[:B]
    A = torch.zeros(2, n_pred, 2, dtype=hot)                  # [2, 2 n_pred]: rows v_x, v_y; columns (s, axis)
    A[0, :, 0] = A[1, :, 1] = torch.arange(1, n_pred + 1, dtype=hot) * ctx.params.dt
    A = A.view(2, 2 * n_pred)
    sub = max(1, 32 * 100 // K)                       # windows per block: the block stays in L2 for the GEMM, copy, add
    rel = torch.empty(min(sub, B), K, n_pred, 2, dtype=hot)
    # a float32 ``out``: each block summed in float64 (while in cache), then rounded once into it: the float64
    # samples' own values, rounded (what a float32 store of them holds), at half the bytes written
    wide = None if samples.dtype == OUT_DTYPE else torch.empty(min(sub, B), K, n_pred, 2, dtype=OUT_DTYPE)
    if ctx.random_walk:                               # one row gather, then one GEMM pass per block
        coef = v29.reshape(B * K, 2).to(hot)
        # the origin tiled along (s, axis), so that adding it runs along contiguous rows of 2 n_pred (a broadcast
        # over the last dim of 2, or a mixed-dtype add, is several times slower; the sums are the same)
        tile = origin[:, None, :].expand(B, n_pred, 2).reshape(B, 1, 2 * n_pred)
    else:                                             # one free path per window (v_29 shared, no innovations)
        free = (v29[:, 0].to(hot) @ A).view(B, 1, n_pred, 2) + origin[:, None, None]     # [B, 1, n_pred, 2] float64
    if e29 is not None:                               # the transient's decay: x_{29+s} loses dt sum_{i<s} (1 - rho^i) e_29
        rho = ctx.params.transient_rho if e_rho is None else e_rho
        xlost = decay_tables(rho, n_pred, ctx.params.dt)[1][..., 1:]                  # [n_pred] or [B, K, n_pred]
    if drift is not None:
        xgain = decay_tables(ctx.params.preferred_rho, n_pred, ctx.params.dt)[1][1:]   # [n_pred]
    if ctx.random_walk and e29 is None and drift is None and assemble_fused(ctx, samples, rows, scale, coef, A[0, 0::2],
                                                                           origin, deltas):
        return samples, stats
    who, jumps = yield_jumps(deltas, B * K, n_pred, hot)
    for a in range(0, B, sub):
        b = min(B, a + sub)
        blk64 = samples[a:b] if wide is None else wide[:b - a]
        if ctx.random_walk:
            blk = ctx.bank.paths(rows[a:b, 0], K, rel[:b - a])
            if scale is not None:                     # sample k's class: innovations s_c sigma_v
                blk.mul_(scale[a:b, :, None, None].to(hot))
            blk.view((b - a) * K, 2 * n_pred).addmm_(coef[a * K:b * K], A)
            blk64.copy_(blk).view(b - a, K, 2 * n_pred).add_(tile[a:b])
        else:
            blk64.copy_(free[a:b].expand(b - a, K, n_pred, 2))
        if e29 is not None:
            blk64.sub_((xlost if xlost.dim() == 1 else xlost[a:b])[..., None] * e29[a:b].to(OUT_DTYPE)[:, :, None])
        if drift is not None:                         # the drift: x_{29+s} gains dt sum_{i<s} (1 - rho^i) d
            blk64.add_(xgain[None, None, :, None] * drift[a:b].to(OUT_DTYPE)[:, None, None, :])
        if who is not None:                           # the block's samples that yielded: rows a K .. b K - 1
            lo, hi = torch.searchsorted(who, torch.tensor([a * K, b * K])).tolist()
            blk64.view((b - a) * K, n_pred, 2).index_add_(0, who[lo:hi] - a * K, jumps[lo:hi])
        if wide is not None:
            samples[a:b].copy_(blk64)
    return samples, stats


def assemble_fused(ctx: Context, samples: Tensor, rows: Tensor, scale: Tensor | None, coef: Tensor, a: Tensor,
                   origin: Tensor, deltas: list) -> bool:
    """``forward``'s block loop (random walk, no transient or drift) and ``yield_jumps`` in one pass per sample,
    steps.cpp's ``assemble`` (the same roundings and sums in the same order, without yield_jumps' arrays of every
    yielding sample's steps), into ``samples`` [B, K, n_pred, 2]; False (nothing written) where the kernel is not
    the same function. ``coef`` [B K, 2] v_29, ``a`` [n_pred] (s + 1) dt, ``deltas``: ``Forward.deltas``."""
    kern = kernels.fused() if ctx.dtype == torch.float32 and samples.is_contiguous() else None
    if kern is None:
        return False
    B, K = rows.shape
    live = [d for d in deltas if len(d[0])]                   # (samples, their step (one per call), corrections)
    kern.assemble(ctx.bank.path.contiguous(), rows[:, 0].contiguous(),
                  torch.empty(0, dtype=ctx.dtype) if scale is None else scale.to(ctx.dtype).contiguous(),
                  coef.view(B, K, 2).contiguous(), a.contiguous(), origin.to(OUT_DTYPE).contiguous(),
                  [d[0].contiguous() for d in live], [int(d[1][0]) for d in live],
                  [d[2].to(ctx.dtype).contiguous() for d in live], samples)
    return True


def yield_jumps(deltas: list, n: int, n_pred: int, hot: torch.dtype) -> tuple[Tensor | None, Tensor | None]:
    """(the flat indices b K + k, ascending, of the ``n`` samples that ever yielded [W]; the sum of their yield
    corrections up to each step [W, n_pred, 2] float64), or (None, None) without any: the step-(j+1) correction
    enters x_{30+j} and every later position."""
    if not deltas:
        return None, None
    idx = torch.cat([d[0] for d in deltas])                                # flat sample index b K + k
    stp = torch.cat([d[1] for d in deltas])
    val = torch.cat([d[2] for d in deltas])
    mark = torch.zeros(n, dtype=torch.int64)
    mark[idx] = 1
    who = mark.nonzero().squeeze(-1)                                       # samples that ever yielded
    pos = mark.cumsum(0).sub_(1)                                           # their rank
    jump = torch.zeros(len(who) * n_pred, 2, dtype=hot)
    jump.index_add_(0, pos[idx] * n_pred + stp, val)                       # step-(j+1) correction enters x_{30+j}
    return who, jump.view(len(who), n_pred, 2).cumsum(1).to(OUT_DTYPE)
