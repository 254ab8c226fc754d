"""The proposals over the desired velocities v_0..v_29 of a window, and the keyed noise bank they draw from.

The q = 1 proposal is the exact posterior of the linear-Gaussian model ``y_t = v_t + N(0, (sigma_x / dt)^2 I)``
on ``y_t = dxhat_{t+1} / dt`` (``inference.kalman.velocity_model``, prior ``v_0 ~ N(0, V0_SCALE^2 I)``):

    q(v) = p(v) prod_t N(dxhat_t; v_{t-1} dt, sigma_x^2 I) / Z_q.

The gain-h proposal scales every step by h: ``q_h(v) = p(v) prod_t N(dxhat_t; h v_{t-1} dt, sigma_x^2 I) / Z_h``,
the same Kalman observing ``y_t / h`` with noise sd ``sigma_x / (h dt)``.

Every window shares the model and the observation mask, so the covariances, the FFBS gains and the smoother's
linear map are common to all of them: a draw is ``v = S y / h + A z`` with a fixed smoother matrix S and fixed
deviations ``A z`` (``kalman.backward_deviations``), computed once per bank row. Randomness comes only from the
keyed bank of ``inference.util.noise``: row r supplies the proposal's normals (frames 0..29), the forward
innovations and the forward uniforms, so a window's samples depend on its own data and key only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch
from torch import Tensor

from inference.kalman import backward_deviations, velocity_posterior
from inference.util.noise import NoiseBank

GAINS = (0.8, 0.6, 0.4, 0.25)   # the gain-h proposals a weak window tries (h = 1 is the q = 1 proposal)


@dataclass(frozen=True)
class Proposal:
    """The gain-h proposal's Kalman pieces per bank row (gain 1 is the q = 1 model)."""
    gain: float
    smoother: Tensor     # [n_obs, n_obs - 1] E[v_t | y] = sum_j S[t, j] y_j / h (float64; [.., 2]: per axis, ``smooth``)
    dev: Tensor          # [M, n_obs, 2]  A z: FFBS deviations from the smoothed mean (float64)
    dev_x: Tensor        # [n_obs, 2M] dev[..., 0] (hot dtype, doubled as in ``Bank``); dev_y likewise
    dev_y: Tensor
    max_dev: Tensor      # [n_obs] max over rows of |dev[:, t]|  (float64)
    sq: Tensor           # [1, 2M] sum over t < n_obs - 1 of |dev[:, t]|^2 (hot dtype, doubled)

    def mean(self, y: Tensor) -> Tensor:
        """[B, n_obs, 2]: E_q[v_t | y] of observed velocities ``y`` [B, n_obs - 1, 2]."""
        return smooth(self.smoother, y)


def smooth(smoother: Tensor, y: Tensor) -> Tensor:
    """[B, n_obs, 2] ``S y``: the smoother [n_obs, n_obs - 1] (both axes), or [n_obs, n_obs - 1, 2] one per axis (the
    heading frame's anisotropic transient, ``sampling.transient``), applied to ``y`` [B, n_obs - 1, 2]."""
    if smoother.dim() == 2:
        return torch.einsum("tj,bjc->btc", smoother, y)
    return torch.einsum("tjc,bjc->btc", smoother, y)


@dataclass(frozen=True)
class Bank:
    """Per bank row precomputations, laid out so that gathering the K consecutive rows of a window is
    one row copy: each per-step quantity is stored step-major and doubled, ``[S, 2M]`` with
    ``a[s, M + r] = a[s, r]``, so ``a[s, key : key + K]`` is contiguous for any key < M (``take``)."""
    bank: NoiseBank
    proposal: Proposal   # the q = 1 proposal (gain 1)
    cz_x: Tensor         # [n_pred, 2M]  cz[s] = sum_{i<s} rho^(s-1-i) z_f[i]: v_{29+s} = v_29 + sigma_v cz[s] (rho: free_rho)
    cz_y: Tensor
    ccz_x: Tensor        # [n_pred + 1, 2M]  ccz[s] = sum_{j<s} cz[j]: free x_{29+s} = x_29 + dt s v_29 + dt sigma_v ccz[s]
    ccz_y: Tensor
    path: Tensor         # [2M, n_pred * 2] dt sigma_v ccz[1..n_pred] per row, doubled (hot dtype)
    thr: Tensor          # [n_pred, 2M] log((1 - u) / u): a single candidate is yielded to iff beta.z < thr
    uniform: Tensor      # [n_pred, 2M] the forward decision uniforms
    max_cz: Tensor       # [n_pred] max over rows of |cz[:, s]|   (float64)
    max_ccz: Tensor      # [n_pred + 1]
    rows: int            # M

    @staticmethod
    def take(a: Tensor, step, key: Tensor, K: int) -> Tensor:
        """[P, K]: a[step_p, key_p + k] for k < K (``step`` an int or [P]); one row copy per p."""
        flat = a.reshape(-1)
        view = flat.as_strided((flat.numel() - K + 1, K), (1, 1))
        return view.index_select(0, step * a.shape[1] + key)

    def paths(self, key: Tensor, K: int, out: Tensor) -> Tensor:
        """``out`` [B, K, n_pred, 2] (hot dtype) := the free random-walk part dt sigma_v ccz[1..n_pred] of every sample."""
        W = self.path.shape[1]
        view = self.path.as_strided((self.rows, K, W), (W, W, 1))
        torch.index_select(view, 0, key, out=out.view(len(key), K, W))
        return out


def doubled(a: Tensor, dtype: torch.dtype) -> Tensor:
    """[M, S] -> [S, 2M] step-major and doubled (``Bank``): the transposing copy once, then its copy."""
    M = a.shape[0]
    out = torch.empty(a.shape[1], 2 * M, dtype=dtype)
    out[:, :M] = a.T
    out[:, M:] = out[:, :M]
    return out


def make_proposal(bank: NoiseBank, n_obs: int, sigma_v: float, obs_sd: float, gain: float, dtype: torch.dtype,
                  first: int = 0) -> Proposal:
    """The gain-``gain`` proposal of every bank row: the velocity model observed through ``y_t / h`` with noise
    sd ``obs_sd / h`` (``N(dxhat_t; h v dt, sigma_x^2 I)`` as a density of v).

    The n_obs - 1 velocity observations sit at frames ``first .. first + n_obs - 2`` (default 0:
    y_t = (xhat_{t+1} - xhat_t) / dt observes v_t and v_29 is unobserved).
    """
    post = velocity_posterior(n_obs, sigma_v, obs_sd, gain, first)
    dev = backward_deviations(post.gains, bank.normal[:, :n_obs])                    # [M, n_obs, 2]
    return Proposal(gain, post.smoother, dev, doubled(dev[..., 0], dtype), doubled(dev[..., 1], dtype),
                    dev.norm(dim=-1).amax(0), doubled(dev[:, :-1].square().sum((1, 2))[:, None], dtype))


@lru_cache(maxsize=16)
def bank_proposal(seed: int, steps: int, n_obs: int, sigma_v: float, obs_sd: float, gain: float,
                  dtype: torch.dtype, first: int = 0, antithetic: bool = False) -> Proposal:
    """``make_proposal`` on the bank of ``seed`` with ``steps`` steps, once per process and arguments (read-only):
    every prediction call of a run reuses the gain-h proposals instead of rebuilding them per batch."""
    return make_proposal(NoiseBank.create(seed, steps, 2, antithetic=antithetic), n_obs, sigma_v, obs_sd, gain,
                         dtype, first)


@lru_cache(maxsize=8)
def noise_bank(seed: int, n_obs: int, n_pred: int, sigma_v: float, obs_sd: float, dt: float, dtype: torch.dtype,
               first: int = 0, antithetic: bool = False, free_rho: float = 1.0) -> Bank:
    """The bank of ``seed`` with its q = 1 proposal and forward prefix sums (once per seed and parameter set);
    ``antithetic``: ``NoiseBank``'s balanced blocks of 4 rows (the deviations and prefix sums are linear in the
    normals, so a block's sum to zero too); ``free_rho`` < 1: the free velocity's deviation from v_29 is the damped
    sum ``cz[s] = rho cz[s-1] + z_f[s-1]`` (``OSPParams.free_rho``; 1: the walk's prefix sums)."""
    bank = NoiseBank.create(seed, n_obs + n_pred, 2, antithetic=antithetic)
    zf = bank.normal[:, n_obs:]                                      # forward innovations
    cz = torch.cat([torch.zeros_like(zf[:, :1]), zf[:, :-1].cumsum(1)], 1) if free_rho == 1.0 \
        else damped_sums(zf, free_rho)                                                # [M, n_pred, 2]
    ccz = torch.cat([torch.zeros_like(zf[:, :1]), cz.cumsum(1)], 1)                   # [M, n_pred + 1, 2]
    u = bank.uniform[:, n_obs:, 0]
    dbl = lambda a: doubled(a, dtype)
    path = (dt * sigma_v * ccz[:, 1:]).reshape(ccz.shape[0], -1)
    return Bank(bank, bank_proposal(seed, n_obs + n_pred, n_obs, sigma_v, obs_sd, 1.0, dtype, first, antithetic),
                dbl(cz[..., 0]), dbl(cz[..., 1]), dbl(ccz[..., 0]), dbl(ccz[..., 1]),
                torch.cat([path, path]).to(dtype).contiguous(), dbl(torch.log1p(-u) - torch.log(u)), dbl(u),
                cz.norm(dim=-1).amax(0), ccz.norm(dim=-1).amax(0), bank.normal.shape[0])


def damped_sums(zf: Tensor, rho: float) -> Tensor:
    """[M, n, 2]: ``c[0] = 0``, ``c[s] = rho c[s-1] + zf[:, s-1]`` of innovations ``zf`` [M, n, 2] (the free steps'
    damped velocity deviation per unit sd; ``osp_pyro.model.free_step_covariance`` is its covariance)."""
    out = torch.zeros_like(zf)
    for s in range(1, zf.shape[1]):
        out[:, s] = rho * out[:, s - 1] + zf[:, s - 1]
    return out


# --------------------------------------------------------------------------------------------------
# The per-step-gain proposal (``inference.sampling.stepgain``): the velocity model observed through gains g_t
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StepGainGaussian:
    """The per-step-gain Kalman posterior of v_0..v_{n_obs-1} of W windows under U random-walk priors (the distinct
    random-walk sds of the scale classes), per axis ``N(mean, P^-1)``.

    It is the Gaussian of ``p(v) prod_t exp E_g[log N(dxhat_t; g v_{t-1} dt, sigma_x^2 I)]`` for a per-step gain
    g_t with moments ``E[g_t]``, ``E[g_t^2]``: precision ``C^-1 + E[g_t^2] / r^2`` at the observed v_t,
    linear term ``E[g_t] y_t / r^2`` (r the velocity observations' sd). Gains 1: the q = 1 proposal. The random
    walk is Markov, so P is tridiagonal and its Cholesky factor ``L`` (``P = L L^T``) bidiagonal: every operation
    is O(n_obs) per draw."""
    mean: Tensor         # [W, U, n_obs, 2]
    diag: Tensor         # [W, U, n_obs]      P_tt
    off: Tensor          # [W, U, n_obs - 1]  P_{t,t+1}
    l_diag: Tensor       # [W, U, n_obs]      L_tt
    l_sub: Tensor        # [W, U, n_obs - 1]  L_{t+1,t}
    gain_precision: Tensor   # [W, n_obs]     P - C^-1 = E[g_t^2] / r^2 (0 at the last step)
    linear: Tensor           # [W, n_obs, 2]  P mean = E[g_t] y_t / r^2
    prior: tuple             # (diagonal [U, n_obs], off-diagonal [U, n_obs - 1]) of C^-1

    @property
    def log_det(self) -> Tensor:
        """[W, U] log det P per axis."""
        return 2 * self.l_diag.log().sum(-1)

    def per_draw(self, a: Tensor, u: Tensor) -> Tensor:
        """``a`` [W, U, ...] at each draw's prior ``u`` [W, K]: [W, K, ...] (a view when U = 1)."""
        if a.shape[1] == 1:
            return a[:, :1].expand(a.shape[0], u.shape[1], *a.shape[2:])
        return a[torch.arange(len(u))[:, None], u]

    def draw(self, z: Tensor, u: Tensor) -> Tensor:
        """[W, K, n_obs, 2]: ``mean + L^-T z`` of standard normals ``z`` [W, K, n_obs, 2] under prior ``u`` [W, K]."""
        # time-major [n, W, K, ...], so that each step of the recursion reads and writes contiguous memory
        tm = lambda a: a.movedim(2, 0).contiguous()                                       # noqa: E731
        ld, ls, zt = tm(self.per_draw(self.l_diag, u)[..., None]), tm(self.per_draw(self.l_sub, u)[..., None]), tm(z)
        x = torch.empty_like(zt)
        n = zt.shape[0]
        torch.div(zt[n - 1], ld[n - 1], out=x[n - 1])
        for t in range(n - 2, -1, -1):                                # back substitution L^T x = z
            torch.div(zt[t] - ls[t] * x[t + 1], ld[t], out=x[t])
        return x.movedim(0, 2).add(self.per_draw(self.mean, u))

    def prior_quad(self, v: Tensor, u: Tensor) -> Tensor:
        """[W, K]: v^T C_u^-1 v over both axes (the part of every component's quadratic form that its gains leave)."""
        pd, po = self.prior
        dd = v.square().sum(-1)                                              # [W, K, n]
        cross = (v[:, :, :-1] * v[:, :, 1:]).sum(-1)                         # [W, K, n - 1]
        if len(pd) == 1:
            return dd @ pd[0] + 2 * (cross @ po[0])
        return (pd[u] * dd).sum(-1) + 2 * (po[u] * cross).sum(-1)

    def log_prob(self, v: Tensor, u: Tensor, prior_quad: Tensor | None = None) -> Tensor:
        """[W, K]: log N(v; mean, P^-1) over both axes of ``v`` [W, K, n_obs, 2] under prior ``u`` [W, K], from
        (v - m)^T P (v - m) = v^T C^-1 v + sum_t a_t |v_t|^2 - 2 b . v + b . m (b = P m, ``linear``)
        (``prior_quad``: the first term, shared by components with the same priors)."""
        W, K, n, _ = v.shape
        pq = self.prior_quad(v, u) if prior_quad is None else prior_quad
        gq = torch.bmm(v.square().sum(-1), self.gain_precision[..., None])[..., 0]          # [W, K]
        bv = torch.bmm(v.reshape(W, K, 2 * n), self.linear.reshape(W, 2 * n, 1))[..., 0]
        bm = (self.per_draw(self.mean, u).reshape(W, K, 2 * n) * self.linear.reshape(W, 1, 2 * n)).sum(-1) \
            if self.mean.shape[1] > 1 else (self.mean[:, 0] * self.linear).sum((-1, -2))[:, None]
        quad = pq + gq - 2 * bv + bm
        return -0.5 * quad + self.per_draw(self.log_det, u) - n * math.log(2 * math.pi)


def relative_log_densities(comps: list[StepGainGaussian], v: Tensor, u: Tensor) -> Tensor:
    """[W, K, C]: log q_j(v | u) of each of the C components (``v`` [W, K, n_obs, 2], priors ``u`` [W, K]) up to a
    term common to components with the same priors, ``-(1/2) v^T C_u^-1 v - n_obs log 2 pi``: ``log_prob``'s
    expanded form without ``prior_quad``, every component's gains' part and linear term in one matrix product."""
    W, K, n, _ = v.shape
    # (t, axis) flattened: the gains' precision repeated for both axes, so that both terms are matrix products
    gains = torch.stack([q.gain_precision for q in comps], -1).repeat_interleave(2, 1)   # [W, 2 n, C]
    linear = torch.stack([q.linear.reshape(W, 2 * n) for q in comps], -1)            # [W, 2 n, C]
    flat = v.reshape(W, K, 2 * n)
    gq = torch.bmm(flat * flat, gains)                                               # [W, K, C]
    bv = torch.bmm(flat, linear)
    # log det P - b . m / 2 per window and prior: [W, U, C]
    const = torch.stack([q.log_det - 0.5 * (q.mean * q.linear[:, None]).sum((-1, -2)) for q in comps], -1)
    per_draw = const[:, :1].expand(W, K, len(comps)) if const.shape[1] == 1 else const[torch.arange(W)[:, None], u]
    return bv.sub_(gq, alpha=0.5).add_(per_draw)


def random_walk_precision(n: int, sds: Tensor, v0_sd: float) -> tuple[Tensor, Tensor]:
    """(diagonal [U, n], off-diagonal [U, n - 1]) of the tridiagonal precision of v_0 ~ N(0, v0_sd^2),
    v_t = v_{t-1} + N(0, sd^2), for each random-walk sd in ``sds`` [U]."""
    a = 1.0 / sds.to(torch.float64)[:, None] ** 2                                    # [U, 1]
    diag = (2 * a).expand(len(sds), n).clone()
    diag[:, 0] = 1.0 / v0_sd ** 2 + a[:, 0]
    diag[:, -1] = a[:, 0]
    return diag, (-a).expand(len(sds), n - 1).clone()


def step_gain_gaussian(prior: tuple[Tensor, Tensor], y: Tensor, g1: Tensor, g2: Tensor,
                       obs_sd: float) -> StepGainGaussian:
    """The ``StepGainGaussian`` of observed velocities ``y`` [W, n_obs - 1, 2] (y_t observes v_t) with gain moments
    ``g1 = E[g_t]``, ``g2 = E[g_t^2]`` [W, n_obs - 1] and tridiagonal prior precisions ``prior``
    (``random_walk_precision``: [U, n_obs], [U, n_obs - 1])."""
    W, m, _ = y.shape
    pd, po = prior
    U = len(pd)
    zero = y.new_zeros(W, 1)
    diag = pd[None] + (torch.cat([g2, zero], 1) / obs_sd ** 2)[:, None]             # [W, U, n]
    off = po[None].expand(W, U, m)
    b = (torch.cat([g1[..., None] * y, y.new_zeros(W, 1, 2)], 1) / obs_sd ** 2)[:, None].expand(W, U, m + 1, 2)
    l_d, l_s, fw = [], [], []                                  # Cholesky of the tridiagonal P, and L w = b
    for t in range(m + 1):
        if t == 0:
            l_d.append(diag[:, :, 0].sqrt())
            fw.append(b[:, :, 0] / l_d[0][..., None])
            continue
        l_s.append(off[:, :, t - 1] / l_d[t - 1])
        l_d.append((diag[:, :, t] - l_s[t - 1] ** 2).sqrt())
        fw.append((b[:, :, t] - l_s[t - 1][..., None] * fw[t - 1]) / l_d[t][..., None])
    mean = [None] * (m + 1)                                    # L^T mean = w
    mean[m] = fw[m] / l_d[m][..., None]
    for t in range(m - 1, -1, -1):
        mean[t] = (fw[t] - l_s[t][..., None] * mean[t + 1]) / l_d[t][..., None]
    return StepGainGaussian(torch.stack(mean, 2), diag, off, torch.stack(l_d, -1), torch.stack(l_s, -1),
                            torch.cat([g2, zero], 1) / obs_sd ** 2, b[:, 0], prior)
