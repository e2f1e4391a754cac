"""The one composition point of casf: a constraint handler maps (x, v) to the velocity to execute.

Every way of dealing with constraints (no shaping, hard projection, the CBF-QP
safety filter, CASF and its variants) is a :class:`ConstraintHandler`, called as
``handler(x, v)`` with x, v of shape (..., D), and swapped by one argument
wherever a policy is integrated.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from casf.checks import check_finite, check_points, check_same_shape
from casf.fields import DistanceField, FieldStack


class ConstraintHandler(nn.Module):
    """Base class: validates inputs, then calls ``_shape(x, v)``.

    Args:
        fields: one distance field or a list of them (None for handlers that need none).
    """

    def __init__(self, fields: DistanceField | Sequence[DistanceField] | None = None):
        super().__init__()
        self.constraints = FieldStack(fields) if fields is not None else None

    @property
    def dim(self) -> int | None:
        """D, the dimension of x and v (None if the handler accepts any)."""
        return None if self.constraints is None else self.constraints.dim

    def forward(self, x: Tensor, v: Tensor) -> Tensor:
        """The velocity to execute at state x for the nominal velocity v; shapes (..., D) -> (..., D)."""
        if self.dim is not None:
            check_points(x, self.dim, "x")
        else:
            check_finite(x, "x")
        check_same_shape(x, v)
        check_finite(v, "v")
        return self._shape(x, v)

    def _shape(self, x: Tensor, v: Tensor) -> Tensor:
        raise NotImplementedError


class NoShaping(ConstraintHandler):
    """The identity handler: ṽ = v (the unshaped policy)."""

    def __init__(self):
        super().__init__(None)

    def _shape(self, x: Tensor, v: Tensor) -> Tensor:
        return v
