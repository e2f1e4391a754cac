"""Obstacle placements per episode: none, on the end-effector's path, or across the arm's sweep alone.

    free   no obstacle
    ee     a sphere (radius 4–6 cm) on the expert's end-effector path, between 35 % and 65 % of it
    body   a sphere (radius 5 cm) through a point of the elbow / forearm / wrist links along the expert's
           joint path, at least EE_CLEAR from every point of the end-effector's path: a filter that
           watches the end-effector alone never feels it (w < 0.01 at κ = 100 beyond 21.5 cm), while
           the arm, if it follows the demonstrated motion, runs into it
    body-avoidable
           the body placements that an arm can avoid while its hand stays on the expert's path
           (:mod:`casf.arm.avoidability`'s oracle: within 2 cm of it, 1 cm clear); the other seeds admit
           none. The same obstacle as ``body`` on every seed it keeps: a whole-body shaper can
           complete these, while on the rest only a different hand path would do
    FILE   a scene JSON {"obstacles": [...]} (world metres), the same for every episode

Placements are drawn from the episode's seed (and the expert plan of that seed), so episode i
meets the same obstacle under every method.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from casf.arm.avoidability import avoidable_placements
from casf.arm.demos import expert_plans
from casf.robots import Robot
from casf.robots.body_points import SurfacePoints, sample_surface_points
from casf.robots.scene import load_obstacles

SCENARIOS = ("free", "ee", "body", "body-avoidable")
PLACED_AS = {"body-avoidable": "body"}  # a scenario that filters another's placements draws from its rng stream
SWEEP_LINKS = {"panda": ("link3", "link4", "link5"), "ur5e": ("upper_arm_link", "forearm_link", "wrist_1_link")}
EE_CLEAR = math.sqrt(math.log(100.0) / 100.0)  # m: w(d) = exp(−κ d²) < 0.01 at the default κ = 100
START_CLEAR = 0.03  # m between the obstacle and the arm's start
BODY_RADIUS = 0.05
SURFACE_POINTS = 15  # per link: the link points that obstacles are placed through


@functools.cache
def _surface(robot: Robot) -> SurfacePoints:
    """Points on the robot's link surfaces (farthest-point samples, seed 0) and their covering radii."""
    return sample_surface_points(robot.mujoco_model(), sorted(set(robot.point_link.tolist())), SURFACE_POINTS)


def _surface_points(robot: Robot, q: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
    """World positions (..., P, 3) of the surface points at q (..., Q), and their links (P,)."""
    s = _surface(robot)
    return robot.link_points(q, torch.from_numpy(s.local), torch.from_numpy(s.link)), s.link


def _start_clearance(robot: Robot, q: torch.Tensor, centre: np.ndarray, radius: float) -> np.ndarray:
    """The surface points' clearance (less their covering radius) to spheres: centre (..., 1, 3) -> (...,)."""
    x, link = _surface_points(robot, q)
    d = (x - torch.as_tensor(centre)).norm(dim=-1) - radius - torch.from_numpy(_surface(robot).covering_radius[link])
    return d.amin(-1).numpy()


def place_obstacles(robot: Robot, task: str, scenario: str, seeds: list[int]) -> list[list[dict] | None]:
    """The obstacles of ``scenario`` (a name or a scene file) for the episodes with these seeds.

    None for a seed that admits no placement ("body": no link point of the expert's path is
    EE_CLEAR from its end-effector path; "body-avoidable": nor one the oracle avoids); the benchmark
    skips such seeds under every method alike.
    """
    if scenario not in SCENARIOS:
        return [load_obstacles(scenario)] * len(seeds)
    if scenario == "free":
        return [[] for _ in seeds]
    _, plans = expert_plans(robot, task, list(seeds))
    stream = SCENARIOS.index(PLACED_AS.get(scenario, scenario))
    placed = [_place(robot, scenario, torch.from_numpy(plan), np.random.default_rng([stream, seed]))
              for plan, seed in zip(plans, seeds)]
    if scenario != "body-avoidable":
        return placed
    return [p if ok else None for p, ok in zip(placed, avoidable_placements(robot, plans, placed))]


def _place(robot: Robot, scenario: str, q: torch.Tensor, rng: np.random.Generator) -> list[dict] | None:
    ee = robot.ee_point(q).numpy()
    if scenario == "ee":
        t = int(rng.uniform(0.35, 0.65) * (len(ee) - 1))
        radius = rng.uniform(0.04, 0.06)
        return [{"type": "sphere", "center": (ee[t] + rng.normal(0, 0.005, 3)).tolist(), "radius": float(radius)}]
    names = SWEEP_LINKS.get(robot.name, robot.body_names[len(robot.body_names) // 2: -2])
    links = [robot.body_names.index(n) for n in names if n in robot.body_names]
    x, link = _surface_points(robot, q)
    points = x[:, np.isin(link, links)].reshape(-1, 3).numpy()  # (T·P', 3)
    ee_t = torch.from_numpy(ee)
    # every candidate centre: a link point (on the link's hull) moved up to 3 cm away from the end-effector
    # path, 0.5 cm noise: the point stays inside the sphere, so the link, following the expert, runs into it
    near = ee[torch.cdist(torch.from_numpy(points), ee_t).argmin(-1).numpy()]
    away = (points - near) / np.linalg.norm(points - near, axis=1, keepdims=True).clip(1e-9)
    centres = points + rng.uniform(0, 0.03, (len(points), 1)) * away + rng.normal(0, 0.005, points.shape)
    ee_gap = torch.cdist(torch.from_numpy(centres), ee_t).amin(-1).numpy() - BODY_RADIUS
    start_gap = _start_clearance(robot, q[0], centres[:, None], BODY_RADIUS)
    valid = np.flatnonzero((ee_gap >= EE_CLEAR) & (start_gap > START_CLEAR))
    if len(valid) == 0:
        return None
    return [{"type": "sphere", "center": centres[rng.choice(valid)].tolist(), "radius": BODY_RADIUS}]
