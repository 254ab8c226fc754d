"""The paper's pseudo-likelihood training (Sec. III-C): block coordinate descent on l_c, exact and vectorised.

Pipeline (``fit``)
==================

1-3. **Tracks, estimated candidates, exclusions, Kalman smoothing** (``inference.fit.tracks``: ``make_tracks``,
   ``estimate_candidates``, ``exclusions``, ``smooth``; the SVI fit uses the same data). Every pedestrian
   excluded is counted in ``FitResult.counts`` and listed in ``FitResult.excluded``. Positions in l_c are
   observed (all its steps are outside Q, where the paper uses ``xhat``).

4. **Block coordinate descent on l_c** (paper eq. nll_ubq), over the steps not in Q::

        l_c = sum_s  c |g_s v_s - y_s|^2 + softplus(-(2 q_s - 1) beta . z_s)
              + alpha_u |u|^2 + alpha_beta |beta|^2,     c = dt^2 / (2 sigma_x^2)

   with ``g_s = 1`` (q_s = 1) or ``f_u(x_perp_s) = A_s . u`` (q_s = 0, ``A_s`` the
   influence basis row at the lateral distance to ``r_s``) and ``z_s`` the risk basis
   at (``xhat_s``, ``v_s``, vehicle ``r_s`` at ``s``). Blocks: ``(u, beta)`` given q, both
   exact: u by box-constrained ([-1, 1]) ridge least squares (``optim.box_qp`` on the
   n_u x n_u normal equations, a primal active-set solver, exact KKT), beta by
   L2-regularised logistic regression (``optim.logistic_ridge``, Newton with exact Hessian
   and backtracking); then q given (u, beta), the exact per-step argmin (ties go to
   q = 1). The objective never increases. Stop when q does not change and the
   relative change of the objective is below ``tol`` (or after ``max_iter`` sweeps).
   Initial q: random, independently per step (the paper). The paper does not say
   with which probability; the descent has distinct basins depending on the initial
   fraction of yielding steps (where most interacting steps yield, fair coins can end
   in a basin with u near 0 while starts with most steps yielding reach the one near
   the truth), so restart r of R draws q_s = 0 with probability
   (r + 1/2) / R (R = 5: 0.1, 0.3, 0.5, 0.7, 0.9; R = 1: the fair coin);
   ``init="coin"``: a fair coin for every restart.
   ``init="speed"``: the first restart uses the original code's rule (q = 1 where
   the observed speed is at least 0.2 x the smoothed desired speed), the others are
   random as above; ``init="params"``: the first restart starts from the q-step at
   the given parameters. Restarts are seeded; the best final objective wins.

What l_c rewards (not a bug): with q a free label per step, the logistic part costs ~0 when every
interacting step has the same label, so a "one class" solution (all steps yield, f_u ~ the average speed
ratio, P(continue) ~ 0) competes with any genuine split, and can be the lowest l_c when sigma_x is large
against the tracks' own jitter (a larger sigma_x weights the velocity evidence less). The hard per-step
choice also biases f_beta toward P = 0 / 1 where most steps yield and f_u down near u_max, by amounts that
do not shrink with more data (tests/test_fit.py).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import pandas as pd
import torch
from torch import Tensor
from torch.nn.functional import softplus

from inference.fit.tracks import (
    DTYPE,
    REASON_NO_FREE,
    REASONS,
    Smoothed,
    Steps,
    Tracks,
    estimate_candidates,
    exclusions,
    make_tracks,
    smooth,
)
from inference.optim import NewtonInfo, QPInfo, box_qp, logistic_ridge
from inference.util.threads import torch_threads
from osp_pyro.data import select_clips
from osp_pyro.functions import influence_basis, risk_basis
from osp_pyro.geometry import risk_features, vehicle_frame
from osp_pyro.params import OSPParams

SPEED_RULE = 0.2            # init="speed": q = 1 where observed speed >= 0.2 x desired speed


# --------------------------------------------------------------------------------------
# Block coordinate descent on l_c
# --------------------------------------------------------------------------------------

@dataclass
class Design:
    """The steps not in Q of the used pedestrians, as design matrices of l_c (N rows)."""
    ped: Tensor               # [N] pedestrian row (in the used tracks)
    step: Tensor              # [N] step index s
    A: Tensor                 # [N, n_u] influence basis at |x_perp| to r_s (f_u(x_perp) = A . u)
    Z: Tensor                 # [N, 1 + n_b^2] risk basis at (xhat_s, v_s, vehicle r_s) (beta . z = logit P(q=1))
    v: Tensor                 # [N, 2] smoothed desired velocity v_s
    y: Tensor                 # [N, 2] observed velocity (xhat_{s+1} - xhat_s) / dt
    c: float                  # dt^2 / (2 sigma_x^2)
    log_tau: Tensor           # [N] risk features (unclipped), for diagnostics
    log_d: Tensor
    x_perp: Tensor            # [N]

    def __len__(self) -> int:
        return self.A.shape[0]


def make_design(tracks: Tracks, steps: Steps, v: Tensor, params: OSPParams) -> Design:
    nonq = steps.valid & (steps.n_cand == 1)
    ped, step = nonq.nonzero(as_tuple=True)
    k = steps.cand_pair[ped, step]
    x, vs = tracks.pos[ped, step], v[ped, step]
    yv, yvel = tracks.veh_pos[k], tracks.veh_vel[k]
    frame = vehicle_frame(x, vs, yv, yvel, min_speed=params.min_vehicle_speed)
    feats = risk_features(x, vs, yv, yvel)
    A = influence_basis(frame.x_perp, params.u_max, params.n_u)
    Z = risk_basis(feats.log_tau, feats.log_d, params.grid_lo, params.grid_hi, params.n_b)
    c = tracks.dt**2 / (2 * params.sigma_x**2)
    return Design(ped, step, A, Z, vs, steps.y[ped, step], c, feats.log_tau, feats.log_d, frame.x_perp)


def step_costs(d: Design, u: Tensor, beta: Tensor) -> tuple[Tensor, Tensor]:
    """Per-step l_c terms for q = 1 and q = 0: ([N], [N])."""
    logit = d.Z @ beta
    g = d.A @ u
    cost1 = d.c * ((d.v - d.y) ** 2).sum(-1) + softplus(-logit)
    cost0 = d.c * ((g[:, None] * d.v - d.y) ** 2).sum(-1) + softplus(logit)
    return cost1, cost0


def objective(d: Design, q: Tensor, u: Tensor, beta: Tensor, alpha_u: float, alpha_beta: float) -> float:
    """l_c (paper eq. nll_ubq) at (q, u, beta)."""
    cost1, cost0 = step_costs(d, u, beta)
    return float(torch.where(q, cost1, cost0).sum() + alpha_u * (u * u).sum() + alpha_beta * (beta * beta).sum())


def solve_u(d: Design, yield_weight: Tensor, alpha_u: float, u0: Tensor | None = None) -> tuple[Tensor, QPInfo]:
    """u given q: min c sum_s w_s |(A_s u) v_s - y_s|^2 + alpha_u |u|^2 on [-1, 1]^n_u.

    ``w_s = 1 - q_s`` (block descent: the yielding steps; soft weights in [0, 1] are accepted too).
    """
    w = yield_weight.to(d.A.dtype) * d.c
    vv = (d.v * d.v).sum(-1)
    vy = (d.v * d.y).sum(-1)
    H = 2 * (d.A * (w * vv)[:, None]).T @ d.A + 2 * alpha_u * torch.eye(d.A.shape[1], dtype=d.A.dtype)
    g = -2 * d.A.T @ (w * vy)
    return box_qp(H, g, -1.0, 1.0, u0)


def solve_q(d: Design, u: Tensor, beta: Tensor) -> Tensor:
    """The exact per-step choice (ties: continue, q = 1)."""
    cost1, cost0 = step_costs(d, u, beta)
    return cost1 <= cost0


@dataclass
class DescentResult:
    u: Tensor
    beta: Tensor
    q: Tensor
    objective: float
    history: list             # objective after every block update ((u, beta), then q), in order
    n_iter: int               # sweeps ((u, beta) then q)
    converged: bool
    init: str
    seconds: float
    qp: QPInfo | None = None
    newton: NewtonInfo | None = None


def block_descent(d: Design, q0: Tensor, alpha_u: float, alpha_beta: float, tol: float = 1e-9, max_iter: int = 100,
                  init: str = "") -> DescentResult:
    """Alternate the exact (u, beta) solve given q and the exact q choice, from q0, until q is fixed."""
    t0 = time.perf_counter()
    q = q0.clone()
    u = beta = None
    history, converged, it = [], False, 0
    qp = newton = None
    for it in range(1, max_iter + 1):      # noqa: B007 (the count is reported after the loop)
        u, qp = solve_u(d, (~q).to(d.A.dtype), alpha_u, u)
        beta, newton = logistic_ridge(d.Z, q, alpha_beta, beta)
        history.append(objective(d, q, u, beta, alpha_u, alpha_beta))
        q_new = solve_q(d, u, beta)
        history.append(objective(d, q_new, u, beta, alpha_u, alpha_beta))
        unchanged = bool((q_new == q).all())
        rel = abs(history[-3] - history[-1]) / max(1.0, abs(history[-1])) if len(history) >= 3 else math.inf
        q = q_new
        if unchanged and rel < tol:
            converged = True
            break
    return DescentResult(u, beta, q, history[-1], history, it, converged, init, time.perf_counter() - t0, qp, newton)


# --------------------------------------------------------------------------------------
# fit
# --------------------------------------------------------------------------------------

@dataclass
class FitResult:
    params: OSPParams
    objective_history: list           # l_c after every block update of the best restart
    n_iter: int                       # sweeps of the best restart
    converged: bool
    counts: dict
    timings: dict
    restarts: list                    # one dict per restart: init, objective, n_iter, converged, seconds
    excluded: pd.DataFrame = field(default_factory=pd.DataFrame)   # clip, agent_id, length, reason
    diagnostics: dict = field(default_factory=dict)
    design: Design | None = None      # the l_c data (steps not in Q) of the fit
    q: Tensor | None = None           # the fitted q on those steps
    smoothed: Smoothed | None = None
    tracks: Tracks | None = None      # the used pedestrians


def fit(table: pd.DataFrame, params: OSPParams | None = None, *, restarts: int = 5, seed: int = 0,
        init: str = "random", tol: float = 1e-9, max_iter: int = 100, clips=None, progress: bool = True,
        smoother: str = "differenced", threads: int | None = 1) -> FitResult:
    """Fit sigma_v, u and beta to whole pedestrian tracks by the paper's pseudo-likelihood (module docstring).

    ``params`` supplies the fixed settings (sigma_x, dt, l, u_max, grids, priors; default ``OSPParams()``) and,
    with ``init="params"``, the starting point. ``clips``: clip names to fit on (default all). ``threads``:
    torch threads during the fit (1 is fastest here: the work is many small operations; None keeps torch's).
    """
    if init not in ("random", "coin", "speed", "params"):
        raise ValueError(f"init must be 'random', 'coin', 'speed' or 'params', got {init!r}")
    if restarts < 1:
        raise ValueError("restarts must be >= 1")
    params = params or OSPParams()
    t_start = time.perf_counter()
    timings = {}
    with torch_threads(threads):
        table = select_clips(table, clips)
        t0 = time.perf_counter()
        all_tracks = make_tracks(table, params.dt)
        all_steps = estimate_candidates(all_tracks, params)
        used, excluded = exclusions(all_tracks, all_steps)
        if not used.any():
            raise ValueError(f"no pedestrian left to fit on: {excluded['reason'].value_counts().to_dict()}")
        tracks = all_tracks.select(used)
        steps = estimate_candidates(tracks, params)
        in_q = steps.valid & (steps.n_cand == 0)
        not_q = steps.valid & (steps.n_cand == 1)
        timings["tracks_and_candidates"] = time.perf_counter() - t0

        sm = smooth(tracks, steps, in_q, params.sigma_x, smoother)
        timings["kalman"] = sm.seconds

        t0 = time.perf_counter()
        design = make_design(tracks, steps, sm.v, params)
        timings["design"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        runs = _restarts(design, params, restarts, seed, init, tol, max_iter, progress)
        timings["block_descent"] = time.perf_counter() - t0
        best = min(runs, key=lambda x: x.objective)

    timings["total"] = time.perf_counter() - t_start
    counts, diagnostics, restart_info, extra = _record(table, all_tracks, used, excluded, tracks, steps, in_q, not_q,
                                                       design, sm, best, runs, seed, init, smoother, timings)
    u = best.u.clamp(-1.0, 1.0)
    fitted = params.replace(u=tuple(u.tolist()), beta=tuple(best.beta.tolist()), sigma_v=sm.sigma_v,
                            source=f"fitted by osp-pyro block descent on {counts['clips']} clip(s)", extra=extra)
    return FitResult(fitted, best.history, best.n_iter, best.converged, counts, timings, restart_info, excluded,
                     diagnostics, design, best.q, sm, tracks)


def _restarts(design: Design, params: OSPParams, restarts: int, seed: int, init: str, tol: float, max_iter: int,
              progress: bool) -> list[DescentResult]:
    """The block descent from each restart's initial q (module docstring), seeded."""
    from tqdm.auto import tqdm
    gen = torch.Generator().manual_seed(int(seed))
    runs = []
    bar = tqdm(range(restarts), desc="block descent", disable=not progress, leave=False)
    for r in bar:
        if r == 0 and init == "speed":
            q0, how = design.y.norm(dim=-1) >= SPEED_RULE * design.v.norm(dim=-1), "speed"
        elif r == 0 and init == "params":
            u0, b0 = params.tensors(DTYPE)
            q0, how = solve_q(design, u0, b0), "params"
        elif init == "coin":
            q0, how = torch.rand(len(design), generator=gen, dtype=DTYPE) >= 0.5, "random (P(yield) = 0.50)"
        else:
            p_yield = (r + 0.5) / restarts
            q0 = torch.rand(len(design), generator=gen, dtype=DTYPE) >= p_yield
            how = f"random (P(yield) = {p_yield:.2f})"
        res = block_descent(design, q0, params.alpha_u, params.alpha_beta, tol, max_iter, how)
        runs.append(res)
        bar.set_postfix(objective=f"{min(x.objective for x in runs):.3f}")
    return runs


def _record(table, all_tracks, used, excluded, tracks, steps, in_q, not_q, design, sm, best, runs, seed, init,
            smoother, timings) -> tuple[dict, dict, list, dict]:
    """(counts, diagnostics, restarts, extra) of a fit: what was used and excluded, and how the descent went."""
    n_nonq_ped = int(torch.zeros(len(tracks), dtype=torch.long).index_add_(
        0, design.ped, torch.ones_like(design.ped)).gt(0).sum())
    by_reason = {reason: int((excluded["reason"] == reason).sum()) for reason in REASONS}
    counts = {
        "pedestrians_total": len(all_tracks),
        "pedestrians_used": int(used.sum()),
        "pedestrians_excluded": int((~used).sum()),
        "excluded_by_reason": by_reason,
        "excluded_no_free_step": [f"{c}:{a}" for c, a in
                                  excluded.loc[excluded["reason"] == REASON_NO_FREE, ["clip", "agent_id"]].itertuples(
                                      index=False)],
        "pedestrians_with_interaction": n_nonq_ped,
        "frames_total": int(steps.valid.sum()),
        "frames_in_Q": int(in_q.sum()),
        "frames_not_in_Q": int(not_q.sum()),
        "frames_yielding": int((~best.q).sum()),
        "clips": int(tracks.index["clip"].nunique()),
    }
    diagnostics = {
        "estimator": "block coordinate descent", "objective": best.objective,
        "sigma_v_std_error": sm.std_error, "sigma_v_log_likelihood": sm.log_likelihood,
        "sigma_v_evaluations": sm.n_eval, "sigma_v_converged": sm.converged, "smoother": smoother,
        "u_kkt_residual": best.qp.kkt_residual if best.qp else 0.0,
        "u_active_lower": best.qp.n_lower if best.qp else 0, "u_active_upper": best.qp.n_upper if best.qp else 0,
        "beta_grad_norm": best.newton.grad_norm if best.newton else 0.0,
        "beta_newton_converged": best.newton.converged if best.newton else True,
    }
    restart_info = [{"restart": i, "init": r.init, "objective": r.objective, "n_iter": r.n_iter,
                     "converged": r.converged, "seconds": round(r.seconds, 3)} for i, r in enumerate(runs)]
    extra = {
        "method": "block-descent (paper Sec. III-C pseudo-likelihood)",
        "data": {"clips": sorted(tracks.index["clip"].unique().tolist()), "rows": int(len(table))},
        "counts": counts, "objective": best.objective, "n_iter": best.n_iter, "converged": best.converged,
        "restarts": restart_info, "seed": seed, "init": init, "smoother": smoother,
        "sigma_v_std_error": sm.std_error, "seconds": round(timings["total"], 3),
    }
    return counts, diagnostics, restart_info, extra
