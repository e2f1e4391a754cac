"""The conditional stabilising flow of a streaming flow policy (Jiang et al. 2025), batched.

A demonstrated action chunk (a_0, …, a_{T−1}) defines ξ(t) on flow time t ∈ [0, 1]
by first-order hold (linear interpolation between a_i at t_i = i / (T − 1)), so ξ̇ is
piecewise constant. Around ξ the conditional flow

    v_ξ(a, t) = ξ̇(t) − k (a − ξ(t)),   a(0) ~ N(ξ(0), σ0² I)

has the solution a(t) − ξ(t) = (a(0) − ξ(0)) e^{−kt}: perturbations decay at rate k.
"""

from __future__ import annotations

import torch
from torch import Tensor


def first_order_hold(chunk: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """ξ(t) and ξ̇(t) of chunks (B, T, D) at flow times t (B,) in [0, 1] -> (B, D), (B, D)."""
    segments = chunk.shape[-2] - 1
    s = t.clamp(0.0, 1.0) * segments
    i = s.floor().clamp(max=segments - 1).long()  # (B,)
    frac = (s - i).unsqueeze(-1)
    start = torch.take_along_dim(chunk, i[:, None, None], dim=-2).squeeze(-2)
    end = torch.take_along_dim(chunk, (i + 1)[:, None, None], dim=-2).squeeze(-2)
    return start + frac * (end - start), (end - start) * segments


def stabilising_flow_sample(chunk: Tensor, t: Tensor, noise: Tensor, gain: float, sigma0: float) -> tuple[Tensor, Tensor]:
    """A training pair (a, u) of the conditional flow at times t: chunk (B, T, D), t (B,), noise (B, D).

    a = ξ(t) + σ0 e^{−kt} ε,   u = v_ξ(a, t) = ξ̇(t) − k σ0 e^{−kt} ε.
    """
    xi, xi_dot = first_order_hold(chunk, t)
    spread = sigma0 * torch.exp(-gain * t).unsqueeze(-1) * noise
    return xi + spread, xi_dot - gain * spread
