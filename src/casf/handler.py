"""The one composition point of casf: a constraint handler maps (x, v) to the velocity to execute.

Every way of dealing with constraints (no shaping, hard projection, the CBF-QP
safety filter, CASF and its variants) is a :class:`ConstraintHandler`, called as
``handler(x, v)`` with x, v of shape (..., D), and swapped by one argument
wherever a policy is integrated.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from casf.checks import check_finite, check_points, check_same_shape, require_number
from casf.fields import DistanceField, FieldStack


class ConstraintHandler(nn.Module):
    """Base class: validates inputs, then calls ``_shape(x, v)``.

    Args:
        fields: one distance field or a list of them (None for handlers that need none), or an
            already built constraint set (an ``nn.Module`` with ``rows_t``, e.g. a robot's; one with ``prepare_t``
            too has what that returns at x passed to ``rows_t(x, prepared)``, computed outside torch.compile).
    """

    def __init__(self, fields: DistanceField | Sequence[DistanceField] | nn.Module | None = None):
        super().__init__()
        if fields is None or (isinstance(fields, nn.Module) and hasattr(fields, "rows_t")):
            self.constraints = fields
        else:
            self.constraints = FieldStack(fields)
        self._time_unit = 1.0

    @property
    def time_unit(self) -> float:
        """Seconds per unit of the time the handler is stepped in (default 1: dt in seconds, velocities per second).

        Fields in motion move per second and joint speed limits are per second; a caller that integrates in
        another time (a streaming policy's flow time: one unit is (T_p − 1) control periods) sets it, and the
        handler converts both."""
        return self._time_unit

    @time_unit.setter
    def time_unit(self, seconds: float) -> None:
        self._time_unit = require_number(seconds, "time_unit", positive=True)

    @property
    def moving(self) -> bool:
        """Whether a constraint moves (a :class:`casf.fields.Moving` among the fields)."""
        return bool(getattr(self.constraints, "moving", None))

    def _advance(self, h: Tensor) -> None:
        """After a step of length h (one per sample, in the handler's time): the fields in motion move on by as much."""
        if self.moving:
            self.constraints.advance(h.reshape(-1) * self._time_unit)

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

    @property
    def wants_plan(self) -> bool:
        """Whether the handler shapes by the nominal plan (:meth:`with_plan`); a streaming policy then integrates its
        unshaped field over each plan's flow time first (CASF's ``side="plan"``)."""
        return False

    def with_plan(self, plan: Tensor) -> ConstraintHandler:
        """The handler for one plan whose nominal (unshaped) path is ``plan`` (B, P, D); this default ignores it."""
        return self

    def euler_step(self, x: Tensor, v: Tensor, dt: Tensor | float, deadline: float | None = None) -> tuple[Tensor, Tensor]:
        """One Euler step per sample: (x⁺ = x + h ṽ, h) with h <= dt; x, v (..., D), dt scalar or (...).

        This default takes the whole step, h = dt: the handler promises nothing in discrete
        time. Handlers with a discrete-time guarantee (the barrier CASF) shorten h per sample. Fields in
        motion then move on by the step taken (their clocks, :meth:`casf.fields.Moving.advance`).
        ``deadline`` (a ``time.perf_counter()`` reading, or None): a handler that searches for its
        step stops searching there and takes the step it can prove safe unchecked (the barrier's
        line search); :func:`casf.integrators.handler_euler` passes it when it has a wall-clock
        budget, so a subclass that overrides this method takes the argument too.
        """
        h = self._step_lengths(x, v, dt)
        x_next = x + h.unsqueeze(-1) * self(x, v)
        self._advance(h)
        return x_next, h

    def _step_lengths(self, x: Tensor, v: Tensor, dt: Tensor | float) -> Tensor:
        """dt as a tensor of shape x.shape[:-1], checked finite and >= 0 (x and v checked too)."""
        if self.dim is not None:
            check_points(x, self.dim, "x")
        check_same_shape(x, v)
        check_finite(v, "v")
        h = torch.as_tensor(dt, dtype=x.dtype, device=x.device)
        try:
            h = h.expand(x.shape[:-1])
        except RuntimeError as err:
            raise ValueError(f"dt must be a scalar or of shape {tuple(x.shape[:-1])}, got {tuple(h.shape)}") from err
        check_finite(h, "dt")
        if bool((h < 0).any()):
            raise ValueError(f"dt must be >= 0, got a minimum of {h.min().item()}")
        return h

    def _shape(self, x: Tensor, v: Tensor) -> Tensor:
        raise NotImplementedError


class NoShaping(ConstraintHandler):
    """The identity handler: ṽ = v (the unshaped policy)."""

    def __init__(self):
        super().__init__(None)

    def _shape(self, x: Tensor, v: Tensor) -> Tensor:
        return v
