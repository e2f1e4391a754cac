"""A robot among obstacles, built twice from one JSON spec: as casf fields and as MuJoCo geoms.

    {"obstacles": [{"type": "sphere", "center": [x, y, z], "radius": r},
                   {"type": "box", "center": [...], "half_extents": [...], "rotation": 3x3 (optional)},
                   {"type": "cylinder", "center": [...], "axis": [...], "radius": r, "half_height": h},
                   {"type": "capsule", "a": [...], "b": [...], "radius": r}]}

in world metres. The casf side shapes; the MuJoCo side is the independent truth: signed
distances between the robot's collision geoms (convex hulls of its meshes, as MuJoCo
collides them) and the obstacle geoms by ``mj_geomDistance``, negative in penetration.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from casf.fields import DistanceField
from casf.fields.spec import field_from_spec
from casf.robots.robot import Robot

GEOM_TYPES = ("sphere", "box", "cylinder", "capsule")


def load_obstacles(source: str | Path | dict | list) -> list[dict]:
    """Obstacle specs from a JSON file, a {"obstacles": [...]} dict or a list, each checked (3-D, a known type)."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"scene file not found: {path}")
        try:
            source = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from err
    specs = source.get("obstacles") if isinstance(source, dict) else source
    if not isinstance(specs, list):
        raise ValueError('a scene is {"obstacles": [...]} or a list of obstacle specs')
    for i, spec in enumerate(specs):
        if not isinstance(spec, dict) or spec.get("type") not in GEOM_TYPES:
            raise ValueError(f"obstacles[{i}]: type must be one of {GEOM_TYPES}, got {spec!r}")
        field = field_from_spec(spec, f"obstacles[{i}]")
        if field.dim != 3 or field.num_components != 1:
            raise ValueError(f"obstacles[{i}]: one 3-D shape per entry, got dimension {field.dim} with {field.num_components} shapes")
    return specs


def scene_fields(specs: list[dict]) -> list[DistanceField]:
    """The casf distance fields of the obstacle specs."""
    return [field_from_spec(spec, f"obstacles[{i}]") for i, spec in enumerate(specs)]


OBSTACLE_RGBA = [0.85, 0.3, 0.25, 0.6]
VISUAL_RGBA = [0.55, 0.6, 0.7, 0.5]


def _add_geom(body, spec: dict, name: str, collide: bool = True, rgba=OBSTACLE_RGBA) -> None:
    import mujoco

    common = dict(name=name, contype=int(collide), conaffinity=int(collide), rgba=rgba)
    kind = spec["type"]
    if kind == "sphere":
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[float(spec["radius"]), 0, 0], pos=spec["center"], **common)
    elif kind == "box":
        quat = np.zeros(4)
        rot = np.asarray(spec.get("rotation", np.eye(3)), dtype=np.float64)
        mujoco.mju_mat2Quat(quat, rot.reshape(-1))
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=spec["half_extents"], pos=spec["center"], quat=quat, **common)
    elif kind == "cylinder":
        axis = np.asarray(spec["axis"], dtype=np.float64)
        quat = np.zeros(4)
        mujoco.mju_quatZ2Vec(quat, axis / np.linalg.norm(axis))
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[float(spec["radius"]), float(spec["half_height"]), 0],
                      pos=spec["center"], quat=quat, **common)
    else:
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[float(spec["radius"]), 0, 0],
                      fromto=[*spec["a"], *spec["b"]], **common)


def add_obstacles(spec, specs: list[dict], moving: bool = False) -> list[str]:
    """Add the obstacles to a ``mujoco.MjSpec``'s world body as colliding geoms; returns their names.

    ``moving``: each obstacle in a mocap body of its own (``casf_mover_i``, at the world origin to start with), so that
    setting the body's ``mocap_pos`` / ``mocap_quat`` moves it rigidly, the spec's coordinates in the body's frame."""
    names = [f"casf_obstacle_{i}" for i in range(len(specs))]
    for i, (name, obstacle) in enumerate(zip(names, specs)):
        _add_geom(spec.worldbody.add_body(name=f"casf_mover_{i}", mocap=True) if moving else spec.worldbody, obstacle, name)
    return names


def add_visuals(spec, specs: list[dict]) -> None:
    """Add drawn, non-colliding geoms (task geometry), a floor and a light to a ``mujoco.MjSpec``."""
    import mujoco

    for i, visual in enumerate(specs):
        _add_geom(spec.worldbody, visual, f"casf_visual_{i}", collide=False, rgba=VISUAL_RGBA)
    spec.worldbody.add_geom(name="casf_floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.01], pos=[0, 0, -0.3],
                            contype=0, conaffinity=0, rgba=[0.9, 0.9, 0.88, 1])
    spec.worldbody.add_light(pos=[0.5, 0.0, 2.0], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7])


class MujocoScene:
    """The robot's MJCF with the obstacles added as world geoms; clearances by MuJoCo.

    Args:
        robot: the robot (its model file is reloaded through ``mujoco.MjSpec``).
        specs: obstacle specs (:func:`load_obstacles`).
        visuals: drawn, non-colliding geoms in the same format (task geometry); with them the scene
            also gets a floor and a light, for rendering.
        edit: a function called with the ``mujoco.MjSpec`` before it is compiled (more bodies).
        moving: the obstacles are mocap bodies, placed with :meth:`place_obstacles` (their specs in their own frames).
    """

    def __init__(self, robot: Robot, specs: list[dict], visuals: list[dict] | None = None, edit=None, moving: bool = False):
        import mujoco

        spec = mujoco.MjSpec.from_file(str(robot.model_path))
        names = add_obstacles(spec, specs, moving)
        if visuals is not None:
            add_visuals(spec, visuals)
        if edit is not None:
            edit(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.obstacles = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in names]
        moved = {int(b) for b in robot.point_link.tolist()}
        self.robot_geoms = [g for g in range(self.model.ngeom) if g not in self.obstacles and int(self.model.geom_bodyid[g]) in moved
                            and (self.model.geom_contype[g] or self.model.geom_conaffinity[g])]
        self.qpos = self.model.jnt_qposadr[np.argsort(robot.mujoco_model().jnt_qposadr)]
        self.dof = robot.dof
        self.movers = ([int(self.model.body(f"casf_mover_{i}").mocapid[0]) for i in range(len(specs))] if moving else [])

    def place_obstacles(self, positions: np.ndarray, rotations: np.ndarray | None = None) -> None:
        """Put the moving obstacles' frames at positions (K, 3) (and rotations (K, 3, 3)); applied at the next kinematics."""
        import mujoco

        if not self.movers:
            raise ValueError("this scene's obstacles are fixed: build it with moving=True")
        positions = np.asarray(positions, dtype=np.float64).reshape(len(self.movers), 3)
        for k, mocap in enumerate(self.movers):
            self.data.mocap_pos[mocap] = positions[k]
            if rotations is not None:
                mujoco.mju_mat2Quat(self.data.mocap_quat[mocap], np.asarray(rotations[k], dtype=np.float64).reshape(-1))

    def clearance(self, q: np.ndarray, distmax: float = 1.0) -> np.ndarray:
        """Smallest signed distance between any moving robot collision geom and any obstacle, per q: (N, Q) -> (N,).

        Distances beyond ``distmax`` read as ``distmax``; negative values are penetration depths.
        """
        import mujoco

        q = np.asarray(q, dtype=np.float64)
        if q.ndim > 2 or q.shape[-1] != self.dof:
            raise ValueError(f"q must have shape (N, {self.dof}) or ({self.dof},), got {q.shape}")
        q = np.atleast_2d(q)
        if not np.isfinite(q).all():
            n, j = np.argwhere(~np.isfinite(q))[0]
            raise ValueError(f"q has a non-finite entry {q[n, j]} at index ({n}, {j}): no distance to judge")
        out = np.full(len(q), distmax)
        fromto = np.zeros(6)
        for n, row in enumerate(q):
            self.data.qpos[self.qpos] = row
            mujoco.mj_kinematics(self.model, self.data)
            for g in self.robot_geoms:
                for o in self.obstacles:
                    out[n] = min(out[n], mujoco.mj_geomDistance(self.model, self.data, g, o, distmax, fromto))
        return out
