"""The barrier's discrete-time guarantee under pressure: many constraints at once, persistent pushes.

Every scene holds casf fields and, beside them, the same geometry written out in NumPy
(the independent truth the clearances are measured with). A rollout pushes each of N
random starts toward a target at a fixed speed, x ← x + h ṽ with h from the shaper's
:meth:`casf.CASF.euler_step` under a cap (the step a user would take), and records the
smallest true clearance, non-finite values and the mean step as a fraction of the cap.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from matplotlib.path import Path as PolygonPath
from torch import Tensor

from casf.bench.sdf_scenes import u_shape
from casf.checks import require_count, require_number
from casf.fields import DistanceField, HalfSpace, InsideBox, Negation, Sphere
from casf.shaping import CASF

F64 = torch.float64


@dataclass
class BarrierScene:
    """Fields for the shaper, the true clearance (N, D) -> (N,) in NumPy, and a sampler of (starts, targets)."""

    name: str
    fields: list[DistanceField]
    clearance: Callable[[np.ndarray], np.ndarray]
    sample: Callable[[torch.Generator, int], tuple[Tensor, Tensor]]
    convex: bool


def _outside(clearance, draw: Callable[[int], Tensor], n: int, min_clearance: float = 0.05) -> Tensor:
    """n points from ``draw`` whose true clearance exceeds ``min_clearance`` (rejection sampling)."""
    kept, count = [], 0
    while count < n:
        x = draw(4 * n)
        x = x[torch.from_numpy(clearance(x.numpy()) > min_clearance)]
        kept.append(x)
        count += len(x)
    return torch.cat(kept)[:n]


def _halfspaces(normals: np.ndarray, offsets: np.ndarray):
    return lambda x: (x @ normals.T - offsets).min(-1)


def _polytope_scene(name: str, normals: np.ndarray, spread: float) -> BarrierScene:
    """Feasible inside {n_k·x >= −1}: starts near the origin, targets far outside (pushes into faces and corners)."""
    offsets = -np.ones(len(normals))
    clearance = _halfspaces(normals, offsets)
    dim = normals.shape[1]

    def sample(g, n):
        starts = _outside(clearance, lambda m: 0.5 * torch.randn(m, dim, generator=g, dtype=F64), n)
        return starts, spread * torch.nn.functional.normalize(torch.randn(n, dim, generator=g, dtype=F64), dim=-1)

    return BarrierScene(name, [HalfSpace(normals, offsets)], clearance, sample, True)


def _spheres_clearance(centres: np.ndarray, radii: np.ndarray):
    return lambda x: (np.linalg.norm(x[:, None] - centres, axis=-1) - radii).min(-1)


def _segment_distance(x: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Unsigned distance from points (N, 2) to a closed polygon's edges."""
    a, b = vertices, np.roll(vertices, -1, 0)
    ab = b - a
    t = np.clip(((x[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(x[:, None] - (a + t[..., None] * ab), axis=-1).min(-1)


def barrier_scenes() -> dict[str, BarrierScene]:
    """The scenes of the interacting-constraints issue, plus two non-convex ones."""
    rng = np.random.default_rng(0)
    scenes: dict[str, BarrierScene] = {}

    centres, radii = np.array([[-0.3, 0.0], [0.3, 0.0]]), np.array([0.3, 0.3])
    touching = _spheres_clearance(centres, radii)

    def sample_touching(g, n):
        starts = _outside(touching, lambda m: 3.0 * torch.rand(m, 2, generator=g, dtype=F64) - 1.5, n)
        return starts, 0.3 * torch.randn(n, 2, generator=g, dtype=F64)

    scenes["two-touching-spheres"] = BarrierScene("two-touching-spheres", [Sphere(centres, radii)], touching, sample_touching, True)

    angles = np.deg2rad([90.0, 210.0, 330.0])
    scenes["three-halfspaces-2d"] = _polytope_scene("three-halfspaces-2d", np.stack([np.cos(angles), np.sin(angles)], -1), 3.0)
    normals = rng.standard_normal((20, 7))
    scenes["twenty-halfspaces-7d"] = _polytope_scene("twenty-halfspaces-7d", normals / np.linalg.norm(normals, axis=-1, keepdims=True), 4.0)
    wedge = np.array([[np.cos(a), np.sin(a)] for a in np.deg2rad([60.0, 120.0])])
    scenes["wedge"] = _polytope_scene("wedge", wedge, 3.0)

    box_clearance = lambda x: np.minimum(x + 1.0, 1.0 - x).min(-1)  # noqa: E731

    def sample_box(g, n):
        starts = _outside(box_clearance, lambda m: 1.8 * torch.rand(m, 2, generator=g, dtype=F64) - 0.9, n)
        corners = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]], dtype=F64)
        return starts, 1.5 * corners[torch.randint(0, 4, (n,), generator=g)] + 0.2 * torch.randn(n, 2, generator=g, dtype=F64)

    scenes["box-corner"] = BarrierScene("box-corner", [InsideBox([-1.0, -1.0], [1.0, 1.0])], box_clearance, sample_box, True)

    beside = lambda x: np.minimum(np.linalg.norm(x - [0.0, 0.35], axis=-1) - 0.3, x[:, 1])  # noqa: E731

    def sample_beside(g, n):
        starts = _outside(beside, lambda m: torch.stack([3.0 * torch.rand(m, generator=g, dtype=F64) - 1.5,
                                                         1.5 * torch.rand(m, generator=g, dtype=F64)], -1), n)
        return starts, torch.tensor([0.0, 0.0], dtype=F64) + 0.2 * torch.randn(n, 2, generator=g, dtype=F64)

    scenes["sphere-beside-halfspace"] = BarrierScene(
        "sphere-beside-halfspace", [Sphere([0.0, 0.35], 0.3), HalfSpace([0.0, 1.0], 0.0)], beside, sample_beside, True)

    inside_ball = lambda x: 1.0 - np.linalg.norm(x, axis=-1)  # noqa: E731

    def sample_ball(g, n):
        starts = _outside(inside_ball, lambda m: 1.8 * torch.rand(m, 3, generator=g, dtype=F64) - 0.9, n)
        return starts, 2.0 * torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=-1)

    scenes["inside-sphere-3d"] = BarrierScene("inside-sphere-3d", [Negation(Sphere([0.0, 0.0, 0.0], 1.0))], inside_ball, sample_ball, False)

    polygon = u_shape()
    verts = polygon.vertices.numpy()
    path = PolygonPath(verts)

    def u_clearance(x):
        sign = np.where(path.contains_points(x), -1.0, 1.0)
        return sign * _segment_distance(x, verts)

    def sample_u(g, n):
        starts = _outside(u_clearance, lambda m: 3.0 * torch.rand(m, 2, generator=g, dtype=F64) - 1.5, n)
        return starts, torch.tensor([0.0, -0.05], dtype=F64) + 0.1 * torch.randn(n, 2, generator=g, dtype=F64)

    scenes["u-shape"] = BarrierScene("u-shape", [polygon], u_clearance, sample_u, False)
    return scenes


def push_rollouts(shaper: CASF, scene: BarrierScene, *, rollouts: int, speed: float, cap: float, steps: int,
                  seed: int) -> dict:
    """Push ``rollouts`` starts toward their targets for ``steps`` Euler steps (h <= cap each); true clearances.

    Returns the smallest clearance over every visited state, the count of rollouts that went
    below 0, the count of non-finite states or steps, the mean and 5th percentile of h / cap
    over the steps of *moving* samples (shaped speed ‖ṽ‖ >= 0.1 ‖v‖: a sample wedged into a
    crevice or pinned at an equilibrium has nowhere to go, and its step length is moot),
    the fraction of steps that are moving, and the wall time.
    """
    g = torch.Generator().manual_seed(seed)
    x, target = scene.sample(g, rollouts)
    lowest = np.full(rollouts, np.inf)
    fractions, moving_count, nonfinite, elapsed = [], 0, 0, 0.0
    for _ in range(steps):
        push = speed * torch.nn.functional.normalize(target - x, dim=-1)
        moving = torch.linalg.vector_norm(shaper(x, push), dim=-1) >= 0.1 * speed
        start = time.perf_counter()
        x, h = shaper.euler_step(x, push, cap)
        elapsed += time.perf_counter() - start
        nonfinite += int((~torch.isfinite(x)).any(-1).sum()) + int((~torch.isfinite(h)).sum())
        x = torch.nan_to_num(x)
        lowest = np.minimum(lowest, scene.clearance(x.numpy()))
        fractions.append((h[moving] / cap).numpy())
        moving_count += int(moving.sum())
    fractions = np.concatenate(fractions) if moving_count else np.ones(1)
    return {
        "min_clearance": float(lowest.min()),
        "rollouts_below_zero": int((lowest < 0).sum()),
        "nonfinite": nonfinite,
        "mean_step_fraction": float(fractions.mean()),
        "p5_step_fraction": float(np.quantile(fractions, 0.05)),
        "moving_fraction": moving_count / (rollouts * steps),
        "seconds": elapsed,
    }


def run_barrier(*, scenes: list[str] | None = None, rollouts: int = 1000, speeds=(1.0, 10.0), margins=(0.0, 1e-9),
                cap: float = 0.01, steps: int = 300, alpha: float = 0.1, kappa: float = 20.0, seed: int = 0,
                progress: Callable[[str], None] | None = None) -> list[dict]:
    """One row per (scene, mode, speed, margin): the :func:`push_rollouts` figures and the settings."""
    rollouts, steps = require_count(rollouts, "rollouts"), require_count(steps, "steps")
    alpha = require_number(alpha, "alpha", positive=True)  # the barrier's α0; 0 would shape nothing
    table = barrier_scenes()
    names = list(table) if scenes is None else scenes
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ValueError(f"unknown barrier scene {unknown[0]!r}; choose from {', '.join(table)}")
    rows = []
    for name in names:
        scene = table[name]
        for directional in (False, True):
            for margin in margins:
                shaper = CASF(scene.fields, kappa=kappa, alpha=alpha, beta=0.0, schedule="barrier",
                              directional=directional, margin=margin)
                for speed in speeds:
                    result = push_rollouts(shaper, scene, rollouts=rollouts, speed=speed, cap=cap, steps=steps, seed=seed)
                    row = {"scene": name, "convex": scene.convex, "mode": "directional" if directional else "barrier",
                           "speed": speed, "margin": margin, "rollouts": rollouts, "steps": steps, "cap": cap, **result}
                    rows.append(row)
                    if progress:
                        progress(format_row(row))
    return rows


def format_row(row: dict) -> str:
    return (f"{row['scene']:<24} {row['mode']:<11} speed {row['speed']:>4g} margin {row['margin']:<6g} "
            f"min clearance {row['min_clearance']: .2e}  below 0: {row['rollouts_below_zero']:>4}  "
            f"non-finite: {row['nonfinite']}  moving {row['moving_fraction']:.2f}, their h/cap mean {row['mean_step_fraction']:.3f} "
            f"p5 {row['p5_step_fraction']:.3f}"
            f"  ({row['seconds']:.1f} s)")


def format_table(rows: list[dict]) -> str:
    head = "| scene | mode | speed | margin | min clearance | rollouts below 0 | non-finite | moving | mean h / cap | p5 h / cap |"
    lines = [head, "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['mode']} | {r['speed']:g} | {r['margin']:g} | {r['min_clearance']:.2e} | "
                     f"{r['rollouts_below_zero']} / {r['rollouts']} | {r['nonfinite']} | {r['moving_fraction']:.2f} | "
                     f"{r['mean_step_fraction']:.3f} | "
                     f"{r['p5_step_fraction']:.3f} |")
    return "\n".join(lines)
