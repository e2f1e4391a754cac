"""Composition of distance fields: union, intersection, negation, and field lists.

Fields measure feasibility (positive = allowed), so combining *forbidden* sets:

- ``Union``: forbidden where any field is violated: d = min_i d_i
  (smooth: d = −s log Σ_i exp(−d_i / s), a lower bound within s log n of the min);
- ``Intersection``: forbidden only where all are violated: d = max_i d_i;
- ``Negation``: the complement: d = −d_i.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from casf.fields.base import ConstraintRows, DistanceField, Motion, nearest_component
from casf.fields.moving import rigid_motion
from casf.fields.primitives import HalfSpace, Primitive, concatenate


def as_field_list(fields: DistanceField | Sequence[DistanceField], name: str = "fields") -> list[DistanceField]:
    """One field or a sequence of them, as a non-empty list of fields of one dimension."""
    items = [fields] if isinstance(fields, DistanceField) else list(fields)
    if not items:
        raise ValueError(f"{name} must hold at least one distance field")
    for i, f in enumerate(items):
        if not isinstance(f, DistanceField):
            raise ValueError(f"{name}[{i}] must be a DistanceField, got {type(f).__name__}")
    dims = {f.dim for f in items}
    if len(dims) != 1:
        raise ValueError(f"{name} must share one dimension, got dimensions {[f.dim for f in items]}")
    return items


class FieldStack(nn.Module):
    """All components of a list of fields, evaluated together: (..., K) distances, (..., K, D) gradients.

    Primitives of one class are merged into one batched field, wherever they stand in
    the list, so 32 spheres (or spheres, boxes and cylinders interleaved) cost one
    evaluation per class; the components come back in the order of the list. The merged
    copy is made again whenever a member's tensors change (moved in place or replaced), so
    moving one sphere of several is seen at the next evaluation. Fields in motion
    (:class:`casf.fields.Moving`) also give each component's :class:`casf.fields.Motion`; a moving primitive with
    one state joins its class's merge where it is now (:meth:`casf.fields.Moving.pose_primitive`), the others
    evaluate themselves.
    """

    def __init__(self, fields: DistanceField | Sequence[DistanceField]):
        super().__init__()
        items = as_field_list(fields)
        self.dim = items[0].dim
        self.members = nn.ModuleList(items)  # the fields as given: the tensors a user moves
        self._groups, order = _group_by_class(items)
        self.num_components = len(order)
        self.unit_gradient = all(f.unit_gradient for f in items)
        self.register_buffer("order", torch.tensor(order, dtype=torch.long), persistent=False)  # merged index of component k
        self.reordered = order != list(range(len(order)))
        convexity = [c for g in self._groups for i in g for c in items[i].component_convexity()]
        self.register_buffer("convex", torch.tensor(convexity, dtype=torch.bool)[self.order], persistent=False)  # (K,)
        self.all_convex = all(convexity)
        self.moving = [f for f in items if f.moves]  # also registered, as members
        self._still_key, self._still = None, {}
        self._current()  # the still merges, made outside any compiled graph

    @property
    def fields(self) -> list[DistanceField]:
        """The fields evaluated: the members, with the primitives of one class merged into one."""
        return [field for field, _ in self._current()]

    @property
    def rotates(self) -> bool:
        """Whether a member spins now (its rows then carry the rotation's second-order terms)."""
        return any(f.rotates for f in self.moving)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Distances (..., K) and unit normals (..., K, D) of every component (no input checks)."""
        return self._stack([f._components(x) for f, _ in self._current()], axis=-1)

    def transposed(self, xt: Tensor) -> tuple[Tensor, Tensor]:
        """Batch last: xt (D, B) -> distances (K, B), unit normals (K, D, B)."""
        return self.evaluate_t(xt)[:2]

    def evaluate_t(self, xt: Tensor, ahead: Tensor | float | None = None, motion: bool = True) -> tuple[Tensor, Tensor, Motion | None]:
        """Batch last, fields in motion at their pose after ``ahead`` more (a number or one per sample): xt (D, B) ->
        distances (K, B), unit normals (K, D, B) and every component's :class:`Motion` (K, B) (None if nothing moves, or
        without ``motion``)."""
        parts, motions = [], []
        for field, frames in self._current(ahead):
            if field.moves:
                d, g, m = field.evaluate_t(xt, ahead, motion)
            else:
                (d, g), m = field._components_t(xt), None
                if frames is not None and motion:
                    origin, velocity, spin = (None if t is None else t.to(xt)[:, :, None] for t in frames)
                    m = rigid_motion(g, xt[None] - origin, velocity, spin)
            parts.append((d, g))
            motions.append(m)
        d, n = self._stack(parts, axis=0)
        if not (self.moving and motion):
            return d, n, None
        fields = [torch.cat([p[0].new_zeros(p[0].shape) if m is None else getattr(m, name) for p, m in zip(parts, motions)])
                  for name in Motion._fields]
        if self.reordered:
            fields = [f.index_select(0, self.order) for f in fields]
        return d, n, Motion(*fields)

    def rows_t(self, xt: Tensor) -> ConstraintRows:
        """Every component a row (rate 1, no curvature term); the non-convex ones are checked after each step;
        fields in motion add their drift ∂d/∂t (and, spinning, the rotation's second-order terms)."""
        d, n, motion = self.evaluate_t(xt)
        rows = ConstraintRows(d, n, checked=None if self.all_convex else d[~self.convex])
        if motion is None:
            return rows
        return rows._replace(drift=motion.drift, sweep=torch.stack([motion.sweep, motion.spin]) if self.rotates else None)

    def checked_t(self, xt: Tensor, ahead: Tensor | float | None = None) -> Tensor:
        """The distances of the non-convex components at xt (D, B) -> (C, B); fields in motion at their pose ``ahead``."""
        return self.evaluate_t(xt, ahead, motion=False)[0][~self.convex]

    def advance(self, elapsed: Tensor | float) -> None:
        """Move the clocks of the fields in motion on by ``elapsed`` (a number or one per sample)."""
        for f in self.moving:
            f.advance(elapsed)

    def _current(self, ahead: Tensor | float | None = None) -> list[tuple[DistanceField, tuple | None]]:
        """What to evaluate, per group in order: (field, frames). A still group: its members merged (merged again where a
        member's tensors changed: their identity or version; under torch.compile the merge the graph was traced with),
        frames None. A group with members in motion: each where it is after ``ahead`` (``Moving.pose_primitive``), merged,
        with the frames' origins, velocities and spins per component (K, D), (K, D), (K, 3) or None — or, where one of
        them has no single pose, every member on its own (a Moving evaluates its own motion)."""
        compiling = torch.compiler.is_compiling()
        still = [gi for gi, g in enumerate(self._groups) if len(g) > 1 and not any(self.members[i].moves for i in g)]
        if still and not compiling:
            tensors = [t for gi in still for i in self._groups[gi] for t in self.members[i].buffers()]
            key = None if any(t.is_inference() for t in tensors) else tuple((id(t), t._version) for t in tensors)  # no counter: merge again
            if key is None or key != self._still_key:
                self._still = {gi: concatenate([self.members[i] for i in self._groups[gi]]) for gi in still}
                self._still_key = key
        parts = []
        for gi, g in enumerate(self._groups):
            members = [self.members[i] for i in g]
            if gi in self._still:
                parts.append((self._still[gi], None))
            elif not any(m.moves for m in members):
                parts.append((members[0], None))
            else:
                parts.extend(_posed(members, ahead))
        return parts

    def _stack(self, parts: list[tuple[Tensor, Tensor]], axis: int) -> tuple[Tensor, Tensor]:
        """Concatenate components along ``axis`` of d (the component axis); normalise non-unit gradients."""
        normal_axis = -2 if axis == -1 else 0
        if len(parts) == 1:
            d, g = parts[0]
        else:
            d, g = torch.cat([d for d, _ in parts], dim=axis), torch.cat([g for _, g in parts], dim=normal_axis)
        if self.reordered:
            d, g = d.index_select(axis, self.order), g.index_select(normal_axis, self.order)
        if not self.unit_gradient:
            d_axis = -1 if axis == -1 else 1
            g = g / torch.linalg.vector_norm(g, dim=d_axis, keepdim=True).clamp_min(torch.finfo(g.dtype).tiny)
        return d, g


def _posed(members: list[DistanceField], ahead: Tensor | float | None) -> list[tuple[DistanceField, tuple | None]]:
    """A merge group with members in motion as parts: one merged primitive where every moving member has one pose, with
    the frames of its components (still members: at rest at the origin); else every member alone."""
    posed = [m.pose_primitive(ahead) if m.moves else None for m in members]
    if any(m.moves and p is None for m, p in zip(members, posed)):
        return [(m, None) for m in members]
    shapes, origins, velocities, spins = [], [], [], []
    for m, p in zip(members, posed):
        field, origin, velocity, spin = (m, None, None, None) if p is None else p
        k, like = m.num_components, (field.params and getattr(field, field.params[0]))
        zero = torch.zeros(m.dim, dtype=like.dtype, device=like.device)
        shapes.append(field)
        origins.append((zero if origin is None else origin).expand(k, m.dim))
        velocities.append((zero if velocity is None else velocity).expand(k, m.dim))
        spins.append(None if spin is None else spin.expand(k, 3))
    spin = None
    if any(s is not None for s in spins):
        spin = torch.cat([torch.zeros(o.shape[0], 3, dtype=o.dtype, device=o.device) if s is None else s for s, o in zip(spins, origins)])
    merged = shapes[0] if len(shapes) == 1 else concatenate(shapes)
    return [(merged, (torch.cat(origins), torch.cat(velocities), spin))]


def _group_by_class(items: list[DistanceField]) -> tuple[list[list[int]], list[int]]:
    """Primitives grouped by class (in order of first appearance) — a moving primitive with its wrapped shape's class —,
    other fields alone; and for every component of the original list its index among the merged groups' components."""
    groups: list[list[int]] = []
    for i, f in enumerate(items):
        kind = _merge_class(f)
        home = next((g for g in groups if kind is not None and _merge_class(items[g[0]]) is kind and f.dim == items[g[0]].dim), None)
        if home is None:
            groups.append([i])
        else:
            home.append(i)
    merged_index: dict[tuple[int, int], int] = {}
    count = 0
    for g in groups:
        for i in g:
            for c in range(items[i].num_components):
                merged_index[(i, c)] = count
                count += 1
    order = [merged_index[(i, c)] for i, f in enumerate(items) for c in range(f.num_components)]
    return groups, order


def _merge_class(field: DistanceField) -> type | None:
    """The primitive class a field merges with: its own, a Moving primitive's wrapped shape's, None for the others."""
    shape = field.field if field.moves else field
    return type(shape) if isinstance(shape, Primitive) else None


def _still_members(fields: Sequence[DistanceField], name: str) -> list[DistanceField]:
    """``fields`` as a list, refusing members in motion: a composed field moves as one (wrap it in Moving)."""
    items = as_field_list(fields, name)
    for i, f in enumerate(items):
        if f.moves:
            raise ValueError(f"{name}[{i}] is a Moving field: compose the still fields and wrap the result in Moving")
    return items


def _member_values(members: nn.ModuleList, x: Tensor) -> tuple[Tensor, Tensor]:
    """Each member's distance and gradient, stacked: (..., n), (..., n, D)."""
    parts = [m._distance_and_gradient(x) for m in members]
    return torch.stack([d for d, _ in parts], -1), torch.stack([g for _, g in parts], -2)


def _member_distances(members: nn.ModuleList, x: Tensor) -> Tensor:
    """Each member's distance alone, stacked: (..., n) — no gradients where only values are read."""
    return torch.stack([m._distance(x) for m in members], -1)


def _smooth_min(d: Tensor, s: float) -> Tensor:
    """−s log Σ_i exp(−d_i / s) over the last axis: (..., n) -> (...)."""
    return -s * torch.logsumexp(-d / s, dim=-1)


class Union(DistanceField):
    """Forbidden where any member is violated: d = min_i d_i, or the smooth minimum with ``smoothness`` s > 0.

    With s = 0 the handlers see every member's components as separate constraints
    (exactly like passing the list); with s > 0 the union is one smooth constraint
    with gradient Σ_i softmax(−d/s)_i ∇d_i.
    """

    def __init__(self, fields: Sequence[DistanceField], smoothness: float = 0.0):
        items = _still_members(fields, "fields")
        super().__init__(items[0].dim)
        if not smoothness >= 0.0:
            raise ValueError(f"smoothness must be >= 0, got {smoothness}")
        self.smoothness = float(smoothness)
        self.members = nn.ModuleList(items)
        self.stack = FieldStack(items) if smoothness == 0.0 else None
        self.unit_gradient = smoothness == 0.0 and all(f.unit_gradient for f in items)
        # per component (the handlers see each member's components apart); d, their min, is not convex
        self.convex = smoothness == 0.0 and all(f.convex for f in items)

    @property
    def num_components(self) -> int:
        return self.stack.num_components if self.stack is not None else 1

    def component_convexity(self) -> list[bool]:
        """With s = 0 each member's components stand alone, so each keeps its own convexity."""
        return self.stack.convex.tolist() if self.stack is not None else [False]

    def _distance_and_gradient(self, x: Tensor) -> tuple[Tensor, Tensor]:
        d, g = _member_values(self.members, x)  # (..., n), (..., n, D)
        if self.smoothness == 0.0:
            return nearest_component(d, g)
        s = self.smoothness
        weights = torch.softmax(-d / s, dim=-1)
        return _smooth_min(d, s), (weights.unsqueeze(-1) * g).sum(-2)

    def _distance(self, x: Tensor) -> Tensor:
        d = _member_distances(self.members, x)
        return d.amin(-1) if self.smoothness == 0.0 else _smooth_min(d, self.smoothness)

    def _components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        if self.stack is not None:
            return self.stack(x)
        d, g = self._distance_and_gradient(x)
        return d.unsqueeze(-1), g.unsqueeze(-2)


class Intersection(DistanceField):
    """Forbidden only where every member is violated: d = max_i d_i, gradient of the maximising member."""

    def __init__(self, fields: Sequence[DistanceField]):
        items = _still_members(fields, "fields")
        super().__init__(items[0].dim)
        self.members = nn.ModuleList(items)
        self.unit_gradient = all(f.unit_gradient for f in items)
        self.convex = all(f.distance_is_convex() for f in items)  # the max of convex functions is convex

    def _distance_and_gradient(self, x: Tensor) -> tuple[Tensor, Tensor]:
        d, g = _member_values(self.members, x)
        d_min, g_min = nearest_component(-d, g)  # max d = −min(−d)
        return -d_min, g_min

    def _distance(self, x: Tensor) -> Tensor:
        return _member_distances(self.members, x).amax(-1)


class Negation(DistanceField):
    """The complement of a field's forbidden set: d = −d_f, ∇d = −∇d_f (e.g. stay inside a sphere).

    Concave where d_f is convex, so not convex (unless d_f is affine, as for a half-space).
    """

    def __init__(self, field: DistanceField):
        (field,) = _still_members(field, "field")
        super().__init__(field.dim)
        self.field = field
        self.unit_gradient = field.unit_gradient
        self.convex = isinstance(field, HalfSpace)

    def _distance_and_gradient(self, x: Tensor) -> tuple[Tensor, Tensor]:
        d, g = self.field._distance_and_gradient(x)
        return -d, -g

    def _distance(self, x: Tensor) -> Tensor:
        return -self.field._distance(x)
