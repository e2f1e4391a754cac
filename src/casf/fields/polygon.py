"""The exact signed distance to a simple polygon in 2-D (convex or not), positive outside."""

from __future__ import annotations

import torch
from torch import Tensor

from casf.checks import as_parameter
from casf.fields.base import DistanceField, unit_or_fallback


class Polygon(DistanceField):
    """d(x) = ±min_i ‖x − closest point of edge i‖, negative inside (crossing-number rule).

    Args:
        vertices: (V, 2), V >= 3, in order (either orientation), not closed (the last edge
            joins the last vertex to the first).

    ∇d = ±(x − c)/‖x − c‖ for the closest boundary point c (analytic); on the medial
    axis the first closest edge decides.
    """

    unit_gradient = True

    def __init__(self, vertices):
        v = as_parameter(vertices, "vertices", ndim=(2,))
        if v.shape[0] < 3 or v.shape[1] != 2:
            raise ValueError(f"vertices must have shape (V >= 3, 2), got {tuple(v.shape)}")
        edges = torch.roll(v, -1, 0) - v
        if (edges.norm(dim=-1) <= 1e-12).any():
            raise ValueError("vertices must not repeat consecutively")
        super().__init__(2)
        self.register_buffer("vertices", v)

    def _distance_and_gradient(self, x: Tensor) -> tuple[Tensor, Tensor]:
        a = self.vertices.to(x)  # (V, 2)
        b = torch.roll(a, -1, 0)
        e = b - a
        w = x.unsqueeze(-2) - a  # (..., V, 2)
        t = ((w * e).sum(-1) / (e * e).sum(-1)).clamp(0.0, 1.0)
        diff = w - t.unsqueeze(-1) * e  # x − closest point of each edge
        dist2 = (diff * diff).sum(-1)
        k = dist2.argmin(-1, keepdim=True)
        nearest = torch.take_along_dim(diff, k.unsqueeze(-1), dim=-2).squeeze(-2)
        direction, dist = unit_or_fallback(nearest)
        # crossing number of the ray from x in +x direction
        above_a, above_b = a[:, 1] > x[..., None, 1], b[:, 1] > x[..., None, 1]
        x_cross = a[:, 0] + (x[..., None, 1] - a[:, 1]) * e[:, 0] / torch.where(e[:, 1] == 0, torch.ones_like(e[:, 1]), e[:, 1])
        crossings = ((above_a != above_b) & (x[..., None, 0] < x_cross)).sum(-1)
        sign = 1.0 - 2.0 * (crossings % 2).to(x)  # −1 inside
        return sign * dist, sign.unsqueeze(-1) * direction

    def _distance(self, x: Tensor) -> Tensor:
        return self._distance_and_gradient(x)[0]
