"""The whole-body barrier under a persistent push, judged by MuJoCo's distances (never casf's points).

Scene: one sphere (radius 6 cm) 20 cm above the elbow link of the home pose — across the
elbow's sweep, more than 25 cm from the end-effector. Starts: the home pose plus seeded
noise, kept where MuJoCo's clearance exceeds 3 cm. Push: the joint velocity that drives the
elbow's points toward the sphere's centre (unit norm, every step). Each method takes Euler
steps of at most ``dt`` through its ``euler_step`` (the barrier shortens them per sample).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import numpy as np
import torch

from casf.arm.handlers import ESCAPE
from casf.checks import require_count, require_number
from casf.methods import ROBOT_METHODS, make_handler
from casf.robots import Robot
from casf.robots.scene import MujocoScene, scene_fields

F64 = torch.float64
ELBOW = {"panda": "link4", "ur5e": "forearm_link"}
# The barrier variants with the arm's redundancy terms as `casf bench arm` uses them (the escape γ, hand tracking
# τ = 1, the slide), at PullbackCASF's default α0 (that benchmark also sets α0 per task): name -> (method, parameters).
VARIANTS = {"casf-barrier+escape": ("casf-barrier", {"escape": ESCAPE}),
            "casf-directional+escape+track": ("casf-directional", {"escape": ESCAPE, "track": 1.0}),
            "casf-directional+escape+track+slide": ("casf-directional", {"escape": ESCAPE, "track": 1.0, "slide": True})}
BARRIER_METHODS = (*ROBOT_METHODS, *VARIANTS)


def elbow_scene(robot: Robot) -> tuple[list[dict], int]:
    """The obstacle spec and the elbow link's body index."""
    link = robot.body_names.index(ELBOW.get(robot.name, robot.body_names[int(robot.point_link[len(robot.point_link) // 2])]))
    points = robot.body_points(robot.home[None])[0]
    centre = points[robot.point_link == link].mean(0) + torch.tensor([0.0, 0.0, 0.2], dtype=F64)
    return [{"type": "sphere", "center": centre.tolist(), "radius": 0.06}], link


def elbow_starts(robot: Robot, scene: MujocoScene, count: int, seed: int, spread: float = 0.15) -> torch.Tensor:
    """Up to ``count`` seeded starts near home, within the joint limits, with MuJoCo clearance > 3 cm."""
    g = torch.Generator().manual_seed(seed)
    q = robot.home + spread * torch.randn(count, robot.dof, generator=g, dtype=F64)
    q = torch.minimum(torch.maximum(q, robot.joint_limits.lower + 0.02), robot.joint_limits.upper - 0.02)
    return q[torch.from_numpy(scene.clearance(q.numpy()) > 0.03)]


def push_elbow(robot: Robot, handler, q: torch.Tensor, link: int, target: torch.Tensor, steps: int,
               dt: float = 0.02) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """Drive the elbow link's mean point toward ``target`` at unit joint speed; yield (q, h) after every step."""
    sel = robot.point_link == link
    for _ in range(steps):
        x, jac = robot.points_and_jacobians(q)
        push = (jac[:, sel].mean(1).mT @ (target - x[:, sel].mean(1)).unsqueeze(-1)).squeeze(-1)
        push = push / push.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        q, h = handler.euler_step(q, push, dt)
        yield q, h


def run_arm_barrier(robot_name: str = "panda", methods=BARRIER_METHODS, rollouts: int = 1000, steps: int = 80,
                    dt: float = 0.02, seed: int = 0, progress: Callable[[str], None] | None = None) -> list[dict]:
    """One row per method (a name of :data:`BARRIER_METHODS`): MuJoCo collision rate, max penetration, min clearance,
    joint-limit crossings, step use."""
    rollouts, steps, dt = require_count(rollouts, "rollouts"), require_count(steps, "steps"), require_number(dt, "dt", positive=True)
    robot = Robot.load(robot_name)
    specs, link = elbow_scene(robot)
    scene = MujocoScene(robot, specs)
    starts = elbow_starts(robot, scene, rollouts, seed)
    target = torch.tensor(specs[0]["center"], dtype=F64)
    ee_gap = float(((robot.ee_point(starts) - target).norm(dim=-1) - 0.06).min())
    lower, upper = robot.joint_limits.lower, robot.joint_limits.upper
    rows = []
    for method in methods:
        base, params = VARIANTS.get(method, (method, {}))
        handler = make_handler(base, scene_fields(specs), robot=robot, **params)
        lowest = np.full(len(starts), np.inf)
        limit_crossings, fractions = 0, []
        start = time.perf_counter()
        for q, h in push_elbow(robot, handler, starts.clone(), link, target, steps, dt):
            lowest = np.minimum(lowest, scene.clearance(q.numpy()))
            limit_crossings += int(((q < lower - 1e-9) | (q > upper + 1e-9)).any(-1).sum())
            fractions.append(float((h / dt).mean()))
        row = {"robot": robot_name, "method": method, "rollouts": len(starts), "steps": steps, "dt": dt,
               "collision_rate": float((lowest < 0).mean()), "max_penetration": float(max(0.0, -lowest.min())),
               "min_clearance": float(lowest.min()), "joint_limit_crossings": limit_crossings,
               "mean_step_fraction": float(np.mean(fractions)), "ee_min_gap_at_start": ee_gap,
               "seconds": time.perf_counter() - start}
        rows.append(row)
        if progress:
            progress(f"{method:>17}: collisions {row['collision_rate']:.3f}, max penetration {row['max_penetration'] * 1000:.1f} mm, "
                     f"min clearance {row['min_clearance'] * 1000:.2f} mm, limit crossings {limit_crossings}, "
                     f"h/dt {row['mean_step_fraction']:.2f} ({row['seconds']:.0f} s)")
    return rows
