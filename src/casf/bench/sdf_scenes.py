"""Scenes for neural SDFs: meshes (vase, box, torus, a link) and a 2-D non-convex obstacle (U shape)."""

from __future__ import annotations

import numpy as np

from casf.fields.polygon import Polygon

MESH_SCENES = ("vase", "box", "torus", "link")
FIELD_SCENES = ("u-shape",)
SCENES = ("sphere", *MESH_SCENES, *FIELD_SCENES)  # every name of "scene:<name>"


def vase_mesh(sections: int = 64):
    """A closed vase: a surface of revolution of r(z) = 0.25 + 0.12 sin(2.2 z + 0.6) − 0.05 z, z ∈ [0, 1.2]."""
    import trimesh

    z = np.linspace(0.0, 1.2, 40)
    r = 0.25 + 0.12 * np.sin(2.2 * z + 0.6) - 0.05 * z
    profile = np.concatenate([[[0.0, 0.0]], np.stack([r, z], -1), [[0.0, 1.2]]])
    return trimesh.creation.revolve(profile, sections=sections)


def link_mesh():
    """A robot-link stand-in: a capsule of radius 0.06 and length 0.3 (a real link mesh is any STL given to fit-sdf)."""
    import trimesh

    return trimesh.creation.capsule(height=0.3, radius=0.06, count=[24, 24])


def scene_mesh(name: str):
    """The watertight mesh of a mesh scene."""
    import trimesh

    meshes = {
        "vase": vase_mesh,
        "box": lambda: trimesh.creation.box(extents=[0.6, 0.4, 0.3]),
        "torus": lambda: trimesh.creation.torus(major_radius=0.5, minor_radius=0.15, major_sections=48, minor_sections=24),
        "link": link_mesh,
    }
    if name not in meshes:
        raise ValueError(f"unknown mesh scene {name!r}; choose from {', '.join(MESH_SCENES)}")
    return meshes[name]()


def u_shape() -> Polygon:
    """A non-convex U-shaped obstacle, opening upwards, in [−0.5, 0.5] × [−0.4, 0.4]."""
    return Polygon([[-0.5, -0.4], [0.5, -0.4], [0.5, 0.4], [0.25, 0.4], [0.25, -0.15], [-0.25, -0.15], [-0.25, 0.4], [-0.5, 0.4]])
