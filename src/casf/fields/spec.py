"""Distance fields from plain data (JSON scenario files): {"type": "sphere", "center": [...], "radius": r}, ..."""

from __future__ import annotations

from casf.fields.base import DistanceField
from casf.fields.bounds import InsideBox
from casf.fields.primitives import Box, Capsule, Cylinder, HalfSpace, Sphere

BUILDERS = {
    "sphere": (Sphere, ("center", "radius"), ()),
    "box": (Box, ("center", "half_extents"), ("rotation",)),
    "cylinder": (Cylinder, ("center", "axis", "radius", "half_height"), ()),
    "capsule": (Capsule, ("a", "b", "radius"), ()),
    "halfspace": (HalfSpace, ("normal", "offset"), ()),
    "inside_box": (InsideBox, ("lower", "upper"), ()),
}


def field_from_spec(spec: dict, where: str = "field") -> DistanceField:
    """The field a spec describes; ``where`` names it in errors (e.g. "Sshape[0]")."""
    if not isinstance(spec, dict) or "type" not in spec:
        raise ValueError(f"{where}: a field spec is an object with a 'type', got {spec!r}")
    kind = spec["type"]
    if kind not in BUILDERS:
        raise ValueError(f"{where}: unknown field type {kind!r}; known: {sorted(BUILDERS)}")
    cls, required, optional = BUILDERS[kind]
    missing = [k for k in required if k not in spec]
    extra = sorted(set(spec) - set(required) - set(optional) - {"type"})
    if missing or extra:
        raise ValueError(f"{where}: {kind} needs {list(required)} (optional {list(optional)}); missing {missing}, unknown {extra}")
    try:
        return cls(**{k: spec[k] for k in (*required, *optional) if k in spec})
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from err

