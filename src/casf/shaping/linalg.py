"""Batched solves of many tiny symmetric positive semi-definite systems.

LAPACK's batched routines spend most of their time on per-matrix overhead when
the matrices are 1×1 to 8×8. Here the factorisation is unrolled over the
matrix size with the batch as the contiguous last axis, so every operation
runs over the whole batch at once (and the lot fuses under ``torch.compile``).
It also handles the semi-definite case the shaping needs: a pivot that
vanishes (a constraint whose normal depends on earlier ones) drops that
unknown instead of dividing by zero. Masks are arithmetic, not boolean:
boolean kernels are an order of magnitude slower on the CPU builds measured.
"""

from __future__ import annotations

import torch
from torch import Tensor


SMALL_BATCH = 256  # below this many systems LAPACK's per-call cost beats the unrolled loop


def psd_solve(A: Tensor, B: Tensor) -> Tensor:
    """X with A X = B for symmetric PSD A (..., n, n) and B (..., n, r).

    Small batches go to LAPACK's Cholesky (a few µs per call); large batches, and
    any batch LAPACK finds not positive definite, to :func:`unrolled_psd_solve`.
    """
    if A.shape[:-2].numel() <= SMALL_BATCH:
        factor, info = torch.linalg.cholesky_ex(A)
        if not bool(info.any()):
            return torch.cholesky_solve(B, factor)
    return unrolled_psd_solve(A, B)


def unrolled_psd_solve(A: Tensor, B: Tensor) -> Tensor:
    """X with A X = B for symmetric PSD A (..., n, n) and B (..., n, r), dropping dependent unknowns.

    A = L Lᵀ is factorised column by column. A pivot p_j = A_jj − Σ_{k<j} L_jk²
    that is <= 64·eps·A_jj marks unknown j as linearly dependent on the earlier
    ones: X_j is set to 0 and L's column j to e_j. For a consistent system (B in
    the range of A) the result is an exact solution; for definite A, the solution.
    """
    n = A.shape[-1]
    eps = 64 * torch.finfo(A.dtype).eps
    At = A.movedim((-2, -1), (0, 1)).contiguous()  # (n, n, ...)
    Bt = B.movedim((-2, -1), (0, 1)).contiguous()  # (n, r, ...)
    below = torch.ones(n, n, dtype=A.dtype, device=A.device).tril(-1)  # below[i, j] = 1 if i > j
    below = below.reshape(n, n, *([1] * (At.ndim - 2)))
    cols: list[Tensor] = []  # column j of L below the diagonal, (n, ...)
    inv_diag: list[Tensor] = []  # 1 / L_jj, or 0 for a dropped unknown, (...)
    for j in range(n):
        a = At[:, j]
        for k in range(j):
            a = a - cols[k] * cols[k][j]
        pivot = a[j]
        keep = (pivot - eps * At[j, j]).sign().clamp_min(0.0)  # 1 if independent else 0
        inv = keep * (pivot * keep + (1.0 - keep)).rsqrt()
        cols.append(a * inv * below[:, j])
        inv_diag.append(inv)
    y: list[Tensor] = []  # forward substitution L Y = B
    for j in range(n):
        r = Bt[j]
        for k in range(j):
            r = r - cols[k][j] * y[k]
        y.append(r * inv_diag[j])
    x: list[Tensor] = [Bt[0]] * n  # back substitution Lᵀ X = Y
    for j in reversed(range(n)):
        r = y[j]
        for k in range(j + 1, n):
            r = r - cols[j][k] * x[k]
        x[j] = r * inv_diag[j]
    return torch.stack(x).movedim((0, 1), (-2, -1))
