"""Obstacles that move across the arm: a sphere or a bar on a straight or curved path through a link that a motion sweeps.

Episode i (seed ``FIRST_SEED`` + i, speed s) is drawn from its seed alone, the same under every method:

- a straight joint-space motion from q₀ to q₁ over ``MOVE_SECONDS`` (both within ``REACH`` rad of the robot's home,
  inside the joint limits), the nominal velocity v = (q₁ − q) / max(T − t, ``SETTLE``) (the motion a policy commands);
- a crossing: a time t* in 30–80 % of the motion and a body point of the forearm, wrist or hand links (``CROSS_LINKS``:
  not the base, a strike there is nobody's to avoid) at q(t*), P; the obstacle's frame passes through P at t*
  with speed s along a random direction e, on a straight line or on a circle of radius ``CURVE_RADIUS``;
- the obstacle: a sphere of radius 5–10 cm, or a bar (a capsule of radius 3 cm and length 30 cm, across its motion:
  a forearm-like bar) — the path redrawn until it starts ``START_CLEAR`` from the arm and never comes within
  ``BASE_CLEAR`` of the robot's base.

The episode runs ``MOVE_SECONDS + AFTER_SECONDS``: 2 s after the motion ends for the obstacle to pass and the arm to go on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from casf.robots import Robot

SPEEDS = (0.25, 0.5, 1.0, 2.0)  # m/s; 2.0 is ISO 13855's hand speed
FIRST_SEED = 300_000
MOVE_SECONDS = 2.0
AFTER_SECONDS = 2.0
SETTLE = 0.25  # s: the nominal's time constant once the motion's time is up
REACH = {"panda": 0.6, "ur5e": 0.6}  # rad about home that q₀ and q₁ stay within
CROSS_LINKS = {"panda": ("link4", "link5", "link6", "link7"), "ur5e": ("forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")}
CURVE_RADIUS = 0.5  # m
START_CLEAR = 0.05  # m between the obstacle and the arm's start
BASE_CLEAR = 0.15  # m between the obstacle's surface and the base's origin, along the whole path
BAR = {"radius": 0.03, "length": 0.3}
TRIES = 50  # directions drawn per episode before another crossing point is drawn


@dataclass(frozen=True)
class MovingEpisode:
    """One episode: the motion, and the obstacle (``spec`` in its own frame) and its path."""

    seed: int
    speed: float
    q_start: np.ndarray  # (Q,)
    q_goal: np.ndarray  # (Q,)
    spec: dict
    path: str  # "straight" or "curved"
    cross_time: float
    cross_point: np.ndarray  # (3,)
    direction: np.ndarray  # (3,) unit, the motion at the crossing
    bend: np.ndarray  # (3,) unit ⟂ direction: towards the curve's centre

    @property
    def seconds(self) -> float:
        return MOVE_SECONDS + AFTER_SECONDS

    def position(self, t: float | np.ndarray) -> np.ndarray:
        """The obstacle frame's position at time(s) t (s): (..., 3)."""
        t = np.asarray(t, dtype=np.float64)[..., None]
        s = self.speed * (t - self.cross_time)
        if self.path == "straight":
            return self.cross_point + s * self.direction
        phi = s / CURVE_RADIUS
        return self.cross_point + CURVE_RADIUS * ((1 - np.cos(phi)) * self.bend + np.sin(phi) * self.direction)

    def velocity(self, t: float | np.ndarray) -> np.ndarray:
        """d/dt of :meth:`position`: (..., 3), of norm ``speed``."""
        t = np.asarray(t, dtype=np.float64)[..., None]
        if self.path == "straight":
            return np.broadcast_to(self.speed * self.direction, t.shape[:-1] + (3,)).copy()
        phi = self.speed * (t - self.cross_time) / CURVE_RADIUS
        return self.speed * (np.sin(phi) * self.bend + np.cos(phi) * self.direction)

    def nominal(self, q: np.ndarray, t: float) -> np.ndarray:
        """The nominal joint velocity at (q, t): (q₁ − q) / max(T − t, ``SETTLE``), rad/s."""
        return (self.q_goal - q) / max(MOVE_SECONDS - t, SETTLE)

    def planned(self, t: float | np.ndarray) -> np.ndarray:
        """The nominal motion's configuration at time(s) t: (..., Q)."""
        f = np.clip(np.asarray(t, dtype=np.float64) / MOVE_SECONDS, 0.0, 1.0)[..., None]
        return self.q_start + f * (self.q_goal - self.q_start)


def _reach(robot: Robot) -> float:
    return REACH.get(robot.name, 0.6)


def _obstacle(rng: np.random.Generator, direction: np.ndarray) -> tuple[dict, float]:
    """A sphere (radius 5–10 cm) or a bar across the direction of motion: (spec in its own frame, its reach from the frame)."""
    if rng.random() < 0.5:
        radius = float(rng.uniform(0.05, 0.10))
        return {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": radius}, radius
    axis = np.cross(direction, rng.normal(size=3))
    axis = axis / np.linalg.norm(axis)
    half = 0.5 * BAR["length"] * axis
    return {"type": "capsule", "a": (-half).tolist(), "b": half.tolist(), "radius": BAR["radius"]}, 0.5 * BAR["length"] + BAR["radius"]


def draw_episode(robot: Robot, seed: int, speed: float) -> MovingEpisode:
    """The episode of ``seed`` at obstacle speed ``speed`` (module docstring)."""
    if not speed > 0.0:
        raise ValueError(f"the obstacle's speed must be > 0 m/s, got {speed}")
    rng = np.random.default_rng([seed, 7])
    lower, upper = robot.joint_limits.lower.numpy(), robot.joint_limits.upper.numpy()
    home = robot.home.numpy()
    reach = _reach(robot)
    names = CROSS_LINKS.get(robot.name, robot.body_names[len(robot.body_names) // 2:])
    links = [robot.body_names.index(n) for n in names if n in robot.body_names]
    on_links = np.isin(robot.point_link.numpy(), links)
    base = robot.frames(torch.as_tensor(home)[None])[1][0, 1].numpy()  # the first body's origin (the base)
    radius = robot.point_radius.numpy()
    while True:
        q_start = np.clip(home + rng.uniform(-reach, reach, home.shape), lower + 0.05, upper - 0.05)
        q_goal = np.clip(q_start + rng.uniform(-reach, reach, home.shape), lower + 0.05, upper - 0.05)
        cross_time = float(rng.uniform(0.3, 0.8) * MOVE_SECONDS)
        episode = MovingEpisode(seed, float(speed), q_start, q_goal, {}, "straight", cross_time, np.zeros(3), np.zeros(3), np.zeros(3))
        points = robot.body_points(torch.as_tensor(episode.planned(cross_time))[None])[0].numpy()
        cross = points[rng.choice(np.flatnonzero(on_links))]
        start = robot.body_points(torch.as_tensor(q_start)[None])[0].numpy()
        times = np.linspace(0.0, episode.seconds, 81)
        for _ in range(TRIES):
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            bend = np.cross(direction, rng.normal(size=3))
            bend /= np.linalg.norm(bend)
            spec, extent = _obstacle(rng, direction)
            path = "curved" if rng.random() < 0.5 else "straight"
            candidate = MovingEpisode(seed, float(speed), q_start, q_goal, spec, path, cross_time, cross, direction, bend)
            track = candidate.position(times)
            first = np.linalg.norm(start - track[0], axis=1) - radius - extent
            if first.min() > START_CLEAR and np.linalg.norm(track - base, axis=1).min() - extent > BASE_CLEAR:
                return candidate


def moving_episodes(robot: Robot, speed: float, count: int, first_seed: int = FIRST_SEED) -> list[MovingEpisode]:
    """``count`` episodes, seeds ``first_seed`` … ``first_seed + count − 1``."""
    return [draw_episode(robot, first_seed + i, speed) for i in range(count)]
