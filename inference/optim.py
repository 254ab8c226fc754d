"""Small exact solvers: a 1-D maximiser (Brent), a box-constrained QP, box ridge least squares and L2 logistic
regression; and Adam (``ClippedAdam``) for the fits that descend by gradient steps.

Used by the track smoother (``inference.fit.tracks.smooth``: sigma_v on log scale), the Kalman module's sigma_v fit
(``kalman.fit_sigma_v``) and the block descent's (u, beta) blocks (``inference.fit.block_descent``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.nn.functional import softplus

# --------------------------------------------------------------------------------------
# Adam
# --------------------------------------------------------------------------------------

class ClippedAdam:
    """Adam with element-wise gradient clipping at ``clip_norm`` and the learning rate multiplied by ``lrd`` before
    every step: the update of ``pyro.optim.ClippedAdam`` (``p -= lr_t sqrt(1 - b2^t) / (1 - b1^t) m / (sqrt(v) +
    eps)``), written out because ``torch.optim`` imports ``torch._dynamo`` on first use (seconds per process).
    ``step(grads)`` takes the gradients (``torch.autograd.grad``) in the order of ``params``."""

    def __init__(self, params: list[Tensor], lr: float, lrd: float = 1.0, betas: tuple = (0.9, 0.999),
                 eps: float = 1e-8, clip_norm: float = math.inf):
        self.params, self.lr, self.lrd, self.betas, self.eps, self.clip_norm = list(params), lr, lrd, betas, eps, clip_norm
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.t = 0

    @torch.no_grad()
    def step(self, grads) -> None:
        b1, b2 = self.betas
        self.t += 1
        self.lr *= self.lrd
        size = self.lr * math.sqrt(1 - b2 ** self.t) / (1 - b1 ** self.t)
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            g = g.clamp(-self.clip_norm, self.clip_norm)
            m.mul_(b1).add_(g, alpha=1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            p.addcdiv_(m, v.sqrt().add_(self.eps), value=-size)


# --------------------------------------------------------------------------------------
# A 1-D maximiser
# --------------------------------------------------------------------------------------

def maximise_1d(f, x0: float, step: float = 1.0, tol: float = 1e-5, max_eval: int = 200,
                lo: float = -30.0, hi: float = 10.0) -> tuple[float, float, int, bool]:
    """Maximise a unimodal f on [lo, hi] from x0: bracket by growing steps, then Brent's method
    (golden section with parabolic interpolation) until the bracket is narrower than ~2 tol.

    Returns (x, f(x), evaluations, converged); converged is False if the maximum is on a bound.
    """
    phi = (1 + 5 ** 0.5) / 2
    cache = {}

    def g(x: float) -> float:                       # minimise -f
        if x not in cache:
            cache[x] = -f(x)
        return cache[x]

    a, b = x0, min(max(x0 + step, lo), hi)
    if g(b) > g(a):
        a, b = b, a
    while True:
        c = min(max(b + phi * (b - a), lo), hi)
        if g(c) >= g(b):
            break
        if c in (lo, hi):
            return c, -g(c), len(cache), False
        a, b = b, c
    a, c = min(a, c), max(a, c)
    # Brent (after Numerical Recipes' brent / scipy's _minimize_scalar_brent)
    cg = 2 - phi
    x = w = v = b
    fx = fw = fv = g(b)
    d = e = 0.0
    while len(cache) < max_eval:
        xm = 0.5 * (a + c)
        tol1 = tol * abs(x) * 1e-3 + tol / 2
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (c - a):
            return x, -fx, len(cache), True
        if abs(e) > tol1:
            r = (x - w) * (fx - fv)
            qq = (x - v) * (fx - fw)
            pp = (x - v) * qq - (x - w) * r
            qq = 2.0 * (qq - r)
            if qq > 0:
                pp = -pp
            qq = abs(qq)
            e_old, e = e, d
            if abs(pp) >= abs(0.5 * qq * e_old) or pp <= qq * (a - x) or pp >= qq * (c - x):
                e = (a - x) if x >= xm else (c - x)
                d = cg * e
            else:
                d = pp / qq
                if (x + d) - a < tol2 or c - (x + d) < tol2:
                    d = tol1 if xm >= x else -tol1
        else:
            e = (a - x) if x >= xm else (c - x)
            d = cg * e
        u = x + d if abs(d) >= tol1 else x + (tol1 if d >= 0 else -tol1)
        fu = g(u)
        if fu <= fx:
            if u >= x:
                a = x
            else:
                c = x
            v, w, x = w, x, u
            fv, fw, fx = fw, fx, fu
        else:
            if u < x:
                a = u
            else:
                c = u
            if fu <= fw or w == x:
                v, w = w, u
                fv, fw = fw, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu
    return x, -fx, len(cache), False




# --------------------------------------------------------------------------------------
# Box-constrained quadratic programming and ridge least squares
# --------------------------------------------------------------------------------------

@dataclass
class QPInfo:
    iterations: int
    kkt_residual: float       # max violation of the KKT conditions, relative to max(1, |g|_inf)
    n_lower: int              # active at the lower bound
    n_upper: int


def box_qp(H: Tensor, g: Tensor, lo: float = -1.0, hi: float = 1.0, x0: Tensor | None = None,
           max_iter: int | None = None) -> tuple[Tensor, QPInfo]:
    """min_x 1/2 x'Hx + g'x  s.t. lo <= x <= hi, H symmetric positive definite (primal active set).

    Each iteration solves the equality-constrained problem on the free variables (bounded ones held at
    their bound); if that point leaves the box, step to the first bound hit and fix that variable; otherwise
    release the fixed variable whose multiplier has the wrong sign (the largest), or stop: the KKT
    conditions hold (free: gradient 0; at lo: gradient >= 0; at hi: gradient <= 0). Finite for strictly
    convex problems; active variables are exactly ``lo`` or ``hi``.
    """
    n = g.shape[0]
    max_iter = max_iter or 20 * n + 20
    x = torch.zeros(n, dtype=g.dtype) if x0 is None else x0.clone().clamp(lo, hi)
    at_lo, at_hi = x <= lo, x >= hi
    x[at_lo], x[at_hi] = lo, hi
    it = 0
    for it in range(1, max_iter + 1):      # noqa: B007 (the count is returned after the loop)
        free = ~(at_lo | at_hi)
        target = x.clone()
        if free.any():
            fixed = ~free
            rhs = -(g[free] + H[free][:, fixed] @ x[fixed])
            target[free] = torch.linalg.solve(H[free][:, free], rhs)
        p = target - x
        leaves = free & ((target < lo) | (target > hi))
        if leaves.any():
            alpha = torch.full((n,), math.inf, dtype=g.dtype)
            down, up = leaves & (p < 0), leaves & (p > 0)
            alpha[down] = (lo - x[down]) / p[down]
            alpha[up] = (hi - x[up]) / p[up]
            j = int(alpha.argmin())
            x = x + alpha[j].clamp(0.0, 1.0) * p
            x = x.clamp(lo, hi)
            if p[j] < 0:
                at_lo[j] = True
                x[j] = lo
            else:
                at_hi[j] = True
                x[j] = hi
            continue
        x = target
        grad = H @ x + g
        wrong = torch.where(at_lo, -grad, torch.where(at_hi, grad, torch.zeros_like(grad)))
        j = int(wrong.argmax())
        if wrong[j] <= 0:
            break
        at_lo[j] = at_hi[j] = False
    grad = H @ x + g
    free = ~(at_lo | at_hi)
    viol = torch.cat([grad[free].abs(), (-grad[at_lo]).clamp_min(0), grad[at_hi].clamp_min(0),
                      (x - hi).clamp_min(0), (lo - x).clamp_min(0)])
    scale = max(1.0, float(g.abs().max()) if n else 1.0)
    return x, QPInfo(it, float(viol.max()) / scale if len(viol) else 0.0, int(at_lo.sum()), int(at_hi.sum()))


def box_ridge_ls(A: Tensor, b: Tensor, alpha: float, lo: float = -1.0, hi: float = 1.0, weights: Tensor | None = None,
                 x0: Tensor | None = None) -> tuple[Tensor, QPInfo]:
    """min_x sum_i w_i (A_i x - b_i)^2 + alpha |x|^2  s.t. lo <= x <= hi  (exact, ``box_qp`` on the normal equations)."""
    w = torch.ones(A.shape[0], dtype=A.dtype) if weights is None else weights
    H = 2 * (A * w[:, None]).T @ A + 2 * alpha * torch.eye(A.shape[1], dtype=A.dtype)
    g = -2 * A.T @ (w * b)
    return box_qp(H, g, lo, hi, x0)



# --------------------------------------------------------------------------------------
# L2-regularised logistic regression
# --------------------------------------------------------------------------------------

@dataclass
class NewtonInfo:
    iterations: int
    grad_norm: float
    converged: bool


def logistic_objective(Z: Tensor, q: Tensor, beta: Tensor, alpha: float, weights: Tensor | None = None) -> Tensor:
    """sum_i w_i [-q_i log sigmoid(z_i . beta) - (1 - q_i) log sigmoid(-z_i . beta)] + alpha |beta|^2.

    ``q`` bool (hard labels, 1 = continue) or float in [0, 1] (soft labels).
    """
    m = Z @ beta
    t = q.to(Z.dtype)
    nll = t * softplus(-m) + (1.0 - t) * softplus(m)
    if weights is not None:
        nll = nll * weights
    return nll.sum() + alpha * (beta * beta).sum()


def logistic_ridge(Z: Tensor, q: Tensor, alpha: float, beta0: Tensor | None = None, weights: Tensor | None = None,
                   max_iter: int = 100) -> tuple[Tensor, NewtonInfo]:
    """L2-regularised logistic regression: Newton's method with the exact Hessian and Armijo backtracking.

    Minimises ``logistic_objective``; P(q = 1) = sigmoid(z . beta). Strictly convex (alpha > 0), so the
    minimiser is unique. Gradient ``Z'(w (sigmoid(m) - q)) + 2 alpha beta``, Hessian
    ``Z' diag(w sigmoid(m) sigmoid(-m)) Z + 2 alpha I``. Once the Newton decrement lambda^2 = -g'd falls below
    1e-12 max(1, |f|) the full step is taken and the iteration stops: Newton converges quadratically there, so
    the error after that step is far below 1e-6 (``grad_norm`` is computed at the returned point).
    """
    n = Z.shape[1]
    beta = torch.zeros(n, dtype=Z.dtype) if beta0 is None else beta0.clone()
    t = q.to(Z.dtype)
    w = torch.ones(Z.shape[0], dtype=Z.dtype) if weights is None else weights
    Zt = Z.T.contiguous()
    reg = 2 * alpha * torch.eye(n, dtype=Z.dtype)

    def gradient(b: Tensor) -> tuple[Tensor, Tensor]:
        m = Z @ b
        # sigmoid(m) - t written so that neither term loses precision when sigmoid(m) is near 1
        resid = torch.where(t > 0.5, (1.0 - t) - torch.sigmoid(-m), torch.sigmoid(m) - t)
        return Zt @ (w * resid) + 2 * alpha * b, m

    f = logistic_objective(Z, t, beta, alpha, w)
    converged, it = False, 0
    for it in range(1, max_iter + 1):      # noqa: B007 (the count is returned after the loop)
        grad, m = gradient(beta)
        H = (Zt * (w * torch.sigmoid(m) * torch.sigmoid(-m))) @ Z + reg
        L = torch.linalg.cholesky(H)
        d = -torch.cholesky_solve(grad[:, None], L)[:, 0]
        dec = float(-(grad @ d))                          # Newton decrement squared
        if dec <= 1e-12 * max(1.0, abs(float(f))):        # quadratic region: a last full step, then stop
            beta = beta + d
            converged = True
            break
        step = 1.0
        while True:                                       # Armijo backtracking
            f_new = logistic_objective(Z, t, beta + step * d, alpha, w)
            if f_new <= f - 1e-4 * step * dec or step < 1e-12:
                break
            step *= 0.5
        beta = beta + step * d
        f = f_new
    grad, _ = gradient(beta)
    return beta, NewtonInfo(it, float(grad.norm()), converged)


def best_gaussian_sigma(se: Tensor) -> Tensor:
    """The maximum-likelihood isotropic spread of a deterministic predictor: sqrt(mean |err|^2 / 2), [H]."""
    return (se.mean(0) / 2).sqrt()
