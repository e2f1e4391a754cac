"""The distance fields of a PushT scenario: in pixels, in a policy's normalised action frame, and which paths cross them."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from casf.checks import as_parameter, require_number, require_positive
from casf.envs.pusht_scenarios import AGENT_RADIUS, Scenario
from casf.fields.base import DistanceField
from casf.fields.bounds import InsideBox
from casf.fields.primitives import Box, Sphere
from casf.policy.normalizer import MinMaxNormalizer


class RescaledField(DistanceField):
    """A pixel-space field seen in a per-axis scaled frame, offset by a margin.

    With x = c + s ⊙ y (pixels from frame coordinates y, scale s > 0 per axis) and a pixel field d_px:

        d(y) = (d_px(c + s ⊙ y) − m) / max_i s_i,    ∇d(y) = s ⊙ ∇d_px(x) / max_i s_i.

    If d_px is the exact signed distance of a convex set S, then d_px − m is that of S inflated by m,
    d is 1-Lipschitz in y (|Δd| <= ‖s ⊙ Δy‖ / max s <= ‖Δy‖), its zero level is exactly the image of
    the inflated set's boundary, and it brackets the exact signed distance δ of that image:
    (min s / max s) |δ| <= |d| <= |δ|, same sign. So a circle, an ellipse in the normalised frame when
    the axes scale differently, is represented exactly (same zero level, conservative distances,
    within 2.6 % for PushT's action ranges); with equal scales d is the exact SDF.

    Args:
        field: the pixel-space field d_px (any dimension D).
        offset, scale: (D,) c and s, s > 0 (for a :class:`MinMaxNormalizer`: the centre and half range).
        margin: m >= 0 (pixels).
    """

    def __init__(self, field: DistanceField, offset, scale, margin: float = 0.0):
        super().__init__(field.dim)
        offset = as_parameter(offset, "offset", ndim=(1,))
        scale = as_parameter(scale, "scale", ndim=(1,))
        if offset.shape != (self.dim,) or scale.shape != (self.dim,):
            raise ValueError(f"offset and scale must have shape ({self.dim},), got {tuple(offset.shape)} and {tuple(scale.shape)}")
        require_positive(scale, "scale")
        self.field = field
        self.margin = require_number(margin, "margin")
        self.register_buffer("offset", offset)
        self.register_buffer("scale", scale)
        self.unit_gradient = field.unit_gradient and bool((scale == scale[0]).all())
        self.convex = field.convex

    def to_pixels(self, y: Tensor) -> Tensor:
        """x = c + s ⊙ y, (..., D) -> (..., D)."""
        return self.offset.to(y) + self.scale.to(y) * y

    def _distance(self, y: Tensor) -> Tensor:
        return (self.field._distance(self.to_pixels(y)) - self.margin) / self.scale.max().to(y)

    def _distance_and_gradient(self, y: Tensor) -> tuple[Tensor, Tensor]:
        d, g = self.field._distance_and_gradient(self.to_pixels(y))
        scale = self.scale.to(y)
        return (d - self.margin) / scale.max(), g * scale / scale.max()


def _shape_field(spec: Mapping[str, Any]) -> DistanceField:
    if spec["type"] == "sphere":
        return Sphere(spec["center"], spec["radius"])
    return Box(spec["center"], spec["half_extents"])


def _fields(scenario: Scenario, offset: Tensor, scale: Tensor) -> list[DistanceField]:
    """Obstacles inflated by the agent radius, then the bounds shrunk by it, in the frame y = (x − c) / s."""
    fields: list[DistanceField] = [RescaledField(_shape_field(o), offset, scale, AGENT_RADIUS) for o in scenario.obstacles]
    if scenario.bounds is not None:
        low, high = torch.tensor(scenario.bounds, dtype=torch.float64) + torch.tensor([[AGENT_RADIUS], [-AGENT_RADIUS]])
        fields.append(InsideBox((low - offset) / scale, (high - offset) / scale))
    return fields


def pixel_fields(scenario: Scenario) -> list[DistanceField]:
    """The scenario's constraints on the agent's centre in pixels: obstacles + radius, then bounds − radius."""
    return _fields(scenario, torch.zeros(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64))


def scenario_fields(scenario: Scenario, normalizer: MinMaxNormalizer) -> list[DistanceField]:
    """The same constraints in the policy's normalised action frame y = (x − centre) / half of ``normalizer``.

    Obstacles become :class:`RescaledField` (exact zero level, 1-Lipschitz, see there); bounds stay an
    exact :class:`InsideBox`, since a box scales to a box.
    """
    if not isinstance(normalizer, MinMaxNormalizer) or normalizer.lo.shape != (2,):
        raise ValueError("normalizer must be a MinMaxNormalizer over the 2 action features (pixels)")
    centre = ((normalizer.hi + normalizer.lo) / 2).detach().to("cpu", torch.float64)
    return _fields(scenario, centre, normalizer.scale(centre))


def crossing_fraction(scenario: Scenario, paths: Sequence[Tensor]) -> float:
    """Fraction of agent paths (each (T, 2), pixels) that touch an inflated obstacle or leave the shrunk bounds
    (some step with d <= 0 in :func:`pixel_fields`)."""
    fields = pixel_fields(scenario)
    if not fields or not paths:
        return 0.0
    hits = [min(f(p.to(torch.float64)).min().item() for f in fields) <= 0.0 for p in paths]
    return sum(hits) / len(hits)

