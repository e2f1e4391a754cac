"""Stay-inside constraints: workspace bounds and joint limits.

Both are the box lower <= x <= upper seen from inside. The distance is exact
(the negated box SDF: the distance to the nearest face inside, minus the
distance to the box outside); the handlers see the 2D faces as separate
half-space constraints, so a corner is two constraints, not one with a kink.
"""

from __future__ import annotations

import torch
from torch import Tensor

from casf.checks import as_parameter
from casf.fields.base import DistanceField
from casf.fields.primitives import box_distance


class InsideBox(DistanceField):
    """Feasible inside lower <= x <= upper: d(x) = −box_distance(x − c, h), c = (l + u)/2, h = (u − l)/2.

    Components (2D of them): x_i − l_i with gradient e_i, then u_i − x_i with gradient −e_i.

    Args:
        lower, upper: (D,) with lower < upper entrywise.
    """

    unit_gradient = True
    convex = True  # every component is affine

    def __init__(self, lower, upper):
        lower = as_parameter(lower, "lower", ndim=(1,))
        upper = as_parameter(upper, "upper", ndim=(1,))
        if lower.shape != upper.shape:
            raise ValueError(f"lower and upper must have the same shape, got {tuple(lower.shape)} and {tuple(upper.shape)}")
        bad = (lower >= upper).nonzero().flatten().tolist()
        if bad:
            i = bad[0]
            raise ValueError(f"lower must be < upper, got lower[{i}] = {lower[i].item()} >= upper[{i}] = {upper[i].item()}")
        super().__init__(lower.shape[0])
        self.register_buffer("lower", lower)
        self.register_buffer("upper", upper)
        eye = torch.eye(self.dim, dtype=torch.float64)
        self.register_buffer("face_normals", torch.cat([eye, -eye]))  # (2D, D)

    @property
    def num_components(self) -> int:
        return 2 * self.dim

    def _distance_and_gradient(self, x: Tensor) -> tuple[Tensor, Tensor]:
        lower, upper = self.lower.to(x), self.upper.to(x)
        d, g = box_distance(x - 0.5 * (lower + upper), 0.5 * (upper - lower))
        return -d, -g

    def _distance(self, x: Tensor) -> Tensor:
        return self._distance_and_gradient(x)[0]

    def _components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        d = torch.cat([x - self.lower.to(x), self.upper.to(x) - x], dim=-1)  # (..., 2D)
        return d, self.face_normals.to(x).expand(*d.shape, self.dim)

    def _components_t(self, xt: Tensor) -> tuple[Tensor, Tensor]:
        d = torch.cat([xt - self.lower.to(xt).unsqueeze(-1), self.upper.to(xt).unsqueeze(-1) - xt])  # (2D, B)
        return d, self.face_normals.to(xt).unsqueeze(-1).expand(2 * self.dim, self.dim, xt.shape[-1])


class JointLimits(InsideBox):
    """Joint limits lower <= q <= upper: the distance to the nearest limit, negative beyond it.

    The same field as :class:`InsideBox`, named for configuration space.
    """
