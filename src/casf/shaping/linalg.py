"""Batched solves of many tiny symmetric positive semi-definite systems, batch last.

LAPACK's batched routines, and PyTorch's kernels on tensors whose last axes are
2 to 8 long, spend most of their time on per-matrix overhead. Here a matrix is a
list of its lower-triangle entries, each a tensor over the whole batch (batch
axis last, contiguous), and the Cholesky factorisation is unrolled over the
matrix size: every operation is one elementwise pass over the batch, and the
lot fuses into one loop under ``torch.compile``. Masks are arithmetic, not
boolean (boolean kernels are an order of magnitude slower on the CPUs measured).

A pivot that vanishes (a constraint whose normal depends on earlier ones)
drops that unknown instead of dividing by zero — the semi-definite case the
shaping needs when several constraints are blocked at once.
"""

from __future__ import annotations

import torch
from torch import Tensor

Entries = list[list[Tensor]]  # a[i][j] for j <= i, each of shape (...)
SMALL_BATCH = 256  # up to this many systems, LAPACK's per-call cost beats one pass per entry
PIVOT_TOLERANCE = 64  # × eps × A_jj: a pivot at or below this marks an unknown as dependent on the earlier ones


def small_batch(t: Tensor) -> bool:
    """Eager and at most SMALL_BATCH systems (under torch.compile the entry-wise form fuses instead)."""
    return t.shape[-1] <= SMALL_BATCH and not torch.compiler.is_compiling()


def gram(a: Tensor, b: Tensor) -> Tensor:
    """G_st = Σ_x a_sx b_tx per sample, batch last: a (S, X, B), b (T, X, B) -> (S, T, B).

    One einsum for small eager batches; one contiguous pass per entry otherwise (an einsum
    over a trailing batch axis becomes a batched matmul of tiny matrices, slow on CPU).
    """
    if small_batch(a):
        return torch.einsum("sxb,txb->stb", a, b)
    return torch.stack([torch.stack([(a_s * b_t).sum(0) for b_t in b]) for a_s in a])


def solve_psd(A: Tensor, rhs: Tensor) -> Tensor:
    """X with A X = rhs for symmetric PSD A (n, n, B) and rhs (n, r, B), batch last.

    Small eager batches: :func:`solve_psd_first`; large batches and under torch.compile,
    :func:`solve_psd_entries` (which drops dependent unknowns).
    """
    if small_batch(A):
        return solve_psd_first(A.permute(2, 0, 1), rhs.permute(2, 0, 1)).permute(1, 2, 0)
    return _solve_batch_last(A, rhs)


def solve_psd_first(A: Tensor, rhs: Tensor) -> Tensor:
    """X with A X = rhs, batch first: A (B, n, n) symmetric PSD, rhs (B, n, r) -> (B, n, r).

    LAPACK's Cholesky, except for the systems whose factorisation fails or has a pivot
    L_jj² <= ``PIVOT_TOLERANCE``·eps·A_jj: those take :func:`solve_psd_entries`, which drops the
    dependent unknowns by that same test. So each system's answer is its own, whatever else is in
    the batch (a system that only just passes Cholesky would otherwise get a solution amplified by
    1/√pivot alone, and the dependency-dropping one beside a system that fails).
    """
    factor, info = torch.linalg.cholesky_ex(A)
    diagonal = A.diagonal(dim1=-2, dim2=-1)
    pivots = factor.diagonal(dim1=-2, dim2=-1).square()
    dependent = (info != 0) | (pivots <= PIVOT_TOLERANCE * torch.finfo(A.dtype).eps * diagonal).any(-1)  # (B,)
    if not bool(dependent.any()):
        return torch.cholesky_solve(rhs, factor)
    definite = torch.where(dependent[:, None, None], torch.eye(A.shape[-1], dtype=A.dtype, device=A.device), A)
    solution = torch.cholesky_solve(rhs, torch.linalg.cholesky_ex(definite)[0])  # refactored: a failed factor's gradient is NaN
    dropped = _solve_batch_last(A[dependent].permute(1, 2, 0), rhs[dependent].permute(1, 2, 0)).permute(2, 0, 1)
    return solution.index_put((dependent,), dropped)  # the dependency-dropping solve for those systems only


def _solve_batch_last(A: Tensor, rhs: Tensor) -> Tensor:
    """:func:`solve_psd_entries` on batch-last tensors A (n, n, B), rhs (n, r, B) -> (n, r, B)."""
    return torch.stack(solve_psd_entries([[A[i, j] for j in range(i + 1)] for i in range(A.shape[0])], list(rhs.unbind(0))))


def solve_psd_entries(a: Entries, b: list[Tensor]) -> list[Tensor]:
    """x with A x = b for symmetric PSD A given by its lower entries a[i][j] (j <= i).

    Shapes: every a[i][j] is (...); b[i] is (..., ) or (r, ...) for r right-hand sides
    (broadcasting against the entries). Returns x[i] shaped like b[i].

    A = L Lᵀ column by column; a pivot p_j = A_jj − Σ_{k<j} L_jk² <= ``PIVOT_TOLERANCE``·eps·A_jj
    marks unknown j as dependent on the earlier ones: x_j = 0 and L's column j
    is e_j. For a consistent system (b in the range of A) the result is an
    exact solution; for definite A, the solution.
    """
    n = len(a)
    eps = PIVOT_TOLERANCE * torch.finfo(a[0][0].dtype).eps
    low: Entries = [[a[0][0]] * (i + 1) for i in range(n)]  # L_ij, j < i
    inv_diag: list[Tensor] = []  # 1 / L_jj, 0 for a dropped unknown
    for j in range(n):
        pivot = a[j][j]
        for k in range(j):
            pivot = pivot - low[j][k] * low[j][k]
        keep = (pivot - eps * a[j][j]).sign().clamp_min(0.0)
        inv = keep * (pivot * keep + (1.0 - keep)).rsqrt()
        inv_diag.append(inv)
        for i in range(j + 1, n):
            t = a[i][j]
            for k in range(j):
                t = t - low[i][k] * low[j][k]
            low[i][j] = t * inv
    y: list[Tensor] = []  # L y = b
    for i in range(n):
        t = b[i]
        for k in range(i):
            t = t - low[i][k] * y[k]
        y.append(t * inv_diag[i])
    x: list[Tensor] = list(y)  # Lᵀ x = y
    for i in reversed(range(n)):
        t = y[i]
        for k in range(i + 1, n):
            t = t - low[k][i] * x[k]
        x[i] = t * inv_diag[i]
    return x
