"""Influence, stiffness and gating functions of the CASF metric.

All are elementwise on distances d of shape (..., K) and return (..., K).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

SCHEDULES = ("paper", "barrier")


INFLUENCE_CUTOFF = 40.0  # κ d² beyond which w is exactly 0 (exp(−40) = 4e−18)


def gaussian_influence(d: Tensor, kappa: Tensor) -> Tensor:
    """w(d) = exp(−κ d²) for d >= 0 and w = 1 for d <= 0 (inside a constraint the influence is full).

    Shifted by exp(−40) so that w is exactly 0 beyond κ d² = 40 (an absolute change below
    5e−18): far constraints then cost no subnormal arithmetic, which is two orders of
    magnitude slower on x86 CPUs.
    """
    z = (kappa * d.clamp_min(0.0).square()).clamp_max(INFLUENCE_CUTOFF)
    return (torch.exp(-z) - math.exp(-INFLUENCE_CUTOFF)) / (1.0 - math.exp(-INFLUENCE_CUTOFF))


def normal_stiffness_ratio(d: Tensor, alpha: Tensor, schedule: str) -> tuple[Tensor, Tensor]:
    """α(d) as a ratio p / q, so that the barrier's α = α0 / d stays exact at d = 0 (q = 0).

    - ``paper``:   α(d) = α (constant): p = α, q = 1;
    - ``barrier``: α(d) = α0 / d:       p = α0, q = max(d, 0) (α = +∞ on and inside the boundary).
    """
    if schedule == "paper":
        return alpha.expand_as(d), torch.ones_like(d)
    if schedule == "barrier":
        return alpha.expand_as(d), d.clamp_min(0.0)
    raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")


def approach_gate(cos_approach: Tensor, width: float) -> Tensor:
    """g(s) = t (2 − t), t = clamp(s / width, 0, 1): 0 for departing or tangential motion (s <= 0), 1 for s >= width.

    s = −(n·v)/‖v‖ is the cosine of the approach angle. The gate rises linearly from
    s = 0 (slope 2/width), which keeps the barrier guarantee: the shaped approach speed
    stays proportional to d however grazing the approach (a gate that starts flat would
    let d fall like √d and reach 0 in finite time).
    """
    t = (cos_approach / width).clamp(0.0, 1.0)
    return t * (2.0 - t)


def approach_gates(n: Tensor, v: Tensor, width: float) -> Tensor:
    """The approach gate g(s_k) (K, B) of velocities v (D, B) against normals n (K, D, B), batch last."""
    speed = (v * v).sum(0).clamp_min(torch.finfo(v.dtype).tiny).sqrt()
    return approach_gate(-(n * v).sum(1) / speed, width)
