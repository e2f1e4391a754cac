"""The two baselines CASF is compared with: hard projection and the CBF-QP safety filter.

Both solve u* = argmin ½‖u − v‖² s.t. n_k·u >= b_k over their active constraints
(:func:`solve_halfspace_qp`); they differ only in which constraints are active
and in the bound b_k. Rows with a rate (pulled back from a robot's body points,
ḋ = rate · n·u) enter with their distance divided by the rate. Constraints in motion
(:class:`casf.Moving`, ḋ = rate · n·u + ∂d/∂t) enter with their drift: the time-varying CBF
n·u >= −γ d − ∂d/∂t (Dai et al. 2023; Chi and Calinon 2024), and the projection keeps ḋ >= 0.
``velocity_limits`` (per second, one value or one per axis) adds the box |u_j| <= l_j to the QP.
Where the rows contradict each other the slack-relaxed
optimum is returned instead (never an exception), and the slack of the last call
is kept in ``last_slack`` (..., K) — zero where every row holds — with a running
count of relaxed samples in ``relaxed_samples`` (reset with :meth:`reset_stats`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from casf.qp import SLACK_WEIGHT, check_solver, constraint_slack, solve_halfspace_qp
from casf.checks import per_entry, require_number, require_positive
from casf.fields import DistanceField
from casf.handler import ConstraintHandler


class _HalfSpaceFilter(ConstraintHandler):
    """A handler whose result is the QP over the half-spaces ``_bounds`` returns."""

    def __init__(self, fields, solver: str, fast_path: bool, slack_weight: float, velocity_limits=None):
        super().__init__(fields)
        if not slack_weight > 0.0:
            raise ValueError(f"slack_weight must be > 0, got {slack_weight}")
        self.solver = check_solver(solver)
        self.fast_path = bool(fast_path)
        self.slack_weight = float(slack_weight)
        limits = None if velocity_limits is None else per_entry(velocity_limits, "velocity_limits", self.constraints.dim, "axis")
        if limits is not None:
            require_positive(limits, "velocity_limits")
        self.register_buffer("velocity_limits", limits)  # (D,) per second, or None
        self.last_slack: Tensor | None = None
        self.relaxed_samples = 0

    def reset_stats(self) -> None:
        """Forget the last slack and zero the count of relaxed samples."""
        self.last_slack, self.relaxed_samples = None, 0

    def _bounds(self, d: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def _shape(self, x: Tensor, v: Tensor) -> Tensor:
        rows = self.constraints.rows_t(x.reshape(-1, x.shape[-1]).T.contiguous()).in_time_unit(self.time_unit)
        rate = None if rows.rate is None else rows.rate.clamp_min(torch.finfo(x.dtype).tiny)
        d = rows.d if rate is None else rows.d / rate  # rate·n·u vs d
        batch = x.shape[:-1]

        def batch_first(t: Tensor) -> Tensor:  # (K, B) -> (..., K)
            return t.T.reshape(*batch, t.shape[0])

        d, n = batch_first(d), rows.n.permute(2, 0, 1).reshape(*batch, *rows.n.shape[:2])
        bounds, active = self._bounds(d)
        if rows.drift is not None:  # ḋ = rate (n·u + ∂d/∂t / rate)
            bounds = bounds - batch_first(rows.drift if rate is None else rows.drift / rate)
        limits = None if self.velocity_limits is None else self.velocity_limits * self.time_unit
        u = solve_halfspace_qp(v, n, bounds, active, self.solver, self.fast_path, self.slack_weight, limits)
        self.last_slack = constraint_slack(u, n, bounds, active, v)
        self.relaxed_samples += int((self.last_slack > 0).any(-1).sum())
        return u


class HardProjection(_HalfSpaceFilter):
    """Remove the inward normal component on every constraint within ``margin``.

    u* = argmin ½‖u − v‖² s.t. n_k·u >= 0 for all k with d_k <= margin: the
    projection onto the cone of non-approaching velocities, with several active
    constraints solved jointly (not projected one after another).
    """

    def __init__(self, fields: DistanceField | Sequence[DistanceField], margin: float = 0.0, *, solver: str = "daqp",
                 slack_weight: float = SLACK_WEIGHT, velocity_limits=None):
        margin = require_number(margin, "margin")
        super().__init__(fields, solver, fast_path=True, slack_weight=slack_weight, velocity_limits=velocity_limits)
        self.margin = margin

    def _bounds(self, d: Tensor) -> tuple[Tensor, Tensor]:
        return d.new_zeros(d.shape), d <= self.margin


class CBFQP(_HalfSpaceFilter):
    """Control-barrier-function safety filter: u* = argmin ½‖u − v‖² s.t. n_k·u >= −γ d_k for all k.

    With the exact distance as barrier h_k = d_k (‖∇d_k‖ = 1), ḣ_k >= −γ h_k keeps
    {d_k >= 0} forward-invariant. Samples where at most one constraint binds use
    the closed form (all of them when K = 1); the rest go to ``solver`` through
    ``qpsolvers`` (``"daqp"`` default; ``"quadprog"``, ``"osqp"`` where installed).
    ``closed_form=False`` sends every sample to the solver. ``margin`` m keeps d_k >= m
    instead (the barrier h_k = d_k − m). Inside several obstacles at once
    the rows can contradict each other: the sample then gets the slack relaxation
    (``slack_weight`` ρ, module docstring) and is counted in ``relaxed_samples``.
    """

    def __init__(
        self,
        fields: DistanceField | Sequence[DistanceField],
        gamma: float = 5.0,
        solver: str = "daqp",
        *,
        closed_form: bool = True,
        slack_weight: float = SLACK_WEIGHT,
        margin: float = 0.0,
        velocity_limits=None,
    ):
        if not gamma > 0.0:
            raise ValueError(f"gamma must be > 0, got {gamma}")
        margin = require_number(margin, "margin")
        super().__init__(fields, solver, fast_path=closed_form, slack_weight=slack_weight, velocity_limits=velocity_limits)
        self.gamma = float(gamma)
        self.margin = margin

    def _bounds(self, d: Tensor) -> tuple[Tensor, Tensor]:
        return -self.gamma * (d - self.margin), d.new_ones(d.shape, dtype=bool)
