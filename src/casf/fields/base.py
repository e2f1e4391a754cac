"""The distance-field interface every constraint of casf implements.

Convention: a field d maps points x of shape (..., D) to signed distances of
shape (...), positive where feasible and negative in violation; its gradient
has shape (..., D). A field may hold K *components* (K spheres, the 2D faces of
a box one must stay inside): ``field(x)`` is then the distance to the nearest
one, while the constraint handlers see each component as a constraint k of its
own through :meth:`DistanceField.components`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from casf.checks import check_points


class ConstraintRows(NamedTuple):
    """Constraints as the shapers see them, batch last: R rows over B samples in a D-dimensional space.

    - ``d`` (R, B): distances, positive where feasible;
    - ``n`` (R, D, B): unit normals, the direction of ∇d;
    - ``rate`` (R, B) or None (= 1): ‖∇d‖, so that ḋ = rate · n·ẋ (pulled-back rows);
    - ``curvature`` (R, B) or None (= 0): c with d(x + h u) >= d + h ∇d·u − c h² ‖u‖₁² along any step;
    - ``checked`` (C, B) or None: the distances that must be re-evaluated at the end of a step
      (non-convex components; every body point of a robot), by the set's ``checked_t``;
    - ``far`` (2, B) or None: a distance and a speed-per-‖u‖₁ bound covering constraints that are not
      rows (a robot's pairs beyond its nearest): h <= θ d / (L ‖u‖₁ + L ‖u‖₁² h) keeps them;
    - ``extra`` (R, B) or None: a constant stiffness e added to the row's scheduled one (the metric
      term becomes w (α + e) rate² n nᵀ): the pulled-back identity of the paper's J_iᵀ M_x,i J_i;
    - ``tangent`` (R,) bool or None: rows that only add metric (tangent directions of a pulled-back
      identity), not constraints: no step bound, no approach gate;
    - ``drift`` (R, B) or None (= 0): ∂d/∂t at fixed x, the part of ḋ = rate · n·ẋ + ∂d/∂t that a moving
      constraint adds (negative where it approaches), per unit of the handler's time;
    - ``sweep`` (2, R, B) or None: a rotating constraint's second-order terms (s₀, s₁): along a step of length h,
      d(x + h u) at the constraint's pose after h is >= d + h (∇d·u + ∂d/∂t) − h² (s₀ + s₁ ‖u‖₁) (on top of the
      curvature term);
    - ``far_motion`` (2, B) or None: (W, s₁) for the pairs behind ``far``: their constraints' frames move any point
      near them by at most h W + h² s₁ ‖u‖₁ over a step.
    """

    d: Tensor
    n: Tensor
    rate: Tensor | None = None
    curvature: Tensor | None = None
    checked: Tensor | None = None
    far: Tensor | None = None
    extra: Tensor | None = None
    tangent: Tensor | None = None
    drift: Tensor | None = None
    sweep: Tensor | None = None
    far_motion: Tensor | None = None

    def less(self, margin: float) -> ConstraintRows:
        """The rows with every distance (rows, checked, far) reduced by ``margin``: a clearance to keep."""
        if not margin:
            return self
        far = None if self.far is None else torch.stack([self.far[0] - margin, self.far[1]])
        checked = None if self.checked is None else self.checked - margin
        return self._replace(d=self.d - margin, checked=checked, far=far)

    def in_time_unit(self, seconds: float) -> ConstraintRows:
        """The rows for a handler whose time unit is ``seconds`` (its dt and velocities per that unit; the fields'
        motion is per second): drift and W scale by it, the second-order terms s₀ by its square and s₁ by it."""
        if seconds == 1.0 or (self.drift is None and self.far_motion is None):
            return self
        sweep = None if self.sweep is None else self.sweep * torch.tensor([seconds**2, seconds], dtype=self.sweep.dtype,
                                                                          device=self.sweep.device)[:, None, None]
        return self._replace(drift=None if self.drift is None else self.drift * seconds, sweep=sweep,
                             far_motion=None if self.far_motion is None else self.far_motion * seconds)


class Motion(NamedTuple):
    """How a field's components move at the points it is asked about, batch last, each (K, C):

    - ``drift``: ∂d/∂t at fixed x (−∇d · u(x), u the frame's velocity at x; −U‖∇d‖ for a speed bound U);
    - ``speed``: W >= ‖u‖ at x, so the frame moves x's preimage by at most h W over a step of length h;
    - ``spin``: ‖ω‖, and ``sweep``: ‖ω‖ (‖ω‖ ‖x − p‖ / 2 + ‖v‖), the rotation's second-order terms.
    """

    drift: Tensor
    speed: Tensor
    spin: Tensor
    sweep: Tensor


class DistanceField(nn.Module):
    """Base class: subclasses implement ``_distance`` and, where they can, analytic gradients.

    Subclasses override

    - ``_distance(x) -> (...)``: the signed distance (required unless
      ``_components`` is given, whose minimum is then the distance);
    - ``_distance_and_gradient(x) -> ((...), (..., D))``: analytic gradient
      (default: autograd through ``_distance``);
    - ``_components(x) -> ((..., K), (..., K, D))``: the per-component
      distances and gradients (default: the field itself, K = 1).

    The public methods validate ``x`` (shape (..., D), finite) and return
    tensors of the dtype and device of ``x``.

    ``unit_gradient`` says whether ‖∇d‖ = 1 holds exactly (exact SDFs); handlers
    normalise the gradients of fields where it does not.

    ``convex`` says whether each component's distance is a convex function of x (the exact
    signed distance of a convex set, or an affine function), so that d(x + h u) >= d(x) + h ∇d(x)·u
    for every step h u — with ∇d any subgradient, including the fallbacks on medial axes. The
    barrier's Euler step bound relies on it; steps against non-convex fields are checked
    at their end instead (:meth:`casf.CASF.euler_step`). With K > 1 components (several shapes,
    a box's faces) d itself, their minimum, is not convex: :meth:`distance_is_convex` says which.
    """

    unit_gradient: bool = False
    convex: bool = False
    moves: bool = False  # a field in motion (:class:`casf.fields.Moving`): its components also have a :class:`Motion`

    def __init__(self, dim: int):
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        self.dim = int(dim)

    @property
    def num_components(self) -> int:
        """K, the number of constraints the handlers see in this field."""
        return 1

    def component_convexity(self) -> list[bool]:
        """Per component (K entries): is its distance a convex function of x?"""
        return [self.convex] * self.num_components

    def distance_is_convex(self) -> bool:
        """Is d itself (not only each component) a convex function of x? One convex component."""
        return self.num_components == 1 and self.component_convexity() == [True]

    def forward(self, x: Tensor) -> Tensor:
        """Signed distance d(x), shape x.shape[:-1]."""
        check_points(x, self.dim)
        return self._distance(x)

    def gradient(self, x: Tensor) -> Tensor:
        """Gradient of the signed distance, shape x.shape; a deterministic unit vector where undefined."""
        check_points(x, self.dim)
        return self._distance_and_gradient(x)[1]

    def distance_and_gradient(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(d, ∇d) in one pass: shapes (...) and (..., D)."""
        check_points(x, self.dim)
        return self._distance_and_gradient(x)

    def components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Per-component distances (..., K) and gradients (..., K, D)."""
        check_points(x, self.dim)
        return self._components(x)

    # ---- overridable kernels (no input checks) ----
    def _distance(self, x: Tensor) -> Tensor:
        return self._components(x)[0].amin(dim=-1)

    def _distance_and_gradient(self, x: Tensor) -> tuple[Tensor, Tensor]:
        if type(self)._components is not DistanceField._components:
            d, g = self._components(x)
            return nearest_component(d, g)
        return autograd_distance_and_gradient(self._distance, x)

    def _components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        d, g = self._distance_and_gradient(x)
        return d.unsqueeze(-1), g.unsqueeze(-2)

    def _components_t(self, xt: Tensor) -> tuple[Tensor, Tensor]:
        """Batch-last components for the shaping kernels: xt (D, B) -> d (K, B), ∇d (K, D, B).

        Default: the batch-first kernel, transposed. Fields on hot paths override it.
        """
        d, g = self._components(xt.T)
        return d.T, g.permute(1, 2, 0)


def nearest_component(d: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
    """The minimum over components: d (..., K), g (..., K, D) -> (...), (..., D)."""
    d_min, k = d.min(dim=-1, keepdim=True)
    g_min = torch.take_along_dim(g, k.unsqueeze(-1), dim=-2).squeeze(-2)
    return d_min.squeeze(-1), g_min


def autograd_distance_and_gradient(distance, x: Tensor) -> tuple[Tensor, Tensor]:
    """(d(x), ∇d(x)) by autograd, without keeping a graph: for fields with no analytic gradient."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        d = distance(xg)
        (g,) = torch.autograd.grad(d.sum(), xg)
    return d.detach(), g


def unit_or_fallback(v: Tensor, fallback: Tensor | None = None, dim: int = -1) -> tuple[Tensor, Tensor]:
    """v / ‖v‖ along axis ``dim``, and ‖v‖; ``fallback`` (a broadcastable unit vector, None: e_0) where ‖v‖ is 0.

    Arithmetic rather than boolean masking (boolean kernels, and ``vector_norm`` over a
    non-last axis, are one to three orders of magnitude slower on CPU): below τ = √tiny
    the norm is τ and the direction blends to ``fallback``, exactly ``fallback`` at v = 0.
    Neither the value nor its autograd gradient is NaN.
    """
    square = (v * v).sum(dim, keepdim=True)
    tau2 = torch.finfo(v.dtype).tiny
    norm = square.clamp_min(tau2).sqrt()
    degenerate = (1.0 - square / tau2).clamp_min(0.0)  # 1 at v = 0, 0 for ‖v‖ >= τ
    unit = v / norm
    if fallback is None:
        unit.narrow(dim, 0, 1).add_(degenerate)
    else:
        unit = unit + degenerate * fallback.to(v)
    return unit, (norm * (1.0 - degenerate)).squeeze(dim)


def perpendicular_unit(axis: Tensor) -> Tensor:
    """A deterministic unit vector orthogonal to each unit ``axis`` (..., D), D >= 2.

    Gram–Schmidt of the coordinate axis least aligned with ``axis``.
    """
    k = axis.abs().argmin(dim=-1, keepdim=True)
    e = torch.zeros_like(axis).scatter_(-1, k, 1.0)
    p = e - (e * axis).sum(-1, keepdim=True) * axis
    return p / torch.linalg.vector_norm(p, dim=-1, keepdim=True)
