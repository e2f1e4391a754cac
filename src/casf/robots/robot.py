"""A robot arm in configuration space: joint limits, spheres that cover every link, their positions and Jacobians.

    robot = Robot.load("panda")            # "panda", "ur5e", or an MJCF / URDF file
    x = robot.body_points(q)               # (..., Q) -> (..., P, 3), world metres: the spheres' centres
    J = robot.body_jacobians(q)            # (..., Q) -> (..., P, 3, Q)
    r = robot.point_radius                 # (P,): the link surface lies within the spheres

Kinematics run in torch (batched, any float dtype and device) or, for at most
``SMALL_BATCH`` configurations on the CPU, through MuJoCo's ``mj_kinematics`` (C),
which avoids torch's per-operation cost; the two agree to 1e-10 (tests).
Self-collision is out of scope: the points serve workspace obstacles.
``robot.velocity_limits`` (Q,) are the joints' speed limits (rad/s; +inf where unknown).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from casf.checks import check_finite, check_points
from casf.fields import JointLimits
from casf.robots.body_points import cover_with_spheres
from casf.robots.kinematics import TreeKinematics, mujoco_frames, points_and_jacobians
from casf.robots.memo import LastAnswer
from casf.robots.model import HINGE, HOME, VELOCITY_LIMITS, kinematic_tree, load_mujoco, model_path, urdf_velocity_limits

SMALL_BATCH = 4
_SPHERES: dict = {}  # the sphere covers computed in this process, by (model file, bodies, N, seed)
UNLIMITED = 1e6  # rad (or m): the "limit" of a joint the model leaves unlimited


class Robot(nn.Module):
    """Kinematics, body points and joint limits of a robot model.

    Args:
        path: the model file (MJCF or URDF), loaded with MuJoCo.
        points_per_link: N, covering spheres per moving link with collision geoms (the paper's 15 points).
        ee_body: the end-effector body (default "right_hand" if the model has one, else its last body).
        home: the default configuration (default: the built-in robot's home, else mid-range).
        seed: the seed of the sphere cover's sampling.
        velocity_limits: the joints' speed limits (rad/s, or m/s for slides), one value or one per joint;
            default: a URDF's ``<limit velocity>``, the data sheet for the built-in robots, else +inf.
    """

    def __init__(self, path: str | Path, points_per_link: int = 15, ee_body: str | None = None, home=None,
                 seed: int = 0, name: str | None = None, velocity_limits=None):
        super().__init__()
        self.model_path = Path(path)
        self.name = name or self.model_path.stem
        self._mj_model = load_mujoco(self.model_path)
        tree = kinematic_tree(self._mj_model)
        self.joint_names = tree.joint_names
        self.dof = len(tree.joint_names)
        self.body_names = tree.names
        self.kinematics = TreeKinematics(tree)
        lower = np.where(np.isfinite(tree.lower), tree.lower, -UNLIMITED)
        upper = np.where(np.isfinite(tree.upper), tree.upper, UNLIMITED)
        self.joint_limits = JointLimits(lower, upper)
        self.register_buffer("home", torch.as_tensor(np.asarray(home if home is not None else 0.5 * (lower + upper)), dtype=torch.float64))
        if self.home.shape != (self.dof,):
            raise ValueError(f"home must have {self.dof} entries (one per joint), got shape {tuple(self.home.shape)}")
        check_finite(self.home, "home")
        if velocity_limits is None:
            velocity_limits = (urdf_velocity_limits(self.model_path, self.joint_names) if self.model_path.suffix.lower() == ".urdf"
                               else np.full(self.dof, np.inf))
        speed = torch.as_tensor(np.broadcast_to(np.asarray(velocity_limits, dtype=np.float64), (self.dof,)).copy())
        if speed.isnan().any() or (speed <= 0).any():
            raise ValueError(f"velocity_limits must be > 0 (one per joint, rad/s), got {speed.tolist()}")
        self.register_buffer("velocity_limits", speed)  # (Q,) rad/s
        moved = [b for b in range(1, len(tree.names)) if tree.ancestors[b].any()]
        points = _cached_spheres(self._mj_model, self.model_path, tuple(moved), points_per_link, seed)
        self.points_per_link = points_per_link
        self.register_buffer("point_local", torch.tensor(points.local))  # (P, 3) sphere centres in link frames
        self.register_buffer("point_link", torch.tensor(points.link))  # (P,) body index
        self.register_buffer("point_radius", torch.tensor(points.radius))  # (P,) sphere radii, m
        self.register_buffer("ancestors", torch.as_tensor(tree.ancestors))  # (NB, Q): the joints that move each body
        self.register_buffer("point_moves", self.ancestors[self.point_link])  # (P, Q)
        self.register_buffer("hinge", torch.as_tensor((tree.joint_kind == HINGE).astype(np.float64)))  # (Q,)
        self.all_hinge = bool((tree.joint_kind == HINGE).all())
        ee = ee_body or ("right_hand" if "right_hand" in tree.names else tree.names[-1])
        if ee not in tree.names:
            raise ValueError(f"ee_body {ee!r} is not a body of {self.model_path.name}; bodies: {tree.names}")
        self.ee_index = tree.names.index(ee)
        self.register_buffer("ee_moves", torch.as_tensor(tree.ancestors[self.ee_index]))
        self.register_buffer("point_lever", torch.as_tensor(self._levers(self.point_local, self.point_link, self.point_moves)))
        self.register_buffer("ee_lever", torch.as_tensor(self._levers(torch.zeros(1, 3, dtype=torch.float64),
                                                                      torch.tensor([self.ee_index]), self.ee_moves[None])))
        self._joints = np.argsort(self._mj_model.jnt_qposadr)  # joint ids in the order of q
        self._qpos_index = self._mj_model.jnt_qposadr[self._joints]  # where q goes in qpos ...
        self._dof_index = self._mj_model.jnt_dofadr[self._joints]  # ... and its columns in MuJoCo's (3, nv) Jacobians
        self._mj_data = None
        self._last_frames = LastAnswer()  # of the last mujoco_frames call
        self._last_ee = LastAnswer()  # of the last mujoco_ee call

    @classmethod
    def load(cls, name_or_path: str | Path, **kwargs) -> Robot:
        """A built-in robot ("panda", "ur5e") or any MJCF / URDF file."""
        name = str(name_or_path)
        kwargs.setdefault("home", HOME.get(name))
        kwargs.setdefault("velocity_limits", VELOCITY_LIMITS.get(name))
        return cls(model_path(name_or_path), name=name if name in HOME else None, **kwargs)

    @property
    def num_points(self) -> int:
        return self.point_local.shape[0]

    def mujoco_model(self):
        """The compiled mujoco.MjModel of the robot (no obstacles)."""
        return self._mj_model

    # ---- kinematics ----
    def points_and_jacobians(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """One kinematics pass: body points (..., P, 3) and their Jacobians (..., P, 3, Q)."""
        return self._points_and_jacobians(q, self.point_local, self.point_link, self.point_moves)

    def link_points(self, q: Tensor, local: Tensor, link: Tensor) -> Tensor:
        """Any points fixed in links: local (L, 3) in the frames of bodies ``link`` (L,), (..., Q) -> (..., L, 3)."""
        return self._points_and_jacobians(q, local, link, self.ancestors[link])[0]

    def _points_and_jacobians(self, q: Tensor, local: Tensor, link: Tensor, moves: Tensor) -> tuple[Tensor, Tensor]:
        frames, batch = self._frames(q)
        x, jac = points_and_jacobians(*frames, local.to(q), link, moves.to(q), self._hinge(q))
        return x.reshape(*batch, *x.shape[1:]), jac.reshape(*batch, *jac.shape[1:])

    def body_points(self, q: Tensor) -> Tensor:
        """World positions of the body points, (..., Q) -> (..., P, 3)."""
        return self.points_and_jacobians(q)[0]

    def body_jacobians(self, q: Tensor) -> Tensor:
        """∂x_p/∂q, (..., Q) -> (..., P, 3, Q)."""
        return self.points_and_jacobians(q)[1]

    def ee_point(self, q: Tensor) -> Tensor:
        """The end-effector body's origin, (..., Q) -> (..., 3)."""
        return self.ee_point_and_jacobian(q)[0]

    def ee_jacobian(self, q: Tensor) -> Tensor:
        """Its Jacobian, (..., Q) -> (..., 3, Q)."""
        return self.ee_point_and_jacobian(q)[1]

    def ee_point_and_jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """The end-effector body's origin (..., 3) and its Jacobian (..., 3, Q): MuJoCo's ``mj_jacBody`` for a small
        batch on the CPU (as :meth:`frames`), else the torch kernel on the frames."""
        check_points(q, self.dof, "q")
        flat, batch = q.reshape(-1, self.dof), q.shape[:-1]
        if self.in_mujoco(flat):
            x, jac = self.mujoco_ee(flat)
        else:
            ee = torch.tensor([self.ee_index], device=q.device)
            x, jac = points_and_jacobians(*self.kinematics(flat), q.new_zeros(1, 3), ee, self.ee_moves.to(q)[None], self._hinge(q))
            x, jac = x[:, 0], jac[:, 0]
        return x.reshape(*batch, 3), jac.reshape(*batch, 3, self.dof)

    @torch.compiler.disable  # C code: torch.compile runs it as it is
    def mujoco_ee(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """The end-effector's origin (B, 3) and Jacobian (B, 3, Q) for q (B, Q) from ``mj_kinematics``, ``mj_comPos``
        and ``mj_jacBody``, one configuration at a time (the last answer kept, as by :meth:`mujoco_frames`; at batch 1
        a tenth of the torch kernel's time: the whole-body shaper asks for it at every Euler step)."""
        import mujoco

        kept = self._last_ee.get(q)
        if kept is not None:
            return kept
        model, data = self._mj_model, self._mujoco_data()
        x, jac = np.empty((q.shape[0], 3)), np.empty((q.shape[0], 3, self.dof))
        full = np.empty((3, model.nv))
        for b, row in enumerate(q.detach().double().numpy()):
            data.qpos[self._qpos_index] = row
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_jacBody(model, data, full, None, self.ee_index)
            x[b], jac[b] = data.xpos[self.ee_index], full[:, self._dof_index]
        return self._last_ee.put(q, (torch.from_numpy(x).to(q), torch.from_numpy(jac).to(q)))

    def _mujoco_data(self):
        """The MjData the small-batch kinematics write into (made at first use)."""
        import mujoco

        if self._mj_data is None:
            self._mj_data = mujoco.MjData(self._mj_model)
        return self._mj_data

    @staticmethod
    def in_mujoco(q: Tensor) -> bool:
        """Whether :meth:`frames` and :meth:`ee_point_and_jacobian` take MuJoCo's C kinematics for q (B, Q): 1 to
        ``SMALL_BATCH`` configurations, CPU, no autograd (else the torch kernel)."""
        return 0 < q.shape[0] <= SMALL_BATCH and q.device.type == "cpu" and not q.requires_grad

    def _hinge(self, like: Tensor) -> Tensor | None:
        return None if self.all_hinge else self.hinge.to(like)

    def _frames(self, q: Tensor) -> tuple[tuple[Tensor, ...], tuple[int, ...]]:
        """Checked q (..., Q): the frames of q flattened to (B, Q), and the batch shape."""
        check_points(q, self.dof, "q")
        return self.frames(q.reshape(-1, self.dof)), q.shape[:-1]

    @torch.compiler.disable  # C code: torch.compile runs it as it is
    def mujoco_frames(self, q: Tensor) -> tuple[Tensor, ...]:
        """The frames of :class:`TreeKinematics` for q (B, Q), computed by ``mj_kinematics`` one configuration at a time.

        The last answer is kept and returned again for the same q (:class:`casf.robots.memo.LastAnswer`).
        """
        kept = self._last_frames.get(q)
        if kept is not None:
            return kept
        q_np = q.detach().double().numpy()
        parts = [mujoco_frames(self._mj_model, self._mujoco_data(), row, self._joints) for row in q_np]
        frames = tuple(torch.from_numpy(parts[0][i][None] if len(parts) == 1 else np.stack([p[i] for p in parts])).to(q)
                       for i in range(4))
        return self._last_frames.put(q, frames)

    def frames(self, q: Tensor) -> tuple[Tensor, ...]:
        """Body rotations (B, NB, 3, 3), origins (B, NB, 3), joint axes and anchors (B, Q, 3) for q (B, Q), unchecked.

        MuJoCo's ``mj_kinematics`` for at most ``SMALL_BATCH`` configurations on the CPU, else the torch kernel.
        """
        if self.in_mujoco(q):
            return self.mujoco_frames(q)
        return self.kinematics(q)

    def _levers(self, local: Tensor, link: Tensor, moves: Tensor) -> np.ndarray:
        """Per point (P,), a configuration-independent bound on its distance to every joint anchor that moves it.

        The path from the first such anchor through the later ones to the point: each segment is rigid
        (an anchor lies on its own axis), so the sum bounds |x_p − o_j| in every configuration (hinges).
        Used by the curvature term of the joint-space step bound.
        """
        rot, origin, axes, anchors = (t[0].numpy() for t in self.kinematics(self.home[None]))
        x = (rot[link.numpy()] @ local.numpy()[..., None])[..., 0] + origin[link.numpy()]
        levers = np.zeros(len(x))
        for p, mask in enumerate(moves.numpy().astype(bool)):
            chain = anchors[mask]
            levers[p] = np.linalg.norm(np.diff(chain, axis=0), axis=-1).sum() + np.linalg.norm(x[p] - chain[-1])
        return levers


def _cached_spheres(model, path: Path, moved: tuple[int, ...], per_link: int, seed: int):
    """cover_with_spheres, once per process for each (model file, bodies, N, seed): it takes ~0.3 s a link."""
    key = (str(Path(path).resolve()), moved, per_link, seed)
    if key not in _SPHERES:
        _SPHERES[key] = cover_with_spheres(model, list(moved), per_link, seed)
    return _SPHERES[key]
