"""CASF: the velocity is reshaped by the inverse of a distance-induced metric, ṽ = M(x)⁻¹ v."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from casf.checks import as_parameter, check_points, check_same_shape, require_positive
from casf.fields import DistanceField
from casf.handler import ConstraintHandler
from casf.shaping.metric import apply_inverse_metric, dense_metric
from casf.shaping.schedules import SCHEDULES, approach_gate, barrier_step_bound, gaussian_influence, normal_stiffness_ratio

DEFAULTS = {"paper": {"alpha": 20.0, "beta": 0.0}, "barrier": {"alpha": 0.1, "beta": -0.5}}


class CASF(ConstraintHandler):
    """Constraint-aware shaping: ṽ = M(x)⁻¹ v with

        M(x) = I + Σ_k w_k(d_k) [α_k(d_k) n_k n_kᵀ + β_k (I − n_k n_kᵀ)],

    d_k the distance to constraint k, n_k its unit normal, w_k = exp(−κ_k d_k²)
    (1 inside), and the schedule of α:

    - ``"paper"``: constant α (default 20). Slows motion into a constraint
      (normal eigenvalue 1 + wα) but cannot stop it: no guarantee.
    - ``"barrier"``: α(d) = α0 / d (``alpha`` is α0, default 0.1), infinite on
      the boundary and inside. **Guarantee**: the shaped normal speed is
      |ṽ·n| <= |v·n| d / (d + w α0), so in continuous time d decays at most
      exponentially and the set {d >= 0} is forward-invariant. For an Euler
      step x⁺ = x + Δt ṽ and one convex constraint (distance convex, e.g. a
      sphere, box, capsule, cylinder, half-space), d(x⁺) > 0 whenever
      d(x) > 0 and Δt ‖v‖ < h* = min_d (d + α0 e^{−κd²}) — see
      :attr:`euler_step_bound` (h* = α0 when α0 √(2κ/e) <= 1). Computed in the
      compliance form (ρ below), exact at d = 0: no clamp, no creep.

    β < 0 (the barrier default, −0.5) *compresses* the tangential directions: the
    tangential eigenvalue 1 + wβ < 1 speeds motion along the surface, which is
    what makes the flow go around an obstacle instead of stalling in front of
    it. β > −1 keeps M positive definite; with several constraints
    c = 1 + Σ_k w_k β_k is floored at ``tangent_floor``. The normal stiffness
    is max(α, β) (the normal direction is never softer than the tangent ones).

    ``directional=True`` (beyond the paper): each constraint's term is gated
    by g(s_k), s_k = −(n_k·v)/‖v‖ the cosine of the approach angle
    (:func:`approach_gate`): velocities moving away from or along a constraint
    are returned unchanged by it; the barrier guarantee still holds.

    Args:
        fields: one distance field or a list; every component is a constraint.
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
        kappa=20.0,
        alpha=None,
        beta=None,
        schedule: str = "paper",
        directional: bool = False,
        *,
        margin: float = 0.0,
        gate_width: float = 0.1,
        tangent_floor: float = 0.25,
        compile: bool = False,
    ):
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        super().__init__(fields)
        self.schedule = schedule
        self.directional = bool(directional)
        if not 0.0 < gate_width <= 1.0:
            raise ValueError(f"gate_width must be in (0, 1], got {gate_width}")
        if not 0.0 < tangent_floor <= 1.0:
            raise ValueError(f"tangent_floor must be in (0, 1], got {tangent_floor}")
        if not margin >= 0.0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        self.margin = float(margin)
        self.gate_width = float(gate_width)
        self.tangent_floor = float(tangent_floor)
        defaults = DEFAULTS[schedule]
        k = self.constraints.num_components
        self._front = torch.compile(self._front_t, dynamic=True) if compile else self._front_t
        self._solve = torch.compile(apply_inverse_metric, dynamic=True) if compile else apply_inverse_metric
        self.register_buffer("kappa", self._per_constraint(kappa, "kappa", k))
        self.register_buffer("alpha", self._per_constraint(defaults["alpha"] if alpha is None else alpha, "alpha", k))
        self.register_buffer("beta", self._per_constraint(defaults["beta"] if beta is None else beta, "beta", k))
        require_positive(self.kappa, "kappa")
        require_positive(self.alpha, "alpha", allow_zero=schedule == "paper")
        if (self.beta <= -1.0).any():
            raise ValueError(f"beta must be > -1 (M positive definite), got {self.beta.tolist()}")

    @staticmethod
    def _per_constraint(value, name: str, k: int) -> Tensor:
        t = as_parameter(value, name, ndim=(0, 1))
        if t.ndim == 1 and t.shape[0] != k:
            raise ValueError(f"{name} must be a scalar or have one entry per constraint ({k}), got {t.shape[0]}")
        return t.expand(k).clone()

    @property
    def euler_step_bound(self) -> float:
        """h*: Euler steps with Δt·‖v‖ < h* never cross a convex constraint (barrier only; inf for "paper")."""
        if self.schedule != "barrier":
            return float("inf")
        return min(barrier_step_bound(a, k) for a, k in zip(self.alpha.tolist(), self.kappa.tolist()))

    def gains(self, x: Tensor, v: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(d, n, ρ, c), batch first: distances (..., K) less the margin, unit normals (..., K, D),
        blocking ρ_k ∈ [0, 1] (..., K) and c (...).

        ρ_k = g_k / (1 + g_k), g_k = w_k (α_k − β_k)⁺ / c; ρ = 1 means motion along −n_k is stopped.
        ``v`` is required in directional mode.
        """
        check_points(x, self.dim, "x")
        if v is not None:
            check_same_shape(x, v)
        elif self.directional:
            raise ValueError("directional CASF needs the velocity v: call metric(x, v) or gains(x, v)")
        xt, vt = _batch_last(x), None if v is None else _batch_last(v)
        d, n = self.constraints.transposed(xt)
        rho, c = self._gains_t(d, n, vt)
        batch = x.shape[:-1]
        return (
            (d - self.margin).T.reshape(*batch, -1),
            n.permute(2, 0, 1).reshape(*batch, *n.shape[:2]),
            rho.T.reshape(*batch, -1),
            c.reshape(batch),
        )

    def max_euler_step(self, x: Tensor, v: Tensor) -> Tensor:
        """Per sample, the largest Euler step Δt that provably keeps every convex constraint (barrier schedule).

        Δt* = min over approaching constraints (v·n_k < 0) of (d_k + w_k α0_k) / |v·n_k|, from
        d⁺ >= d − Δt |v·n| d / (d + w α0) > 0 (the shaped normal speed is at most |v·n| d / (d + w α0));
        w includes the approach gate in directional mode. +inf where nothing approaches, and
        everywhere for the paper schedule (no guarantee). Shapes (..., D) -> (...).
        """
        check_points(x, self.dim, "x")
        check_same_shape(x, v)
        if self.schedule != "barrier":
            return torch.full(x.shape[:-1], float("inf"), dtype=x.dtype, device=x.device)
        vt = _batch_last(v)
        d, n = self.constraints.transposed(_batch_last(x))
        d = d - self.margin
        w = self._influence_t(d, n, vt)
        approach = (-(n * vt).sum(1)).clamp_min(0.0)  # (K, B)
        room = d.clamp_min(0.0) + w * self.alpha.to(d)[:, None]
        return (room / approach).amin(0).reshape(x.shape[:-1])

    def metric(self, x: Tensor, v: Tensor | None = None) -> Tensor:
        """M(x) of shape (..., D, D) (directional mode: M(x, v)); blocked constraints get stiffness 1/eps."""
        _, n, rho, c = self.gains(x, v)
        return dense_metric(n, rho, c)

    def _gains_t(self, d: Tensor, n: Tensor, v: Tensor | None) -> tuple[Tensor, Tensor]:
        """Batch last: d (K, B), n (K, D, B), v (D, B) -> ρ (K, B), c (B)."""
        if self.margin:
            d = d - self.margin
        alpha, beta = self.alpha.to(d)[:, None], self.beta.to(d)[:, None]  # (K, 1)
        w = self._influence_t(d, n, v)
        c = (1.0 + (w * beta).sum(0)).clamp_min(self.tangent_floor)
        p, q = normal_stiffness_ratio(d, alpha, self.schedule)
        excess = w * (p - beta * q).clamp_min(0.0)  # w (α − β)⁺ q
        rho = excess / (excess + c * q).clamp_min(torch.finfo(d.dtype).tiny)
        return rho, c

    def _influence_t(self, d: Tensor, n: Tensor, v: Tensor | None) -> Tensor:
        """w_k (K, B): the Gaussian influence, times the approach gate in directional mode."""
        w = gaussian_influence(d, self.kappa.to(d)[:, None])
        if self.directional:
            speed = (v * v).sum(0).clamp_min(torch.finfo(v.dtype).tiny).sqrt()
            w = w * approach_gate(-(n * v).sum(1) / speed, self.gate_width)
        return w

    def _front_t(self, xt: Tensor, vt: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Batch last: xt, vt (D, B) -> normals (K, D, B), ρ (K, B), c (B)."""
        d, n = self.constraints.transposed(xt)
        rho, c = self._gains_t(d, n, vt)
        return n, rho, c

    def _shape(self, x: Tensor, v: Tensor) -> Tensor:
        vt = _batch_last(v)
        n, rho, c = self._front(_batch_last(x), vt)
        return self._solve(vt, n, rho, c).T.reshape(x.shape)


def _batch_last(x: Tensor) -> Tensor:
    """(..., D) -> (D, B), contiguous."""
    return x.reshape(-1, x.shape[-1]).T.contiguous()
