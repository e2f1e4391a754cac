"""casf: constraint-aware streaming flow policies.

The public API, re-exported here and kept stable:

- distance fields: :class:`Sphere`, :class:`Box`, :class:`Cylinder`, :class:`Capsule`,
  :class:`HalfSpace`, :class:`InsideBox`, :class:`JointLimits`, :class:`Union`,
  :class:`Intersection`, :class:`Negation`, :class:`Polygon` (2-D), :class:`NeuralSDF` (learned);
  :class:`Moving` (any of them in rigid motion);
- constraint handlers, each called as ``handler(x, v)``: :class:`CASF`,
  :class:`HardProjection`, :class:`CBFQP`, :class:`NoShaping`;
- robots in configuration space: :class:`Robot` (kinematics, body points, joint limits) and
  :class:`PullbackCASF` (whole-body CASF over joint velocities).

``import casf`` is light: each name is imported from its module on first use (PEP 562), so the
command line's ``--help`` and tools that only need one corner of the package do not load torch.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# Each public name and the module that defines it: a new public name is one line here.
_EXPORTS = {
    "CASF": "casf.shaping",
    "CBFQP": "casf.baselines",
    "Box": "casf.fields",
    "Capsule": "casf.fields",
    "ConstraintHandler": "casf.handler",
    "Cylinder": "casf.fields",
    "DistanceField": "casf.fields",
    "HalfSpace": "casf.fields",
    "HardProjection": "casf.baselines",
    "InsideBox": "casf.fields",
    "Intersection": "casf.fields",
    "JointLimits": "casf.fields",
    "Moving": "casf.fields",
    "Negation": "casf.fields",
    "NeuralSDF": "casf.fields",
    "NoShaping": "casf.handler",
    "Polygon": "casf.fields",
    "PullbackCASF": "casf.shaping",
    "Robot": "casf.robots",
    "Sphere": "casf.fields",
    "Union": "casf.fields",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    """The public name ``name``, imported from its module the first time it is asked for (then cached here)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'casf' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
