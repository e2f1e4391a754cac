"""Exact planar clearances from obstacle specs, by shapely: the truth the 2-D benchmarks are judged by.

Written apart from :mod:`casf.fields` (which makes the safety claim), so a violation is measured by a
different engine than the one that shapes the motion. Per spec type (the field specs of
:func:`casf.fields.spec.field_from_spec`, positive outside the forbidden set):

- ``sphere``: dist(x, centre) − r;  ``capsule``: dist(x, segment ab) − r;
- ``box`` (optionally rotated): ± the distance to the rectangle's boundary, negative inside;
- ``inside_box``: the same with the sign turned (feasible inside);
- ``halfspace``: (n·x − offset)/‖n‖ (unbounded, so NumPy).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

PLANAR_TYPES = ("sphere", "capsule", "box", "inside_box", "halfspace")


def _rectangle(center, half, rotation=None):
    import shapely

    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * np.asarray(half, dtype=np.float64)
    if rotation is not None:
        corners = corners @ np.asarray(rotation, dtype=np.float64).T
    return shapely.Polygon(corners + np.asarray(center, dtype=np.float64))


def _signed_to_polygon(points: np.ndarray, polygon) -> np.ndarray:
    """Distance (N,) from points (N, 2) to the polygon's boundary, negative inside."""
    import shapely

    to_boundary = shapely.distance(shapely.points(points), polygon.exterior)
    return np.where(shapely.contains_xy(polygon, points[:, 0], points[:, 1]), -to_boundary, to_boundary)


def _spec_clearance(spec: dict, where: str) -> Callable[[np.ndarray], np.ndarray]:
    import shapely

    kind = spec.get("type") if isinstance(spec, dict) else None
    if kind not in PLANAR_TYPES:
        raise ValueError(f"{where}: no exact planar geometry for {kind!r}; the 2-D benchmarks take {list(PLANAR_TYPES)}")
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in spec.items() if k != "type"}
    if kind == "halfspace":
        normal = arrays["normal"]
        return lambda x: (x @ normal - float(arrays["offset"])) / np.linalg.norm(normal)
    if kind == "sphere":  # one centre (2,) or several (K, 2), with one radius or K
        centres = arrays["center"].reshape(-1, 2)
        radii = np.broadcast_to(arrays["radius"], (len(centres),))
        cores = [shapely.Point(c) for c in centres]
        return lambda x: np.min([shapely.distance(shapely.points(x), c) - r for c, r in zip(cores, radii)], axis=0)
    if kind == "capsule":
        core, radius = shapely.LineString([arrays["a"], arrays["b"]]), float(arrays["radius"])
        return lambda x: shapely.distance(shapely.points(x), core) - radius
    if kind == "box":
        polygon = _rectangle(arrays["center"], arrays["half_extents"], arrays.get("rotation"))
        return lambda x: _signed_to_polygon(x, polygon)
    lower, upper = arrays["lower"], arrays["upper"]
    polygon = _rectangle(0.5 * (lower + upper), 0.5 * (upper - lower))
    return lambda x: -_signed_to_polygon(x, polygon)


def exact_clearance(specs: Sequence[dict], where: str = "obstacles") -> Callable[[np.ndarray], np.ndarray]:
    """points (..., 2) -> the signed distance to the nearest forbidden set (...), exact, from the specs alone."""
    parts = [_spec_clearance(spec, f"{where}[{i}]") for i, spec in enumerate(specs)]
    if not parts:
        raise ValueError(f"{where}: no obstacle specs")

    def clearance(points: np.ndarray) -> np.ndarray:
        x = np.asarray(points, dtype=np.float64)
        if x.shape[-1] != 2:
            raise ValueError(f"points must have shape (..., 2), got {x.shape}")
        flat = x.reshape(-1, 2)
        return np.min([part(flat) for part in parts], axis=0).reshape(x.shape[:-1])

    return clearance
