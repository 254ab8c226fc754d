"""Small-matrix algebra in the batch-last layout of the recursions (state indices first, batch last)."""
from __future__ import annotations

import torch
from torch import Tensor

# --------------------------------------------------------------------------------------
# Small-matrix algebra in the batch-last layout
# --------------------------------------------------------------------------------------
# Inside the recursions a vector is [n, ..., B] and a matrix is [n, n, ..., B]: the small
# state indices come first and the big batch last, so every elementwise op runs over long
# contiguous rows.  (Batched [B, n, n] matmuls on 2x2 matrices are several times slower:
# the per-matrix overhead dominates.)  The helpers below contract the leading indices;
# extra leading dimensions of x (e.g. samples) broadcast.


def matvec(M: Tensor, x: Tensor) -> Tensor:
    """(M x)_i = sum_k M_ik x_k.   M [n, k, *b], x [..., k, *b] -> [..., n, *b]."""
    k_dim = -(M.dim() - 1)  # the k index of x, counted from the right
    out = M[:, 0] * x.select(k_dim, 0).unsqueeze(k_dim)
    for k in range(1, M.shape[1]):  # n is tiny: unrolled sums beat a broadcast-and-reduce
        out = out + M[:, k] * x.select(k_dim, k).unsqueeze(k_dim)
    return out


def matmul(A: Tensor, B: Tensor) -> Tensor:
    """(A B)_ij = sum_k A_ik B_kj.   A [n, k, *b], B [k, m, *b] -> [n, m, *b]."""
    out = A[:, 0].unsqueeze(1) * B[0].unsqueeze(0)
    for k in range(1, A.shape[1]):
        out = out + A[:, k].unsqueeze(1) * B[k].unsqueeze(0)
    return out


def mT(A: Tensor) -> Tensor:
    return A.transpose(0, 1)


def sym(A: Tensor) -> Tensor:
    return 0.5 * (A + mT(A))


def const_lmul(M: Tensor, X: Tensor) -> Tensor:
    """M X for a constant (unbatched) M [r, n] and X [n, *rest]: one GEMM."""
    return (M @ X.reshape(X.shape[0], -1)).reshape((M.shape[0],) + X.shape[1:])


def const_congruence(FkronF: Tensor, P: Tensor) -> Tensor:
    """F P F^T via vec(F P F^T) = (F kron F) vec(P) (row-major vec): one GEMM."""
    return (FkronF @ P.reshape(FkronF.shape[0], -1)).reshape(P.shape)


def solve_spd(A: Tensor, G: Tensor) -> Tensor:
    """A^{-1} G for batched symmetric positive-definite A [n, n, *b], G [n, m, *b].

    n = 1 and 2 (the two OSP designs) are written out; larger n falls back to LAPACK.
    """
    n = A.shape[0]
    if n == 1:
        return G / A
    if n == 2:  # Cramer's rule
        a, b, d = A[0, 0], A[0, 1], A[1, 1]
        det = a * d - b * b
        return torch.stack([d * G[0] - b * G[1], a * G[1] - b * G[0]]) / det
    perm = tuple(range(2, A.dim())) + (0, 1)
    inv_perm = (A.dim() - 2, A.dim() - 1) + tuple(range(A.dim() - 2))
    return torch.linalg.solve(A.permute(perm), G.permute(perm)).permute(inv_perm)


def psd_sqrt(C: Tensor) -> Tensor:
    """L with L L^T = C for symmetric PSD C [n, n, *b], tolerating exact singularity.

    Needed for singular matrices such as the position-velocity Q = diag(0, sigma_v^2).
    For n = 2 this is Cholesky with the pivots clamped at 0 (a PSD matrix with a = 0 has
    b = 0, so dropping b / sqrt(a) there is exact); otherwise an eigendecomposition.
    """
    n = C.shape[0]
    if n == 1:
        return C.clamp_min(0.0).sqrt()
    if n == 2:
        a, b, d = C[0, 0].clamp_min(0.0), C[0, 1], C[1, 1]
        l11 = a.sqrt()
        l21 = torch.where(a > 0, b / l11, 0.0)
        l22 = (d - l21**2).clamp_min(0.0).sqrt()
        zero = torch.zeros_like(l11)
        return torch.stack([torch.stack([l11, zero]), torch.stack([l21, l22])])
    perm = tuple(range(2, C.dim())) + (0, 1)
    inv_perm = (C.dim() - 2, C.dim() - 1) + tuple(range(C.dim() - 2))
    evals, evecs = torch.linalg.eigh(C.permute(perm))
    return (evecs * evals.clamp_min(0.0).sqrt()[..., None, :]).permute(inv_perm)


def row_factor(M: Tensor) -> Tensor:
    """Lower-triangular L [n, n, *b] with L L^T = M M^T, for M [n, k, *b], without forming M M^T.

    Gram-Schmidt on the rows of M (M = L W with orthonormal rows W), i.e. an LQ
    decomposition.  When M M^T is singular the dependent rows leave residuals of size
    eps |M| rather than the sqrt(eps) |M| a factorisation of the rounded product gives.
    """
    n = M.shape[0]
    L = M.new_zeros((n, n) + M.shape[2:])
    basis: list[Tensor] = []
    for i in range(n):
        r = M[i]
        for j, w in enumerate(basis):
            L[i, j] = (r * w).sum(0)
            r = r - L[i, j] * w
        norm = (r * r).sum(0).sqrt()
        L[i, i] = norm
        basis.append(torch.where(norm > 0, r / norm, 0.0))
    return L


def to_internal_matrix(X: Tensor) -> Tensor:
    """User [..., n, n] broadcastable to [B, 2, n, n]  ->  [n, n, A|1, B|1]."""
    X = X.reshape((1,) * (4 - X.dim()) + X.shape)
    return X.permute(2, 3, 1, 0).contiguous()
