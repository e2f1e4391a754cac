"""Obstacle placements per episode: none, on the end-effector's path, or across the arm's sweep alone.

    free   no obstacle
    ee     a sphere (radius 4–6 cm) on the expert's end-effector path, between 35 % and 65 % of it
    body   a sphere (radius 5 cm) through a point of the elbow / forearm / wrist links along the expert's
           joint path, at least EE_CLEAR from every point of the end-effector's path: a filter that
           watches the end-effector alone never feels it (w < 0.01 at κ = 100 beyond 21.5 cm), while
           the arm, if it follows the demonstrated motion, runs into it
    FILE   a scene JSON {"obstacles": [...]} (world metres), the same for every episode

Placements are drawn from the episode's seed (and the expert plan of that seed), so episode i
meets the same obstacle under every method.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from casf.arm.demos import expert_plans
from casf.robots import Robot
from casf.robots.scene import load_obstacles

SCENARIOS = ("free", "ee", "body")
SWEEP_LINKS = {"panda": ("link3", "link4", "link5"), "ur5e": ("upper_arm_link", "forearm_link", "wrist_1_link")}
EE_CLEAR = math.sqrt(math.log(100.0) / 100.0)  # m: w(d) = exp(−κ d²) < 0.01 at the default κ = 100
START_CLEAR = 0.03  # m between the obstacle and the arm's start
BODY_RADIUS = 0.05


def _point_clearance(robot: Robot, q: torch.Tensor, centre: np.ndarray, radius: float) -> np.ndarray:
    """casf's clearance of the body points (inflated by their links' covering radii) to spheres: centre (..., 1, 3) -> (...,)."""
    x = robot.body_points(q)
    d = (x - torch.as_tensor(centre)).norm(dim=-1) - radius - robot.covering_radius[robot.point_link]
    return d.amin(-1).numpy()


def place_obstacles(robot: Robot, task: str, scenario: str, seeds: list[int]) -> list[list[dict] | None]:
    """The obstacles of ``scenario`` (a name or a scene file) for the episodes with these seeds.

    None for a seed that admits no placement ("body": no link point of the expert's path is
    EE_CLEAR from its end-effector path); the benchmark skips such seeds under every method alike.
    """
    if scenario not in SCENARIOS:
        return [load_obstacles(scenario)] * len(seeds)
    if scenario == "free":
        return [[] for _ in seeds]
    _, plans = expert_plans(robot, task, list(seeds))
    return [_place(robot, scenario, torch.from_numpy(plan), np.random.default_rng([SCENARIOS.index(scenario), seed]))
            for plan, seed in zip(plans, seeds)]


def _place(robot: Robot, scenario: str, q: torch.Tensor, rng: np.random.Generator) -> list[dict] | None:
    ee = robot.ee_point(q).numpy()
    if scenario == "ee":
        t = int(rng.uniform(0.35, 0.65) * (len(ee) - 1))
        radius = rng.uniform(0.04, 0.06)
        return [{"type": "sphere", "center": (ee[t] + rng.normal(0, 0.005, 3)).tolist(), "radius": float(radius)}]
    names = SWEEP_LINKS.get(robot.name, robot.body_names[len(robot.body_names) // 2: -2])
    links = [robot.body_names.index(n) for n in names if n in robot.body_names]
    points = robot.body_points(q)[:, np.isin(robot.point_link.numpy(), links)].reshape(-1, 3).numpy()  # (T·P', 3)
    ee_t = torch.from_numpy(ee)
    # every candidate centre: a link point (on the link's hull) moved up to 3 cm away from the end-effector
    # path, 0.5 cm noise: the point stays inside the sphere, so the link, following the expert, runs into it
    near = ee[torch.cdist(torch.from_numpy(points), ee_t).argmin(-1).numpy()]
    away = (points - near) / np.linalg.norm(points - near, axis=1, keepdims=True).clip(1e-9)
    centres = points + rng.uniform(0, 0.03, (len(points), 1)) * away + rng.normal(0, 0.005, points.shape)
    ee_gap = torch.cdist(torch.from_numpy(centres), ee_t).amin(-1).numpy() - BODY_RADIUS
    start_gap = _point_clearance(robot, q[0], centres[:, None], BODY_RADIUS)
    valid = np.flatnonzero((ee_gap >= EE_CLEAR) & (start_gap > START_CLEAR))
    if len(valid) == 0:
        return None
    return [{"type": "sphere", "center": centres[rng.choice(valid)].tolist(), "radius": BODY_RADIUS}]
