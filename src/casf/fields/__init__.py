"""Differentiable signed distance fields: positive where feasible, negative in violation."""

from casf.fields.base import ConstraintRows, DistanceField, Motion
from casf.fields.bounds import InsideBox, JointLimits
from casf.fields.compose import FieldStack, Intersection, Negation, Union, as_field_list
from casf.fields.moving import Moving
from casf.fields.neural import NeuralSDF
from casf.fields.polygon import Polygon
from casf.fields.primitives import Box, Capsule, Cylinder, HalfSpace, Primitive, Sphere, box_distance

__all__ = [
    "ConstraintRows",
    "Box",
    "Capsule",
    "Cylinder",
    "DistanceField",
    "FieldStack",
    "HalfSpace",
    "InsideBox",
    "Intersection",
    "JointLimits",
    "Motion",
    "Moving",
    "Negation",
    "NeuralSDF",
    "Polygon",
    "Primitive",
    "Sphere",
    "Union",
    "as_field_list",
    "box_distance",
]
