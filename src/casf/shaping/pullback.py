"""CASF in configuration space: workspace metrics at points on every link, pulled back and fused with joint limits.

    M(q) = I + Σ_{i,k} w_ik [α ‖g_ik‖² m_ik m_ikᵀ + β (I − m_ik m_ikᵀ)] + Σ_l w_l [α_l n_l n_lᵀ + β_l (I − n_l n_lᵀ)],

with g_ik = J_iᵀ n_ik the joint-space gradient of body point i's distance to workspace
constraint k and m_ik = g_ik / ‖g_ik‖: the normal term α J_iᵀ n nᵀ J_i of the paper's
pullback J_iᵀ M_x,i J_i, exactly (``pullback="normal"``, the default). Its identity part
(J_iᵀ J_i, which also slows every joint that moves point i *along* the surface) is left out;
β acts on the joint-space tangent directions of each row instead, as it does in the
workspace. ``pullback="full"`` is the paper's literal form,
M = I + Σ w_ik J_iᵀ [I + α n nᵀ + β (I − n nᵀ)] J_i (+ the joint limits): per pair the normal
row with stiffness (1 + α) ‖J_iᵀ n‖² and two metric-only rows along J_iᵀ t_1, J_iᵀ t_2 with
(1 + β) ‖J_iᵀ t‖². The shaped flow is q̇ = M⁻¹ v, computed by the same solve as :class:`casf.CASF`.

What is proven and what is measured. For one active point, a convex obstacle and the
barrier schedule (α = α0/d): the point's distance rate is ḋ = ‖g‖ m·q̇, and the shaped
normal speed is at most |v·m| d / (d + w α0 ‖g‖²), so d decays at most exponentially
(continuous time). For Euler steps, :meth:`max_euler_step` covers the kinematics'
curvature (|d²x_i/ds²| <= 2 L_i ‖q̇‖₁², L_i the point's lever) and every pair, near or
far, so every convex obstacle keeps every body point out for any number of active
points and limits. That the *link surfaces* stay out, between points, rests on the
covering spheres (each point's distance less its sphere's radius) and is measured against MuJoCo's distances.

Redundancy (``escape`` = γ > 0, an extension beyond the paper). M⁻¹ only brakes: a link the
policy drives straight into an obstacle stops, and the task stalls (as under a CBF-QP). An arm
with more joints than its task needs can move the link clear without moving the end-effector.
The escape joins the nominal velocity before the metric acts:

    q̇ = M⁻¹ (v + γ ‖v‖ ρ_max N_ee p̂),   p̂ = Σ_ik ρ_ik m_ik / ‖Σ_ik ρ_ik m_ik‖,   N_ee = I − J_ee⁺ J_ee,

with ρ_ik ∈ [0, 1] how blocked each workspace row is (0 far away, 1 at contact) and J_ee⁺ the
damped pseudo-inverse of the end-effector's position Jacobian. M⁻¹ brakes whatever the push
approaches, so the step bound, the end-of-step checks and the guarantee above hold as for any
nominal v (tested against MuJoCo). What the push achieves is measured, not designed: M⁻¹ brakes
its part along the blocked rows, and the rest, no longer in the null space, moves the other joints
(at a stalled Panda elbow mostly the wrist, and with it the hand), which unsticks the stall: on
the Panda pillar task with an obstacle across the elbow (seeds 200,000+, covering spheres, α0 = 0.01),
task successes 3/24 without it, 17/24 (barrier and directional) with γ = 6, no collisions by MuJoCo.
(Added after M⁻¹ instead, the push ran into other rows unbraked and the Euler steps collapsed:
147 sub-steps per control step.)

Anticipation (``anticipate`` = η >= 0, with the escape). ρ is near 0 until a link is nearly at its
margin (the barrier brakes late), so the escape starts where the arm may already be caught in a
posture from which the hand cannot go on: on the Panda shelf task the forearm reached the margin
where the hand velocity the policy asked needed 5 rad/s of joint speed. With anticipation the
escape's blocking of each workspace row is max(ρ_ik, η w_ik g_ik), w the row's Gaussian influence
exp(−κ d²) and g its approach gate (directional mode; 1 otherwise): the link is moved aside in
the null space while it approaches, long before the metric brakes it. It changes only the
nominal, as the escape does.

Hand tracking (``track`` = τ ∈ [0, 1], beyond the paper). What M⁻¹ (and the escape) take away from
the end-effector's velocity, r = τ J_ee (v − M⁻¹ v'), v' the nominal so far, is given back through
the joints the metric leaves free: with A = J_ee M⁻¹ (3 × Q),

    e = Aᵀ (A Aᵀ + λ² I)⁻¹ r,   ‖e‖ <= ‖v‖,   q̇ = M⁻¹ (v' + e),

so J_ee q̇ = J_ee M⁻¹ v' + A Aᵀ (A Aᵀ + λ² I)⁻¹ r ≈ J_ee v where the redundancy allows it (damped
least squares, λ = ``ESCAPE_DAMPING``). Like the escape it only changes the nominal, so every
guarantee above holds (tested against MuJoCo). Measured (Panda, body scenarios, seeds 200,000+,
24 episodes, barrier / directional successes): hammer 18 / 9 → 23 / 24, saw 9 / 12 → 6 / 23,
shelf 5 / 6 → 8 / 9, but pillar 18 / 21 → 16 / 16: there the arm reaches the goal only if its
hand leaves the demonstrated path (see :data:`casf.arm.handlers.TRACK`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from casf.fields import DistanceField
from casf.robots.constraints import RobotConstraints
from casf.robots.kinematics import damped_pseudo_inverse
from casf.robots.robot import Robot
from casf.shaping.casf import CASF, DEFAULTS, PerConstraint

PULLBACKS = ("normal", "full")
UNLIMITED_SPEED = 1e6  # rad/s: the box entry of a joint whose model gives no speed limit
ESCAPE_DAMPING = 0.01  # m: λ of the end-effector's damped pseudo-inverse (escape and tracking)
SLIDE_DAMPING = 0.1  # m/rad: ε = this² in the slide's metric W = J_eeᵀ J_ee + ε I (the hand moves least)
PULLBACK_DEFAULTS = {"kappa": 100.0, "limit_kappa": 20.0, "barrier": {"alpha": 0.05, "beta": 0.0}, "paper": {"alpha": 20.0, "beta": 0.0}}


class PullbackCASF(CASF):
    """Whole-body CASF over joint velocities: ``shaper(q, v)`` with q, v (..., Q).

    Args:
        robot: a :class:`casf.Robot`.
        fields: workspace obstacles (3-D fields, world metres).
        schedule, directional, margin, gate_width, tangent_floor, compile: as :class:`casf.CASF`.
        slide: as :class:`casf.CASF`, the slide's velocity the closest in the hand's metric J_eeᵀ J_ee + ε I.
        kappa, alpha, beta: the workspace rows' influence (1/m²), stiffness (α, or α0 in metres
            for the barrier) and tangent stiffness; None takes the defaults (κ = 100: w = 1/2
            at 8 cm; barrier α0 = 0.05, paper α = 20; β = 0).
        limit_kappa, limit_alpha, limit_beta: the same for the joint limits (1/rad², rad).
        limits: fuse the robot's joint limits (default True).
        points: ``"body"`` (whole body) or ``"ee"`` (the end-effector point only, the task-space filter).
        inflate: inflate obstacles by each body point's covering-sphere radius (default True).
        nearest: (point, obstacle) pairs per sample that enter the metric (the nearest ones; the
            others only bound the step).
        pullback: ``"normal"`` (default: only the normal term is pulled back) or ``"full"`` (the
            paper's J_iᵀ M_x,i J_i with its identity; not with ``directional``).
        escape: γ >= 0, the null-space escape speed as a fraction of ‖v‖ (module docstring; 0: off, the paper's form).
        anticipate: η >= 0, how far ahead the escape starts: each row's blocking is max(ρ, η w g) (module
            docstring; 0: at ρ alone).
        track: τ ∈ [0, 1], the fraction of the end-effector velocity lost to the metric that the other joints
            give back (module docstring; 0: off).
        velocity_limits: True (default) keeps every joint within ``robot.velocity_limits`` (rad/s; the handler's
            ``time_unit`` converts them), False none, or the limits themselves (one value or one per joint).

    Obstacles in motion (:class:`casf.Moving`) are seen by every body point: a pair's rate is
    ḋ_ik = g_ikᵀ q̇ + ∂d_k/∂t(x_i), the step bound and the end-of-step checks see them where they are after the step,
    and the arm gives way along the pulled-back normals within its joint speed limits (:class:`casf.CASF`).
    """

    def __init__(self, robot: Robot, fields: DistanceField | Sequence[DistanceField] | None, kappa: PerConstraint | None = None,
                 alpha: PerConstraint | None = None, beta: PerConstraint | None = None, schedule: str = "barrier",
                 directional: bool = False, *, limit_kappa: PerConstraint | None = None,
                 limit_alpha: PerConstraint | None = None, limit_beta: PerConstraint | None = None, limits: bool = True,
                 points: str = "body", inflate: bool = True, nearest: int = 48,
                 pullback: str = "normal", escape: float = 0.0, anticipate: float = 0.0, track: float = 0.0, margin: float = 0.0,
                 gate_width: float = 0.1, tangent_floor: float = 0.25, slide: bool = False, velocity_limits=True,
                 solver: str = "daqp", compile: bool = False):
        if schedule not in DEFAULTS:
            raise ValueError(f"schedule must be one of {tuple(DEFAULTS)}, got {schedule!r}")
        if pullback not in PULLBACKS:
            raise ValueError(f"pullback must be one of {PULLBACKS}, got {pullback!r}")
        if pullback == "full" and directional:
            raise ValueError("pullback='full' adds metric-only tangent rows, which have no approach to gate: not with directional=True")
        defaults = PULLBACK_DEFAULTS[schedule]
        beta_ws = float(defaults["beta"] if beta is None else beta)
        full = pullback == "full"
        constraints = RobotConstraints(robot, fields, points=points, inflate=inflate, nearest=nearest, limits=limits,
                                       identity=1.0 + beta_ws if full else None)
        pairs, tangents = constraints.num_pairs_rows, constraints.num_tangent_rows
        joints = constraints.num_components - pairs - tangents

        def per_row(workspace, tangent, limit):
            return torch.tensor([float(workspace)] * pairs + [float(tangent)] * tangents + [float(limit)] * joints, dtype=torch.float64)

        ws_kappa = PULLBACK_DEFAULTS["kappa"] if kappa is None else kappa
        ws_alpha = defaults["alpha"] if alpha is None else alpha
        super().__init__(
            constraints,
            kappa=per_row(ws_kappa, ws_kappa, PULLBACK_DEFAULTS["limit_kappa"] if limit_kappa is None else limit_kappa),
            alpha=per_row(ws_alpha, 0.0, defaults["alpha"] if limit_alpha is None else limit_alpha),
            beta=per_row(0.0 if full else beta_ws, 0.0, defaults["beta"] if limit_beta is None else limit_beta),
            schedule=schedule, directional=directional, margin=margin, gate_width=gate_width,
            tangent_floor=tangent_floor, slide=slide, velocity_limits=joint_speeds(robot, velocity_limits), solver=solver,
            compile=compile,
        )
        self.robot = robot
        if not escape >= 0.0:
            raise ValueError(f"escape must be >= 0, got {escape}")
        if escape and points == "ee":
            raise ValueError("escape moves the body in the end-effector's null space: not with points='ee'")
        if not anticipate >= 0.0:
            raise ValueError(f"anticipate must be >= 0, got {anticipate}")
        if anticipate and not escape:
            raise ValueError("anticipate starts the null-space escape earlier: it needs escape > 0")
        if not 0.0 <= track <= 1.0:
            raise ValueError(f"track must be in [0, 1], got {track}")
        if track and points == "ee":
            raise ValueError("track moves the body to keep the end-effector's velocity: not with points='ee'")
        self.escape = float(escape)
        self.anticipate = float(anticipate)
        self.track = float(track)
        self.num_pair_rows = pairs

    def _velocity_t(self, xt: torch.Tensor, vt: torch.Tensor, rows, terms, gate, rho, c) -> torch.Tensor:
        """Batch last: q̇ = M⁻¹ (v + the null-space escape + the hand tracking) (Q, B) at the rows' gains."""
        if not ((self.escape or self.track) and self.num_pair_rows):
            return self._solve(vt, rows.n, rho, c)
        _, jac = self.robot.ee_point_and_jacobian(xt.T)  # (B, 3, Q)
        policy_v = vt
        if self.escape:
            pairs = self.num_pair_rows
            blocked = rho[:pairs]
            if self.anticipate:  # the escape while a link approaches, before the metric brakes it
                near = terms.influence[:pairs]
                blocked = torch.maximum(blocked, self.anticipate * (near if gate is None else near * gate[:pairs]))
            vt = vt + self._escape_t(vt, jac, rows.n[:pairs], blocked)
            if self.directional:
                rho, c = self._gains_t(terms, self._gate(rows, vt))
        if self.track:
            vt = vt + self._track_t(policy_v, vt, jac, rows.n, rho, c)
            if self.directional:
                rho, c = self._gains_t(terms, self._gate(rows, vt))
        return self._solve(vt, rows.n, rho, c)

    def _slide_weight_t(self, xt: torch.Tensor) -> torch.Tensor:
        """W = J_eeᵀ J_ee + ε I (B, Q, Q): the slide takes the approach out where it moves the hand least (the
        plain tangent step moves it by −(m·q̇) J_ee m, which took the hand off the hammer's nail)."""
        _, jac = self.robot.ee_point_and_jacobian(xt.T)  # (B, 3, Q)
        eye = torch.eye(jac.shape[-1], dtype=jac.dtype, device=jac.device)
        return jac.mT @ jac + SLIDE_DAMPING**2 * eye

    def _escape_t(self, vt: torch.Tensor, jac: torch.Tensor, m: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
        """γ ‖v‖ ρ_max N_ee p̂ (Q, B) from v (Q, B), the end-effector Jacobian (B, 3, Q), the pair rows' normals m (P, Q, B)
        and blocking ρ (P, B)."""
        push = (rho[:, None] * m).sum(0)  # (Q, B)
        size = push.norm(dim=0)
        pinv = damped_pseudo_inverse(jac, ESCAPE_DAMPING)  # (B, Q, 3)
        p = (push / size.clamp_min(torch.finfo(vt.dtype).tiny)).T[..., None]  # (B, Q, 1)
        null = (p - pinv @ (jac @ p))[..., 0].T  # (Q, B)
        scale = self.escape * vt.norm(dim=0) * rho.amax(0) * (size > 0)
        return scale * null

    def _track_t(self, v: torch.Tensor, nominal: torch.Tensor, jac: torch.Tensor, n: torch.Tensor, rho: torch.Tensor,
                 c: torch.Tensor) -> torch.Tensor:
        """e = Aᵀ (A Aᵀ + λ² I)⁻¹ τ J (v − M⁻¹ v'), ‖e‖ <= ‖v‖ (Q, B): v the policy's velocity, v' the nominal so far
        (Q, B), J (B, 3, Q), the metric's rows n (R, Q, B), ρ (R, B), c (B); A = J M⁻¹, Aᵀ = M⁻¹ Jᵀ (M symmetric)."""
        columns = torch.cat([jac.permute(2, 1, 0), nominal[:, None]], dim=1)  # [Jᵀ | v'] per sample, (Q, 4, B)
        solved = self._solve(columns, n, rho, c)  # M⁻¹ [Jᵀ | v'], one solve
        a_t = solved[:, :3]  # (Q, 3, B)
        lost = self.track * torch.einsum("bjq,qb->bj", jac, v - solved[:, 3])  # (B, 3)
        eye = torch.eye(3, dtype=v.dtype, device=v.device)
        y = torch.linalg.solve(torch.einsum("qib,qjb->bij", a_t, a_t) + ESCAPE_DAMPING**2 * eye, lost)  # (B, 3)
        e = torch.einsum("qjb,bj->qb", a_t, y)
        size = e.norm(dim=0)
        return e * (v.norm(dim=0) / size.clamp_min(torch.finfo(v.dtype).tiny)).clamp(max=1.0)


def joint_speeds(robot: Robot, velocity_limits) -> torch.Tensor | None:
    """The joint speed box of ``PullbackCASF(velocity_limits=...)``: True the robot's (None if none is finite), False/None none."""
    if velocity_limits is True:
        limits = robot.velocity_limits
        return limits.clamp(max=UNLIMITED_SPEED) if bool(limits.isfinite().any()) else None
    if velocity_limits is False or velocity_limits is None:
        return None
    return velocity_limits
