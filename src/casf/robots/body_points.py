"""Points on a robot's links, link by link: spheres that cover the collision geoms, and surface samples.

**Covering spheres** (what the shaping uses). A link's collision geoms are convex (a mesh geom
collides as its convex hull, a primitive is convex), so the depth of a point inside the link is
exact from the hulls' face planes, δ(c) = max_parts min_faces (b_f − a_f·c). N centres c_j inside
the link get radii r_j = δ(c_j) + e, with e — how far a sphere may reach beyond the surface — the
smallest for which a greedy set cover of N spheres covers a sample of the surface (bisection on e).
The radii are then raised by the residual on a denser, independent sample, so every sampled surface
point lies in some sphere: a point that clears an obstacle by more than its radius,
d(c_j) > r_j for every j, means the link surface clears it (a distance field is 1-Lipschitz). With
N = 15 a sphere reaches 1.2–2.2 cm beyond the Panda's links (the covering radius of 15 surface points
is 3.5–7.5 cm: the inflation that kept the arm 4–5 cm from every obstacle).

**Surface points** (kept for placing obstacles across a link's sweep). The geoms' union is sampled
by area and thinned to N points by farthest-point sampling (the first point is the sample nearest
the surface's centroid); their *covering radius* is the largest distance from the surface to the
nearest point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DENSE = 20_000  # surface samples per link for the covering radius, and to check the spheres
CANDIDATES = 4_000  # surface samples per link that farthest-point sampling chooses from
COVER_SURFACE = 2_000  # surface samples per link the greedy sphere cover must cover
COVER_CANDIDATES = 1_500  # interior candidate centres per link
BISECTIONS = 14


@dataclass
class BodySpheres:
    """Covering spheres: centres ``local`` (P, 3) in their link frames, ``link`` (P,) body indices, ``radius`` (P,) m."""

    local: np.ndarray
    link: np.ndarray
    radius: np.ndarray


@dataclass
class SurfacePoints:
    """local (P, 3) points in their link frames, link (P,) body indices, covering radius per body (NB,) (0 off-robot)."""

    local: np.ndarray
    link: np.ndarray
    covering_radius: np.ndarray


def collision_surface(model, body: int):
    """The union of a body's collision geoms as one trimesh in the body frame, or None if it has none."""
    import trimesh

    parts = collision_parts(model, body)
    return trimesh.util.concatenate(parts) if parts else None


def collision_parts(model, body: int) -> list:
    """A body's collision geoms as convex trimeshes in the body frame (a mesh geom as its convex hull)."""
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
    return parts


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


def sample_surface_points(model, moved_bodies: list[int], per_link: int, seed: int = 0) -> SurfacePoints:
    """Up to ``per_link`` points on each moved body's collision surface, with every body's covering radius."""
    import trimesh

    _check_count(per_link)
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
    _check_found(local)
    return SurfacePoints(np.concatenate(local), np.array(link), radius)


def cover_with_spheres(model, moved_bodies: list[int], per_link: int, seed: int = 0) -> BodySpheres:
    """``per_link`` spheres inside each moved body's collision geoms that cover its surface (module docstring)."""
    import trimesh

    _check_count(per_link)
    local, link, radius = [], [], []
    for b in moved_bodies:
        parts = collision_parts(model, b)
        if not parts:
            continue
        surface = trimesh.util.concatenate(parts)
        planes = [_face_planes(p) for p in parts]
        rng = np.random.default_rng([seed, b])
        samples, _ = trimesh.sample.sample_surface(surface, COVER_SURFACE, seed=seed + 2000 + b)
        centres, depth = _interior_candidates(surface.bounds, planes, rng)
        chosen, reach = _greedy_cover(centres, depth, samples, per_link)
        r = depth[chosen] + reach
        dense, _ = trimesh.sample.sample_surface(surface, DENSE, seed=seed + 1000 + b)
        outside = (np.linalg.norm(dense[:, None] - centres[chosen][None], axis=-1) - r).min(1).max()
        local.append(centres[chosen])
        radius.append(r + max(float(outside), 0.0))
        link.extend([b] * len(chosen))
    _check_found(local)
    return BodySpheres(np.concatenate(local), np.array(link), np.concatenate(radius))


def _face_planes(part) -> tuple[np.ndarray, np.ndarray]:
    """A convex part's outward unit face normals A (F, 3) and offsets b (F,): inside is A x <= b."""
    hull = part.convex_hull
    return hull.face_normals, (hull.face_normals * hull.triangles[:, 0]).sum(1)


def _depth(x: np.ndarray, planes) -> np.ndarray:
    """Depth of points (N, 3) inside the union of convex parts (> 0 inside): max_parts min_faces (b − A x)."""
    return np.max([np.min(b[None] - x @ a.T, axis=1) for a, b in planes], axis=0)


def _interior_candidates(bounds: np.ndarray, planes, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """COVER_CANDIDATES uniform points inside the parts (rejection in the bounding box) and their depths.

    A link whose geoms fill less than 1/2,000 of their bounding box (50 rounds) keeps what was found.
    """
    found, count = [], 0
    for _ in range(50):
        x = rng.uniform(bounds[0], bounds[1], (4 * COVER_CANDIDATES, 3))
        x = x[_depth(x, planes) > 0]
        found.append(x)
        count += len(x)
        if count >= COVER_CANDIDATES:
            break
    if count == 0:
        raise ValueError("a link's collision geoms have no interior (flat or degenerate): no covering spheres")
    x = np.concatenate(found)[:COVER_CANDIDATES]
    return x, _depth(x, planes)


def _greedy_cover(centres: np.ndarray, depth: np.ndarray, samples: np.ndarray, count: int) -> tuple[np.ndarray, float]:
    """Indices of ``count`` centres and the smallest reach e (bisection) at which spheres r = depth + e cover the samples."""
    need = (np.linalg.norm(centres[:, None] - samples[None], axis=-1) - depth[:, None]).astype(np.float32)  # (C, S)

    def cover(reach: float) -> list[int] | None:
        covers, open_ = (need <= reach).astype(np.float32), np.ones(len(samples), dtype=np.float32)
        chosen = []
        for _ in range(count):
            chosen.append(int(np.argmax(covers @ open_)))
            open_ *= 1.0 - covers[chosen[-1]]
            if not open_.any():
                return chosen
        return None

    lo, hi = 0.0, float(need.min(0).max()) + float(np.ptp(samples, axis=0).max())
    best = cover(hi)
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        found = cover(mid)
        lo, hi, best = (lo, mid, found) if found is not None else (mid, hi, best)
    chosen = best + [best[-1]] * (count - len(best))  # fewer spheres sufficed: repeat the last (P stays N per link)
    return np.array(chosen), hi


def _check_count(per_link: int) -> None:
    if per_link < 1:
        raise ValueError(f"points per link must be >= 1, got {per_link}")


def _check_found(local: list) -> None:
    if not local:
        raise ValueError("the model has no collision geoms on its moving bodies: no body points to shape with")
