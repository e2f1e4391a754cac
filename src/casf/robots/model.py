"""Robot models: where their MJCF files are, and the kinematic tree read out of a compiled MuJoCo model.

MuJoCo parses the model (MJCF, or URDF through MuJoCo's importer); casf keeps what
forward kinematics needs — per body its parent and fixed pose, per joint its body,
type, axis and anchor — as plain arrays for the torch kernel in
:mod:`casf.robots.kinematics`.

The two built-in robots come from the ``robosuite`` 1.5.2 wheel, used for its
asset files only (MIT licence): it ships the Franka Panda and the UR5e with
watertight collision meshes. Its Python package is never imported, so its
requirements (``mink`` pins numpy < 2) are not needed: ``make`` installs it
with ``pip install --no-deps robosuite==1.5.2``.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BUILTIN = {"panda": "panda", "ur5e": "ur5e"}
# The home configurations robosuite starts these arms in (radians); other models start mid-range.
HOME = {
    "panda": [0.0, np.pi / 16.0, 0.0, -np.pi / 2.0 - np.pi / 3.0, 0.0, np.pi - 0.2, np.pi / 4.0],
    "ur5e": [-0.470, -1.735, 2.480, -2.275, -1.590, -1.991],
}
# Joint speed limits from the makers' data sheets (rad/s), in the order of q: the MJCF files carry none.
# Franka Emika Panda: 2.175 rad/s joints 1-4, 2.61 rad/s joints 5-7; Universal Robots UR5e: 180 °/s every joint.
VELOCITY_LIMITS = {"panda": [2.175] * 4 + [2.61] * 3, "ur5e": [np.pi] * 6}
HINGE, SLIDE = 3, 2  # mujoco.mjtJoint values


def urdf_velocity_limits(path: Path, joint_names: list[str]) -> np.ndarray:
    """The ``<limit velocity=...>`` of each named joint of a URDF file (+inf where it has none): (Q,)."""
    import xml.etree.ElementTree as ElementTree

    found = {}
    for joint in ElementTree.parse(path).getroot().iter("joint"):
        limit = joint.find("limit")
        if limit is not None and limit.get("velocity") is not None:
            found[joint.get("name")] = float(limit.get("velocity"))
    return np.array([found.get(name, np.inf) for name in joint_names])


def model_path(name_or_path: str | Path) -> Path:
    """The model file of a built-in robot ("panda", "ur5e") or an MJCF / URDF path, checked to exist."""
    name = str(name_or_path)
    if name in BUILTIN:
        spec = importlib.util.find_spec("robosuite")  # locates the package without importing it
        if spec is None or spec.origin is None:
            raise ValueError(f"robot {name!r} needs the robot models of robosuite 1.5.2: "
                             "pip install --no-deps robosuite==1.5.2 (make does this)")
        path = Path(spec.origin).parent / "models" / "assets" / "robots" / BUILTIN[name] / "robot.xml"
    else:
        path = Path(name)
        if path.suffix.lower() not in (".xml", ".mjcf", ".urdf"):
            raise ValueError(f"unknown robot {name!r}: choose from {', '.join(BUILTIN)} or give an MJCF / URDF file")
    if not path.is_file():
        raise FileNotFoundError(f"robot model file not found: {path}")
    return path


def load_mujoco(path: Path):
    """mujoco.MjModel from a file, with a one-line error naming the file when it does not parse."""
    import mujoco

    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as err:
        raise ValueError(f"{path}: MuJoCo could not load the model: {str(err).splitlines()[0]}") from err


@dataclass
class KinematicTree:
    """What forward kinematics needs, read from a compiled MjModel (NumPy, float64).

    bodies are in MuJoCo's order (parents before children; body 0 is the world):
    parent (NB,), pos (NB, 3), rot (NB, 3, 3) the fixed pose in the parent frame;
    joints (Q of them, the model's hinge and slide joints in qpos order): body (Q,),
    kind (Q,) HINGE or SLIDE, axis (Q, 3) and anchor (Q, 3) in the body frame, qpos0 (Q,).
    ``ancestors`` (NB, Q) is 1 where joint j moves body b.
    """

    names: list[str]
    parent: np.ndarray
    pos: np.ndarray
    rot: np.ndarray
    joint_names: list[str]
    joint_body: np.ndarray
    joint_kind: np.ndarray
    joint_axis: np.ndarray
    joint_anchor: np.ndarray
    qpos0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    ancestors: np.ndarray


def kinematic_tree(model) -> KinematicTree:
    """The tree of a MuJoCo model whose joints are all hinges or slides (each one qpos entry)."""
    import mujoco

    kinds = model.jnt_type
    bad = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt) if kinds[j] not in (HINGE, SLIDE)]
    if bad:
        raise ValueError(f"only hinge and slide joints are supported, the model has free or ball joints: {bad}")
    if model.njnt == 0:
        raise ValueError("the model has no joints: nothing to control")
    order = np.argsort(model.jnt_qposadr)
    rot = np.zeros((model.nbody, 3, 3))
    for b in range(model.nbody):
        mujoco.mju_quat2Mat(rot[b].reshape(-1), model.body_quat[b])
    ancestors = np.zeros((model.nbody, model.njnt))
    joint_body = model.jnt_bodyid[order]
    for b in range(1, model.nbody):
        chain, a = set(), b
        while a > 0:
            chain.add(a)
            a = model.body_parentid[a]
        ancestors[b] = [jb in chain for jb in joint_body]
    limited = model.jnt_limited[order].astype(bool)
    rng = model.jnt_range[order]
    return KinematicTree(
        names=[mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in range(model.nbody)],
        parent=model.body_parentid.copy(), pos=model.body_pos.copy(), rot=rot,
        joint_names=[mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}" for j in order],
        joint_body=joint_body.copy(), joint_kind=kinds[order].copy(), joint_axis=model.jnt_axis[order].copy(),
        joint_anchor=model.jnt_pos[order].copy(), qpos0=model.qpos0[model.jnt_qposadr[order]].copy(),
        lower=np.where(limited, rng[:, 0], -np.inf), upper=np.where(limited, rng[:, 1], np.inf), ancestors=ancestors,
    )
