"""The half-space QP behind the baselines and the giving way: the closest velocity satisfying linear constraints.

    u* = argmin_u ½‖u − v‖²  s.t.  n_k·u >= b_k  for every active k.

Batched fast path: a sample whose v violates at most one active constraint,
and whose projection onto that constraint satisfies all the others, has the
closed-form optimum u = v + (b_j − n_j·v)⁺ n_j (KKT with one multiplier). The
remaining samples, where several constraints interact, go to a real QP solver
through ``qpsolvers`` one by one (NumPy at the edge; they are the rare case).

Where the constraints contradict each other (a CBF state inside two obstacles
whose normals oppose: both ask to move out at once), the hard QP has no solution
and the sample gets the standard slack relaxation instead,

    (u*, δ*) = argmin ½‖u − v‖² + ½ ρ ‖δ‖²  s.t.  n_k·u >= b_k − δ_k,

which always has one (δ >= 0 holds at the optimum without being imposed: a
negative δ_k only tightens its row). The slack δ_k = (b_k − n_k·u*)⁺ of the
returned u is what :func:`constraint_slack` reports.
"""

from __future__ import annotations

import numpy as np
import qpsolvers
import torch
from torch import Tensor

FEASIBILITY_TOL = 1e-9  # plus the rounding of n·u − b in the tensors' dtype (float32's is ~1e−7 of its terms)
SLACK_WEIGHT = 1e4  # ρ of the relaxation: violating a row by δ costs as much as a velocity change of 100 δ


def feasibility_tolerance(normals: Tensor, v: Tensor, bounds: Tensor) -> Tensor:
    """Per row (..., K): FEASIBILITY_TOL + 16 eps (|n|·|v| + |b|), a miss of n·u >= b that is the rounding of a
    correction u of v, not infeasibility (float64: ~1e−15 of the terms, below the constant; float32: ~2e−6)."""
    scale = (normals.abs() @ v.abs().unsqueeze(-1)).squeeze(-1) + bounds.abs()
    return FEASIBILITY_TOL + 16.0 * torch.finfo(v.dtype).eps * scale


def check_solver(solver: str) -> str:
    """The solver name if ``qpsolvers`` has it installed, else a ValueError listing those it has."""
    if solver not in qpsolvers.available_solvers:
        raise ValueError(f"QP solver {solver!r} is not installed; available: {sorted(qpsolvers.available_solvers)}")
    return solver


def solve_halfspace_qp(v: Tensor, normals: Tensor, bounds: Tensor, active: Tensor, solver: str, fast_path: bool = True,
                       slack_weight: float = SLACK_WEIGHT, limits: Tensor | None = None) -> Tensor:
    """u* for v (..., D), unit normals (..., K, D), bounds b (..., K), active (..., K) bool.

    ``limits`` (D,) > 0 adds the box |u_j| <= l_j (joint speed limits), always kept: v is expected inside it
    (the samples where it is not go to the solver), and where rows and box contradict each other the rows
    are relaxed. ``fast_path=False`` sends every sample with an active constraint to the solver
    (the per-sample loop a user of a QP library would write). Infeasible samples get the
    slack-relaxed optimum with weight ``slack_weight`` (ρ); never an exception.
    """
    slack = (normals @ v.unsqueeze(-1)).squeeze(-1) - bounds  # n·v − b, (..., K)
    violated = active & (slack < 0)
    u = v.clone()
    if fast_path:
        count = violated.sum(-1)
        step = torch.where(violated, -slack, torch.zeros_like(slack))  # at most one non-zero where count <= 1
        single = v + (step.unsqueeze(-1) * normals).sum(-2)
        single_slack = (normals @ single.unsqueeze(-1)).squeeze(-1) - bounds
        ok = (count <= 1) & ~(active & (single_slack < -feasibility_tolerance(normals, v, bounds))).any(-1)
        if limits is not None:
            ok = ok & (single.abs() <= limits.to(v)).all(-1)
        u = torch.where(ok.unsqueeze(-1), single, u)
        todo = ~ok
    else:
        todo = active.any(-1)
        if limits is not None:
            todo = todo | (v.abs() > limits.to(v)).any(-1)
    if bool(todo.any()):
        u[todo] = _solve_each(v[todo], normals[todo], bounds[todo], active[todo], solver, slack_weight, limits)
        if limits is not None:  # the solver's tolerance (~1e-9 relative) is not the box's: clip to it exactly
            box = limits.to(v)
            u = torch.maximum(torch.minimum(u, box), -box)
    return u


def constraint_slack(u: Tensor, normals: Tensor, bounds: Tensor, active: Tensor, v: Tensor) -> Tensor:
    """δ_k = (b_k − n_k·u)⁺ on active rows, 0 elsewhere (..., K): by how much the correction u of v misses each
    constraint, beyond rounding (:func:`feasibility_tolerance`)."""
    miss = (bounds - (normals @ u.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
    return torch.where(active & (miss > feasibility_tolerance(normals, v, bounds)), miss, torch.zeros_like(miss))


def _solve_each(v: Tensor, normals: Tensor, bounds: Tensor, active: Tensor, solver: str, slack_weight: float,
                limits: Tensor | None = None) -> Tensor:
    """Per-sample solver calls: v (S, D), normals (S, K, D), bounds (S, K), active (S, K), the box limits (D,) -> (S, D)."""
    v_np = v.detach().cpu().double().numpy()
    n_np = normals.detach().cpu().double().numpy()
    b_np = bounds.detach().cpu().double().numpy()
    box = None if limits is None else limits.detach().cpu().double().numpy()
    mask = active.cpu().numpy()
    eye = np.eye(v_np.shape[-1])
    out = np.empty_like(v_np)
    for i in range(v_np.shape[0]):
        rows = mask[i]
        if box is None:
            u = qpsolvers.solve_qp(eye, -v_np[i], -n_np[i][rows], -b_np[i][rows], solver=solver)
        else:
            u = qpsolvers.solve_qp(eye, -v_np[i], -n_np[i][rows], -b_np[i][rows], lb=-box, ub=box, solver=solver)
        out[i] = u if u is not None else _relaxed(v_np[i], n_np[i][rows], b_np[i][rows], solver, slack_weight, box)
    return torch.from_numpy(out).to(v)


def _relaxed(v: np.ndarray, normals: np.ndarray, bounds: np.ndarray, solver: str, slack_weight: float,
             box: np.ndarray | None = None) -> np.ndarray:
    """The slack-relaxed optimum u* (D,) for contradictory rows normals (m, D) u >= bounds (m,), inside the box |u| <= box.

    Variables z = (u, δ): P = diag(I, ρ I), q = (−v, 0), rows −N u − δ <= −b, the box on u alone. Always
    feasible; if even this fails numerically, the least-squares compromise of the rows' bounds alone,
    u = N⁺ b (clipped to the box), is returned (the velocity that misses the rows least, ignoring v).
    """
    dim, m = v.shape[0], normals.shape[0]
    p = np.diag(np.concatenate([np.ones(dim), np.full(m, slack_weight)]))
    q = np.concatenate([-v, np.zeros(m)])
    g = -np.concatenate([normals, np.eye(m)], axis=1)
    if box is None:
        z = qpsolvers.solve_qp(p, q, g, -bounds, solver=solver)
    else:
        z = qpsolvers.solve_qp(p, q, g, -bounds, lb=np.concatenate([-box, np.full(m, -np.inf)]),
                               ub=np.concatenate([box, np.full(m, np.inf)]), solver=solver)
    if z is None:
        u = np.linalg.lstsq(normals, bounds, rcond=None)[0]
        return u if box is None else np.clip(u, -box, box)
    return z[:dim]
