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
tangent plane of the row that cut it (and of the row that stops that slide), with every other row
kept by the same first-order bound.
"""

from __future__ import annotations

import torch
from torch import Tensor

from casf.fields import ConstraintRows

ROUNDING = 256  # τ / (eps ‖v‖)
SLIDE_ROWS = 2  # most rows a slide moves along at once: the one that cut the step and the one that stops the slide
SLIDE_PARALLEL = 1e-3  # a row joins the slide's plane only if sin² of its W-angle to the plane exceeds this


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
    """a = −rate · n·u − ∂d/∂t per row (R, B) for velocities ut (D, B): the rate at which d falls, the constraint's own
    motion included; 0 where |a| <= tol (B,) and on metric-only rows. A moving row's tolerance also covers the rounding
    of its drift and of the executed velocity (a state that gives way on contact moves with the constraint: a = 0
    exactly, and ±eps of it must not stop the step)."""
    normal = -(rows.n * ut.unsqueeze(0)).sum(1)  # (R, B)
    if rows.rate is not None:
        normal = rows.rate * normal
    if rows.drift is not None:
        eps = ROUNDING * torch.finfo(ut.dtype).eps
        tol = tol + eps * (rows.drift.abs() + (1.0 if rows.rate is None else rows.rate) * (ut * ut).sum(0).sqrt())
        normal = normal - rows.drift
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
    quad = _second_order(rows, speed1) if curvature else None
    if quad is not None and rows.tangent is not None:
        quad = torch.where(rows.tangent[:, None], torch.zeros_like(quad), quad)
    bound = row_step_bounds(rows.d, approach, quad, theta).amin(0)
    if rows.far is not None:
        d_far, lever = rows.far
        far_approach, far_quad = lever * speed1, lever * speed1 * speed1
        if rows.far_motion is not None:  # their constraints' frames move a point by <= h W + h² s₁ ‖u‖₁
            far_approach, far_quad = far_approach + rows.far_motion[0], far_quad + rows.far_motion[1] * speed1
        bound = torch.minimum(bound, row_step_bounds(d_far, far_approach, far_quad if curvature else None, theta))
    return bound


def _second_order(rows: ConstraintRows, speed1: Tensor) -> Tensor | None:
    """The h² coefficient per row (R, B) at ‖u‖₁ = speed1 (B,): the kinematics' curvature c ‖u‖₁² plus a spinning
    constraint's s₀ + s₁ ‖u‖₁; None where the rows have neither."""
    quad = None if rows.curvature is None else rows.curvature * speed1 * speed1
    if rows.sweep is not None:
        spin = rows.sweep[0] + rows.sweep[1] * speed1
        quad = spin if quad is None else quad + spin
    return quad


def project_out(normal: Tensor, ut: Tensor, basis: list[tuple[Tensor, Tensor, Tensor]],
                weight: Tensor | None = None) -> Tensor:
    """Take a row's first-order approach out of u (D, B), keeping the rows already in ``basis`` out: u′ (D, B).

    With W (B, D, D) SPD (None: the identity) and the rows' normals N, u′ = u − W⁻¹N (NᵀW⁻¹N)⁻¹ Nᵀu is
    the velocity closest to u in the metric W with Nᵀu′ = 0. One row at a time, by Gram–Schmidt in the
    inner product ⟨a, b⟩ = aᵀW⁻¹b: ñ = n − Σ_j ñ_j ⟨ñ_j, n⟩ / ⟨ñ_j, ñ_j⟩, t̃ = W⁻¹ñ, and

        u′ = u − t̃ (ñ·u) / (ñ·t̃),

    which keeps every earlier ñ_j·u′ = 0 (⟨ñ_j, ñ⟩ = 0). ``basis`` holds (ñ_j, t̃_j, ñ_j·t̃_j) and gains the
    new row's; a row whose ñ·t̃ is below ``SLIDE_PARALLEL`` of n·W⁻¹n (nearly parallel to the earlier ones:
    their tangent plane already keeps it, or a corridor leaves no direction) changes nothing. Shapes:
    normal (D, B).
    """
    towards = normal if weight is None else torch.linalg.solve(weight, normal.T.unsqueeze(-1)).squeeze(-1).T
    full = (normal * towards).sum(0)  # nᵀW⁻¹n (B,)
    for n_j, t_j, g_j in basis:
        c = (t_j * normal).sum(0) / g_j
        normal, towards = normal - c * n_j, towards - c * t_j
    gram = (normal * towards).sum(0)
    kept = gram > SLIDE_PARALLEL * full
    gram = torch.where(kept, gram, torch.full_like(gram, float("inf")))
    basis.append((normal, towards, gram))
    return ut - (normal * ut).sum(0) / gram * towards


def slide(rows: ConstraintRows, ut: Tensor, vt: Tensor, h: Tensor, dt: Tensor, theta: float,
          weight: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The rest of a step cut short, spent along the constraints that cut and stop it: (s (B), u′ (D, B)).

    After the first-order safe step h u (h < Δt), the binding row k* = argmin_k of the rows' bounds
    loses θ d_k*⁺ of its clearance and every other row less. The slide moves along the tangent plane
    of an active set A of rows, u′ = :func:`project_out` (the velocity closest to u in the
    metric W (B, D, D) SPD, default I, whose first-order approach to every row of A is 0; for an arm,
    W = J_eeᵀ J_ee + ε I takes the approach out where it moves the hand least). It runs for the
    longest s <= Δt − h at which every other row (and the far term) still keeps, at first order,

        h a_k + s b_k <= θ d_k⁺,   b_k = −rate_k n_k·u′,

    so x⁺ = x + h u + s u′ keeps every convex constraint at d_k(x⁺) >= d_k − h a_k − s b_k >= (1 − θ) d_k,
    the plain step's guarantee (a convex distance lies above its tangent; b_k = 0 on A, and a row
    nearly parallel to A's plane stays out of it with its own b_k). A starts as {k*}; while a row
    stops the slide before Δt, that row joins A (up to ``SLIDE_ROWS`` rows: an arm pressed between two
    obstacles, or on an obstacle and a joint limit, slides along both), and it replaces k*'s own slide
    where it goes further the way u asks: a larger ⟨s u′, u⟩_W = s ‖u′‖²_W (u′ is u's W-projection),
    so a longer slide along an edge does not win by dropping most of u (a hammer's strike). The
    curvature terms are dropped: rows that have them (a robot's body points) are checked at the
    step's end by the caller. Moving constraints enter a and b with their drift (b = −∂d/∂t on A: the slide
    takes out the robot's approach, not the obstacle's); with a spinning one there is no slide. Where h = Δt,
    or nothing approaches, s = 0. Shapes: ut, vt (D, B),
    h, dt (B,).
    """
    tol = approach_rounding(vt)
    approach = approach_speeds(rows, ut, tol)  # (R, B)
    room = (theta * rows.d.clamp_min(0.0) - h * approach.clamp_min(0.0)).clamp_min(0.0)
    row = row_step_bounds(rows.d, approach, None, theta).argmin(0)[None]  # (1, B): k* first, then what stops its slide
    if rows.far is not None:
        d_far, lever = rows.far
        far_drift = 0.0 if rows.far_motion is None else rows.far_motion[0]  # their frames' speed W (B,)
        room_far = (theta * d_far.clamp_min(0.0) - h * (lever * ut.abs().sum(0) + far_drift)).clamp_min(0.0)
    best = None  # (s, u′, s ‖u′‖²_W) of the slide kept so far
    along, basis = ut, []
    on_plane = torch.zeros_like(approach, dtype=torch.bool)  # (R, B): the rows u′ has no approach to
    for _ in range(SLIDE_ROWS):
        normal = rows.n.gather(0, row[:, None].expand(1, rows.n.shape[1], -1))[0]  # (D, B)
        along = project_out(normal, along, basis, weight)
        on_plane = on_plane.scatter(0, row, on_plane.gather(0, row) | basis[-1][2].isfinite()[None])
        departure = approach_speeds(rows, along, tol)  # b; on the plane by construction only the constraint's own drift
        departure = torch.where(on_plane, torch.zeros_like(departure) if rows.drift is None else -rows.drift, departure)
        bounds = row_step_bounds(room, departure, None, 1.0)  # (R, B)
        s = torch.minimum(dt - h, bounds.amin(0))
        if rows.far is not None:
            s = torch.minimum(s, row_step_bounds(room_far, lever * along.abs().sum(0) + far_drift, None, 1.0))
        metric_along = along if weight is None else (weight @ along.T.unsqueeze(-1)).squeeze(-1).T  # W u′
        candidate = (s, along, s * (along * metric_along).sum(0))  # progress ⟨s u′, u⟩_W = s ‖u′‖²_W
        if best is None:  # k*'s own slide first
            best = candidate
        else:
            better = candidate[2] > best[2]
            best = tuple(torch.where(better, new, old) for new, old in zip(candidate, best))
        row = bounds.argmin(0)[None]
    best_s, best_along, _ = best
    moving = (h < dt) & (approach > 0).any(0)
    if rows.sweep is not None:  # a spinning constraint's second-order terms are not in the slide's first-order bound
        moving = torch.zeros_like(moving)
    return torch.where(moving, best_s, torch.zeros_like(best_s)), best_along
