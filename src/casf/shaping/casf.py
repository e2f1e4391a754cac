"""CASF: the velocity is reshaped by the inverse of a distance-induced metric, ṽ = M(x)⁻¹ v."""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from casf.qp import check_solver
from casf.checks import check_finite, check_points, check_same_shape, per_entry, require_number, require_positive
from casf.fields import ConstraintRows, DistanceField, FieldStack
from casf.handler import ConstraintHandler
from casf.shaping.checked import checked_step, end_losses, past
from casf.shaping.give_way import give_way
from casf.shaping.metric import apply_inverse_metric, dense_metric
from casf.shaping.schedules import SCHEDULES, approach_gates, gaussian_influence, normal_stiffness_ratio
from casf.shaping.side import PlanExits, plan_exits, toward_exit
from casf.shaping.steps import approach_rounding, slide, step_bound

PerConstraint = float | Sequence[float] | Tensor  # one value for every constraint, or one per constraint (K,)
DEFAULTS = {"paper": {"alpha": 20.0, "beta": 0.0}, "barrier": {"alpha": 0.1, "beta": -0.5}}
SIDES = ("flow", "plan")  # which way round a blocked flow goes: its own tangential part's, or the nominal plan's exit
STEP_FRACTION = 0.9  # θ: a safe Euler step spends at most this fraction of any clearance


class RowTerms(NamedTuple):
    """What the gains take from the rows alone, batch last (computed once per state, shared by every
    velocity the state's metric is asked about): the Gaussian influence exp(−κ d²) (R, B), the normal
    stiffness excess (α rate² − β)⁺ q (R, B), the schedule's denominator q (R, B) and β (R, 1)."""

    influence: Tensor
    stiffness: Tensor
    q: Tensor
    beta: Tensor


class CASF(ConstraintHandler):
    """Constraint-aware shaping: ṽ = M(x)⁻¹ v with

        M(x) = I + Σ_k w_k(d_k) [α_k(d_k) n_k n_kᵀ + β_k (I − n_k n_kᵀ)],

    d_k the distance to constraint k, n_k its unit normal, w_k = exp(−κ_k d_k²)
    (1 inside), and the schedule of α:

    - ``"paper"``: constant α (default 20). Slows motion into a constraint
      (normal eigenvalue 1 + wα) but cannot stop it: no guarantee.
    - ``"barrier"``: α(d) = α0 / d (``alpha`` is α0, default 0.1), infinite on
      the boundary and inside. **Guarantee** (continuous time, one constraint): the
      shaped normal speed is |ṽ·n| <= |v·n| d / (d + w α0), so d decays at most
      exponentially and {d >= 0} is forward-invariant. **Discrete time, any number
      of constraints**: an Euler step x⁺ = x + Δt ṽ with Δt below
      :meth:`max_euler_step` keeps every convex constraint at once (spheres, boxes,
      cylinders, capsules, half-spaces, workspace bounds, joint limits; the
      components of a ``Union``; an ``Intersection`` of convex fields), and
      :meth:`euler_step` takes such steps per sample, checking non-convex fields
      (``Polygon``, ``NeuralSDF``, ``Negation``, smooth unions) at the step's end.
      Computed in the compliance form (ρ below), exact at d = 0: no clamp, no creep.

    β < 0 (the barrier default, −0.5) *compresses* the tangential directions: the
    tangential eigenvalue 1 + wβ < 1 speeds motion along the surface, which is
    what makes the flow go around an obstacle instead of stalling in front of
    it. β > −1 keeps M positive definite; with several constraints
    c = 1 + Σ_k w_k β_k is floored at ``tangent_floor``. The normal stiffness
    is max(α, β) (the normal direction is never softer than the tangent ones).

    ``slide=True`` (beyond the paper; barrier schedule): an Euler step that the bound cuts short
    spends the rest of its time along the tangent plane of the constraint that cut it, and of the
    one that would stop that slide (:func:`casf.shaping.steps.slide`), with the same guarantee.
    Without it the rest of the step is left to further sub-steps, each as short when the state
    presses on a constraint.

    ``restore_speed=c`` (beyond the paper; c >= 1, 1 = off): where the shaping slowed the velocity, its
    speed is given back up to the factor c, ṽ ← ṽ · min(‖v‖ / ‖ṽ‖, c) — the public prototype rescales to
    ‖v‖ without a cap, which undoes the barrier head-on. Capped, the barrier's bound becomes
    |ṽ·n| <= c |v·n| d / (d + w α0): d still decays at most exponentially, and the safe Euler step,
    computed from the velocity executed, is unchanged. Velocities the shaping did not slow (departing
    ones in directional mode; the tangential speed-up of β < 0) are left as they are.

    ``side="plan"`` (beyond the paper; fields only): where the nominal plan of a streaming policy goes through a
    constraint and the nominal velocity does not head towards where the plan leaves it, the shaped velocity's
    tangential part is turned towards that exit and given back the speed the shaping took, weighted by the influence
    (:mod:`casf.shaping.side`; ``gate_width`` is the cosine beyond which v already heads there); the approach to that
    constraint and the safe Euler step are unchanged. The policy passes each plan's nominal path
    (:meth:`with_plan`); without one, or with ``side="flow"`` (the default), the flow goes round the way its own
    tangential part points.

    ``directional=True`` (beyond the paper): each constraint's term is gated
    by g(s_k), s_k = −(n_k·v)/‖v‖ the cosine of the approach angle
    (:func:`approach_gate`): velocities moving away from or along a constraint
    are returned unchanged by it; the barrier guarantee still holds.

    **A world that moves** (fields wrapped in :class:`casf.Moving`): a constraint's rate is ḋ = rate · n·ṽ + ∂d/∂t,
    and both guarantees hold for it. The step bound takes each row's approach as a = −rate · n·ṽ − ∂d/∂t (the
    tangent bound in the obstacle's frame: exact for a translating convex field, with the rotation's second-order
    terms for a spinning one; :mod:`casf.fields.moving`), and end-of-step checks see the obstacle where it is after
    the step. The metric alone cannot move a state away from an obstacle that comes to it (with v = 0 nothing
    moves): where one approaches faster than the barrier allows, the handler *gives way* — the smallest motion
    along the normals that restores the barrier condition (:mod:`casf.shaping.give_way`), the identity again once
    the obstacle is far or leaving; a sample where that is impossible within the velocity limits is counted in
    ``infeasible_samples`` (and ``last_infeasible``). Each step moves the fields' clocks on by the time it took.

    ``velocity_limits`` l (one value or one per axis, per second: a robot's joint speeds): the executed velocity
    keeps |ṽ_j| <= l_j — the shaped velocity is scaled into the box (every approach scales with it, so the barrier
    holds) before giving way, which stays inside it.

    The constraints come as rows (:class:`casf.fields.ConstraintRows`): from distance fields
    here (every component a row), or pulled back from a robot's body points
    (:class:`casf.PullbackCASF`), where a row also carries its rate ‖∇d‖ — the normal
    stiffness is then α ‖∇d‖², the pullback J_iᵀ α n nᵀ J_i — and a curvature term.

    Args:
        fields: one distance field or a list; every component is a constraint. (Or a
            constraint set with ``rows_t``, as :class:`casf.PullbackCASF` passes.)
        kappa: influence sharpness κ (1/length²), scalar or one per constraint.
        alpha: α (paper) or α0 (barrier); None takes the schedule's default.
        beta: tangential stiffness β > −1; None takes the schedule's default.
        schedule: ``"paper"`` or ``"barrier"``.
        directional: gate every constraint by the approach direction.
        margin: a clearance to keep: every constraint becomes d_k >= margin. In floating
            point the barrier holds d to within the rounding of its computation (~1e-16
            in float64 after long pushes); a margin of 1e-9 makes d > 0 strict.
        gate_width: the approach cosine at which the gate is fully open.
        tangent_floor: lower bound of c = 1 + Σ w β.
        restore_speed: c >= 1, the most a slowed velocity is sped back up towards ‖v‖ (1: off).
        slide: spend a short Euler step's remaining time along the binding constraint (barrier schedule).
        side: ``"flow"`` or ``"plan"``: which way round a blocked flow goes (above).
        velocity_limits: None, or the most |ṽ_j| may be per second (a number, or one per axis).
        solver: the QP solver (``qpsolvers``) of the give-way where several rows need it at once.
        compile: run the two stages (fields and gains; the solve) through ``torch.compile``
            with dynamic batch size. Compiled separately on purpose: fused into one graph,
            inductor recomputes the normals inside every entry of the D×D system (6× slower).

    Example:
        >>> shaper = CASF(Sphere([0.0, 0.0], 0.3), schedule="barrier")
        >>> shaper(torch.tensor([[-0.5, 0.0]]), torch.tensor([[1.0, 0.0]]))  # slowed head-on
        tensor([[0.8166, 0.0000]])
    """

    def __init__(
        self,
        fields: DistanceField | Sequence[DistanceField],
        kappa: PerConstraint = 20.0,
        alpha: PerConstraint | None = None,
        beta: PerConstraint | None = None,
        schedule: str = "paper",
        directional: bool = False,
        *,
        margin: float = 0.0,
        gate_width: float = 0.1,
        tangent_floor: float = 0.25,
        restore_speed: float = 1.0,
        slide: bool = False,
        side: str = "flow",
        velocity_limits: float | Sequence[float] | Tensor | None = None,
        solver: str = "daqp",
        compile: bool = False,
    ):
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        if side not in SIDES:
            raise ValueError(f"side must be one of {SIDES}, got {side!r}")
        super().__init__(fields)
        if side == "plan" and not isinstance(self.constraints, FieldStack):
            raise ValueError("side='plan' needs distance fields (a row per component, the same at every state), "
                             "not a constraint set such as a robot's")
        self.side = side
        self._exits: PlanExits | None = None  # set on the copy that :meth:`with_plan` makes for one plan
        self.schedule = schedule
        self.directional = bool(directional)
        if not 0.0 < gate_width <= 1.0:
            raise ValueError(f"gate_width must be in (0, 1], got {gate_width}")
        if not 0.0 < tangent_floor <= 1.0:
            raise ValueError(f"tangent_floor must be in (0, 1], got {tangent_floor}")
        self.margin = require_number(margin, "margin")
        self.gate_width = float(gate_width)
        self.tangent_floor = float(tangent_floor)
        self.restore_speed = require_number(restore_speed, "restore_speed")
        if not self.restore_speed >= 1.0:
            raise ValueError(f"restore_speed must be >= 1 (1: off), got {restore_speed}")
        if slide and schedule != "barrier":
            raise ValueError("slide spends the time the barrier's step bound leaves: it needs schedule='barrier'")
        self.slide = bool(slide)
        defaults = DEFAULTS[schedule]
        k = self.constraints.num_components
        self._front = torch.compile(self._front_t, dynamic=True) if compile else self._front_t
        self._solve = torch.compile(apply_inverse_metric, dynamic=True) if compile else apply_inverse_metric
        self.register_buffer("kappa", per_entry(kappa, "kappa", k, "constraint"))
        self.register_buffer("alpha", per_entry(defaults["alpha"] if alpha is None else alpha, "alpha", k, "constraint"))
        self.register_buffer("beta", per_entry(defaults["beta"] if beta is None else beta, "beta", k, "constraint"))
        require_positive(self.kappa, "kappa")
        require_positive(self.alpha, "alpha", allow_zero=True)  # α = 0: a row without shaping
        if (self.beta <= -1.0).any():
            raise ValueError(f"beta must be > -1 (M positive definite), got {self.beta.tolist()}")
        limits = None if velocity_limits is None else per_entry(velocity_limits, "velocity_limits", self.constraints.dim, "axis")
        if limits is not None:
            require_positive(limits, "velocity_limits")
        self.register_buffer("velocity_limits", limits)  # (D,) per second, or None
        self.solver = check_solver(solver)
        self.infeasible_samples = 0  # samples the give-way could not make safe within the velocity limits, since reset_stats
        self.last_infeasible: Tensor | None = None  # (...) bool, of the last shaped batch

    def reset_stats(self) -> None:
        """Forget the last infeasible flags and zero the count."""
        self.infeasible_samples, self.last_infeasible = 0, None

    @property
    def wants_plan(self) -> bool:
        return self.side == "plan"

    def with_plan(self, plan: Tensor) -> CASF:
        """A copy of this handler (sharing its buffers) that turns sliding velocities towards where the nominal
        ``plan`` (B, P, D) leaves each constraint (``side="plan"``); with ``side="flow"`` the handler itself."""
        if self.side != "plan":
            return self
        if plan.ndim != 3 or plan.shape[-1] != self.dim:
            raise ValueError(f"plan must have shape (B, P, {self.dim}), got {tuple(plan.shape)}")
        check_finite(plan, "plan")
        points = plan.permute(2, 1, 0)  # (D, P, B)
        d = self.constraints.rows_t(points.reshape(self.dim, -1)).less(self.margin).d  # (R, P·B)
        view = copy.copy(self)
        view._exits = plan_exits(d.reshape(d.shape[0], *points.shape[1:]), points.transpose(0, 1))
        return view

    def gains(self, x: Tensor, v: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(d, n, ρ, c), batch first: distances (..., K) less the margin, unit normals (..., K, D),
        blocking ρ_k ∈ [0, 1] (..., K) and c (...).

        ρ_k = g_k / (1 + g_k), g_k = w_k (α_k rate_k² − β_k)⁺ / c; ρ = 1 means motion along −n_k is stopped.
        ``v`` is required in directional mode.
        """
        check_points(x, self.dim, "x")
        if v is not None:
            check_same_shape(x, v)
            check_finite(v, "v")
        elif self.directional:
            raise ValueError("directional CASF needs the velocity v: call metric(x, v) or gains(x, v)")
        rows, _, _, rho, c = self._metric_t(_batch_last(x), None if v is None else _batch_last(v))
        batch = x.shape[:-1]
        return (
            rows.d.T.reshape(*batch, rows.d.shape[0]),
            rows.n.permute(2, 0, 1).reshape(*batch, *rows.n.shape[:2]),
            rho.T.reshape(*batch, rho.shape[0]),
            c.reshape(batch),
        )

    def max_euler_step(self, x: Tensor, v: Tensor) -> Tensor:
        """Per sample, Δt* such that every Euler step x⁺ = x + Δt ṽ with 0 <= Δt < Δt* keeps every convex constraint.

        Shapes (..., D) -> (...). With ṽ = M⁻¹ v the velocity actually executed (barrier schedule),

            Δt* = min_k  d_k⁺ / a_k  over the constraints with a_k = −n_k·ṽ > τ,   +inf if there are none.

        Proof: a convex d_k lies above its tangent, d_k(x + Δt ṽ) >= d_k(x) + Δt ∇d_k(x)·ṽ
        = d_k − Δt a_k, which is > 0 for Δt < d_k / a_k (and >= d_k when a_k <= 0) — whatever
        the other constraints did to ṽ, so the bound holds for all of them at once. States on
        or inside a constraint they approach get Δt* = 0 (any step would go deeper); where
        nothing approaches, +inf. τ = 256 eps ‖v‖ absorbs the rounding of n_k·ṽ on a blocked
        constraint (exactly 0 in exact arithmetic), so a step may enter by at most Δt τ.
        Rows with a curvature term (a robot's body points) take the quadratic bound of
        :mod:`casf.shaping.steps` instead. Non-convex components enter the minimum as a
        first-order estimate only. The shaping keeps the bound away from 0 near a boundary:
        a blocked constraint's a_k shrinks with d_k. The paper schedule guarantees nothing: +inf.
        """
        check_points(x, self.dim, "x")
        check_same_shape(x, v)
        check_finite(v, "v")
        if self.schedule != "barrier":
            return torch.full(x.shape[:-1], float("inf"), dtype=x.dtype, device=x.device)
        vt = _batch_last(v)
        ut, rows = self._shaped_t(_batch_last(x), vt)
        return step_bound(rows, ut, vt, 1.0).reshape(x.shape[:-1])

    def euler_step(self, x: Tensor, v: Tensor, dt: Tensor | float, deadline: float | None = None) -> tuple[Tensor, Tensor]:
        """One safe Euler step per sample: (x⁺ = x + h ṽ, h) with h <= dt, shapes (..., D), (...).

        Barrier schedule: h = min(dt, θ Δt*) with θ = ``STEP_FRACTION`` and Δt* the first-order
        bound of :meth:`max_euler_step`, so every convex constraint keeps d_k⁺ >= (1 − θ) d_k > 0.
        Checked rows (non-convex components; a robot's body points) are re-evaluated at x⁺: where
        one ends below d − θ d⁺ (for d > 0: more than the fraction θ of its clearance lost;
        inside: deeper), h is cut (:func:`casf.shaping.checked.checked_step`) — never below the
        proven curvature bound where the rows have one (a step at that bound is kept unchecked) —
        at most ``MAX_SHRINKS`` times, then 0 (the sample holds its state, which is safe). Each
        check costs one evaluation of the checked distances. With ``slide``, a step cut short goes on
        along the binding constraint for s more (h reported as h + s; checked rows checked again at
        the end, s = 0 where they fail). Paper schedule: the plain step h = dt.

        With a ``deadline`` (a ``time.perf_counter()`` reading) no end-of-step check starts after it:
        a sample whose step still fails takes the proven bound unchecked (0 where the rows have none:
        it holds), and no slide starts — the guarantee unchanged, the time of a step with a long line
        search bounded (a real-time loop's budget, :attr:`casf.StreamingFlowPolicy.substep_budget`).
        """
        dt = self._step_lengths(x, v, dt).reshape(-1)
        xt, vt = _batch_last(x), _batch_last(v)
        ut, rows = self._shaped_t(xt, vt)
        h = dt
        allowance = tau = None  # the end-of-step check's tolerances (checked rows only), shared with the slide's check
        if self.schedule == "barrier":
            h = torch.minimum(dt, step_bound(rows, ut, vt, STEP_FRACTION, curvature=False))
            if rows.checked is not None:
                allowance, tau = STEP_FRACTION * rows.checked.clamp_min(0.0), approach_rounding(vt)
                h = checked_step(self._ends_t, xt, ut, vt, rows, h, allowance, tau, STEP_FRACTION, deadline)
            if rows.drift is not None and bool(self.last_infeasible.any()):
                # no step keeps a sample that could not give way in time, and holding is worse: it goes on with the
                # velocity that gets it farthest away within the limits (the relaxed give-way) for the whole step
                h = torch.where(self.last_infeasible, dt, h)
        x_next = xt + h * ut
        if self.slide and bool((h < dt).any()) and not past(deadline):  # slide implies the barrier schedule
            s, along = self._slide_t(xt, x_next, ut, vt, rows, h, dt, allowance, tau)
            x_next, h = x_next + s * along, h + s
        self._advance(h)
        return x_next.T.reshape(x.shape), h.reshape(x.shape[:-1])

    def _slide_t(self, xt: Tensor, x_next: Tensor, ut: Tensor, vt: Tensor, rows: ConstraintRows, h: Tensor,
                 dt: Tensor, allowance: Tensor | None, tau: Tensor | None) -> tuple[Tensor, Tensor]:
        """Batch last: the slide (s (B), u′ (D, B)) of :func:`casf.shaping.steps.slide` after the cut step x → x_next (D, B);
        checked rows are evaluated at x_next + s u′ and s = 0 where one loses more than the step may (:func:`end_losses`, with
        the step's own tolerances ``allowance`` and ``tau``; None where no row is checked)."""
        s, along = slide(rows, ut, vt, h, dt, STEP_FRACTION, self._slide_weight_t(xt))
        if allowance is not None and bool((s > 0).any()):
            failed = end_losses(self._ends_t(x_next + s * along, h + s), rows, h + s, tau, allowance)[1]
            s = torch.where(failed, torch.zeros_like(s), s)
        return s, along

    def _slide_weight_t(self, xt: Tensor) -> Tensor | None:
        """The metric W (B, D, D) in which the slide is the closest tangent velocity (None: the identity)."""
        return None

    def _ends_t(self, x_next: Tensor, h: Tensor) -> Tensor:
        """The checked distances (C, B) less the margin at x_next (D, B), the end of a step of length h (B): fields in motion
        at their pose after it."""
        ends = self.constraints.checked_t(x_next, h * self.time_unit) if self.moving else self.constraints.checked_t(x_next)
        return ends - self.margin

    def metric(self, x: Tensor, v: Tensor | None = None) -> Tensor:
        """M(x) of shape (..., D, D) (directional mode: M(x, v)); blocked constraints get stiffness 1/eps."""
        _, n, rho, c = self.gains(x, v)
        return dense_metric(n, rho, c)

    def _row_terms_t(self, rows: ConstraintRows) -> RowTerms:
        """Batch last: the parts of the gains that the rows fix (d less the margin), whatever the velocity."""
        d = rows.d
        alpha, beta = self.alpha.to(d)[:, None], self.beta.to(d)[:, None]  # (R, 1)
        p, q = normal_stiffness_ratio(d, alpha, self.schedule)
        if rows.extra is not None:  # a constant stiffness on top of the schedule: (α + e) = (p + e q) / q
            p = p + rows.extra * q
        if rows.rate is not None:  # pulled back: J_iᵀ α n nᵀ J_i = α ‖J_iᵀ n‖² m mᵀ
            p = p * rows.rate.square()
        return RowTerms(gaussian_influence(d, self.kappa.to(d)[:, None]), (p - beta * q).clamp_min(0.0), q, beta)

    def _gains_t(self, terms: RowTerms, gate: Tensor | None) -> tuple[Tensor, Tensor]:
        """Batch last: ρ (R, B) and c (B) from the rows' terms and, in directional mode, the approach gate (R, B).

        w = exp(−κ d²) g, c = max(1 + Σ w β, floor), ρ = w (α rate² − β)⁺ q / (w (α rate² − β)⁺ q + c q).
        """
        w = terms.influence if gate is None else terms.influence * gate
        c = (1.0 + (w * terms.beta).sum(0)).clamp_min(self.tangent_floor)
        excess = w * terms.stiffness  # w (α rate² − β)⁺ q
        rho = excess / (excess + c * terms.q).clamp_min(torch.finfo(excess.dtype).tiny)
        return rho, c

    def _gate(self, rows: ConstraintRows, v: Tensor) -> Tensor | None:
        """The approach gate g(s_k(v)) (R, B) in directional mode, None otherwise (tangent rows are refused in
        directional mode by PullbackCASF)."""
        return approach_gates(rows.n, v, self.gate_width) if self.directional else None

    def _front_t(self, xt: Tensor, vt: Tensor | None,
                 prepared: tuple[Tensor, ...] | None = None) -> tuple[ConstraintRows, RowTerms, Tensor | None, Tensor, Tensor]:
        """Batch last: xt, vt (D, B) -> the rows (distances less the margin), their terms, v's gate, ρ (R, B), c (B);
        ``prepared``: what the constraint set's ``prepare_t`` gave at xt (a robot's frames), made outside this stage."""
        rows = self.constraints.rows_t(xt) if prepared is None else self.constraints.rows_t(xt, prepared)
        rows = rows.less(self.margin).in_time_unit(self.time_unit)
        terms = self._row_terms_t(rows)
        gate = None if vt is None else self._gate(rows, vt)
        rho, c = self._gains_t(terms, gate)
        return rows, terms, gate, rho, c

    def _metric_t(self, xt: Tensor, vt: Tensor | None) -> tuple[ConstraintRows, RowTerms, Tensor | None, Tensor, Tensor]:
        """Batch last: (rows, their terms, v's own approach gate (None unless directional), ρ, c) of the metric that shapes vt.

        Directional mode takes two passes: a constraint that v departs from can be approached
        by M⁻¹ v once another constraint has pushed it aside (at the corner of an acute wedge
        the push out of one wall points into the other), so the gates open again for every
        constraint the first answer u approaches: g_k = max(g(s_k(v)), g(s_k(u))). Ungated, such
        a constraint would be met head-on and stop the Euler steps short (the step bound would
        shrink with its d).
        """
        prepare = getattr(self.constraints, "prepare_t", None)  # a robot's kinematics: not in the compiled stage
        rows, terms, gate, rho, c = self._front(xt, vt, None if prepare is None else prepare(xt))
        if self.directional:
            rho, c = self._gains_t(terms, torch.maximum(gate, self._gate(rows, self._solve(vt, rows.n, rho, c))))
        return rows, terms, gate, rho, c

    def _shaped_t(self, xt: Tensor, vt: Tensor) -> tuple[Tensor, ConstraintRows]:
        """Batch last: ṽ (D, B) and the rows it was shaped by: the metric's velocity (:meth:`_velocity_t`), kept in the
        velocity limits and giving way to constraints that move (:func:`casf.shaping.give_way.give_way`)."""
        rows, terms, gate, rho, c = self._metric_t(xt, vt)
        ut = self._velocity_t(xt, vt, rows, terms, gate, rho, c)
        if rows.drift is None and self.velocity_limits is None:
            return ut, rows
        limits = None if self.velocity_limits is None else self.velocity_limits * self.time_unit
        ut, infeasible = give_way(ut, rows, self._blocking_t(rows, terms), limits, self.solver)
        self.last_infeasible = infeasible
        self.infeasible_samples += int(infeasible.sum())
        return ut, rows

    def _blocking_t(self, rows: ConstraintRows, terms: RowTerms) -> Tensor:
        """How blocked each row is by its distance alone (R, B), as the giving way reads it: ρ̂ = w α / (q + w α) with the
        schedule's α = α0 / d as p / q (barrier: 1/2 at d = w α0, 1 on contact; paper: w α / (1 + w α)) — the metric's own ρ
        without a pulled-back row's rate² (a body point that the joints move slowly would be blocked only mm from
        contact, too late for the joints to give way in time), without β and without an approach gate."""
        p, q = normal_stiffness_ratio(rows.d, self.alpha.to(rows.d)[:, None], self.schedule)
        push = terms.influence * p
        return push / (q + push).clamp_min(torch.finfo(push.dtype).tiny)

    def _velocity_t(self, xt: Tensor, vt: Tensor, rows: ConstraintRows, terms: RowTerms, gate: Tensor | None, rho: Tensor,
                    c: Tensor) -> Tensor:
        """Batch last: the metric's answer for vt (D, B) at the rows' gains — M⁻¹ v, its speed given back where asked, turned
        towards the plan's exits when it has them."""
        ut = self._restored_t(vt, self._solve(vt, rows.n, rho, c))
        if self._exits is None:
            return ut
        if self._exits.points.shape[-1] != xt.shape[-1]:
            raise ValueError(f"this handler was given a plan for {self._exits.points.shape[-1]} samples, "
                             f"and is asked about {xt.shape[-1]}")
        return toward_exit(ut, vt, xt, rows.n, terms.influence, self._exits, self.gate_width)

    def _restored_t(self, vt: Tensor, ut: Tensor) -> Tensor:
        """Batch last: the shaped velocity ut (D, B) with the speed the shaping took from vt (D, B) given back,
        ut · clamp(‖v‖ / ‖u‖, 1, ``restore_speed``)."""
        if self.restore_speed == 1.0:
            return ut
        speed = ut.norm(dim=0).clamp_min(torch.finfo(ut.dtype).tiny)
        return ut * (vt.norm(dim=0) / speed).clamp(1.0, self.restore_speed)

    def _shape(self, x: Tensor, v: Tensor) -> Tensor:
        return self._shaped_t(_batch_last(x), _batch_last(v))[0].T.reshape(x.shape)


def _batch_last(x: Tensor) -> Tensor:
    """(..., D) -> (D, B), contiguous."""
    return x.reshape(-1, x.shape[-1]).T.contiguous()
