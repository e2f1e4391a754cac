"""The arm under MuJoCo physics, tracking streamed joint-position targets.

Joint position control by computed torque, per physics step (``timestep`` 2 ms):

    τ = M(q) [k_p (q*(t) − q) + k_d (q̇* − q̇)] + c(q, q̇),   clipped to the motors' torque ranges,

with q*(t) the first-order hold between the last two commands (a ramp over one control period,
q̇* its slope), M the joint-space inertia and c the bias forces (gravity, Coriolis). k_p = ω²,
k_d = 2ω (critically damped, ω = 20 rad/s). The robots' own torque motors apply τ; obstacles
are colliding geoms, so a commanded pose inside one is resisted by contact, as on a real arm.

The interface (``dt``, ``q()``, ``qd()``, ``command(q)``, ``step()``) is the one the UR adapter
drives (:mod:`casf.deploy`); ``ee()``, ``clearance()`` and ``set_object()`` serve the benchmark.
"""

from __future__ import annotations

import numpy as np

from casf.robots import Robot
from casf.robots.scene import MujocoScene

OMEGA = 20.0  # rad/s, the tracking bandwidth
OBJECT_HALF = 0.015  # m, the shelf task's cube


class ArmSim:
    """Robot + obstacles (+ drawn task geometry and a carried object) under physics at control period ``dt``.

    Args:
        robot: the arm.
        obstacles: obstacle specs (world metres), colliding.
        visuals: task geometry specs, drawn only.
        dt: the control period (s), a multiple of the physics time step.
        carried_object: add a mocap cube (the shelf task's object), placed with ``set_object``.
        obstacle_path: obstacles that move: t (s since reset) -> their frames' positions (K, 3), each obstacle's spec in
            its own frame (MuJoCo mocap bodies, moved at every physics step).
    """

    def __init__(self, robot: Robot, obstacles: list[dict], visuals: list[dict] = (), dt: float = 0.05,
                 carried_object: bool = False, obstacle_path=None):
        import mujoco

        def add_object(spec):
            body = spec.worldbody.add_body(name="casf_object", mocap=True)
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[OBJECT_HALF] * 3, contype=0, conaffinity=0, rgba=[0.2, 0.6, 0.3, 1])

        self.robot = robot
        self.scene = MujocoScene(robot, obstacles, visuals=list(visuals), edit=add_object if carried_object else None,
                                 moving=obstacle_path is not None)
        self.obstacle_path = obstacle_path
        self.time = 0.0
        self.model, self.data = self.scene.model, self.scene.data
        self.substeps = int(round(dt / self.model.opt.timestep))
        if self.substeps < 1 or abs(self.substeps * self.model.opt.timestep - dt) > 1e-9:
            raise ValueError(f"dt must be a multiple of the physics time step {self.model.opt.timestep}, got {dt}")
        self.dt = dt
        self.qpos = self.scene.qpos
        self.dof = robot.dof
        self.dofadr = self.model.jnt_dofadr[np.argsort(robot.mujoco_model().jnt_qposadr)]
        joint_of = self.model.actuator_trnid[:, 0]
        self.actuators = np.array([int(np.flatnonzero(joint_of == j)[0]) for j in np.argsort(robot.mujoco_model().jnt_qposadr)])
        self.torque_limit = self.model.actuator_ctrlrange[self.actuators, 1] * self.model.actuator_gear[self.actuators, 0]
        self.ee_body = robot.ee_index
        self.object_mocap = int(self.model.body("casf_object").mocapid[0]) if carried_object else None
        self._target = self._previous = None
        self._obstacle_geoms, self._robot_geoms = np.array(self.scene.obstacles), np.array(self.scene.robot_geoms)
        self.period_contact_depth = float("inf")  # the deepest robot–obstacle contact of the last step()'s sub-steps

    def reset(self, q0: np.ndarray) -> None:
        import mujoco

        q0 = np.asarray(q0, dtype=np.float64)
        if q0.shape != (self.dof,) or not np.isfinite(q0).all():
            raise ValueError(f"q0 must be {self.dof} finite joint values, got {q0.tolist()}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.qpos] = q0
        self.time = 0.0
        self._place_obstacles()
        mujoco.mj_forward(self.model, self.data)
        self._target = self._previous = np.asarray(q0, dtype=np.float64).copy()

    def q(self) -> np.ndarray:
        return self.data.qpos[self.qpos].copy()

    def qd(self) -> np.ndarray:
        return self.data.qvel[self.dofadr].copy()

    def ee(self) -> np.ndarray:
        """The end-effector body's position (3,)."""
        return self.data.xpos[self.ee_body].copy()

    def command(self, q_target: np.ndarray) -> None:
        """The next joint target (Q,): reached by a ramp over the coming control period."""
        q_target = np.asarray(q_target, dtype=np.float64)
        if q_target.shape != (self.dof,) or not np.isfinite(q_target).all():
            raise ValueError(f"the joint target must be {self.dof} finite values, got {q_target}")
        self._previous, self._target = self._target, q_target.copy()

    def step(self) -> None:
        """Advance the physics by one control period under the computed-torque law."""
        import mujoco

        if self._target is None:
            raise ValueError("call reset(q0) before step()")
        mass = np.zeros((self.model.nv, self.model.nv))
        self.period_contact_depth = float("inf")
        rate = (self._target - self._previous) / self.dt
        kp, kd = OMEGA**2, 2 * OMEGA
        for i in range(self.substeps):
            wanted = self._previous + rate * ((i + 1) * self.model.opt.timestep)
            mujoco.mj_fullM(self.model, self.data, mass)
            m = mass[np.ix_(self.dofadr, self.dofadr)]
            acc = kp * (wanted - self.q()) + kd * (rate - self.qd())
            torque = m @ acc + self.data.qfrc_bias[self.dofadr]
            self.data.ctrl[self.actuators] = np.clip(torque, -self.torque_limit, self.torque_limit)
            mujoco.mj_step(self.model, self.data)
            self.time += self.model.opt.timestep
            self._place_obstacles()
            self.period_contact_depth = min(self.period_contact_depth, self._contact_distance())
        self._previous = self._target

    def _place_obstacles(self) -> None:
        """Moving obstacles where their path has them now (the next physics step collides them there)."""
        if self.obstacle_path is not None:
            self.scene.place_obstacles(self.obstacle_path(self.time))

    def _contact_distance(self) -> float:
        """The most negative distance among the physics' contacts between a robot geom and an obstacle (+inf if none)."""
        if not self.data.ncon:
            return float("inf")
        contacts = self.data.contact
        g1, g2 = contacts.geom1, contacts.geom2
        between = ((np.isin(g1, self._obstacle_geoms) & np.isin(g2, self._robot_geoms))
                   | (np.isin(g2, self._obstacle_geoms) & np.isin(g1, self._robot_geoms)))
        return float(contacts.dist[between].min()) if between.any() else float("inf")

    def period_clearance(self) -> float:
        """The smallest clearance of the last control period: MuJoCo's distance now, or lower, the deepest
        contact the physics met between the robot and an obstacle at any of its sub-steps (m)."""
        return min(self.clearance(), self.period_contact_depth)

    def clearance(self) -> float:
        """MuJoCo's smallest signed distance between the robot and the obstacles now (m; 1.0 when none is near)."""
        return float(self.scene.clearance(self.q()[None])[0]) if self.scene.obstacles else 1.0

    def set_object(self, position: np.ndarray) -> None:
        if self.object_mocap is not None:
            self.data.mocap_pos[self.object_mocap] = position
