"""What a LASA policy observes per step, [x, ẋ], x or [x, ẋ, x₀]: in a rollout, along a training path and in the figures."""

from __future__ import annotations

import torch
from torch import Tensor


def observe(positions: Tensor, previous: Tensor, dt: float, observation: str, commanded: Tensor | None = None,
            blend: float = 0.0, start: Tensor | None = None) -> Tensor:
    """One observation per row: [x, ẋ], x, or [x, ẋ, x₀]; positions, previous, start (the episode's, x₀) (..., 2).

    ẋ = (x − x_prev)/dt, or with a commanded velocity ẋ_cmd (..., 2) (per second) (1 − λ)(x − x_prev)/dt + λ ẋ_cmd,
    λ = ``blend``.
    """
    if observation == "position":
        return positions
    velocity = (positions - previous) / dt
    if commanded is not None and blend:
        velocity = (1.0 - blend) * velocity + blend * commanded
    if observation == "position-velocity-start":
        return torch.cat([positions, velocity, start], dim=-1)
    return torch.cat([positions, velocity], dim=-1)


def observe_path(positions: Tensor, dt: float, observation: str, start: Tensor | None = None) -> Tensor:
    """:func:`observe` along a path of positions (T, 2), float32: ẋ the backward difference, ẋ_0 = 0 (a path starts at
    rest), x₀ = ``start`` (2,) when observed."""
    previous = torch.cat([positions[:1], positions[:-1]])
    starts = None if start is None else start.expand_as(positions)
    return observe(positions, previous, dt, observation, start=starts).float()

