"""Damped least-squares inverse kinematics of the end-effector position, batched, on casf's own Jacobians.

For a target x* and the current q, one iteration

    e = x* − x(q),   J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹,   q ← clamp(q + J⁺ e + (I − J⁺ J) k (q_home − q))

(position only: an arm with Q > 3 keeps Q − 3 redundant directions, spent pulling towards the
home posture in the null space). Tracking a path warm-starts every target from the previous
solution, so consecutive configurations stay close: the joint trajectory is smooth.
"""

from __future__ import annotations

import torch
from torch import Tensor

from casf.robots import Robot
from casf.robots.kinematics import damped_pseudo_inverse

DAMPING = 0.05  # λ, metres
POSTURE_GAIN = 0.1  # k
LIMIT_INSET = 0.05  # rad kept from every joint limit


def ik_track(robot: Robot, targets: Tensor, q0: Tensor, iterations: int = 4, posture: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Joint configurations (N, T, Q) reaching end-effector targets (N, T, 3), each warm-started from the last.

    q0 (Q,) or (N, Q) is the configuration before the first target; ``posture`` (Q,) or (N, Q) the
    null-space target (default the robot's home). Returns (q, residual (N, T) m).
    """
    if targets.ndim != 3 or targets.shape[-1] != 3:
        raise ValueError(f"targets must have shape (N, T, 3), got {tuple(targets.shape)}")
    n = targets.shape[0]
    q = q0.to(targets).expand(n, robot.dof).clone()
    home = (robot.home if posture is None else posture).to(targets)
    lower = robot.joint_limits.lower.to(targets) + LIMIT_INSET
    upper = robot.joint_limits.upper.to(targets) - LIMIT_INSET
    eye_q = torch.eye(robot.dof, dtype=targets.dtype, device=targets.device)
    out, residual = [], []
    for t in range(targets.shape[1]):
        for _ in range(iterations):
            x, jac = robot.ee_point_and_jacobian(q)
            pinv = damped_pseudo_inverse(jac, DAMPING)  # (N, Q, 3)
            step = (pinv @ (targets[:, t] - x)[..., None])[..., 0]
            null = ((eye_q - pinv @ jac) @ (POSTURE_GAIN * (home - q))[..., None])[..., 0]
            q = torch.minimum(torch.maximum(q + step + null, lower), upper)
        out.append(q)
        residual.append((targets[:, t] - robot.ee_point(q)).norm(dim=-1))
    return torch.stack(out, 1), torch.stack(residual, 1)
