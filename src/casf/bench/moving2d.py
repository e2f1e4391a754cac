"""LASA with a moving obstacle: a circle that crosses each test trajectory, every method, judged by exact geometry.

Scene (per shape, direction and speed): the LASA policies of :mod:`casf.bench.lasa` (trained on demonstrations
0–5, the same cache), the test demonstration's starts, and one circle of the protocol's radius that passes the
test demonstration's point at half its arc length, c, at the time the demonstration does, t_c: centre
p(t) = c + (t − t_c) u, u = f × the demonstration's mean speed along −τ (``head-on``), the left normal of τ
(``side``) or τ (``behind``), τ the demonstration's direction at c. The rollouts run 1.2 × the demonstration's
length plus the time the circle needs to pass a point (2 (r + 0.1) / ‖u‖), so a policy has time to go on after it.

Methods: ``none``; ``casf-barrier-static`` (today's barrier, told where the circle is at every control step, not how it
moves); ``casf-barrier`` and ``casf-directional`` with the circle as a :class:`casf.Moving` field (the relative barrier,
giving way); ``cbf`` (the time-varying CBF-QP); ``projection`` (ḋ >= 0 on contact). The barriers go round the way their
flow slides (``side="flow"``: the plan's exits of ``side="plan"`` are where the still circle was). The handler works in
the policy's flow time (``time_unit`` = (T_p − 1) Δt); the circle's velocity is per second of the protocol's Δt.

A still policy (v = 0) stands at c while the circle passes through it: each handler must step it aside.

Truth: the exact distance to the circle at each control step's time (the circle's known path), in float64.
Metrics per (shape, direction, speed, method), over the starts: M.P.D., the starts that penetrate, success
(at the goal, never inside), the masked Fréchet distance to the unshaped rollout of the same start as in Table II
(pairs kept where the unshaped rollout is clear of the circle *at that time* by δ), the ticks the handler called
infeasible, and the mean control-step time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from casf.bench.lasa import FLOAT32_MARGIN, METHOD_PARAMS, LasaProtocol, perturbed_starts, rollout, shape_policy, single_thread
from casf.data.lasa import LasaShape, load_lasa
from casf.eval.metrics import discrete_frechet
from casf.fields import Moving, Sphere
from casf.handler import ConstraintHandler
from casf.integrators import handler_euler
from casf.methods import make_handler
from casf.policy import SFPConfig

SPEEDS = (0.25, 0.5, 1.0)  # × the test demonstration's mean speed
DIRECTIONS = ("head-on", "side", "behind")
METHODS = ("none", "casf-barrier-static", "casf-barrier", "casf-directional", "cbf", "projection")
PASS_MARGIN = 0.1  # the circle has passed a point once its centre is r + this beyond it
STILL_SUBSTEPS = 20  # the still policy's sub-steps per control step


@dataclass(frozen=True)
class Crossing:
    """A circle of ``radius`` whose centre moves as p(t) = ``centre0`` + t ``velocity`` (t in seconds of the protocol's Δt)."""

    direction: str
    factor: float
    centre0: np.ndarray  # (2,)
    velocity: np.ndarray  # (2,)
    radius: float
    point: np.ndarray  # (2,) c, the test demonstration's point it crosses
    time: float  # t_c

    def centre(self, t: np.ndarray | float) -> np.ndarray:
        """p(t) (..., 2) for times t (...)."""
        return self.centre0 + np.asarray(t, dtype=np.float64)[..., None] * self.velocity

    def clearance(self, points: np.ndarray, t: np.ndarray | float) -> np.ndarray:
        """The exact signed distance of points (..., 2) to the circle at times t (broadcast with points[..., 0])."""
        return np.linalg.norm(np.asarray(points, dtype=np.float64) - self.centre(t), axis=-1) - self.radius

    def passing_time(self) -> float:
        """How long the circle takes to pass a point: 2 (r + ``PASS_MARGIN``) / ‖u‖."""
        return 2.0 * (self.radius + PASS_MARGIN) / float(np.linalg.norm(self.velocity))


def crossing(shape: LasaShape, protocol: LasaProtocol, direction: str, factor: float) -> Crossing:
    """The circle that meets the test demonstration at half its arc length when the demonstration gets there."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    if not factor > 0.0:
        raise ValueError(f"the circle's speed factor must be > 0, got {factor}")
    truth = shape.demos[protocol.test_demo].numpy().astype(np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    i = int(np.clip(np.searchsorted(arc, arc[-1] / 2), 1, len(truth) - 2))
    tangent = truth[i + 1] - truth[i - 1]
    tangent = tangent / np.linalg.norm(tangent)
    heading = {"head-on": -tangent, "behind": tangent, "side": np.array([-tangent[1], tangent[0]])}[direction]
    mean_speed = arc[-1] / ((len(truth) - 1) * shape.dt)
    velocity = factor * mean_speed * heading
    t_c = i * shape.dt
    return Crossing(direction, float(factor), truth[i] - t_c * velocity, velocity, protocol.obstacle_radius, truth[i], t_c)


def moving_handler(method: str, scene: Crossing, time_unit: float) -> tuple[ConstraintHandler | None, Moving | None, bool]:
    """(handler, its circle, whether the circle's velocity is told): the method over a Moving circle, in float32."""
    if method == "none":
        return None, None, False
    circle = Moving(Sphere([0.0, 0.0], scene.radius))
    base = "casf-barrier" if method == "casf-barrier-static" else method
    params = {**METHOD_PARAMS[base], "margin": FLOAT32_MARGIN}  # every method keeps float32's rounding (the truth is float64)
    handler = make_handler(base, [circle], **params).float()
    handler.time_unit = time_unit
    return handler, circle, method != "casf-barrier-static"


def _placer(circle: Moving | None, scene: Crossing, dt: float, told: bool) -> Callable[[int], None] | None:
    """world(i): the circle where it is at control step i (and how it moves where the method is told)."""
    if circle is None:
        return None
    velocity = torch.as_tensor(scene.velocity)

    def place(i: int) -> None:
        circle.update(position=torch.as_tensor(scene.centre(i * dt)), velocity=velocity if told else None)

    return place


def masked_frechet_in_time(path: np.ndarray, reference: np.ndarray, dt: float, scene: Crossing, delta: float,
                           n: int = 300) -> float:
    """Table II's masked Fréchet with the mask in time: both (T, 2) resampled by arc length to n points (with the time each
    point is passed), pairs kept where the reference is clear of the circle at its time by δ; NaN if none is kept."""
    def resample(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64)
        t = dt * np.arange(len(p))
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        targets = np.linspace(0.0, s[-1], n) if s[-1] > 0 else np.zeros(n)
        return np.stack([np.interp(targets, s, c) for c in (p[:, 0], p[:, 1], t)], axis=1)

    a, r = resample(path), resample(reference)
    keep = scene.clearance(r[:, :2], r[:, 2]) > delta
    return discrete_frechet(a[keep, :2], r[keep, :2]) if keep.any() else float("nan")


def still_policy(handler: ConstraintHandler | None, circle: Moving | None, told: bool, scene: Crossing, dt: float) -> dict:
    """A state held at c (v = 0) while the circle passes through it, over 2 t_c: its least clearance and how far it moved."""
    x = torch.as_tensor(scene.point, dtype=torch.float32)[None]
    steps = int(np.ceil(2 * scene.time / dt))
    place = _placer(circle, scene, dt, told)
    worst, moved = float("inf"), 0.0
    for i in range(steps):
        if handler is not None:
            place(i)
            x = handler_euler(lambda a, t: torch.zeros_like(a), handler, x, 0.0, dt / handler.time_unit, STILL_SUBSTEPS)
        worst = min(worst, float(scene.clearance(x[0].double().numpy(), (i + 1) * dt)))
        moved = max(moved, float(np.linalg.norm(x[0].double().numpy() - scene.point)))
    return {"still_min_clearance": worst, "still_penetrated": bool(worst < 0.0), "still_moved": moved}


def run_crossing(shape: LasaShape, policy, protocol: LasaProtocol, scene: Crossing, methods: Sequence[str],
                 starts: torch.Tensor) -> tuple[list[dict], dict[str, np.ndarray]]:
    """Every method's rollouts from ``starts`` (S, 2) past one moving circle: rows and paths (T, S, 2)."""
    truth = shape.demos[protocol.test_demo]
    goal = truth[-1].float()
    dt = shape.dt
    steps = int(round(protocol.budget_factor * len(truth) + scene.passing_time() / dt))
    time_unit = (policy.config.pred_horizon - 1) * dt
    times = dt * np.arange(steps + 1)
    paths, rows = {}, []
    for method in ("none", *[m for m in methods if m != "none"]):
        handler, circle, told = moving_handler(method, scene, time_unit)
        began = time.perf_counter()
        with single_thread():
            path = rollout(policy, handler, starts, dt, steps, goal, protocol.goal_tolerance, protocol.observation,
                           protocol.commanded_velocity, world=_placer(circle, scene, dt, told)).double().numpy()
        seconds = time.perf_counter() - began
        paths[method] = path
        if method not in methods:
            continue
        clear = scene.clearance(path, times[:, None])  # (T + 1, S)
        depth = np.maximum(0.0, -clear)
        at_goal = np.linalg.norm(path[-1] - goal.numpy(), axis=-1) <= protocol.goal_tolerance
        frechet = [masked_frechet_in_time(path[:, s], paths["none"][:, s], dt, scene, protocol.clear_margin)
                   for s in range(path.shape[1])]
        infeasible = getattr(handler, "infeasible_samples", getattr(handler, "relaxed_samples", 0)) if handler else 0
        still = still_policy(*moving_handler(method, scene, 1.0), scene, dt) if method != "none" else {}
        rows.append({"task": shape.name, "direction": scene.direction, "speed_factor": scene.factor,
                     "speed": float(np.linalg.norm(scene.velocity)), "method": method,
                     "mpd": float(depth.max()), "penetrated": int((depth.max(axis=0) > 0).sum()), "starts": int(path.shape[1]),
                     "min_clearance": float(clear.min()), "success": float(np.mean(at_goal & (depth.max(axis=0) == 0))),
                     "reached": float(np.mean(at_goal)),
                     "masked_frechet": float(np.nanmean(frechet)) if not np.isnan(frechet).all() else float("nan"),
                     "infeasible_ticks": int(infeasible), "step_ms": 1000.0 * seconds / steps, **still})
    return rows, paths


def run_moving2d(shapes: Sequence[str], methods: Sequence[str], protocol: LasaProtocol, config: SFPConfig, cache: Path,
                 speeds: Sequence[float] = SPEEDS, directions: Sequence[str] = DIRECTIONS, progress: bool = True,
                 log: Callable[[str], None] = print) -> tuple[list[dict], dict]:
    """Every shape × direction × speed: rows, the unobstructed success per shape, and one scene's paths for the figure
    ({"scene", "paths", "shape"} of the first shape's first direction at the middle speed)."""
    rows, figure = [], {}
    for name in shapes:
        shape = load_lasa(name, protocol.downsample)
        policy = shape_policy(shape, protocol, config, cache, progress)
        starts = perturbed_starts(shape, protocol, config.seed)
        free = _unobstructed_success(shape, policy, protocol, starts)
        cells = [(d, f) for d in directions for f in speeds]
        for direction, factor in tqdm(cells, desc=name, disable=not progress, leave=False):
            scene = crossing(shape, protocol, direction, factor)
            cell_rows, paths = run_crossing(shape, policy, protocol, scene, methods, starts)
            for r in cell_rows:
                r["unobstructed_success"] = free
            rows.extend(cell_rows)
            if not figure and factor == speeds[len(speeds) // 2]:
                figure = {"scene": scene, "paths": paths, "shape": shape, "protocol": protocol}
        worst = max((r["mpd"] for r in rows if r["task"] == name and r["method"] != "none"), default=0.0)
        log(f"{name}: unobstructed success {free:.2f}; worst M.P.D. over the shaped methods {worst:.4f}")
    return rows, figure


def _unobstructed_success(shape: LasaShape, policy, protocol: LasaProtocol, starts: torch.Tensor) -> float:
    """The unshaped policy's success without an obstacle (the rate the target compares with)."""
    truth = shape.demos[protocol.test_demo]
    goal = truth[-1].float()
    steps = int(round(protocol.budget_factor * len(truth)))
    with single_thread():
        path = rollout(policy, None, starts, shape.dt, steps, goal, protocol.goal_tolerance, protocol.observation,
                       protocol.commanded_velocity).numpy()
    return float(np.mean(np.linalg.norm(path[-1] - goal.numpy(), axis=-1) <= protocol.goal_tolerance))


def summary(rows: list[dict]) -> list[dict]:
    """Per method and speed over shapes and directions: penetrated rollouts, M.P.D., success, masked F.D., still policy."""
    out = []
    for method in dict.fromkeys(r["method"] for r in rows):
        for factor in sorted({r["speed_factor"] for r in rows}):
            cell = [r for r in rows if r["method"] == method and r["speed_factor"] == factor]
            still = [r for r in cell if "still_penetrated" in r]
            out.append({"method": method, "speed_factor": factor, "cells": len(cell),
                        "rollouts": sum(r["starts"] for r in cell), "penetrated": sum(r["penetrated"] for r in cell),
                        "mpd": max(r["mpd"] for r in cell), "success": float(np.mean([r["success"] for r in cell])),
                        "unobstructed_success": float(np.mean([r["unobstructed_success"] for r in cell])),
                        "masked_frechet": float(np.nanmean([r["masked_frechet"] for r in cell])),
                        "infeasible_ticks": sum(r["infeasible_ticks"] for r in cell),
                        "still_penetrated": sum(r["still_penetrated"] for r in still) if still else None,
                        "step_ms": float(np.mean([r["step_ms"] for r in cell]))})
    return out


def format_table(summary_rows: list[dict]) -> str:
    """The summary as a Markdown table."""
    lines = ["| method | speed × demo | rollouts | penetrated | M.P.D. | success (unobstructed) | masked F.D. | "
             "still policy hit | infeasible ticks | step (ms) |", "| --- " * 10 + "|"]
    for r in summary_rows:
        still = "–" if r["still_penetrated"] is None else f"{r['still_penetrated']} of {r['cells']}"
        lines.append(f"| {r['method']} | {r['speed_factor']:.2f} | {r['rollouts']} | {r['penetrated']} | {r['mpd']:.4f} | "
                     f"{r['success']:.2f} ({r['unobstructed_success']:.2f}) | {r['masked_frechet']:.3f} | {still} | "
                     f"{r['infeasible_ticks']} | {r['step_ms']:.1f} |")
    return "\n".join(lines)
