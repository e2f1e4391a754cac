"""The CASF metric in its factored form, and ṽ = M⁻¹ v without forming or inverting M.

With K constraints of unit normals n_k, influence w_k and stiffnesses α_k, β_k,

    M = I + Σ_k w_k [α_k n_k n_kᵀ + β_k (I − n_k n_kᵀ)] = c (I + N diag(g) Nᵀ),
    c = 1 + Σ_k w_k β_k,   g_k = w_k (α_k − β_k) / c.

Everything below is written with ρ_k = g_k / (1 + g_k) ∈ [0, 1] instead of g_k:
ρ = 0 is "no effect", ρ = 1 is "blocked" (g = ∞, the barrier at d = 0), and
both are exact. With m_k = √ρ_k n_k and Λ = diag(1 − ρ), Woodbury gives

    (I + N diag(g) Nᵀ)⁻¹ = I − Mₛ (Λ + MₛᵀMₛ)⁻¹ Mₛᵀ,   Mₛ = [m_1 … m_K],

a K×K system with unit diagonal and bounded entries, even where g = ∞. For
K > D the ``EXACT`` (= 2) constraints of largest ρ take this exact route and
the rest enter a D×D matrix B = I + Σ_rest g_k n_k n_kᵀ, and the identity
becomes H⁻¹ = B⁻¹ − B⁻¹Mₛ (Λ + MₛᵀB⁻¹Mₛ)⁻¹ MₛᵀB⁻¹. B is finite unless more
than two constraints are blocked at one state (a third one gets the stiffness
1/eps: its inward speed is then eps·‖v‖ rather than 0).
"""

from __future__ import annotations

import torch
from torch import Tensor

from casf.shaping.linalg import psd_solve


EXACT = 2  # constraints on the exact (compliance) route when K > D


def _stiffness(rho: Tensor) -> Tensor:
    """g = ρ / (1 − ρ), capped at 1/eps where ρ = 1."""
    eps = torch.finfo(rho.dtype).eps
    return rho / (1.0 - rho).clamp_min(eps)


def _identity_plus_outer(normals: Tensor, g: Tensor) -> Tensor:
    """I + Σ_k g_k n_k n_kᵀ: normals (..., K, D), g (..., K) -> (..., D, D)."""
    eye = torch.eye(normals.shape[-1], dtype=normals.dtype, device=normals.device)
    return eye + torch.einsum("...kd,...k,...ke->...de", normals, g, normals)


def dense_metric(normals: Tensor, rho: Tensor, c: Tensor) -> Tensor:
    """M = c (I + N diag(g) Nᵀ): normals (..., K, D), rho (..., K), c (...) -> (..., D, D).

    For inspection and tests; the shaping never forms M. Blocked constraints
    (ρ = 1) get the finite stiffness 1/eps.
    """
    return c[..., None, None] * _identity_plus_outer(normals, _stiffness(rho))


def apply_inverse_metric(v: Tensor, normals: Tensor, rho: Tensor, c: Tensor) -> Tensor:
    """ṽ = M⁻¹ v for M = c (I + N diag(ρ/(1−ρ)) Nᵀ).

    Shapes: v (..., D), normals (..., K, D) unit rows, rho (..., K) in [0, 1], c (...) > 0.
    Exact for blocked constraints (ρ = 1) when K <= D, and for K > D whenever at
    most ``EXACT`` of them are blocked at one state; a blocked normal that depends on other blocked
    normals is redundant and dropped (see :func:`psd_solve`).
    """
    k, dim = normals.shape[-2:]
    if k == 1:  # Sherman–Morrison: ṽ = (v − ρ n (n·v)) / c
        n = normals[..., 0, :]
        return (v - rho * n * (n * v).sum(-1, keepdim=True)) / c.unsqueeze(-1)
    if k <= dim:  # every constraint takes the exact route, B = I
        selected_rho = rho
        m = rho.sqrt().unsqueeze(-1) * normals  # (..., K, D), rows √ρ_k n_kᵀ
        b_inv_m, b_inv_v = m.mT, v
    else:  # the most blocking constraints take the exact route, the rest enter B
        selected_rho, index = rho.topk(min(EXACT, dim), dim=-1)
        m = selected_rho.sqrt().unsqueeze(-1) * torch.take_along_dim(normals, index.unsqueeze(-1), dim=-2)
        b = _identity_plus_outer(normals, _stiffness(rho.scatter(-1, index, 0.0)))  # (..., D, D)
        sol = psd_solve(b, torch.cat([m.mT, v.unsqueeze(-1)], dim=-1))  # B⁻¹ [Mₛ | v]
        b_inv_m, b_inv_v = sol[..., :-1], sol[..., -1]
    capacitance = m @ b_inv_m + torch.diag_embed(1.0 - selected_rho)  # Λ + Mₛᵀ B⁻¹ Mₛ, (..., S, S)
    z = psd_solve(capacitance, m @ b_inv_v.unsqueeze(-1))  # (..., S, 1)
    return (b_inv_v - (b_inv_m @ z).squeeze(-1)) / c.unsqueeze(-1)
