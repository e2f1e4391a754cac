"""Exact signed distances to analytic obstacles: sphere, box, cylinder, capsule, half-space.

Every primitive holds K >= 1 shapes of one kind (parameters with a leading K
axis), so that K spheres are one batched evaluation, not K. Distances are
positive outside the shape (feasible) and negative inside. Gradients are
analytic; on the medial axis (where the gradient is undefined) they are a
deterministic unit vector, never NaN.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import Tensor

from casf.checks import as_parameter, per_entry, require_positive
from casf.fields.base import DistanceField, perpendicular_unit, unit_or_fallback


class Primitive(DistanceField):
    """K shapes of one kind; parameters are float64 buffers with a leading K axis.

    Subclasses list their buffer names in ``params``; shapes of one class concatenate
    into one field with :func:`concatenate` (that is how a list of spheres is
    evaluated in one pass).
    """

    params: tuple[str, ...] = ()
    # how each parameter moves with the shapes' frame x -> R x + p: "point" (R c + p), "direction" (R a), "frame"
    # (R M, a rotation), "size" (unchanged); a class whose parameters move otherwise overrides :meth:`moved`
    motion: dict[str, str] = {}
    unit_gradient = True
    convex = True  # exact SDFs of convex shapes (and affine half-spaces)

    def moved(self, rotation: Tensor | None, offset: Tensor) -> Primitive:
        """The same shapes carried by the rigid motion x -> R x + p (rotation (D, D) or None for I, offset (D,)), as a new
        primitive of this class: where a :class:`casf.Moving` frame has them now, evaluated without moving the points."""
        moved = {}
        for name in self.params:
            value, kind = getattr(self, name), self.motion[name]
            if kind == "point":
                value = (value if rotation is None else value @ rotation.mT) + offset
            elif kind == "direction" and rotation is not None:
                value = value @ rotation.mT
            elif kind == "frame" and rotation is not None:
                value = rotation @ value
            moved[name] = value
        return _primitive_like(self, moved)

    def _set_params(self, **tensors: Tensor) -> None:
        counts = {name: t.shape[0] for name, t in tensors.items()}
        if len(set(counts.values())) != 1:
            raise ValueError(f"{type(self).__name__}: parameters disagree on the number of shapes: {counts}")
        for name, t in tensors.items():
            self.register_buffer(name, t)

    @property
    def num_components(self) -> int:
        return getattr(self, self.params[0]).shape[0]

    def _p(self, name: str, like: Tensor) -> Tensor:
        return getattr(self, name).to(dtype=like.dtype, device=like.device)


def concatenate(fields: Sequence[Primitive]) -> Primitive:
    """One field holding the shapes of several fields of the same class and dimension, in order."""
    cls = type(fields[0])
    if any(type(f) is not cls or f.dim != fields[0].dim for f in fields):
        raise ValueError("concatenate needs fields of one class and one dimension")
    return _primitive_like(fields[0], {name: torch.cat([getattr(f, name) for f in fields]) for name in cls.params})


def _primitive_like(field: Primitive, params: dict[str, Tensor]) -> Primitive:
    """A primitive of ``field``'s class and dimension with these parameters (already checked): a shallow copy with its own
    buffers, made per control tick for fields in motion, so no module is constructed (which costs ~20x as much)."""
    counts = {name: t.shape[0] for name, t in params.items()}
    if len(set(counts.values())) != 1:
        raise ValueError(f"{type(field).__name__}: parameters disagree on the number of shapes: {counts}")
    made = copy.copy(field)
    made._buffers = {**field._buffers, **params}
    return made


def _points(value, name: str, count: int | None = None) -> Tensor:
    """A (K, D) parameter from (D,) or (K, D); with ``count``, (D,) is repeated K times."""
    t = as_parameter(value, name, ndim=(1, 2))
    t = t.unsqueeze(0) if t.ndim == 1 else t
    if count is None:
        return t
    if t.shape[0] not in (1, count):
        raise ValueError(f"{name} must have shape (D,) or ({count}, D), got {tuple(t.shape)}")
    return t.expand(count, t.shape[-1]).clone()


def _unit_rows(value, name: str, count: int | None = None) -> Tensor:
    t = _points(value, name, count)
    norm = torch.linalg.vector_norm(t, dim=-1, keepdim=True)
    if (norm <= 1e-12).any():
        raise ValueError(f"{name} must be a non-zero vector, got {t.tolist()}")
    return t / norm


class Sphere(Primitive):
    """d(x) = ‖x − c‖ − r: a circle in 2-D, a ball in 3-D, any D.

    Args:
        center: (D,) or (K, D) for K spheres.
        radius: scalar or (K,), >= 0.

    Example:
        >>> s = Sphere([0.0, 0.0], 0.5)
        >>> s(torch.tensor([[1.0, 0.0]]))
        tensor([0.5000])
    """

    params = ("center", "radius")
    motion = {"center": "point", "radius": "size"}

    def __init__(self, center, radius):
        center = _points(center, "center")
        super().__init__(center.shape[-1])
        radius = per_entry(radius, "radius", center.shape[0], "shape")
        require_positive(radius, "radius", allow_zero=True)
        self._set_params(center=center, radius=radius)

    def _components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        diff = x.unsqueeze(-2) - self._p("center", x)  # (..., K, D)
        n, dist = unit_or_fallback(diff)
        return dist - self._p("radius", x), n

    def _components_t(self, xt: Tensor) -> tuple[Tensor, Tensor]:
        diff = xt.unsqueeze(0) - self._p("center", xt).unsqueeze(-1)  # (K, D, B)
        n, dist = unit_or_fallback(diff, dim=1)
        return dist - self._p("radius", xt).unsqueeze(-1), n


def box_distance(p: Tensor, half: Tensor, dim: int = -1) -> tuple[Tensor, Tensor]:
    """Exact SDF of the box |p_i| <= h_i in its own frame, and its gradient there.

    d = ‖max(q, 0)‖ + min(max_i q_i, 0), q = |p| − h. Outside, ∇d = sign(p) ⊙ q⁺/‖q⁺‖;
    inside, ∇d = sign(p_i) e_i for the face i = argmax q (first index on ties, sign(0) = +1).

    Shapes: p (..., D) with the coordinates along ``dim``, half broadcastable to p; returns
    the distance without that axis and the gradient shaped like p.
    """
    sign = (2.0 * p.sign() + 1.0).sign()  # sign with sign(0) = +1
    q = p.abs() - half
    q_max, face = q.max(dim=dim, keepdim=True)
    inside_dir = torch.zeros_like(q).scatter_(dim, face, 1.0)
    direction, out_norm = unit_or_fallback(q.clamp_min(0.0), inside_dir, dim=dim)  # inside_dir where q <= 0
    return out_norm + q_max.squeeze(dim).clamp_max(0.0), sign * direction


class Box(Primitive):
    """A solid box with centre c, half extents h and orientation R (columns = box axes).

    d(x) = box_distance(Rᵀ(x − c), h). Any dimension D.

    Args:
        center: (D,) or (K, D). half_extents: (D,) or (K, D), > 0.
        rotation: None (axis-aligned), (D, D) or (K, D, D) orthonormal.
    """

    params = ("center", "half_extents", "rotation")
    motion = {"center": "point", "half_extents": "size", "rotation": "frame"}

    def __init__(self, center, half_extents, rotation=None):
        center = _points(center, "center")
        super().__init__(center.shape[-1])
        k, dim = center.shape
        half = _points(half_extents, "half_extents", k)
        if half.shape[-1] != dim:
            raise ValueError(f"half_extents must have {dim} entries per box, got shape {tuple(half.shape)}")
        require_positive(half, "half_extents")
        if rotation is None:
            rotation = torch.eye(dim, dtype=torch.float64).expand(k, dim, dim).clone()
        else:
            rotation = as_parameter(rotation, "rotation", ndim=(2, 3))
            rotation = rotation.expand(k, dim, dim).clone() if rotation.ndim == 2 else rotation
            if rotation.shape != (k, dim, dim):
                raise ValueError(f"rotation must have shape ({dim}, {dim}) or ({k}, {dim}, {dim}), got {tuple(rotation.shape)}")
            err = (rotation.mT @ rotation - torch.eye(dim, dtype=torch.float64)).abs().max()
            if err > 1e-6:
                raise ValueError(f"rotation must be orthonormal (RᵀR = I), off by {err:.2e}")
        self._set_params(center=center, half_extents=half, rotation=rotation)

    def _components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        rot = self._p("rotation", x)  # (K, D, D)
        diff = x.unsqueeze(-2) - self._p("center", x)  # (..., K, D)
        local = (diff.unsqueeze(-2) @ rot).squeeze(-2)  # Rᵀ(x − c), (..., K, D)
        d, g_local = box_distance(local, self._p("half_extents", x))
        return d, (rot @ g_local.unsqueeze(-1)).squeeze(-1)

    def _components_t(self, xt: Tensor) -> tuple[Tensor, Tensor]:
        rot = self._p("rotation", xt).unsqueeze(-1)  # (K, D, D, 1); elementwise: tiny batched matmuls are slow on CPU
        diff = xt.unsqueeze(0) - self._p("center", xt).unsqueeze(-1)  # (K, D, B)
        local = (rot * diff.unsqueeze(2)).sum(1)  # Rᵀ(x − c): Σ_j R_ji diff_j, (K, D, B)
        d, g_local = box_distance(local, self._p("half_extents", xt).unsqueeze(-1), dim=1)
        return d, (rot * g_local.unsqueeze(1)).sum(2)  # R g: Σ_i R_ji g_i


class Cylinder(Primitive):
    """A finite solid cylinder: axis through ``center`` along ``axis``, radius r, half height H.

    With h = (x − c)·a and ρ = ‖(x − c) − h a‖, d is the 2-D box distance of (ρ, h)
    with half extents (r, H). Any D >= 2 (in D > 3 the "radial" part is (D−1)-dimensional).
    """

    params = ("center", "axis", "radius", "half_height")
    motion = {"center": "point", "axis": "direction", "radius": "size", "half_height": "size"}

    def __init__(self, center, axis, radius, half_height):
        center = _points(center, "center")
        super().__init__(center.shape[-1])
        if self.dim < 2:
            raise ValueError(f"Cylinder needs D >= 2, got center of shape {tuple(center.shape)}")
        k = center.shape[0]
        axis = _unit_rows(axis, "axis", k)
        if axis.shape[-1] != self.dim:
            raise ValueError(f"axis must have {self.dim} entries, got shape {tuple(axis.shape)}")
        radius = per_entry(radius, "radius", k, "shape")
        half_height = per_entry(half_height, "half_height", k, "shape")
        require_positive(radius, "radius")
        require_positive(half_height, "half_height")
        self._set_params(center=center, axis=axis, radius=radius, half_height=half_height)

    def _components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        axis = self._p("axis", x)  # (K, D)
        diff = x.unsqueeze(-2) - self._p("center", x)  # (..., K, D)
        h = (diff * axis).sum(-1)  # (..., K)
        radial, rho = unit_or_fallback(diff - h.unsqueeze(-1) * axis, perpendicular_unit(axis))
        local = torch.stack([rho, h], dim=-1)
        half = torch.stack([self._p("radius", x), self._p("half_height", x)], dim=-1)
        d, g_local = box_distance(local, half)
        return d, g_local[..., :1] * radial + g_local[..., 1:] * axis

    def _components_t(self, xt: Tensor) -> tuple[Tensor, Tensor]:
        axis = self._p("axis", xt).unsqueeze(-1)  # (K, D, 1)
        diff = xt.unsqueeze(0) - self._p("center", xt).unsqueeze(-1)  # (K, D, B)
        h = (diff * axis).sum(1, keepdim=True)  # (K, 1, B)
        radial, rho = unit_or_fallback(diff - h * axis, perpendicular_unit(axis.squeeze(-1)).unsqueeze(-1), dim=1)
        half = torch.stack([self._p("radius", xt), self._p("half_height", xt)], dim=-1).unsqueeze(-1)  # (K, 2, 1)
        d, g_local = box_distance(torch.cat([rho.unsqueeze(1), h], dim=1), half, dim=1)
        return d, g_local[:, :1] * radial + g_local[:, 1:] * axis


class Capsule(Primitive):
    """The set within ``radius`` of the segment [a, b]: d(x) = ‖x − p(x)‖ − r, p(x) the closest segment point."""

    params = ("a", "b", "radius")
    motion = {"a": "point", "b": "point", "radius": "size"}

    def __init__(self, a, b, radius):
        a, b = _points(a, "a"), _points(b, "b")
        if a.shape != b.shape:
            raise ValueError(f"a and b must have the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")
        super().__init__(a.shape[-1])
        if (torch.linalg.vector_norm(b - a, dim=-1) <= 1e-12).any():
            raise ValueError("a and b must differ (a capsule with a == b is a Sphere)")
        radius = per_entry(radius, "radius", a.shape[0], "shape")
        require_positive(radius, "radius", allow_zero=True)
        self._set_params(a=a, b=b, radius=radius)

    def _components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        a, b = self._p("a", x), self._p("b", x)
        ab = b - a  # (K, D)
        t = (((x.unsqueeze(-2) - a) * ab).sum(-1) / (ab * ab).sum(-1)).clamp(0.0, 1.0)  # (..., K)
        diff = x.unsqueeze(-2) - (a + t.unsqueeze(-1) * ab)
        fallback = perpendicular_unit(ab / torch.linalg.vector_norm(ab, dim=-1, keepdim=True)) if self.dim > 1 else ab.sign()
        n, dist = unit_or_fallback(diff, fallback)
        return dist - self._p("radius", x), n


class HalfSpace(Primitive):
    """Feasible where normal·x >= offset: d(x) = (n·x − offset)/‖n‖, ∇d = n/‖n‖."""

    params = ("normal", "offset")

    def moved(self, rotation: Tensor | None, offset: Tensor) -> Primitive:
        """n·x >= o carried by x -> R x + p: (R n)·x >= o + (R n)·p."""
        normal = self.normal if rotation is None else self.normal @ rotation.mT
        return _primitive_like(self, {"normal": normal, "offset": self.offset + normal @ offset})

    def __init__(self, normal, offset):
        raw = _points(normal, "normal")
        super().__init__(raw.shape[-1])
        scale = torch.linalg.vector_norm(raw, dim=-1)
        unit = _unit_rows(raw, "normal")
        offset = per_entry(offset, "offset", raw.shape[0], "shape") / scale
        self._set_params(normal=unit, offset=offset)

    def _components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        n = self._p("normal", x)  # (K, D)
        d = x @ n.mT - self._p("offset", x)  # (..., K)
        return d, n.expand(*d.shape, self.dim)

    def _components_t(self, xt: Tensor) -> tuple[Tensor, Tensor]:
        n = self._p("normal", xt)  # (K, D)
        d = n @ xt - self._p("offset", xt).unsqueeze(-1)  # (K, B)
        return d, n.unsqueeze(-1).expand(*n.shape, xt.shape[-1])
