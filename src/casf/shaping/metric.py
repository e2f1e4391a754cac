"""The CASF metric in factored form, and ṽ = M⁻¹ v without forming or inverting M.

With K constraints of unit normals n_k, influence w_k and stiffnesses α_k, β_k,

    M = I + Σ_k w_k [α_k n_k n_kᵀ + β_k (I − n_k n_kᵀ)] = c (I + N diag(g) Nᵀ),
    c = 1 + Σ_k w_k β_k,   g_k = w_k (α_k − β_k) / c.

Everything is written with ρ_k = g_k / (1 + g_k) ∈ [0, 1] instead of g_k:
ρ = 0 is "no effect", ρ = 1 is "blocked" (g = ∞, the barrier at d = 0), and
both are exact. With m_k = √ρ_k n_k and Λ = diag(1 − ρ), Woodbury gives

    (I + N diag(g) Nᵀ)⁻¹ = I − Mₛ (Λ + MₛᵀMₛ)⁻¹ Mₛᵀ,   Mₛ = [m_1 … m_K],

a K×K system with unit diagonal and bounded entries, even where g = ∞. For
K > D the ``EXACT`` (= 2) constraints of largest ρ take this exact route and
the rest enter a D×D matrix B = I + Σ_rest g_k n_k n_kᵀ:
H⁻¹ = B⁻¹ − B⁻¹Mₛ (Λ + MₛᵀB⁻¹Mₛ)⁻¹ MₛᵀB⁻¹. Where more than two constraints are
(nearly) blocked at one state, an orthonormal basis of their normals' span takes the exact
route instead (blocking each is blocking the span), so B stays well conditioned; under
torch.compile, whose graph is fixed, a third one gets the stiffness 1/eps in B, which
leaves B's other directions to rounding.

The solve takes its inputs *batch last*: v (D, B), normals (K, D, B), ρ (K, B), c (B),
so that every operation is a contiguous pass over the batch (see
:mod:`casf.shaping.linalg`); a small eager batch (a control loop's batch of 1) is solved
with batch-first matrix products instead, which take a third of the operations.
"""

from __future__ import annotations

import torch
from torch import Tensor

from casf.shaping.linalg import PIVOT_TOLERANCE, gram, small_batch, solve_psd, solve_psd_first

EXACT = 2  # constraints on the exact (compliance) route when K > D


def _stiffness(rho: Tensor) -> Tensor:
    """g = ρ / (1 − ρ), capped at 1/eps where ρ = 1."""
    return rho / (1.0 - rho).clamp_min(torch.finfo(rho.dtype).eps)


def dense_metric(normals: Tensor, rho: Tensor, c: Tensor) -> Tensor:
    """M = c (I + N diag(g) Nᵀ), batch first: normals (..., K, D), rho (..., K), c (...) -> (..., D, D).

    For inspection and tests; the shaping never forms M. Blocked constraints
    (ρ = 1) get the finite stiffness 1/eps.
    """
    eye = torch.eye(normals.shape[-1], dtype=normals.dtype, device=normals.device)
    outer = torch.einsum("...kd,...k,...ke->...de", normals, _stiffness(rho), normals)
    return c[..., None, None] * (eye + outer)


def _dot(a: Tensor, b: Tensor) -> Tensor:
    """Inner product over the leading (D) axis: (D, ...) · (D, ...) -> (...)."""
    return (a * b).sum(0)


def largest_onehot(values: Tensor) -> Tensor:
    """(K, B) -> (K, B): 1 at each sample's largest entry over the rows (the first of ties), 0 elsewhere."""
    return torch.zeros_like(values).scatter_(0, values.max(0, keepdim=True).indices, 1.0)  # max: 8× faster than argmax


def _take_largest(rho: Tensor, normals: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The constraint of largest ρ per sample: (ρ_s (B), n_s (D, B), ρ with that entry zeroed (K, B))."""
    onehot = largest_onehot(rho)  # (K, B)
    return (rho * onehot).sum(0), (normals * onehot.unsqueeze(1)).sum(0), rho * (1.0 - onehot)


def apply_inverse_metric(v: Tensor, normals: Tensor, rho: Tensor, c: Tensor) -> Tensor:
    """ṽ = M⁻¹ v for M = c (I + N diag(ρ/(1−ρ)) Nᵀ), batch last.

    Shapes: v (D, B), or (D, R, B) for R right-hand sides under one metric; normals (K, D, B)
    unit, rho (K, B) in [0, 1], c (B,) > 0 -> like v.
    Exact for blocked constraints (ρ = 1) when K <= D; for K > D in eager mode whatever their number
    (more than ``EXACT`` stiff ones at a state: their span takes the exact route, :func:`_blocked_span`),
    under torch.compile whenever at most ``EXACT`` are blocked at one state; a blocked normal that
    depends on other blocked normals is redundant and dropped.
    """
    k, dim = normals.shape[:2]
    columns = v if v.ndim == 3 else v.unsqueeze(1)  # (D, R, B)
    if k == 1:  # Sherman–Morrison: ṽ = (v − ρ n (n·v)) / c
        n = normals[0].unsqueeze(1)
        out = (columns - rho[0] * n * _dot(n, columns)) / c
    else:
        exact = min(EXACT, dim)
        stiff = None if k <= dim or torch.compiler.is_compiling() else _stiff(rho)
        if stiff is not None and bool((stiff.sum(0) > exact).any()):
            normals, rho = _blocked_span(normals, rho, stiff)
            exact = max(exact, int(rho[:dim].sum(0).amax()))  # the span's largest dimension over the batch
        if k > dim and small_batch(normals):
            out = _inverse_few_samples(columns, normals, rho, c, exact)
        else:
            out = _inverse_batch_last(columns, normals, rho, c, exact)
    return out if v.ndim == 3 else out[:, 0]


def _stiff(rho: Tensor) -> Tensor:
    """Rows (K, B) of stiffness g >= 1/√eps (ρ >= 1 − √eps): in B = I + Σ g n nᵀ each would cost B's soft directions
    g·eps of their accuracy (forming B rounds its entries by that much), all of it where g = 1/eps (a blocked row)."""
    return rho >= 1.0 - torch.finfo(rho.dtype).eps ** 0.5


def _blocked_span(normals: Tensor, rho: Tensor, stiff: Tensor) -> tuple[Tensor, Tensor]:
    """The rows with the stiff ones (``stiff`` (K, B) from :func:`_stiff`; more than ``EXACT`` at some state) replaced
    by an orthonormal basis of their span, blocked: (normals (D + K, D, B), ρ (D + K, B)), the basis first (ρ = 1 on
    the span's directions, 0 on the others) and the stiff rows' own ρ set to 0. Blocking each stiff normal is blocking
    their span, so the solve is exact with the span's basis rows on its exact route and B well conditioned — where the
    1/eps rows in B had left the answer to rounding (0.1 apart between batch 1 and batch 5 of the same states). Eager
    only."""
    stiff = stiff.to(rho.dtype)  # (K, B)
    span = torch.einsum("kdb,kb,keb->bde", normals, stiff, normals)  # Σ_stiff n nᵀ, (B, D, D)
    values, vectors = torch.linalg.eigh(span)  # ascending, (B, D), (B, D, D)
    tolerance = PIVOT_TOLERANCE * torch.finfo(rho.dtype).eps * values[:, -1:]
    blocked = (values > tolerance).to(rho.dtype).T  # (D, B)
    basis = vectors.permute(2, 1, 0)  # (D rows, D, B): row j is the eigenvector j
    return torch.cat([basis, normals]), torch.cat([blocked, rho * (1.0 - stiff)])


def _inverse_batch_last(v: Tensor, normals: Tensor, rho: Tensor, c: Tensor, exact: int = EXACT) -> Tensor:
    """M⁻¹ v, v (D, R, B), one contiguous pass over the batch per entry (large batches, torch.compile); K > D: the
    ``exact`` constraints of largest ρ on the exact route."""
    k, dim = normals.shape[:2]
    if k <= dim:  # every constraint on the exact route, B = I
        selected_rho = rho  # (S, B)
        m = rho.sqrt().unsqueeze(1) * normals  # rows √ρ_k n_kᵀ, (S, D, B)
        b_inv_m, b_inv_v = m, v
    else:  # the most blocking constraints on the exact route, the rest in B
        chosen, rest = [], rho
        for _ in range(min(exact, dim)):
            rho_s, n_s, rest = _take_largest(rest, normals)
            chosen.append((rho_s, n_s))
        selected_rho = torch.stack([r for r, _ in chosen])
        m = torch.stack([r.sqrt() * n for r, n in chosen])  # (S, D, B)
        eye = torch.eye(dim, dtype=v.dtype, device=v.device).unsqueeze(-1)
        b = eye + gram((_stiffness(rest).unsqueeze(1) * normals).transpose(0, 1), normals.transpose(0, 1))  # (D, D, B)
        sol = solve_psd(b, torch.cat([m.transpose(0, 1), v], dim=1))  # B⁻¹ [Mₛ | v], (D, S + R, B)
        b_inv_m, b_inv_v = sol[:, : len(chosen)].transpose(0, 1), sol[:, len(chosen):]
    capacitance = gram(m, b_inv_m) + torch.diag_embed((1.0 - selected_rho).T).permute(1, 2, 0)  # Λ + Mₛᵀ B⁻¹ Mₛ
    z = solve_psd(capacitance, gram(m, b_inv_v.transpose(0, 1)))  # (S, R, B)
    return (b_inv_v - (z.unsqueeze(1) * b_inv_m.unsqueeze(2)).sum(0)) / c


def _inverse_few_samples(v: Tensor, normals: Tensor, rho: Tensor, c: Tensor, exact: int = EXACT) -> Tensor:
    """M⁻¹ v for K > D on a small eager batch, v (D, R, B): the same Woodbury split as
    :func:`_inverse_batch_last` in batch-first matrix products (a third of the operations; at
    batch 1 every operation's fixed cost is what counts)."""
    _, dim, batch = normals.shape
    exact = min(exact, dim)
    rho_s, index = rho.topk(exact, dim=0)  # (S, B)
    n_s = normals.gather(0, index.unsqueeze(1).expand(exact, dim, batch))  # (S, D, B)
    rows = normals.permute(2, 0, 1)  # (B, K, D)
    stiffness = _stiffness(rho.scatter(0, index, 0.0)).T.unsqueeze(-1)  # (B, K, 1)
    b = rows.mT @ (stiffness * rows) + torch.eye(dim, dtype=v.dtype, device=v.device)  # (B, D, D)
    m = (rho_s.sqrt().unsqueeze(1) * n_s).permute(2, 1, 0)  # (B, D, S)
    sol = solve_psd_first(b, torch.cat([m, v.permute(2, 0, 1)], dim=2))  # B⁻¹ [Mₛ | v], (B, D, S + R)
    b_inv_m, b_inv_v = sol[..., :exact], sol[..., exact:]
    capacitance = m.mT @ b_inv_m + torch.diag_embed(1.0 - rho_s.T)  # (B, S, S)
    z = solve_psd_first(capacitance, m.mT @ b_inv_v)  # (B, S, R)
    return ((b_inv_v - b_inv_m @ z) / c[:, None, None]).permute(1, 2, 0)
