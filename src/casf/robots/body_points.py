"""Points on a robot's collision surfaces, spread evenly link by link, and how well they cover them.

For every body that a joint moves and that has collision geoms (contype or
conaffinity non-zero), the geoms are turned into one surface in the body's frame —
a mesh geom as its convex hull, which is what MuJoCo collides, and primitives as
tessellations — sampled by area, and thinned to N points by farthest-point
sampling (the first point is the sample nearest the surface's centroid).

Surface points leave gaps. The *covering radius* of a link is the largest distance
from its collision surface to the nearest of its points (estimated on a dense
sample): if every point keeps a clearance above it, no point of the surface can
touch an obstacle (a distance field is 1-Lipschitz).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DENSE = 20_000  # surface samples per link for the covering radius
CANDIDATES = 4_000  # surface samples per link that farthest-point sampling chooses from


@dataclass
class BodyPoints:
    """local (P, 3) points in their link frames, link (P,) body indices, covering radius per body (NB,) (0 off-robot)."""

    local: np.ndarray
    link: np.ndarray
    covering_radius: np.ndarray


def collision_surface(model, body: int):
    """The union of a body's collision geoms as one trimesh in the body frame, or None if it has none."""
    import mujoco
    import trimesh

    parts = []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != body or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        kind, size = model.geom_type[g], model.geom_size[g]
        if kind == mujoco.mjtGeom.mjGEOM_MESH:
            m = model.geom_dataid[g]
            start, count = model.mesh_vertadr[m], model.mesh_vertnum[m]
            part = trimesh.Trimesh(model.mesh_vert[start:start + count].astype(np.float64)).convex_hull
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            part = trimesh.creation.box(extents=2.0 * size)
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            part = trimesh.creation.icosphere(subdivisions=3, radius=size[0])
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            part = trimesh.creation.capsule(height=2.0 * size[1], radius=size[0])
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            part = trimesh.creation.cylinder(radius=size[0], height=2.0 * size[1])
        else:
            raise ValueError(f"collision geom {g} of body {body} has type {kind}, which casf cannot sample points on")
        rotation = np.zeros(9)  # (a slice of the pose would be a copy: mju_quat2Mat must write a contiguous array)
        mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
        pose = np.eye(4)
        pose[:3, :3] = rotation.reshape(3, 3)
        pose[:3, 3] = model.geom_pos[g]
        parts.append(part.apply_transform(pose))
    return trimesh.util.concatenate(parts) if parts else None


def farthest_points(candidates: np.ndarray, count: int) -> np.ndarray:
    """Indices of ``count`` candidates (N, 3) chosen greedily farthest from those chosen, from the one nearest the centroid."""
    chosen = [int(np.argmin(np.linalg.norm(candidates - candidates.mean(0), axis=-1)))]
    nearest = np.linalg.norm(candidates - candidates[chosen[0]], axis=-1)
    for _ in range(min(count, len(candidates)) - 1):
        chosen.append(int(np.argmax(nearest)))
        nearest = np.minimum(nearest, np.linalg.norm(candidates - candidates[chosen[-1]], axis=-1))
    return np.array(chosen)


def covering_radius(surface: np.ndarray, points: np.ndarray) -> float:
    """max over surface samples (S, 3) of the distance to the nearest point (P, 3)."""
    from scipy.spatial import cKDTree

    return float(cKDTree(points).query(surface)[0].max())


def sample_body_points(model, moved_bodies: list[int], per_link: int, seed: int = 0) -> BodyPoints:
    """Up to ``per_link`` points on each moved body's collision surface, with every body's covering radius."""
    import trimesh

    if per_link < 1:
        raise ValueError(f"points per link must be >= 1, got {per_link}")
    local, link, radius = [], [], np.zeros(model.nbody)
    for b in moved_bodies:
        surface = collision_surface(model, b)
        if surface is None:
            continue
        candidates, _ = trimesh.sample.sample_surface(surface, CANDIDATES, seed=seed + b)
        points = candidates[farthest_points(candidates, per_link)]
        dense, _ = trimesh.sample.sample_surface(surface, DENSE, seed=seed + 1000 + b)
        radius[b] = covering_radius(dense, points)
        local.append(points)
        link.extend([b] * len(points))
    if not local:
        raise ValueError("the model has no collision geoms on its moving bodies: no body points to shape with")
    return BodyPoints(np.concatenate(local), np.array(link), radius)
