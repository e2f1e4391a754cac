"""Can an obstacle be avoided without leaving the hand's path? A whole-body IK oracle that knows the path.

A `body` obstacle is meant to test whole-body avoidance: the demonstrated arm runs into it, and
an arm that moves its links aside can still put its hand where the demonstration did. Whether
such a motion exists depends on the robot's redundancy, not on any shaper: a 6-joint arm doing a
3-D position task can move its upper arm only by tilting its wrist, a few centimetres. This oracle
answers the question for a given expert plan q*(t) (T, Q) and a sphere (centre c, radius ρ): from
q*(0) it tracks the plan's hand path x*(t), at every control step a few iterations of

    δq = argmin ‖J_ee δq − (x*(t) − x_ee(q))‖² + λ² ‖δq‖² + μ ‖δq − (q*(t) − q)‖²
         s.t.  d_i + g_iᵀ δq >= d_i − γ (d_i − m)     for the N nearest body spheres i
               (d_i = ‖x_i − c‖ − ρ − r_i, g_i = J_iᵀ n_i, n_i = (x_i − c) / ‖x_i − c‖)
               q_lo <= q + δq <= q_hi,   |δq_j| <= s

(a CBF-style rate γ on each sphere's clearance above the margin m, a step bound s). It is a local
controller too, one QP per step, but one given the exact hand path and a hard clearance row: where
it fails, a shaper that only sees the policy's velocity has little hope of keeping the hand on the
path (evidence, not a proof: trajectory optimisation over the whole joint path with restarts agreed
on the seeds it was tried on, docs/arm.md). The obstacle is *avoidable* if the hand stays within ``tolerance`` of
x*(t) at every step (the QP keeps the clearance). The QP is solved in whitened variables
u = Lᵀ δq (P = L Lᵀ), where it is the closest point to v = −L⁻¹ c under half-spaces, by
:func:`casf.qp.solve_halfspace_qp` (closed form for one active row, daqp
for the rest): batched over episodes, each with its own plan and sphere.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from casf.arm.demos import stack_padded
from casf.qp import solve_halfspace_qp
from casf.robots import Robot

TOLERANCE = 0.02  # m: the hand's largest allowed distance from the expert's path
MARGIN = 0.01  # m: the clearance the oracle keeps (the benchmark's shaped commands keep the same)
RATE = 0.5  # γ
DAMPING = 0.02  # λ
POSTURE = 1e-3  # μ: the pull towards the plan's own configuration (breaks ties in the null space)
STEP = 0.1  # s, rad per iteration
ITERATIONS = 4  # per control step
NEAREST = 8  # body spheres per episode that become rows


def hand_path_deviation(robot: Robot, plans: Tensor, centres: Tensor, radii: Tensor,
                        iterations: int = ITERATIONS, margin: float = MARGIN) -> tuple[Tensor, Tensor, Tensor]:
    """The oracle's largest hand deviation (B,) m, smallest sphere clearance (B,) m and its path (B, T, Q).

    plans (B, T, Q) float64 (a shorter plan padded with its last configuration), centres (B, 3),
    radii (B,): one sphere per episode.
    """
    if plans.ndim != 3 or plans.shape[-1] != robot.dof:
        raise ValueError(f"plans must have shape (B, T, {robot.dof}), got {tuple(plans.shape)}")
    if centres.shape != (plans.shape[0], 3) or radii.shape != (plans.shape[0],):
        raise ValueError(f"need one sphere per plan: centres (B, 3), radii (B,); got {tuple(centres.shape)}, {tuple(radii.shape)}")
    b, q_dof = plans.shape[0], robot.dof
    target = robot.ee_point(plans)  # (B, T, 3)
    lower, upper = robot.joint_limits.lower.to(plans), robot.joint_limits.upper.to(plans)
    eye = torch.eye(q_dof, dtype=plans.dtype, device=plans.device)
    q = plans[:, 0].clone()
    deviation = plans.new_zeros(b)
    clearance = torch.full_like(deviation, float("inf"))
    path = []
    for t in range(plans.shape[1]):  # a path in time, batched over episodes
        for _ in range(iterations):
            x, j_ee = robot.ee_point_and_jacobian(q)  # (B, 3), (B, 3, Q)
            d, g = _sphere_rows(robot, q, centres, radii)  # (B, N), (B, N, Q)
            hessian = j_ee.mT @ j_ee + (DAMPING**2 + POSTURE) * eye
            linear = -(j_ee.mT @ (target[:, t] - x)[..., None])[..., 0] - POSTURE * (plans[:, t] - q)
            low = torch.clamp(lower - q, min=-STEP)
            high = torch.clamp(upper - q, max=STEP)
            rows = torch.cat([g, eye.expand(b, -1, -1), -eye.expand(b, -1, -1)], 1)  # rows · δq >= bounds
            bounds = torch.cat([-RATE * (d - margin), low, -high], 1)
            q = q + _whitened_qp(hessian, linear, rows, bounds)
        deviation = torch.maximum(deviation, (target[:, t] - robot.ee_point(q)).norm(dim=-1))
        clearance = torch.minimum(clearance, _sphere_clearance(robot, robot.body_points(q), centres, radii)[0].amin(-1))
        path.append(q)
    return deviation, clearance, torch.stack(path, 1)


def avoidable(robot: Robot, plans: Tensor, centres: Tensor, radii: Tensor, tolerance: float = TOLERANCE) -> Tensor:
    """(B,) bool: the oracle keeps the hand within ``tolerance`` of each plan's path, clear of its sphere."""
    deviation, clearance, _ = hand_path_deviation(robot, plans, centres, radii)
    return (deviation <= tolerance) & (clearance >= 0.0)


def avoidable_placements(robot: Robot, plans: list[np.ndarray], placements: list[list[dict] | None],
                         tolerance: float = TOLERANCE) -> list[bool | None]:
    """Per episode, the oracle's verdict on its placement: plans (T_k, Q) and obstacle lists, one per episode;
    None where the placement is not a single sphere (no obstacle, several, or another shape)."""
    if len(plans) != len(placements):
        raise ValueError(f"need one plan per placement, got {len(plans)} plans and {len(placements)} placements")
    spheres = [k for k, p in enumerate(placements) if p is not None and len(p) == 1 and p[0].get("type") == "sphere"]
    verdicts: list[bool | None] = [None] * len(placements)
    if not spheres:
        return verdicts
    padded = torch.from_numpy(stack_padded([plans[k] for k in spheres]))
    centres = torch.tensor([placements[k][0]["center"] for k in spheres], dtype=torch.float64)
    radii = torch.tensor([placements[k][0]["radius"] for k in spheres], dtype=torch.float64)
    for k, ok in zip(spheres, avoidable(robot, padded, centres, radii, tolerance).tolist()):
        verdicts[k] = ok
    return verdicts


def _sphere_clearance(robot: Robot, points: Tensor, centres: Tensor, radii: Tensor) -> tuple[Tensor, Tensor]:
    """Body points (B, P, 3) -> each body sphere's clearance to its episode's sphere (B, P) and the unit normals (B, P, 3)."""
    offset = points - centres[:, None]
    dist = offset.norm(dim=-1)
    return dist - radii[:, None] - robot.point_radius.to(points), offset / dist[..., None]


def _sphere_rows(robot: Robot, q: Tensor, centres: Tensor, radii: Tensor) -> tuple[Tensor, Tensor]:
    """The NEAREST body spheres' clearances (B, N) to each episode's sphere and their gradients J_iᵀ n_i (B, N, Q)."""
    points, jac = robot.points_and_jacobians(q)  # (B, P, 3), (B, P, 3, Q)
    d, n = _sphere_clearance(robot, points, centres, radii)
    d_near, idx = torch.topk(d, min(NEAREST, d.shape[1]), dim=-1, largest=False)
    n = torch.gather(n, 1, idx[..., None].expand(-1, -1, 3))
    j = torch.gather(jac, 1, idx[..., None, None].expand(-1, -1, 3, robot.dof))
    return d_near, (n[..., None, :] @ j)[..., 0, :]


def _whitened_qp(hessian: Tensor, linear: Tensor, rows: Tensor, bounds: Tensor) -> Tensor:
    """argmin ½ δqᵀ P δq + cᵀ δq s.t. rows δq >= bounds, (B, Q): with P = L Lᵀ and u = Lᵀ δq it is the
    point nearest v = −L⁻¹ c under the half-spaces (rows L⁻ᵀ) u >= bounds, unit-normalised for the solver."""
    chol = torch.linalg.cholesky(hessian)
    v = -torch.linalg.solve_triangular(chol, linear[..., None], upper=False)[..., 0]
    normals = torch.linalg.solve_triangular(chol, rows.mT, upper=False).mT  # rows L⁻ᵀ, (B, K, Q)
    scale = normals.norm(dim=-1).clamp_min(1e-12)
    u = solve_halfspace_qp(v, normals / scale[..., None], bounds / scale, torch.ones_like(bounds, dtype=torch.bool), "daqp")
    return torch.linalg.solve_triangular(chol.mT, u[..., None], upper=True)[..., 0]
