"""`casf fit-sdf` and `casf bench sdf`: fit neural SDFs to the scenes, measure accuracy and speed, and shape with them."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch

from casf.bench.sdf_scenes import FIELD_SCENES, SCENES, scene_mesh, u_shape
from casf.fields import DistanceField, Sphere
from casf.fields.neural import NeuralSDF
from casf.fields.sdf_fit import SDFFitConfig, SDFSamples, fit_sdf, samples_from_field, samples_from_mesh, samples_from_points
from casf.shaping import CASF


def check_scene(name: str) -> str:
    """``name`` if it is one of the SDF scenes, else a ValueError listing them."""
    if name not in SCENES:
        raise ValueError(f"unknown SDF scene {name!r}; choose from {', '.join(SCENES)}")
    return name


def load_source(source: str, n: int, seed: int, unsigned: bool = False) -> tuple[SDFSamples, object, DistanceField | None]:
    """(samples, mesh or None, exact field or None) for "scene:<name>", a point cloud .npz (points, normals) or a mesh file."""
    if source.startswith("scene:"):
        name = check_scene(source[6:])
        if name in FIELD_SCENES or name == "sphere":
            exact = u_shape() if name == "u-shape" else Sphere([0.0, 0.0, 0.0], 0.4)
            box = 0.6 if name == "u-shape" else 0.5
            lo, hi = [-box] * exact.dim, [box] * exact.dim
            return samples_from_field(exact, lo, hi, n, seed), None, exact
        mesh = scene_mesh(name)
        return samples_from_mesh(mesh, n, seed, unsigned), mesh, None
    path = Path(source)
    if not path.is_file():
        raise ValueError(f"{source}: no such file (or use scene:<{'|'.join(SCENES)}>)")
    if path.suffix == ".npz":
        try:
            data = np.load(path)  # (no pickle: allow_pickle stays False)
        except (OSError, ValueError, EOFError) as err:
            raise ValueError(f"{path}: not a point cloud .npz ({err})") from None
        if "points" not in data or "normals" not in data:
            raise ValueError(f"{path}: a point cloud .npz needs arrays 'points' and 'normals', has {list(data.keys())}")
        return samples_from_points(data["points"], data["normals"], n, seed), None, None
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh")
    except (NotImplementedError, ValueError, KeyError, IndexError) as err:  # an unknown or broken format, as trimesh says it
        raise ValueError(f"{path}: not a mesh trimesh can read ({type(err).__name__}: {err})") from None
    return samples_from_mesh(mesh, n, seed, unsigned), mesh, None


def eval_milliseconds(field: NeuralSDF, points: int = 100_000, repeats: int = 5) -> float:
    """Median time to evaluate φ and ∇φ at ``points`` random points."""
    x = torch.rand(points, field.dim) * 2 - 1
    field.distance_and_gradient(x)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        field.distance_and_gradient(x)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def fit_source(source: str, config: SDFFitConfig, samples: int = 30_000, progress: bool = True):
    """Fit one source: (field, metrics with timings, mesh, exact field, samples)."""
    began = time.perf_counter()
    data, mesh, exact = load_source(source, samples, config.seed, config.unsigned)
    validation, _, _ = load_source(source, samples // 5, config.seed + 1, config.unsigned)
    labelled = time.perf_counter()
    field, metrics = fit_sdf(data, config, validation, progress)
    metrics.update(source=source, label_seconds=labelled - began, fit_seconds=time.perf_counter() - began,
                   eval_ms_1e5=eval_milliseconds(field))
    return field, metrics, mesh, exact, data


def shaping_comparison(exact: DistanceField, learned: NeuralSDF, margin: float, starts: int = 200, seed: int = 0) -> dict:
    """CASF-barrier Euler rollouts around a 2-D obstacle with the exact and the learned field; M.P.D. against the exact one.

    Straight-to-goal unit-speed field from below the obstacle to above it, Δt = 0.01, 500 steps.
    The learned obstacle is inflated by ``margin`` (its largest validated error near the surface): the
    guarantee holds for φ >= margin, hence for the true distance.
    """
    g = torch.Generator().manual_seed(seed)
    x0 = torch.stack([torch.rand(starts, generator=g) * 1.6 - 0.8, torch.full((starts,), -0.9)], -1)
    goal = torch.tensor([0.0, 0.9])
    out = {}
    for name, handler in (("exact", CASF(exact, schedule="barrier", kappa=200.0, alpha=0.05)),
                          ("learned", CASF(learned, schedule="barrier", kappa=200.0, alpha=0.05, margin=margin))):
        x, worst = x0.clone(), 0.0
        with torch.no_grad():
            for _ in range(500):
                v = goal - x
                v = v / v.norm(dim=-1, keepdim=True).clamp_min(0.05)
                x = x + 0.01 * handler(x, v)
                worst = max(worst, float((-exact(x.double())).clamp_min(0).max()))
        out[f"mpd_{name}"] = worst
        out[f"reached_{name}"] = float(((x - goal).norm(dim=-1) < 0.1).float().mean())
    out["margin"] = margin
    return out
