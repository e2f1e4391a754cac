"""Giving way: the smallest change of a shaped velocity that keeps the barrier when constraints move, within a speed box.

The metric only rescales the velocity a policy asks for (ṽ = M⁻¹ v): it brakes an approach, it cannot move a
state that the policy holds still, and it does not see an obstacle that comes to the state. With u' the shaped
velocity scaled into the box |u_j| <= l_j (σ = min(1, min_j l_j / |u_j|): every approach speed scales by σ <= 1,
so the static barrier's bound holds for u'), each row k — rate r_k, unit normal n_k, blocking ρ_k ∈ [0, 1] by its
distance (:meth:`casf.CASF._blocking_t`: under the barrier ρ = w α0 / (d + w α0), 1/2 at d = w α0, 1 on contact),
drift ∂_t d_k — asks for

    ḋ_k = r_k n_k·u + ∂_t d_k  >=  min(0, r_k n_k·u') − Λ_k,    Λ_k = G (1 − ρ_k) / ρ_k,    G = max_j (−∂_t d_j)⁺:

the rate of d_k no worse than what the barrier lets the policy's own motion do, less an allowance Λ_k that is
unbounded where the row is far (ρ = 0), the fastest approach of a constraint G where ρ = 1/2, and 0 on contact —
under the barrier Λ_k = G d_k / (w_k α0), the allowance γ d of a time-varying CBF with the gain G / (w α0). The
returned velocity is the closest to u' that meets every row and the box,

    u = argmin ½ ‖u − u'‖²  s.t.  r_k n_k·u >= min(0, r_k n_k·u') − Λ_k − ∂_t d_k,   |u_j| <= l_j,

(the half-space QP of the baselines, :func:`casf.qp.solve_halfspace_qp`: one row closed form,
more by daqp): the identity where nothing moves (G = 0: u' meets every row), where a moving constraint is far or
leaves (∂_t d >= 0), and a motion along the normals — also for v = 0 — where one comes closer than the barrier allows
(ρ > 1/2 for the fastest). The guarantee (continuous time): ḋ_k >= −|r_k n_k·u'| − G d_k / (w_k α0), so d_k decays at
most exponentially and never reaches 0. Where the rows and the box contradict each other (an obstacle faster than the
joints can run, or the state pressed between two), the rows are relaxed (the slack QP: the state goes as far as the box
allows) and the sample is reported infeasible. Rows the state cannot move (r_k <= ``STILL_RATE``: no joint moves the
point) and metric-only rows are left out.
"""

from __future__ import annotations

import torch
from torch import Tensor

from casf.qp import constraint_slack, solve_halfspace_qp
from casf.fields import ConstraintRows

STILL_RATE = 1e-9  # a row's rate at or below which the state cannot change its distance
ROUNDING = 64  # × eps of the terms: a row missed by less is met (the rounding of r n·u')
INFEASIBLE = 1e-6  # a row the give-way's answer misses by more (its normal speed, per unit time) makes the sample infeasible;
# below it is the QP solver's tolerance (daqp misses rows by 1e-9 to 1e-8)


def into_box(ut: Tensor, limits: Tensor | None) -> Tensor:
    """ut (D, B) scaled by σ = min(1, min_j l_j / |u_j|) into the box |u_j| <= l_j (limits (D,); None: unchanged)."""
    if limits is None:
        return ut
    ratio = limits.to(ut)[:, None] / ut.abs().clamp_min(torch.finfo(ut.dtype).tiny)
    return ut * ratio.amin(0).clamp(max=1.0)


def give_way(ut: Tensor, rows: ConstraintRows, rho: Tensor, limits: Tensor | None, solver: str = "daqp") -> tuple[Tensor, Tensor]:
    """The velocity to execute (D, B) and whether each sample's rows could not all be met (B,) bool.

    ut (D, B): the shaped velocity; rows: its constraint rows (drift per unit of the handler's time); rho (R, B):
    their blocking by distance; limits (D,) the box (the handler's time unit), or None. A sample reported infeasible
    gets the slack-relaxed velocity (the one that misses the rows least within the box).
    """
    u = into_box(ut, limits)
    none = torch.zeros(ut.shape[1], dtype=torch.bool, device=ut.device)
    if rows.drift is None:
        return u, none
    rate = torch.ones_like(rows.d) if rows.rate is None else rows.rate
    usable = rate > STILL_RATE
    if rows.tangent is not None:
        usable = usable & ~rows.tangent[:, None]
    rate = rate.clamp_min(STILL_RATE)
    normal_speed = rate * (rows.n * u.unsqueeze(0)).sum(1)  # r n·u' (R, B)
    speed = (-rows.drift).clamp_min(0.0).masked_fill(~usable, 0.0).amax(0)  # G (B,)
    allowance = torch.where(rho > 0, speed * (1.0 - rho) / rho.clamp_min(torch.finfo(rho.dtype).tiny),
                            torch.full_like(rho, float("inf")))  # Λ (R, B)
    required = normal_speed.clamp_max(0.0) - allowance - rows.drift  # (R, B)
    usable = usable & required.isfinite()
    scale = normal_speed.abs() + rows.drift.abs() + speed
    short = usable & (required > normal_speed + ROUNDING * torch.finfo(u.dtype).eps * scale)
    todo = short.any(0)
    if not bool(todo.any()):
        return u, none
    bounds = torch.where(usable, required / rate, torch.zeros_like(required))[:, todo].T  # (S, R): n·u >= b
    normals = rows.n[:, :, todo].permute(2, 0, 1)  # (S, R, D)
    active = usable[:, todo].T
    start = u[:, todo].T  # (S, D)
    solved = solve_halfspace_qp(start, normals, bounds, active, solver, limits=None if limits is None else limits.to(u))
    u = u.clone()
    u[:, todo] = solved.T
    infeasible = none.clone()
    infeasible[todo] = (constraint_slack(solved, normals, bounds, active, start) > INFEASIBLE).any(-1)
    return u, infeasible
