"""casf: constraint-aware streaming flow policies.

The public API, re-exported here and kept stable:

- distance fields: :class:`Sphere`, :class:`Box`, :class:`Cylinder`, :class:`Capsule`,
  :class:`HalfSpace`, :class:`InsideBox`, :class:`JointLimits`, :class:`Union`,
  :class:`Intersection`, :class:`Negation`, :class:`Polygon` (2-D), :class:`NeuralSDF` (learned);
- constraint handlers, each called as ``handler(x, v)``: :class:`CASF`,
  :class:`HardProjection`, :class:`CBFQP`, :class:`NoShaping`;
- robots in configuration space: :class:`Robot` (kinematics, body points, joint limits) and
  :class:`PullbackCASF` (whole-body CASF over joint velocities).
"""

from casf.baselines import CBFQP, HardProjection
from casf.fields import (
    Box,
    Capsule,
    Cylinder,
    DistanceField,
    HalfSpace,
    InsideBox,
    Intersection,
    JointLimits,
    Negation,
    NeuralSDF,
    Polygon,
    Sphere,
    Union,
)
from casf.handler import ConstraintHandler, NoShaping
from casf.robots import Robot
from casf.shaping import CASF, PullbackCASF

__version__ = "0.1.0"

__all__ = [
    "CASF",
    "CBFQP",
    "Box",
    "Capsule",
    "ConstraintHandler",
    "Cylinder",
    "DistanceField",
    "HalfSpace",
    "HardProjection",
    "InsideBox",
    "Intersection",
    "JointLimits",
    "Negation",
    "NeuralSDF",
    "NoShaping",
    "Polygon",
    "PullbackCASF",
    "Robot",
    "Sphere",
    "Union",
]
