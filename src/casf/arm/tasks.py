"""The four manipulation tasks (modelled on the paper's real-robot tasks): layout, expert plan, progress, success.

Every task is laid out relative to the robot's home end-effector position ``origin`` (world
metres), so one definition serves the Panda and the UR5e. A seed draws an instance: object
and goal positions and the scripted expert's end-effector via-points, traversed with
minimum-jerk timing at :data:`EXPERT_SPEED`.

    pillar  reach a goal behind a pillar, round its left or its right side (a fair coin per seed:
            the demonstrations are bimodal)
    shelf   reach into a shelf, take the object, carry it over a box and lower it in
            (grasping simplified: the object attaches to the hand within GRASP_RADIUS, and is
            released when it is inside the box's footprint below its rim)
    saw     a back-and-forth stroke of ±SAW_STROKE along y through a drawn centre, twice each way
    hammer  move above a nail, strike down onto its head, lift

Observation features (what the policy sees beside q): pillar the goal; shelf the object's
current position and the box's; saw the stroke's centre; hammer the nail head.
Task geometry (pillar, shelf, box, nail, saw line) is drawn and judged, not collided with:
the counted obstacles are the scenario's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TASKS = ("pillar", "shelf", "saw", "hammer")
EXPERT_SPEED = 0.25  # m/s, mean speed of the expert's segments
STRIKE_SPEED = 0.5  # m/s, the hammer's downward stroke
HOLD = 1.0  # s the expert holds its last via-point
REACH_TOLERANCE = 0.03  # m
GRASP_RADIUS = 0.025  # m
SAW_STROKE = 0.10  # m
PILLAR_RADIUS = 0.04  # m


@dataclass
class TaskInstance:
    """One seeded instance: via-points (W, 3) and segment durations (W − 1,) s, the layout, the drawn geometry."""

    task: str
    seed: int
    waypoints: np.ndarray
    durations: np.ndarray
    layout: dict[str, np.ndarray]
    geoms: list[dict] = field(default_factory=list)


def _box(center, half) -> dict:
    return {"type": "box", "center": [float(c) for c in center], "half_extents": [float(h) for h in half]}


def sample_task(task: str, origin: np.ndarray, seed: int) -> TaskInstance:
    """The instance of ``task`` for ``seed``, laid out around ``origin`` (3,)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    rng = np.random.default_rng([TASKS.index(task), seed])
    o = np.asarray(origin, dtype=np.float64)
    u = lambda lo, hi: rng.uniform(lo, hi)  # noqa: E731
    if task == "pillar":
        pillar = o + [0.13, 0.0, 0.0]
        goal = o + [0.26 + u(-0.03, 0.03), u(-0.05, 0.05), u(-0.03, 0.03)]
        side = 1.0 if rng.random() < 0.5 else -1.0
        via = pillar + [0.0, side * 0.13, 0.0]
        points = [o, via, goal]
        layout = {"goal": goal, "pillar": pillar, "side": np.array([side])}
        geoms = [{"type": "cylinder", "center": pillar.tolist(), "axis": [0, 0, 1], "radius": PILLAR_RADIUS, "half_height": 0.15}]
        speeds = [EXPERT_SPEED] * 2
    elif task == "shelf":
        obj = o + [0.16 + u(-0.02, 0.02), u(-0.08, 0.08), 0.10]
        box = o + [0.02 + u(-0.03, 0.03), -0.26 + u(-0.03, 0.03), -0.10]
        pre = obj - [0.10, 0.0, 0.0]
        points = [o, pre, obj, obj + [0, 0, 0.02], pre + [0, 0, 0.02], box + [0, 0, 0.16], box + [0, 0, 0.05]]
        layout = {"object": obj, "box": box}
        shelf_z = obj[2] - 0.02
        geoms = [_box(o + [0.19, 0.0, shelf_z - o[2] - 0.01], [0.06, 0.14, 0.01]),  # shelf board
                 _box(o + [0.19, 0.0, shelf_z - o[2] + 0.12], [0.06, 0.14, 0.01]),
                 _box(box + [0, 0, 0.0], [0.06, 0.06, 0.005]), _box(box + [0.06, 0, 0.03], [0.005, 0.06, 0.03]),
                 _box(box + [-0.06, 0, 0.03], [0.005, 0.06, 0.03]), _box(box + [0, 0.06, 0.03], [0.06, 0.005, 0.03]),
                 _box(box + [0, -0.06, 0.03], [0.06, 0.005, 0.03])]
        speeds = [EXPERT_SPEED, 0.5 * EXPERT_SPEED, 0.5 * EXPERT_SPEED, 0.5 * EXPERT_SPEED, EXPERT_SPEED, 0.5 * EXPERT_SPEED]
    elif task == "saw":
        centre = o + [0.12 + u(-0.03, 0.03), u(-0.05, 0.05), u(-0.06, 0.0)]
        a, b = centre - [0, SAW_STROKE, 0], centre + [0, SAW_STROKE, 0]
        points = [o, a, b, a, b, a]
        layout = {"centre": centre}
        geoms = [{"type": "capsule", "a": (a - [0, 0, 0.03]).tolist(), "b": (b - [0, 0, 0.03]).tolist(), "radius": 0.01}]
        speeds = [EXPERT_SPEED] * 5
    else:
        nail = o + [0.16 + u(-0.03, 0.03), u(-0.10, 0.10), -0.12 + u(0.0, 0.03)]
        points = [o, nail + [0, 0, 0.15], nail + [0, 0, 0.01], nail + [0, 0, 0.10]]
        layout = {"nail": nail}
        geoms = [{"type": "cylinder", "center": (nail - [0, 0, 0.02]).tolist(), "axis": [0, 0, 1], "radius": 0.006, "half_height": 0.02},
                 {"type": "cylinder", "center": nail.tolist(), "axis": [0, 0, 1], "radius": 0.015, "half_height": 0.003}]
        speeds = [EXPERT_SPEED, STRIKE_SPEED, EXPERT_SPEED]
    points = np.stack(points)
    durations = np.linalg.norm(np.diff(points, axis=0), axis=1) / np.asarray(speeds)
    return TaskInstance(task, seed, points, np.maximum(durations, 0.2), layout, geoms)


def expert_path(instance: TaskInstance, dt: float) -> np.ndarray:
    """End-effector targets (T, 3) every ``dt`` s: minimum-jerk segments s = 10τ³ − 15τ⁴ + 6τ⁵, then HOLD s still."""
    out = [instance.waypoints[:1]]
    for a, b, duration in zip(instance.waypoints[:-1], instance.waypoints[1:], instance.durations):
        tau = np.arange(1, int(np.ceil(duration / dt)) + 1) / np.ceil(duration / dt)
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        out.append(a + s[:, None] * (b - a))
    out.append(np.repeat(instance.waypoints[-1:], int(round(HOLD / dt)), axis=0))
    return np.concatenate(out)


class TaskProgress:
    """What an episode has achieved so far, fed the end-effector position after every control step.

    ``features()`` (F,) the observation features; ``object`` the shelf object's position (None otherwise);
    ``success`` whether the task is done (pillar: the goal reached without entering the pillar; shelf: the
    object in the box; saw: both stroke ends visited alternately four times; hammer: the nail head
    reached from at least 8 cm above it).
    """

    def __init__(self, instance: TaskInstance):
        self.instance = instance
        self.layout = instance.layout
        self.object = self.layout["object"].copy() if instance.task == "shelf" else None
        self.attached = self.placed = self.pillar_hit = False
        self.visits: list[int] = []
        self.raised = False
        self.reached = False

    def features(self) -> np.ndarray:
        task, lay = self.instance.task, self.layout
        if task == "pillar":
            return lay["goal"].copy()
        if task == "shelf":
            return np.concatenate([self.object, lay["box"]])
        return (lay["centre"] if task == "saw" else lay["nail"]).copy()

    def update(self, ee: np.ndarray) -> None:
        task, lay = self.instance.task, self.layout
        if task == "pillar":
            self.pillar_hit |= bool(np.linalg.norm((ee - lay["pillar"])[:2]) < PILLAR_RADIUS and abs(ee[2] - lay["pillar"][2]) < 0.15)
            self.reached = bool(np.linalg.norm(ee - lay["goal"]) < REACH_TOLERANCE)
        elif task == "shelf":
            if not self.attached and not self.placed and np.linalg.norm(ee - self.object) < GRASP_RADIUS:
                self.attached = True
            if self.attached:
                self.object = ee.copy()
                inside = np.abs((ee - lay["box"])[:2]).max() < 0.05 and ee[2] - lay["box"][2] < 0.07
                if inside:
                    self.attached, self.placed = False, True
                    self.object = lay["box"] + [0, 0, 0.01]
        elif task == "saw":
            ends = lay["centre"] + np.array([[0, -SAW_STROKE, 0], [0, SAW_STROKE, 0]])
            near = np.linalg.norm(ends - ee, axis=1) < REACH_TOLERANCE
            for end in np.flatnonzero(near):
                if not self.visits or self.visits[-1] != end:
                    self.visits.append(int(end))
        else:
            above = ee[2] - lay["nail"][2]
            self.raised |= bool(above > 0.08 and np.linalg.norm((ee - lay["nail"])[:2]) < 0.05)
            self.reached |= bool(self.raised and above < 0.02 and np.linalg.norm((ee - lay["nail"])[:2]) < 0.02)

    @property
    def success(self) -> bool:
        task = self.instance.task
        if task == "pillar":
            return self.reached and not self.pillar_hit
        if task == "shelf":
            return self.placed
        if task == "saw":
            return len(self.visits) >= 4
        return self.reached
