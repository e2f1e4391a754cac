"""The velocity network v_θ(a, t | h): time embedding, observation encoder, FiLM-conditioned residual MLP."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class SinusoidalEmbedding(nn.Module):
    """e(t) = [sin(s t ω_j), cos(s t ω_j)], ω_j = 10000^(−j/(E/2)), s = ``scale`` (t ∈ [0, 1] is small): (B,) -> (B, E)."""

    def __init__(self, dim: int, scale: float):
        super().__init__()
        if dim % 2:
            raise ValueError(f"time embedding size must be even, got {dim}")
        self.scale = scale
        self.register_buffer("freqs", torch.exp(-math.log(10000.0) * torch.arange(dim // 2) / (dim // 2)))

    def forward(self, t: Tensor) -> Tensor:
        angle = self.scale * t.unsqueeze(-1) * self.freqs.to(t)
        return torch.cat([angle.sin(), angle.cos()], dim=-1)


class FiLMResidualBlock(nn.Module):
    """h + W2 SiLU(γ(c) ⊙ W1 LN(h) + b(c)): a residual MLP block modulated by the condition c."""

    def __init__(self, hidden: int, cond: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.inner = nn.Linear(hidden, hidden)
        self.film = nn.Linear(cond, 2 * hidden)
        self.outer = nn.Linear(hidden, hidden)
        nn.init.zeros_(self.outer.weight)
        nn.init.zeros_(self.outer.bias)

    def forward(self, h: Tensor, c: Tensor) -> Tensor:
        gamma, beta = self.film(c).chunk(2, dim=-1)
        return h + self.outer(nn.functional.silu((1.0 + gamma) * self.inner(self.norm(h)) + beta))


class StateEncoder(nn.Module):
    """Flattened observation history (B, T_o, O) -> (B, H) by a two-layer MLP."""

    def __init__(self, obs_dim: int, obs_horizon: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim * obs_horizon, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs.flatten(-2))


class VelocityNet(nn.Module):
    """v_θ(a, t | h) in normalised units: a (B, D), t (B,), obs (B, T_o, O) -> (B, D).

    ``encoder`` maps the observation history to a (B, hidden) feature; the state
    encoder is the default, an image encoder goes in the same slot.
    """

    def __init__(self, action_dim: int, hidden: int, depth: int, time_embed: int, time_scale: float, encoder: nn.Module):
        super().__init__()
        self.encoder = encoder
        self.time = nn.Sequential(SinusoidalEmbedding(time_embed, time_scale), nn.Linear(time_embed, hidden), nn.SiLU())
        self.inp = nn.Linear(action_dim, hidden)
        self.blocks = nn.ModuleList(FiLMResidualBlock(hidden, 2 * hidden) for _ in range(depth))
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, action_dim))

    def forward(self, a: Tensor, t: Tensor, obs: Tensor) -> Tensor:
        return self.flow(a, t, self.encoder(obs))

    def flow(self, a: Tensor, t: Tensor, features: Tensor) -> Tensor:
        """v_θ from the encoded observation ``features`` (B, hidden): an integration encodes its history once."""
        cond = torch.cat([self.time(t), features], dim=-1)
        h = self.inp(a)
        for block in self.blocks:
            h = block(h, cond)
        return self.out(h)
