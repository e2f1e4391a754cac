"""Safe Euler step lengths from constraint rows: how far x⁺ = x + h u may go before a constraint is at risk.

For a row with distance d, approach speed a = −rate · n·u and curvature coefficient c,

    d(x + h u) >= d − a h − c ‖u‖₁² h²,

(the tangent bound of a convex distance, a = −∇d·u, plus, for a robot's body point, the
second-order remainder of the kinematics), so the step keeps d(x⁺) >= d − θ d⁺ whenever

    c ‖u‖₁² h² + a h <= θ d⁺,   i.e.   h <= 2 θ d⁺ / (a + √(a² + 4 c ‖u‖₁² θ d⁺)).

For d > 0 that floor is (1 − θ) d > 0; on or inside a constraint (d⁺ = 0) it allows only
steps that do not go deeper (departing rows, a < 0, with c > 0 up to −a / (c ‖u‖₁²)).
Approach speeds below τ = ``ROUNDING`` eps ‖v‖ count as rounding: exact blocking gives
a = 0, but n·M⁻¹v rounds to ±eps ‖v‖ (so a step may sink by h τ at most).
"""

from __future__ import annotations

import torch
from torch import Tensor

from casf.fields import ConstraintRows

ROUNDING = 256  # τ / (eps ‖v‖)


def approach_rounding(vt: Tensor) -> Tensor:
    """τ = ``ROUNDING`` eps ‖v‖ (B,) for velocities vt (D, B): approach speeds below it are rounding."""
    return ROUNDING * torch.finfo(vt.dtype).eps * (vt * vt).sum(0).sqrt()


def row_step_bounds(d: Tensor, approach: Tensor, quad: Tensor | None, theta: float) -> Tensor:
    """Per row, the largest h with quad h² + approach h <= θ d⁺ (+inf if no h is limited); shapes broadcast."""
    room = theta * d.clamp_min(0.0)
    tiny = torch.finfo(d.dtype).tiny
    if quad is None:  # linear: θ d⁺ / a for approaching rows
        return torch.where(approach > 0, room / approach.clamp_min(tiny), torch.full_like(room, float("inf")))
    root = (approach * approach + 4.0 * quad * room).sqrt()
    toward = 2.0 * room / (approach + root).clamp_min(tiny)  # stable for a > 0
    away = (root - approach) / (2.0 * quad).clamp_min(tiny)  # a <= 0: the larger root
    bound = torch.where(approach > 0, toward, away)
    return torch.where((quad > 0) | (approach > 0), bound, torch.full_like(bound, float("inf")))


def step_bound(rows: ConstraintRows, ut: Tensor, vt: Tensor, theta: float, curvature: bool = True) -> Tensor:
    """min over rows (and the far term) of :func:`row_step_bounds` for the executed velocity ut (D, B) -> (B,).

    ``curvature=False`` drops the second-order terms: the first-order step, to be checked at its end.
    """
    tol = approach_rounding(vt)  # (B,)
    normal = -(rows.n * ut.unsqueeze(0)).sum(1)  # (R, B)
    if rows.rate is not None:
        normal = rows.rate * normal
    approach = torch.where(normal.abs() > tol, normal, torch.zeros_like(normal))
    if rows.tangent is not None:  # metric-only rows bound nothing
        approach = torch.where(rows.tangent[:, None], torch.zeros_like(approach), approach)
    speed1 = ut.abs().sum(0)  # ‖u‖₁ (B,)
    quad = rows.curvature * speed1 * speed1 if curvature and rows.curvature is not None else None
    if quad is not None and rows.tangent is not None:
        quad = torch.where(rows.tangent[:, None], torch.zeros_like(quad), quad)
    bound = row_step_bounds(rows.d, approach, quad, theta).amin(0)
    if rows.far is not None:
        d_far, lever = rows.far
        bound = torch.minimum(bound, row_step_bounds(d_far, lever * speed1, lever * speed1 * speed1 if curvature else None, theta))
    return bound
