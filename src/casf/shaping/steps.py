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

A step cut short (h < Δt) may spend the rest of its time sliding (:func:`slide`): along the
tangent plane of the row that cut it, with every other row kept by the same first-order bound.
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


def approach_speeds(rows: ConstraintRows, ut: Tensor, tol: Tensor) -> Tensor:
    """a = −rate · n·u per row (R, B) for velocities ut (D, B); 0 where |a| <= tol (B,) and on metric-only rows."""
    normal = -(rows.n * ut.unsqueeze(0)).sum(1)  # (R, B)
    if rows.rate is not None:
        normal = rows.rate * normal
    approach = torch.where(normal.abs() > tol, normal, torch.zeros_like(normal))
    if rows.tangent is not None:  # metric-only rows bound nothing
        approach = torch.where(rows.tangent[:, None], torch.zeros_like(approach), approach)
    return approach


def step_bound(rows: ConstraintRows, ut: Tensor, vt: Tensor, theta: float, curvature: bool = True) -> Tensor:
    """min over rows (and the far term) of :func:`row_step_bounds` for the executed velocity ut (D, B) -> (B,).

    ``curvature=False`` drops the second-order terms: the first-order step, to be checked at its end.
    """
    approach = approach_speeds(rows, ut, approach_rounding(vt))
    speed1 = ut.abs().sum(0)  # ‖u‖₁ (B,)
    quad = rows.curvature * speed1 * speed1 if curvature and rows.curvature is not None else None
    if quad is not None and rows.tangent is not None:
        quad = torch.where(rows.tangent[:, None], torch.zeros_like(quad), quad)
    bound = row_step_bounds(rows.d, approach, quad, theta).amin(0)
    if rows.far is not None:
        d_far, lever = rows.far
        bound = torch.minimum(bound, row_step_bounds(d_far, lever * speed1, lever * speed1 * speed1 if curvature else None, theta))
    return bound


def slide(rows: ConstraintRows, ut: Tensor, vt: Tensor, h: Tensor, dt: Tensor, theta: float,
          weight: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The rest of a step cut short, spent along the constraint that cut it: (s (B), u′ (D, B)).

    After the first-order safe step h u (h < Δt), the binding row k* = argmin_k of the rows' bounds
    loses θ d_k*⁺ of its clearance and every other row less. The slide moves along that row's
    tangent plane: u′ = u − (n·u) / (nᵀW⁻¹n) W⁻¹n, n = n_k*, the velocity closest to u in the metric
    W (B, D, D) SPD (default I: u′ = u − (n·u) n) whose first-order approach to k* is 0; for an arm,
    W = J_eeᵀ J_ee + ε I takes the approach out where it moves the hand least. It runs for the longest s <= Δt − h
    at which every other row (and the far term) still keeps, at first order,

        h a_k + s b_k <= θ d_k⁺,   b_k = −rate_k n_k·u′,

    so x⁺ = x + h u + s u′ keeps every convex constraint at d_k(x⁺) >= d_k − h a_k − s b_k >= (1 − θ) d_k,
    the plain step's guarantee (a convex distance lies above its tangent). The curvature terms are
    dropped: rows that have them (a robot's body points) are checked at the step's end by the caller.
    Where h = Δt, or nothing approaches, s = 0. Shapes: ut, vt (D, B), h, dt (B,).
    """
    tol = approach_rounding(vt)
    approach = approach_speeds(rows, ut, tol)  # (R, B)
    binding = row_step_bounds(rows.d, approach, None, theta).argmin(0)  # (B,)
    normal = rows.n.gather(0, binding[None, None].expand(1, rows.n.shape[1], -1))[0]  # (D, B)
    if weight is None:
        along = ut - (normal * ut).sum(0, keepdim=True) * normal
    else:
        towards = torch.linalg.solve(weight, normal.T.unsqueeze(-1)).squeeze(-1).T  # W⁻¹n (D, B)
        along = ut - (normal * ut).sum(0, keepdim=True) / (normal * towards).sum(0, keepdim=True) * towards
    departure = approach_speeds(rows, along, tol).scatter(0, binding[None], 0.0)  # b, 0 on k* by construction
    room = (theta * rows.d.clamp_min(0.0) - h * approach.clamp_min(0.0)).clamp_min(0.0)
    s = torch.minimum(dt - h, row_step_bounds(room, departure, None, 1.0).amin(0))
    if rows.far is not None:
        d_far, lever = rows.far
        room_far = (theta * d_far.clamp_min(0.0) - lever * h * ut.abs().sum(0)).clamp_min(0.0)
        s = torch.minimum(s, row_step_bounds(room_far, lever * along.abs().sum(0), None, 1.0))
    moving = (h < dt) & (approach > 0).any(0)
    return torch.where(moving, s.clamp_min(0.0), torch.zeros_like(s)), along
