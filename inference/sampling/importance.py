"""OSP prediction by importance sampling: the default, correct sampler (``osp``, ``osp-av``, ``osp-no-vehicles``).

Target (the anchored model of ``docs/design.md``)
------------------------------------------------
For one pedestrian-window with observed positions ``xhat_0..xhat_29`` the
desired velocities ``v = (v_0, .., v_29)`` have the prior
``p(v) = N(v_0; 0, 2^2 I) prod_t N(v_t; v_{t-1}, sigma_v^2 I)`` and each observed
step ``t = 1..29`` contributes, with ``(r_t, q_t)`` summed out exactly,

    L_t(v_{t-1}) = sum_j pi_tj N(dxhat_t; g_tj v_{t-1} dt, sigma_x^2 I),     dxhat_t = xhat_t - xhat_{t-1},

where ``(pi_tj, g_tj)`` is the step's mixture (``osp_pyro.interaction.mixture``)
at the state ``(xhat_{t-1}, v_{t-1})`` and the vehicles at ``t-1``: V yield
components ``g = f_u^i`` and one continue component ``g = 1`` (all of the
weight when ``R_t`` is empty). The target is
``pi(v) = p(v) prod_t L_t(v_{t-1}) / Z``.

Proposal and weights
--------------------
The proposal is the exact posterior of the q = 1 model, the linear-Gaussian
model ``y_t = v_t + N(0, (sigma_x/dt)^2 I)`` on ``y_t = dxhat_{t+1} / dt``
(``inference.kalman.velocity_model``, same prior), sampled jointly by
forward-filter backward-sample:
``q(v) = p(v) prod_t N_t(v_{t-1}) / Z_q`` with
``N_t(v) = N(dxhat_t; v dt, sigma_x^2 I)`` (the density of ``y`` differs from
that of ``dxhat`` by the constant Jacobian ``dt^2`` per step, which cancels).

*Claim.* ``pi(v) / q(v) = (Z_q / Z) prod_t L_t(v_{t-1}) / N_t(v_{t-1})``: the
prior terms cancel.
*Proof.* Both densities are the same prior ``p(v)`` times a product of per-step
factors of ``v_{t-1}``; dividing, ``p(v)`` cancels and the constants
``Z, Z_q`` do not depend on ``v``, so they disappear under self-normalisation.
Moreover ``L_t / N_t = sum_j pi_tj exp(delta_tj)`` with
``delta_tj = [|dxhat_t - v dt|^2 - |dxhat_t - g_tj v dt|^2] / (2 sigma_x^2)
       = [2 (g - 1) dt dxhat_t.v + (1 - g^2) dt^2 |v|^2] / (2 sigma_x^2)``,
which is 0 for the continue component; so a step with ``R_t`` empty has ratio
exactly 1. The log weight of sample k is
``sum_t logsumexp_j(log pi_tj + delta_tj)`` (finite: the continue component's
log weight is finite), normalised by a softmax over the K samples. QED.

Weak windows: the gain-h proposals. Where a pedestrian yields while observed, the q = 1 proposal sits
at the slow observed velocity while the target's desired velocity is faster, and the weights collapse.
A window whose ESS is below ``refine_fraction`` x K (default 0.1) also tries the proposals
``q_h(v) = p(v) prod_t N(dxhat_t; h v_{t-1} dt, sigma_x^2 I) / Z_h`` for h in ``GAINS`` (every step
scaled by h: the same Kalman observing ``y_t / h`` with noise sd ``sigma_x / (h dt)``, same bank
rows), in that order while its ESS stays below the threshold. By the claim's argument, ``pi / q_h`` is proportional to ``prod_t (N_t / N^h_t)(L_t / N_t)``: the
q = 1 ratio of the samples times
``exp sum_t [|dxhat_t - h v_{t-1} dt|^2 - |dxhat_t - v_{t-1} dt|^2] / (2 sigma_x^2)``. It keeps
the proposal with the largest ESS (h = 1 included), so its estimate is the self-normalised estimate
of that proposal; the choice, made on the same samples, adds a bias of order 1/K, as self-normalisation
does. ``Prediction.info["refined"]`` counts the windows that changed proposal.

The effective sample size per window is ``1 / sum_k w_k^2``; windows with
ESS < 5 % of K are counted in ``Prediction.info["collapsed"]``.

Forward
-------
From ``x_29 = xhat_29``, 50 free steps: at step ``t = 30..79`` the mixture at the
*simulated* state ``(x_{t-1}, v_{t-1})`` and the vehicles at ``t-1`` is sampled
(one uniform per step) and ``x_t = x_{t-1} + g v_{t-1} dt``. The desired velocity
has two readings (``options["forward"]``):

* ``"posterior-mean"`` (the default): every sample starts from the importance
  estimate of ``E[v_29 | data]`` and keeps it (no forward innovations); the K
  samples differ in their attention / yield decisions only and are equally
  weighted (the observed-window weights went into the velocity). This is the
  prediction the project recommends: the E[d] / RMSE metrics of the paper reward
  sharpness, and the random walk's spread at 5 s (``dt sigma_v sqrt(sum s^2)``,
  0.9 m per axis with the fitted ``sigma_v``) scores worse than its mean on them.
  Estimate: ``E_q[v_29] + sum_k (w_k - 1/K) dev_k`` (``dev_k`` the proposal's
  deviations, mean 0), exact when the weights are uniform.
* ``"sample"``: the model's full posterior predictive, as the paper samples it:
  sample k continues from its own ``v_29`` with ``v_t = v_{t-1} + N(0, sigma_v^2 I)``
  and keeps its weight ``w_k``.

Vehicles: ``config.vehicles`` ``"cv"`` (``geometry.extrapolate_vehicles``),
``"true"`` (the AV scenario) or ``"none"`` (every vehicle masked).

Randomness
----------
Only from the keyed bank of ``inference.noise`` (``window_keys(windows.index)``,
``config.seed``): bank row ``r`` supplies the proposal's standard normals
(frames 0..29), the forward innovations and the forward uniforms, so every
window's samples depend on its own data and key only, not on batch size,
chunking or order.

How it is fast (exact shortcuts only)
-------------------------------------
* The Kalman covariances are the same for every window (same model, full
  observation mask), so the FFBS draw is ``v = E[v | y] + A z`` with a fixed
  matrix ``A`` from the backward recursion: the deviations ``A z`` are
  computed once per bank row, and ``E[v | y] = S y`` with a fixed smoother
  matrix ``S`` (both read off ``inference.kalman``'s filter / smoother).
* The forward random walk and the free (q = 1) positions are prefix sums of
  bank noise, also precomputed per bank row; interaction only adds a
  correction ``dt (g - 1) v_{t-1}`` at the steps where a sample yields
  (applied at the end, for the samples that ever yielded).
* Bank quantities are stored step-major and doubled (``_Bank``), so the K
  consecutive bank rows of a window are one contiguous row copy.
* Observed steps: ``R_t``'s geometric part (vehicle moving, ``x_par >= -l``,
  ``|x_perp| <= u_max``) depends on ``xhat_{t-1}`` only, and the sign
  condition ``v^T z < 0`` can be excluded for all samples at once with the
  bound ``|A z| <= max over bank rows``; only the remaining (window, step)
  pairs are evaluated per sample, vehicles compacted to those candidates and
  grouped by their number.
* Forward steps: a window is skipped at a step when a ball that provably
  contains every sample's position (and a ball for the velocities) cannot
  meet any vehicle's candidate region (``_Forward.possible``, thresholds for
  all steps precomputed); the other windows are evaluated per sample with a
  single-vehicle or a two-vehicle closed form of the mixture (general V:
  ``_slots`` + ``_fast_mixture``), the decision drawn from the step's uniform.
* The mixture is evaluated by the arithmetic of ``interaction()`` +
  ``mixture()`` specialised to these inputs: per-pair geometry computed once,
  ``f_beta`` by ``grid_sample`` (bilinear, border padding = the clipping)
  instead of a dense 26-column basis, boolean masks replaced by float
  indicators (boolean tensors are slow on this CPU build).
  ``options["kernel"] = "reference"`` evaluates every mixture with
  ``interaction()`` + ``mixture()`` instead; the tests check that both agree.

Options (``config.options``): ``sampler`` (``"compat"`` = the original code's
heuristics, ``importance_compat.py``), ``dtype`` (hot loop, ``"float32"``
default, or ``"float64"``), ``out_dtype`` (samples, ``"float32"`` default:
coordinates are within 100 m, so 1e-5 m resolution), ``kernel``
(``"fast"`` | ``"reference"``), ``refine_fraction`` (0.1; 0 keeps the q = 1 proposal only), ``chunk_size`` (pedestrian-windows per
internal chunk, 4096), ``collapse_fraction`` (0.05), ``l`` (candidate
half-length, default ``params.l``), ``forward`` (``"posterior-mean"`` | ``"sample"``, above),
``workers`` (forked processes sharing the chunks, default 1; results do not depend on it), ``threads``
(torch threads per process, default 1: ``inference.threads``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import torch
from torch import Tensor
from torch.nn.functional import grid_sample, logsigmoid

from osp_pyro.data import Windows
from osp_pyro.functions import influence
from osp_pyro.geometry import EPS_V, FAR, FLOOR
from osp_pyro.interaction import interaction, mixture
from osp_pyro.params import OSPParams
from inference.kalman import kalman_filter, rts_smoother, velocity_model
from inference.util.noise import NoiseBank, window_keys
from inference.types import Prediction, PredictConfig
from inference.util.threads import torch_threads

PRIOR_VEL_SD = 2.0            # v_0 ~ N(0, 2^2 I), design.md
LOG10_FAR = math.log10(FAR)
_MARGIN = 1e-3                # m (and m/s): slack on the forward skip bounds against rounding
_DTYPES = {"float32": torch.float32, "float64": torch.float64}
FORWARD_MODES = ("posterior-mean", "sample")
GAINS = (0.8, 0.6, 0.4, 0.25)   # the gain-h proposals a weak window tries (h = 1 is the q = 1 proposal)
REFINE_FRACTION = 0.1           # a window with ESS below this fraction of K tries them


# ----------------------------------------------------------------------------------------------
# Bank-level precomputation (once per seed and parameter set)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Proposal:
    """The gain-h proposal's Kalman pieces per bank row (``_proposal``; gain 1 is the q = 1 model)."""
    gain: float
    smoother: Tensor     # [n_obs, n_obs - 1] E[v_t | y] = sum_j S[t, j] y_j / h   (float64)
    dev: Tensor          # [M, n_obs, 2]  A z: FFBS deviations from the smoothed mean (float64)
    dev_x: Tensor        # [n_obs, 2M] dev[..., 0] (hot dtype, doubled as in ``_Bank``); dev_y likewise
    dev_y: Tensor
    max_dev: Tensor      # [n_obs] max over rows of |dev[:, t]|  (float64)
    sq: Tensor           # [1, 2M] sum over t < n_obs - 1 of |dev[:, t]|^2 (hot dtype, doubled)


@dataclass(frozen=True)
class _Bank:
    """Per bank row precomputations, laid out so that gathering the K consecutive rows of a window is
    one row copy: each per-step quantity is stored step-major and doubled, ``[S, 2M]`` with
    ``a[s, M + r] = a[s, r]``, so ``a[s, key : key + K]`` is contiguous for any key < M (``take``)."""
    bank: NoiseBank
    proposal: "_Proposal"   # the q = 1 proposal (gain 1)
    cz_x: Tensor         # [n_pred, 2M]  cz[s] = sum_{i<s} z_f[i]: v_{29+s} = v_29 + sigma_v cz[s]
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

    def paths(self, key: Tensor, K: int, out: Tensor | None = None, dtype=None) -> Tensor:
        """[B, K, n_pred, 2]: the free random-walk part dt sigma_v ccz[1..n_pred] of every sample."""
        W = self.path.shape[1]
        view = self.path.as_strided((self.rows, K, W), (W, W, 1))
        if out is not None and out.dtype == self.path.dtype:
            torch.index_select(view, 0, key, out=out.view(len(key), K, W))
            return out
        res = view.index_select(0, key).view(len(key), K, W // 2, 2)
        if dtype is not None and dtype != res.dtype:
            res = res.to(dtype)
        if out is not None:
            out.copy_(res)
            return out
        return res


def _kalman_pieces(n_obs: int, obs_sd: float, sigma_v: float, first: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """(smoother matrix S [n_obs, n_obs-1], backward gains J [n_obs-1], sqrt conditional variances [n_obs]).

    All windows share the velocity model and the observation mask (the n_obs - 1 velocity observations
    sit at frames ``first .. first + n_obs - 2``; default 0: y_t = (xhat_{t+1} - xhat_t) / dt observes
    v_t and v_29 is unobserved), so the filter covariances, the FFBS gains and the smoother's linear map
    are common to all windows.
    """
    model = velocity_model(obs_sd, sigma_v, prior_vel_sd=PRIOR_VEL_SD)
    m = n_obs - 1
    # The smoothed mean is linear in y (prior mean 0): column j is the response to a unit y_j.
    eye = torch.eye(m, dtype=torch.float64)
    obs = torch.zeros(m, n_obs, 2, dtype=torch.float64)
    obs[:, first:first + m, 0] = eye
    mask = torch.zeros(m, n_obs, dtype=torch.bool)
    mask[:, first:first + m] = True
    smooth = rts_smoother(model, obs, mask).mean[..., 0, 0]          # [m (impulse j), n_obs (t)]
    S = smooth.T.contiguous()
    f = kalman_filter(model, obs[:1], mask[:1])
    P = f.cov[0, :, 0, 0, 0]                                         # [n_obs] filtered variances
    Pp = f.pred_cov[0, :, 0, 0, 0]                                   # [n_obs] predicted variances
    J = P[:-1] / Pp[1:]                                              # F = 1
    cond = torch.cat([(P[:-1] - J * P[:-1]).clamp_min(0.0), P[-1:]]).sqrt()
    return S, J, cond


def _doubled(a: Tensor, dtype: torch.dtype) -> Tensor:
    """[M, S] -> [S, 2M] step-major and doubled (``_Bank``)."""
    return torch.cat([a.T, a.T], 1).to(dtype).contiguous()


def _proposal(bank: NoiseBank, n_obs: int, sigma_v: float, obs_sd: float, gain: float, dtype: torch.dtype,
              first: int = 0) -> _Proposal:
    """The FFBS deviations of every bank row under the gain-``gain`` proposal: the velocity model observed
    through ``y_t / h`` with noise sd ``obs_sd / h`` (``N(dxhat_t; h v dt, sigma_x^2 I)`` as a density of v)."""
    S, J, cond = _kalman_pieces(n_obs, obs_sd / gain, sigma_v, first)
    z = bank.normal[:, :n_obs]                                       # proposal normals
    dev = torch.empty_like(z)
    dev[:, -1] = cond[-1] * z[:, -1]
    for t in range(n_obs - 2, -1, -1):                               # e_t = J_t e_{t+1} + sqrt(C_t) z_t
        dev[:, t] = J[t] * dev[:, t + 1] + cond[t] * z[:, t]
    return _Proposal(gain, S / gain, dev, _doubled(dev[..., 0], dtype), _doubled(dev[..., 1], dtype),
                     dev.norm(dim=-1).amax(0), _doubled(dev[:, :-1].square().sum((1, 2))[:, None], dtype))


@lru_cache(maxsize=8)
def _bank(seed: int, n_obs: int, n_pred: int, sigma_v: float, obs_sd: float, dt: float, dtype: torch.dtype,
          first: int = 0) -> _Bank:
    bank = NoiseBank.create(seed, n_obs + n_pred, 2)
    zf = bank.normal[:, n_obs:]                                      # forward innovations
    cz = torch.cat([torch.zeros_like(zf[:, :1]), zf[:, :-1].cumsum(1)], 1)           # [M, n_pred, 2]
    ccz = torch.cat([torch.zeros_like(zf[:, :1]), cz.cumsum(1)], 1)                   # [M, n_pred + 1, 2]
    u = bank.uniform[:, n_obs:, 0]
    dbl = lambda a: _doubled(a, dtype)
    path = (dt * sigma_v * ccz[:, 1:]).reshape(ccz.shape[0], -1)
    return _Bank(bank, _proposal(bank, n_obs, sigma_v, obs_sd, 1.0, dtype, first),
                 dbl(cz[..., 0]), dbl(cz[..., 1]), dbl(ccz[..., 0]), dbl(ccz[..., 1]),
                 torch.cat([path, path]).to(dtype).contiguous(), dbl(torch.log1p(-u) - torch.log(u)), dbl(u),
                 cz.norm(dim=-1).amax(0), ccz.norm(dim=-1).amax(0), bank.normal.shape[0])


# ----------------------------------------------------------------------------------------------
# The step's mixture, fast: the arithmetic of interaction() + mixture() for these inputs
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Risk:
    """f_beta = bias + bilinear interpolation of the n_b x n_b grid (rows log10 d, columns log10 tau),
    inputs clipped to the grid: exactly ``functions.continue_logit``, evaluated by ``grid_sample``
    (bilinear, border padding = the clipping) instead of a dense (1 + n_b^2)-column basis."""
    grid: Tensor         # [1, 1, n_b, n_b]
    bias: float
    scale: float         # log10 -> normalised grid coordinate in [-1, 1]: c = scale log10(.) + shift
    shift: float
    far: float           # normalised coordinate of log10(FAR) (moving apart: tau = d = FAR)

    @classmethod
    def of(cls, params: OSPParams, dtype) -> "_Risk":
        nb = params.n_b
        grid = torch.tensor(params.beta[1:], dtype=dtype).reshape(1, 1, nb, nb)
        scale = 2.0 / (params.grid_hi - params.grid_lo)
        shift = -1.0 - params.grid_lo * scale
        return cls(grid, float(params.beta[0]), scale, shift, LOG10_FAR * scale + shift)

    def logit(self, px, py, pp, wx, wy) -> Tensor:
        """beta . z at relative position p = x_ped - x_veh (|p|^2 = pp) and relative velocity w = v_ped - v_veh.

        ``wx``, ``wy`` must be full-size tensors that may be overwritten. Boolean tensors are slow on
        this path, so the "moving apart" case is handled arithmetically.
        """
        w2 = torch.addcmul(wx * wx, wy, wy).clamp_min_(EPS_V)
        pw = torch.addcmul(px * wx, py, wy)
        nt = pw / w2                                                   # -tau
        d2 = torch.addcmul(pp, pw, nt, value=-1.0).clamp_min_(FLOOR * FLOOR)
        apart = nt.sign().clamp_min_(0.0)                              # 1 where tau < 0: moving apart
        shape = nt.shape
        xy = torch.empty(*shape, 2, dtype=nt.dtype)                   # grid_sample's (x = tau, y = d) pairs
        ct = nt.neg_().clamp_min_(FLOOR).log10_().mul_(self.scale).add_(self.shift)
        cd = d2.log10_().mul_(0.5 * self.scale).add_(self.shift)       # log10 sqrt(d2)
        if self.far >= 1.0:                                            # FAR is past the grid: any c >= 1 clips
            apart.mul_(4.0 * self.far + 4.0)
            ct.add_(apart)
            cd.add_(apart)
        else:
            ct.addcmul_(apart, self.far - ct)
            cd.addcmul_(apart, self.far - cd)
        xy[..., 0] = ct
        xy[..., 1] = cd
        z = grid_sample(self.grid, xy.view(1, 1, -1, 2), mode="bilinear", padding_mode="border", align_corners=True)
        return z.view(shape).add_(self.bias)


def _ge(a: Tensor, b) -> Tensor:
    """Float indicator [a >= b] (1.0 / 0.0) without boolean tensors (slow here)."""
    return (a - b).sign_().add_(1.0).clamp_(0.0, 1.0)


def _gt0(a: Tensor) -> Tensor:
    """Float indicator [a > 0]."""
    return a.sign().clamp_min_(0.0)


def _toward(lat: Tensor, vn: Tensor) -> Tensor:
    """Float indicator of geometry.vehicle_frame's x_perp <= 0: lat * vn < 0, or on the line (lat == 0)."""
    on_line = 1.0 - lat.sign().abs_()
    return (lat * vn).neg_().sign_().add_(on_line).clamp_(0.0, 1.0)


def _softplus(x: Tensor) -> Tensor:
    """log(1 + e^x), stable: max(x, 0) + log(1 + e^-|x|)."""
    return x.abs().neg_().exp_().add_(1.0).log_().add_(x.clamp_min(0.0))


def _fast_mixture(risk: _Risk, u: Tensor, u_max: float, cand: Tensor, px, py, pp, wx, wy, lat) -> tuple[Tensor, Tensor]:
    """(log weights [..., g + 1], factors [..., g + 1]) of one step, continue last, as ``mixture(interaction())``.

    ``cand`` [..., g] is R_t over the g vehicle slots; p = x_ped - y, w = v_ped - y_v, ``lat`` the
    signed lateral coordinate (|x_perp|). Broadcasting is allowed between the inputs.
    """
    shape = torch.broadcast_shapes(px.shape, wx.shape, cand.shape)
    z = risk.logit(px, py, pp, wx.expand(shape).clone(), wy.expand(shape).clone())
    cand = cand.expand(shape)
    neg_inf = torch.tensor(float("-inf"), dtype=z.dtype)
    att = torch.where(cand, -z, neg_inf)
    any_c = cand.any(-1, keepdim=True)
    if att.shape[-1] == 1:
        log_att = torch.where(cand, 0.0, neg_inf)
    else:
        log_att = torch.where(any_c, att - torch.logsumexp(torch.where(any_c, att, 0.0), -1, keepdim=True), att)
    log_yield = log_att + logsigmoid(-z)
    log_cont = torch.logsumexp(log_att + logsigmoid(z), -1, keepdim=True)
    log_cont = torch.where(any_c, log_cont, 0.0)
    fu = influence(lat, u, u_max).expand(shape)
    return torch.cat([log_yield, log_cont], -1), torch.cat([fu, torch.ones_like(fu[..., :1])], -1)


def _reference_mixture(params: OSPParams, l: float, cand: Tensor, x, v, y, y_v) -> tuple[Tensor, Tensor]:
    """The same through ``interaction()`` + ``mixture()`` (x, v [..., 2]; y, y_v [..., g, 2])."""
    return mixture(interaction(x, v, y, y_v, cand, params, l=l))


def _slots(cand: Tensor):
    """Group rows of ``cand`` [N, V] by their number g >= 1 of candidates: (g, rows, slot index [n, g])."""
    n = cand.sum(-1)
    V = cand.shape[-1]
    for g in range(1, V + 1):
        rows = (n == g).nonzero().squeeze(-1)
        if len(rows) == 0:
            continue
        if g == V:
            slots = torch.arange(V).expand(len(rows), V)
        elif g == 1:
            slots = cand[rows].to(torch.int8).argmax(-1, keepdim=True)
        else:
            slots = torch.sort((~cand[rows]).to(torch.int8), stable=True, dim=-1).indices[:, :g]
        yield g, rows, slots


# ----------------------------------------------------------------------------------------------
# Vehicles
# ----------------------------------------------------------------------------------------------


@dataclass
class _Vehicles:
    """Per pedestrian-window vehicle quantities at frames 0..L-1 (float64): [B, V, L, ...]."""
    pos: Tensor
    vel: Tensor
    heading: Tensor
    normal: Tensor
    ok: Tensor           # [B, V, L] mask & has_heading

    def select(self, idx: Tensor) -> "_Vehicles":
        return _Vehicles(self.pos[idx], self.vel[idx], self.heading[idx], self.normal[idx], self.ok[idx])

    @classmethod
    def of(cls, windows: Windows, scenario: str, min_speed: float) -> "_Vehicles":
        """``min_speed``: a vehicle slower than this at a frame has no frame there (never a candidate)."""
        pos, vel, mask = windows.scenario_vehicles(scenario)
        speed = vel.norm(dim=-1)
        heading = vel / speed.clamp_min(min_speed).unsqueeze(-1)
        normal = torch.stack([-heading[..., 1], heading[..., 0]], -1)
        ok = mask[..., None] & (speed > min_speed)
        s = windows.scene
        return cls(pos[s], vel[s], heading[s], normal[s], ok[s])


# ----------------------------------------------------------------------------------------------
# The sampler
# ----------------------------------------------------------------------------------------------


@dataclass
class _Ctx:
    params: OSPParams
    l: float
    dtype: torch.dtype
    out_dtype: torch.dtype
    kernel: str
    risk: _Risk
    u: Tensor
    bank: _Bank
    n_samples: int
    random_walk: bool = True      # forward desired velocity: a random walk (True) or held constant
    refine: float = REFINE_FRACTION   # windows with ESS below this fraction of K try the other gains
    max_elems: int = 1 << 16      # elements per evaluation block (keeps temporaries in cache)
    proposals: dict = field(default_factory=dict)   # gain -> _Proposal, built when first needed

    def proposal(self, gain: float) -> _Proposal:
        if gain == 1.0:
            return self.bank.proposal
        if gain not in self.proposals:
            p = self.params
            self.proposals[gain] = _proposal(self.bank.bank, self.bank.proposal.dev.shape[1], float(p.sigma_v),
                                             float(p.sigma_x / p.dt), gain, self.dtype)
        return self.proposals[gain]

    @property
    def sigma_fwd(self) -> float:
        """Per-step sd of the forward desired-velocity innovations."""
        return self.params.sigma_v if self.random_walk else 0.0


def _pair_candidates(pr: Tensor, sl: Tensor, rel: Tensor, vel: Tensor, nrm: Tensor, lat: Tensor,
                     vx: Tensor, vy: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The g vehicle slots ``sl`` [P, g] of pair rows ``pr`` [P] (pair-major tables ``rel, vel, nrm`` [., V, 2],
    ``lat`` [., V]) and R_t's per-sample sign condition (moving toward the vehicle's line, or on it) for
    velocities ``vx, vy`` [P, K, 1]: (rel [P, g, 2], vehicle velocity [P, g, 2], lateral [P, 1, g], cand [P, K, g])."""
    take = lambda a: a[pr[:, None], sl]
    prel, pvel, pnrm, lt = take(rel), take(vel), take(nrm), take(lat)[:, None]
    vn = vx * pnrm[:, None, :, 0] + vy * pnrm[:, None, :, 1]
    return prel, pvel, lt, (lt * vn < 0) | (lt == 0)


def _observed_log_ratio(ctx: _Ctx, prop: _Proposal, obs: Tensor, veh: _Vehicles, vmean: Tensor,
                        rows: Tensor) -> tuple[Tensor, dict]:
    """sum_t log L_t / N_t per window and sample: [B, K] (zeros where no step has a candidate), for the samples
    ``vmean + dev`` of proposal ``prop``."""
    B, K = rows.shape
    p, hot, bank = ctx.params, ctx.dtype, ctx.bank
    n = obs.shape[1] - 1                                          # observed steps t = 1..n use frames 0..n-1
    logr = torch.zeros(B, K, dtype=hot)
    stats = {"obs_pairs": 0, "obs_elements": 0}
    rel = obs[:, None, :n] - veh.pos[:, :, :n]                    # [B, V, n, 2] xhat_{t-1} - y_{t-1}
    nrm = veh.normal[:, :, :n]
    par = (rel * veh.heading[:, :, :n]).sum(-1)
    lat = (rel * nrm).sum(-1)
    geo = veh.ok[:, :, :n] & (par >= -ctx.l) & (lat.abs() <= p.u_max)      # [B, V, n]
    # ... and some sample may move toward the line: v_k = E[v] + dev_k with |dev_k| <= max_dev (all bank rows).
    vn_mean = (vmean[:, None, :n] * nrm).sum(-1)
    geo &= (lat == 0) | (torch.sign(lat) * vn_mean < prop.max_dev[:n] + _MARGIN)
    if not geo.any():
        return logr, stats
    V = geo.shape[1]
    pm = lambda a: a.transpose(1, 2).reshape(B * n, V, *a.shape[3:])       # pair-major (b, t) x vehicles
    geo = pm(geo)
    rel, vel, nrm, lat = pm(rel).to(hot), pm(veh.vel[:, :, :n]).to(hot), pm(nrm).to(hot), pm(lat).to(hot)
    dx = (obs[:, 1:] - obs[:, :-1]).reshape(B * n, 2).to(hot)
    vm = vmean[:, :n].reshape(B * n, 2).to(hot)
    dt, sx2 = p.dt, p.sigma_x ** 2
    for g, pairs, slots in _slots(geo):
        block = max(1, ctx.max_elems // (K * g))
        for start in range(0, len(pairs), block):
            pr = pairs[start:start + block]
            sl = slots[start:start + block]
            b, t = pr // n, pr % n
            key = rows[b, 0]
            vm_p = vm[pr]
            vx = bank.take(prop.dev_x, t, key, K).add_(vm_p[:, :1])       # [P, K] sample velocities v_{t-1}
            vy = bank.take(prop.dev_y, t, key, K).add_(vm_p[:, 1:])
            d = dx[pr]
            stats["obs_pairs"] += len(pr)
            stats["obs_elements"] += len(pr) * K * g
            if g == 1 and ctx.kernel == "fast":
                i = sl[:, 0]
                q = lambda a: a[pr, i][:, None]                      # [P, 1] pair quantities
                px, py = q(rel[..., 0]), q(rel[..., 1])
                la = lat[pr, i]
                sgn = torch.sign(la)[:, None]
                on_line = (1.0 - sgn.abs())
                fu = influence(la, ctx.u, p.u_max)[:, None]
                a1 = dt * (fu - 1) / sx2                             # delta = a1 dxhat.v + a2 |v|^2
                a2 = dt * dt * (1 - fu * fu) / (2 * sx2)
                vn = torch.addcmul(vx * q(nrm[..., 0]), vy, q(nrm[..., 1]))
                cand = vn.mul_(sgn).neg_().sign_().add_(on_line).clamp_(0.0, 1.0)   # v^T z < 0, or on the line
                z = ctx.risk.logit(px, py, px * px + py * py, vx - q(vel[..., 0]), vy - q(vel[..., 1]))
                delta = torch.addcmul(vx * d[:, :1], vy, d[:, 1:]).mul_(a1).addcmul_(torch.addcmul(vx * vx, vy, vy), a2)
                # log(sigma(z) + sigma(-z) e^delta) = softplus(delta - z) - softplus(-z); delta -> 0 off R_t.
                z.neg_()
                lr = _softplus(delta.mul_(cand).add_(z)).sub_(_softplus(z))
            else:
                vxe, vye = vx[..., None], vy[..., None]              # [P, K, 1]
                prel, pvel, lt, cand = _pair_candidates(pr, sl, rel, vel, nrm, lat, vxe, vye)
                if ctx.kernel == "reference":
                    v = torch.stack([vx, vy], -1)
                    xs = obs[b, t].to(hot)[:, None].expand(-1, K, -1)
                    ys = (obs[b, t][:, None] - prel.to(torch.float64)).to(hot)[:, None].expand(-1, K, -1, -1)
                    log_w, fac = _reference_mixture(p, ctx.l, cand, xs, v, ys, pvel[:, None].expand(-1, K, -1, -1))
                else:
                    px, py = prel[:, None, :, 0], prel[:, None, :, 1]
                    log_w, fac = _fast_mixture(ctx.risk, ctx.u, p.u_max, cand, px, py, px * px + py * py,
                                               vxe - pvel[:, None, :, 0], vye - pvel[:, None, :, 1], lt)
                dv = (vx * d[:, None, 0] + vy * d[:, None, 1])[..., None]       # [P, K, 1]
                v2 = (vx * vx + vy * vy)[..., None]
                delta = (2 * dt * (fac - 1) * dv + dt * dt * (1 - fac * fac) * v2) / (2 * sx2)
                lr = torch.logsumexp(log_w + delta, -1)              # [P, K]
            logr.index_add_(0, b, lr)
    return logr, stats


class _Forward:
    """The free steps of the windows that can meet a vehicle; see ``_forward``."""

    def __init__(self, ctx: _Ctx, origin: Tensor, v29: Tensor, vcenter: Tensor, veh: _Vehicles, rows: Tensor,
                 wins: Tensor, n_obs: int, n_pred: int):
        hot = ctx.dtype
        self.ctx, self.wins, self.K = ctx, wins, rows.shape[1]
        self.key = rows[wins, 0]
        v = v29[wins]
        self.v29x, self.v29y = v[..., 0].to(hot), v[..., 1].to(hot)
        self.vc = vcenter[wins]                                             # [Bw, 2] float64
        self.rho = (v - self.vc[:, None]).norm(dim=-1).amax(1)               # [Bw] radius of the v_29 cloud
        Bw = len(wins)
        self.cx = torch.zeros(Bw, self.K, dtype=hot)                         # accumulated dt (g - 1) v
        self.cy = torch.zeros(Bw, self.K, dtype=hot)
        self.rcorr = torch.zeros(Bw, dtype=torch.float64)
        f0 = n_obs - 1
        sl = slice(f0, f0 + n_pred)
        sub = lambda a: a.index_select(0, wins)[:, :, sl]
        self.ok = sub(veh.ok)                                                   # [Bw, V, n_pred]
        self.y = (sub(veh.pos) - origin.index_select(0, wins)[:, None, None]).to(hot)   # [Bw, V, n_pred, 2]
        self.yv, self.h, self.n = sub(veh.vel).to(hot), sub(veh.heading).to(hot), sub(veh.normal).to(hot)
        # The skip test of every step at once (see ``possible``): vehicle i can be a candidate of some
        # sample at step j only if R_j + rcorr >= thresh[j, b, i], R_j the radius of the x ball without
        # the yield corrections, rcorr a running bound on them (hot dtype: the margin covers rounding).
        p, bank = ctx.params, ctx.bank
        dt, sv = p.dt, ctx.sigma_fwd
        jj = torch.arange(n_pred, dtype=hot)
        vc = self.vc.to(hot)
        cxx = (dt * jj)[None, None] * vc[:, None, None, 0] - self.y[..., 0]    # centre - vehicle, [Bw, V, n_pred]
        cxy = (dt * jj)[None, None] * vc[:, None, None, 1] - self.y[..., 1]
        hx, hy, nx, ny = self.h[..., 0], self.h[..., 1], self.n[..., 0], self.n[..., 1]
        par_c = cxx * hx + cxy * hy
        lat_c = cxx * nx + cxy * ny
        vn_c = vc[:, None, None, 0] * nx + vc[:, None, None, 1] * ny
        rho = self.rho.to(hot)
        self.R0 = (dt * jj[None] * rho[:, None] + dt * sv * bank.max_ccz[:n_pred].to(hot)[None] + _MARGIN).T.contiguous()
        Rv = (rho[:, None] + sv * bank.max_cz[:n_pred].to(hot)[None] + _MARGIN)[:, None]       # [Bw, 1, n_pred]
        alat = lat_c.abs()
        need = torch.maximum(-ctx.l - par_c, alat - p.u_max)
        tw = torch.where(torch.sign(lat_c) * vn_c < Rv, float("-inf"), alat)
        thresh = torch.where(self.ok, torch.maximum(need, tw), float("inf"))
        self.thresh = thresh.permute(2, 0, 1).contiguous()                      # [n_pred, Bw, V]
        self.rcorr = torch.zeros(Bw, dtype=hot)
        # One row per (window, vehicle, step): y, y_v, heading, normal (8 numbers), for one-gather lookups.
        self.V = self.y.shape[1]
        self.table = torch.cat([self.y, self.yv, self.h, self.n], -1).transpose(1, 2).reshape(-1, 8).contiguous()
        self.deltas: list[tuple[Tensor, Tensor, Tensor]] = []
        self.stats = {"fwd_window_steps": 0, "fwd_samples": 0, "fwd_yields": 0}

    def possible(self, j: int) -> Tensor:
        """[Bw, V]: could some sample have vehicle i in R_t at this step? (False only if provably not.)

        Every sample's x_{t-1} lies in the ball of centre dt j E[v_29] (relative to x_29) and radius
        dt j rho + dt sigma_v max|ccz_j| + rcorr (rho: radius of the v_29 cloud, rcorr: bound on the
        yield corrections so far), and v_{t-1} in the ball of centre E[v_29] and radius
        rho + sigma_v max|cz_j|; the step's test (x_par >= -l, |x_perp| <= u_max, moving toward the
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
        if sv == 0.0:                  # velocity held constant (forward = "posterior-mean"): no innovations
            return key, r(self.cx).add_(v29x, alpha=dt * j), r(self.cy).add_(v29y, alpha=dt * j), v29x, v29y
        xx = g(bank.ccz_x).mul_(dt * sv).add_(v29x, alpha=dt * j).add_(r(self.cx))
        xy = g(bank.ccz_y).mul_(dt * sv).add_(v29y, alpha=dt * j).add_(r(self.cy))
        vx = g(bank.cz_x).mul_(sv).add_(v29x)
        vy = g(bank.cz_y).mul_(sv).add_(v29y)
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
        y_x, y_y, yv_x, yv_y, h_x, h_y, nx, ny = self.vehicle(act, slot, j)
        relx, rely = xx - y_x, xy - y_y
        par = torch.addcmul(relx * h_x, rely, h_y)
        lat = torch.addcmul(relx * nx, rely, ny)
        vn = torch.addcmul(vx * nx, vy, ny)
        z = ctx.risk.logit(relx, rely, torch.addcmul(relx * relx, rely, rely), vx - yv_x, vy - yv_y)
        cand = _ge(par, -ctx.l).mul_(_ge(-lat.abs(), -p.u_max)).mul_(_toward(lat, vn))
        return cand, z, lat

    def _yielders(self, act: Tensor, yld: Tensor, j: int, lat: Tensor, vx: Tensor, vy: Tensor) -> None:
        """Apply the yields marked by the float indicator ``yld`` [a, K] (factor f_u of ``lat``)."""
        hit = (yld.amax(1) > 0).nonzero().squeeze(-1)                      # windows with a yield
        if len(hit) == 0:
            return
        a_h, k = yld.index_select(0, hit).nonzero(as_tuple=True)
        a_i = hit[a_h]
        gx = influence(lat[a_i, k], self.ctx.u, self.ctx.params.u_max)
        self.apply(act[a_i], k, j, gx, vx[a_i, k], vy[a_i, k])

    def step_single(self, act: Tensor, slot: Tensor, j: int) -> None:
        """Windows with exactly one possibly-candidate vehicle: a single-candidate mixture per sample.

        Yield iff the vehicle is in R_t and u < P(yield) = sigmoid(-z), i.e. z < log((1 - u) / u).
        """
        key, xx, xy, vx, vy = self.state(act, j)
        cand, z, lat = self._one_vehicle(act, slot, j, xx, xy, vx, vy)
        yld = cand.mul_(_gt0(self.ctx.bank.take(self.ctx.bank.thr, j, key, self.K).sub_(z)))
        self.stats["fwd_samples"] += xx.numel()
        self._yielders(act, yld, j, lat, vx, vy)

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
        y0 = _gt0(w0 - u)                                                    # u < w0
        y1 = _gt0(w0 + w1 - u).sub_(y0)                                      # w0 <= u < w0 + w1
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
        par = (rel * h_).sum(-1)
        lat = (rel * n_).sum(-1)
        vn = (v[:, :, None] * n_).sum(-1)
        cand = self.ok[act, :, j][:, None] & (par >= -ctx.l) & (lat.abs() <= p.u_max) & ((lat * vn < 0) | (lat == 0))
        cand = cand.reshape(-1, cand.shape[-1])                              # [a K, V]
        self.stats["fwd_samples"] += cand.shape[0]
        anyc = cand.any(-1).nonzero().squeeze(-1)
        if len(anyc) == 0:
            return
        rel, lat = rel.reshape(-1, *rel.shape[2:]), lat.reshape(-1, lat.shape[-1])
        xf, vf = x.reshape(-1, 2), v.reshape(-1, 2)
        uf = bank.take(bank.uniform, j, idx, K).reshape(-1)
        for g, rr, sl in _slots(cand[anyc]):
            r = anyc[rr]                                                     # flat rows (a K)
            wa = act[r // K]
            prel, plat = rel[r[:, None], sl], lat[r[:, None], sl]            # [n, g, 2], [n, g]
            pvel = self.yv[wa[:, None], sl, j]
            vv = vf[r]
            cg = torch.ones_like(plat, dtype=torch.bool)
            if ctx.kernel == "reference":
                log_w, fac = _reference_mixture(p, ctx.l, cg, xf[r], vv, xf[r][:, None] - prel, pvel)
            else:
                px, py = prel[..., 0], prel[..., 1]
                log_w, fac = _fast_mixture(ctx.risk, ctx.u, p.u_max, cg, px, py, px * px + py * py,
                                           vv[:, None, 0] - pvel[..., 0], vv[:, None, 1] - pvel[..., 1], plat)
            cdf = log_w.exp().cumsum(-1)
            comp = (uf[r][:, None] >= cdf[:, :-1]).sum(-1)                   # chosen component (continue = g)
            yld = (comp < g).nonzero().squeeze(-1)
            if len(yld):
                ry = r[yld]
                gx = fac[yld].gather(-1, comp[yld, None])[:, 0]
                self.apply(act[ry // K], ry % K, j, gx, vv[yld, 0], vv[yld, 1])

    def run(self, n_pred: int) -> None:
        for j in range(n_pred):                        # step s = j + 1: state at frame 29 + j, x_{30 + j}
            poss = self.possible(j)
            npos = poss.sum(-1)
            if not bool((npos > 0).any()):
                continue
            self.stats["fwd_window_steps"] += int((npos > 0).sum())
            if self.ctx.kernel == "fast":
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


def _forward(ctx: _Ctx, origin: Tensor, v29: Tensor, veh: _Vehicles, rows: Tensor, n_obs: int,
             n_pred: int, vcenter: Tensor, out: Tensor | None = None) -> tuple[Tensor, dict]:
    """Free steps from x_29 = xhat_29: samples [B, K, n_pred, 2] (``ctx.out_dtype``).

    Every sample follows its free (q = 1) path ``x_29 + dt s v_29 + dt sigma_v ccz[s]`` plus the
    corrections ``dt (g - 1) v_{t-1}`` of the steps where it yielded. Only windows where a vehicle can
    be a candidate are stepped (``_Forward``); the others are the free path exactly. ``out``: an
    optional preallocated [>= B, K, n_pred, 2] buffer to write into (fresh pages cost more than the
    arithmetic on this machine; ``bench`` reuses one buffer for all chunks).
    """
    B, K = rows.shape
    odt = ctx.out_dtype
    has_veh = veh.ok[:, :, n_obs - 1:n_obs - 1 + n_pred].flatten(1).any(-1)
    wins = has_veh.nonzero().squeeze(-1)
    stats = {"fwd_window_steps": 0, "fwd_samples": 0, "fwd_yields": 0}
    deltas = []
    if len(wins):
        fw = _Forward(ctx, origin, v29, vcenter, veh, rows, wins, n_obs, n_pred)
        fw.run(n_pred)
        stats, deltas = fw.stats, fw.deltas
    # samples = dt sigma_v ccz[s] (bank rows) + origin + dt s v_29: one row gather, then one GEMM pass
    # [B K, 4] @ [4, 2 n_pred] with columns (s, axis) and rows (v_x, v_y, origin_x, origin_y).
    samples = torch.empty(B, K, n_pred, 2, dtype=odt) if out is None else out[:B]
    flat = samples.view(B * K, n_pred, 2)
    steps = torch.arange(1, n_pred + 1, dtype=odt) * ctx.params.dt
    A = torch.zeros(4, n_pred, 2, dtype=odt)
    A[0, :, 0] = A[1, :, 1] = steps
    A[2, :, 0] = A[3, :, 1] = 1.0
    A = A.view(4, 2 * n_pred)
    if ctx.random_walk:
        coef = torch.cat([v29.reshape(B * K, 2), origin[:, None].expand(B, K, 2).reshape(B * K, 2)], 1).to(odt)
        sub = max(1, 256 * 100 // K)                  # windows per block: the block stays in cache for the GEMM
        for a in range(0, B, sub):
            b = min(B, a + sub)
            blk = ctx.bank.paths(rows[a:b, 0], K, out=samples[a:b], dtype=odt)
            blk.view((b - a) * K, 2 * n_pred).addmm_(coef[a * K:b * K], A)
    else:                                             # one free path per window (v_29 shared, no innovations)
        free = torch.cat([v29[:, 0], origin], 1).to(odt) @ A                  # [B, 2 n_pred]
        samples.view(B, K, 2 * n_pred).copy_(free[:, None])
    if deltas:
        idx = torch.cat([d[0] for d in deltas])                                # flat sample index b K + k
        stp = torch.cat([d[1] for d in deltas])
        val = torch.cat([d[2] for d in deltas]).to(odt)
        mark = torch.zeros(B * K, dtype=torch.int64)
        mark[idx] = 1
        who = mark.nonzero().squeeze(-1)                                       # samples that ever yielded
        pos = mark.cumsum(0).sub_(1)                                           # their rank
        jump = torch.zeros(len(who) * n_pred, 2, dtype=odt)
        jump.index_add_(0, pos[idx] * n_pred + stp, val)                       # step-(j+1) correction enters x_{30+j}
        flat.index_add_(0, who, jump.view(len(who), n_pred, 2).cumsum(1))
    return samples, stats


def _ess(logr: Tensor) -> Tensor:
    """[B]: 1 / sum_k w_k^2 of the self-normalised weights of log ratios [B, K]."""
    w = torch.softmax(logr, -1)
    return 1.0 / (w * w).sum(-1)


def _gain_log_ratio(ctx: _Ctx, prop: _Proposal, obs: Tensor, vmean: Tensor, rows: Tensor) -> Tensor:
    """[B, K]: sum_t log N_t / N^h_t = sum_t [|dxhat_t - h v_{t-1} dt|^2 - |dxhat_t - v_{t-1} dt|^2] / (2 sigma_x^2)
    for the samples ``v = vmean + dev`` of proposal ``prop`` (gain h), up to a constant per window.

    Expanded: (h^2 - 1) dt^2 sum_t |v_{t-1}|^2 - 2 (h - 1) dt sum_t dxhat_t . v_{t-1}; in v = vmean + dev, the part
    that varies with the sample is sum_t c_t . dev_{t-1} + (h^2 - 1) dt^2 sum_t |dev_{t-1}|^2 with
    c_t = 2 (h^2 - 1) dt^2 vmean_{t-1} - 2 (h - 1) dt dxhat_t (a window constant cancels in the weights).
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


def _refine(ctx: _Ctx, obs: Tensor, y: Tensor, veh: _Vehicles, rows: Tensor, weak: Tensor,
            logr: Tensor, ess: Tensor, vmean: Tensor, dev: Tensor) -> int:
    """The windows ``weak`` [W] (their ``obs``, ``y``, ``veh``, ``rows``) through the gain-h proposals, same bank
    rows: in the order of ``GAINS``, while a window's ESS stays below ``ctx.refine`` x K it tries the next one and
    keeps the proposal with the largest ESS so far, written into ``logr`` [B, K], ``ess`` [B], ``vmean``
    [B, n_obs, 2] and ``dev`` [B, K, 2] (v_29) at its row. Returns how many windows changed proposal."""
    K, n_obs = rows.shape[1], obs.shape[1]
    changed = torch.zeros(len(weak), dtype=torch.bool)
    todo = torch.arange(len(weak))                                           # positions in ``weak`` still weak
    for gain in GAINS:
        prop = ctx.proposal(gain)
        o, r = obs[todo], rows[todo]
        vm = torch.einsum("tj,bjc->btc", prop.smoother, y[todo])               # [W', n_obs, 2]
        lr, _ = _observed_log_ratio(ctx, prop, o, veh.select(todo), vm, r)
        lr = (lr + _gain_log_ratio(ctx, prop, o, vm, r)).to(torch.float64)
        e = _ess(lr)
        better = e > ess[weak[todo]]
        i, w = todo[better], weak[todo[better]]
        logr[w], ess[w], vmean[w], dev[w] = lr[better], e[better], vm[better], prop.dev[r[better], n_obs - 1]
        changed[i] = True
        todo = todo[ess[weak[todo]] < ctx.refine * K]
        if not len(todo):
            break
    return int(changed.sum())


def _predict_chunk(windows: Windows, params: OSPParams, config: PredictConfig, ctx: _Ctx,
                   out: Tensor | None = None) -> Prediction:
    obs = windows.observed.to(torch.float64)
    B, n_obs, _ = obs.shape
    K = config.n_samples
    dt = params.dt
    bank = ctx.bank
    rows = bank.bank.rows(window_keys(windows.index), K)          # [B, K]
    y = (obs[:, 1:] - obs[:, :-1]) / dt                            # [B, n_obs - 1, 2]
    veh = _Vehicles.of(windows, config.vehicles, params.min_vehicle_speed)
    prop = ctx.proposal(1.0)
    vmean = torch.einsum("tj,bjc->btc", prop.smoother, y)          # [B, n_obs, 2] E_q[v_t | y]
    logr, st_obs = _observed_log_ratio(ctx, prop, obs, veh, vmean, rows)
    logr = logr.to(torch.float64)
    ess = _ess(logr)
    dev = prop.dev[rows, n_obs - 1]                                # [B, K, 2] proposal deviations of v_29
    weak = (ess < ctx.refine * K).nonzero().squeeze(-1)
    refined = _refine(ctx, obs[weak], y[weak], veh.select(weak), rows[weak], weak, logr, ess, vmean, dev) \
        if len(weak) else 0
    weights = torch.softmax(logr, -1)
    if ctx.random_walk:
        v29, vcenter = vmean[:, -1][:, None] + dev, vmean[:, -1]
    else:
        # E[v_29 | data] = E_q[v_29] + sum_k (w_k - 1/K) dev_k: the proposal's mean is exact (E_q[dev] = 0),
        # so with uniform weights (no candidate observed) the estimate is exact, not a Monte Carlo mean.
        vcenter = vmean[:, -1] + ((weights - 1.0 / K)[..., None] * dev).sum(1)
        v29 = vcenter[:, None].expand(B, K, 2)
    samples, st_fwd = _forward(ctx, obs[:, -1], v29, veh, rows, n_obs, windows.n_pred, vcenter, out)
    frac = float(config.options.get("collapse_fraction", 0.05))
    info = {"collapsed": int((ess < frac * K).sum()), "ess_sum": float(ess.sum()), "n_windows": B,
            "refined": refined, **st_obs, **st_fwd}
    # Held-constant forward: every sample is a draw of the decisions given the same velocity, so equally weighted.
    out_w = weights if ctx.random_walk else torch.full_like(weights, 1.0 / K)
    return Prediction(samples=samples, weights=out_w.to(windows.observed.dtype), ess=ess, info=info)


def make_context(params: OSPParams, config: PredictConfig, n_obs: int, n_pred: int) -> _Ctx:
    dtype = _DTYPES[str(config.options.get("dtype", "float32"))]
    out_dtype = _DTYPES[str(config.options.get("out_dtype", "float32"))]
    kernel = str(config.options.get("kernel", "fast"))
    if kernel not in ("fast", "reference"):
        raise ValueError(f"options['kernel'] must be 'fast' or 'reference', got {kernel!r}")
    forward = str(config.options.get("forward", "posterior-mean"))
    if forward not in FORWARD_MODES:
        raise ValueError(f"options['forward'] must be one of {FORWARD_MODES}, got {forward!r}")
    bank = _bank(int(config.seed), n_obs, n_pred, float(params.sigma_v), float(params.sigma_x / params.dt),
                 float(params.dt), dtype)
    u = torch.tensor(params.u, dtype=dtype)
    l = float(config.options.get("l", params.l))
    return _Ctx(params, l, dtype, out_dtype, kernel, _Risk.of(params, dtype), u, bank, config.n_samples,
                random_walk=(forward == "sample"),
                refine=float(config.options.get("refine_fraction", REFINE_FRACTION)))


def _run_chunks(windows: Windows, params: OSPParams, config: PredictConfig, ctx: _Ctx, chunk: int,
                workers: int = 1, keep: bool = True) -> tuple[Prediction | None, dict]:
    """Predict ``windows`` chunk by chunk; ``workers`` > 1 forks that many processes, each taking every
    ``workers``-th chunk (the chunks are independent: keyed noise, no shared state).

    ``keep``: write samples, weights and ESS into one output (shared memory with workers); otherwise every
    worker reuses a single chunk buffer and only the diagnostics come back (``bench``: a streaming
    predictor, whose peak memory is not the 2.8 GB of all of DUT's samples).
    """
    B, K, n_pred = len(windows), config.n_samples, windows.n_pred
    starts = list(range(0, B, chunk))
    if keep:
        samples = torch.empty(B, K, n_pred, 2, dtype=ctx.out_dtype)
        weights = torch.empty(B, K, dtype=windows.observed.dtype)
        ess = torch.empty(B, dtype=torch.float64)
        if workers > 1:
            for t in (samples, weights, ess):
                t.share_memory_()

    def work(rank: int) -> dict:
        info: dict = {}
        buf = None if keep else torch.empty(min(chunk, B), K, n_pred, 2, dtype=ctx.out_dtype).fill_(0.0)
        with torch.inference_mode():
            for a in starts[rank::workers]:
                b = min(a + chunk, B)
                part = windows.select(torch.arange(a, b))
                pred = _predict_chunk(part, params, config, ctx, out=samples[a:b] if keep else buf)
                if keep:
                    weights[a:b], ess[a:b] = pred.weights, pred.ess
                for k, v in pred.info.items():
                    info[k] = info.get(k, 0) + v
        return info

    if workers <= 1:
        infos = [work(0)]
    else:
        infos = _forked(work, workers)
    info: dict = {}
    for part in infos:
        for k, v in part.items():
            info[k] = info.get(k, 0) + v
    return (Prediction(samples, weights, ess, None, info) if keep else None), info


def _forked(work, workers: int) -> list:
    """[work(rank) for rank < workers], each in a forked process with one torch thread."""
    import multiprocessing as mp
    mpc = mp.get_context("fork")
    queue = mpc.SimpleQueue()

    def child(rank):
        torch.set_num_threads(1)
        try:
            queue.put((rank, work(rank), None))
        except BaseException as err:              # report, never hang the parent
            queue.put((rank, None, repr(err)))

    procs = [mpc.Process(target=child, args=(r,), daemon=True) for r in range(workers)]
    for pr in procs:
        pr.start()
    results = [queue.get() for _ in procs]
    for pr in procs:
        pr.join()
    errors = [e for _, _, e in results if e is not None]
    if errors:
        raise RuntimeError(f"prediction worker failed: {errors[0]}")
    return [r for _, r, _ in sorted(results, key=lambda x: x[0])]


def predict_osp(windows: Windows, params: OSPParams, config: PredictConfig) -> Prediction:
    """Weighted samples [B, K, n_pred, 2] of the OSP posterior predictive (see the module docstring)."""
    with torch_threads(int(config.options.get("threads", 1))):
        if config.paper_compat or config.options.get("sampler") == "compat":
            from inference.sampling.compat import predict_osp_compat
            return predict_osp_compat(windows, params, config)
        if params is None:
            raise ValueError("OSP needs parameters")
        if not torch.isfinite(windows.observed).all():
            raise ValueError("observed positions must be finite")
        ctx = make_context(params, config, windows.n_obs, windows.n_pred)
        chunk = int(config.options.get("chunk_size", 4096))
        workers = int(config.options.get("workers", 1))
        pred, _ = _run_chunks(windows, params, config, ctx, chunk, workers)
        return pred
