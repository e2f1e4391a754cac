"""The QP behind both baselines: the closest velocity satisfying linear constraints.

    u* = argmin_u ½‖u − v‖²  s.t.  n_k·u >= b_k  for every active k.

Batched fast path: a sample whose v violates at most one active constraint,
and whose projection onto that constraint satisfies all the others, has the
closed-form optimum u = v + (b_j − n_j·v)⁺ n_j (KKT with one multiplier). The
remaining samples, where several constraints interact, go to a real QP solver
through ``qpsolvers`` one by one (NumPy at the edge; they are the rare case).
"""

from __future__ import annotations

import numpy as np
import qpsolvers
import torch
from torch import Tensor

FEASIBILITY_TOL = 1e-9


def check_solver(solver: str) -> str:
    """The solver name if ``qpsolvers`` has it installed, else a ValueError listing those it has."""
    if solver not in qpsolvers.available_solvers:
        raise ValueError(f"QP solver {solver!r} is not installed; available: {sorted(qpsolvers.available_solvers)}")
    return solver


def solve_halfspace_qp(v: Tensor, normals: Tensor, bounds: Tensor, active: Tensor, solver: str, fast_path: bool = True) -> Tensor:
    """u* for v (..., D), unit normals (..., K, D), bounds b (..., K), active (..., K) bool.

    ``fast_path=False`` sends every sample with an active constraint to the solver
    (the per-sample loop a user of a QP library would write).
    """
    slack = (normals @ v.unsqueeze(-1)).squeeze(-1) - bounds  # n·v − b, (..., K)
    violated = active & (slack < 0)
    u = v.clone()
    if fast_path:
        count = violated.sum(-1)
        step = torch.where(violated, -slack, torch.zeros_like(slack))  # at most one non-zero where count <= 1
        single = v + (step.unsqueeze(-1) * normals).sum(-2)
        single_slack = (normals @ single.unsqueeze(-1)).squeeze(-1) - bounds
        ok = (count <= 1) & ~(active & (single_slack < -FEASIBILITY_TOL)).any(-1)
        u = torch.where(ok.unsqueeze(-1), single, u)
        todo = ~ok
    else:
        todo = active.any(-1)
    if bool(todo.any()):
        u[todo] = _solve_each(v[todo], normals[todo], bounds[todo], active[todo], solver)
    return u


def _solve_each(v: Tensor, normals: Tensor, bounds: Tensor, active: Tensor, solver: str) -> Tensor:
    """Per-sample solver calls: v (S, D), normals (S, K, D), bounds (S, K), active (S, K) -> (S, D)."""
    v_np = v.detach().cpu().double().numpy()
    n_np = normals.detach().cpu().double().numpy()
    b_np = bounds.detach().cpu().double().numpy()
    mask = active.cpu().numpy()
    eye = np.eye(v_np.shape[-1])
    out = np.empty_like(v_np)
    for i in range(v_np.shape[0]):
        rows = mask[i]
        u = qpsolvers.solve_qp(eye, -v_np[i], -n_np[i][rows], -b_np[i][rows], solver=solver)
        if u is None:
            raise RuntimeError(
                f"the velocity QP is infeasible (solver {solver!r}) for sample {i} of {v_np.shape[0]}: "
                f"{int(rows.sum())} active constraints with bounds {b_np[i][rows].tolist()}"
            )
        out[i] = u
    return torch.from_numpy(out).to(v)
