"""Learning a NeuralSDF from samples: sample sources (mesh, analytic field, point cloud), the loss, the metrics.

Loss (paper, section IV-B): λ_mse (φ(x) − s)² + λ_eik (‖∇φ(x)‖ − 1)², s the signed
distance label (or |s| with ``unsigned``), on samples concentrated near the surface
plus uniform samples in the bounding volume.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from casf.checks import check_points
from casf.fields.base import DistanceField
from casf.fields.neural import NeuralSDF


@dataclass
class SDFSamples:
    """Labelled points: points (N, D), signed distances (N,), unit outward normals ∇s (N, D), the object's bounding box [lo, hi]."""

    points: Tensor
    distances: Tensor
    normals: Tensor
    lo: Tensor
    hi: Tensor

    @property
    def diagonal(self) -> float:
        return float((self.hi - self.lo).norm())

    def __post_init__(self):
        if self.points.ndim != 2 or self.points.shape[0] == 0:
            raise ValueError(f"SDF samples need a non-empty (N, D) point set, got shape {tuple(self.points.shape)}")
        check_points(self.points, self.points.shape[1], "points")
        check_points(self.normals, self.points.shape[1], "normals")
        if self.distances.shape != self.points.shape[:1] or not torch.isfinite(self.distances).all():
            raise ValueError(f"distances must be {self.points.shape[0]} finite numbers, got shape {tuple(self.distances.shape)}")


def _mixture(n: int, surface: Tensor, lo: Tensor, hi: Tensor, g: torch.Generator, near_scales=(0.01, 0.04)) -> tuple[Tensor, Tensor]:
    """n/2 surface points perturbed by N(0, (σ·diag)²) for each σ of ``near_scales``, n/4 uniform; plus n/4 surface indices."""
    diag = float((hi - lo).norm())
    per_scale = n // (2 * len(near_scales))
    near = [surface[torch.randint(len(surface), (per_scale,), generator=g)]
            + sigma * diag * torch.randn(per_scale, surface.shape[1], generator=g, dtype=surface.dtype)
            for sigma in near_scales]
    margin = 0.1 * (hi - lo)
    uniform = lo - margin + (hi - lo + 2 * margin) * torch.rand(n // 4, surface.shape[1], generator=g, dtype=surface.dtype)
    return torch.cat([*near, uniform]), torch.randint(len(surface), (n // 4,), generator=g)


def samples_from_field(field: DistanceField, lo, hi, n: int = 30_000, seed: int = 0) -> SDFSamples:
    """Labels from an analytic field (a teacher): surface points by projecting uniform samples in [lo, hi], x − d ∇d, from inside.

    [lo, hi] must contain the object; the samples' box is the surface's bounding box.
    """
    lo, hi = torch.as_tensor(lo, dtype=torch.float64), torch.as_tensor(hi, dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    uniform = lo + (hi - lo) * torch.rand(4 * n, lo.shape[0], generator=g, dtype=torch.float64)
    d, grad = field.distance_and_gradient(uniform)
    inside = d < 0  # projected from inside, surface points spread by area (from outside they pile up on edges and corners)
    if inside.sum() < n // 4:
        inside = torch.ones_like(inside)
    surface = (uniform - d.unsqueeze(-1) * grad)[inside]
    surface = surface[((surface >= lo) & (surface <= hi)).all(-1)]
    if len(surface) < 2:
        raise ValueError(f"{len(surface)} surface points from {4 * n} uniform samples in [lo, hi]: the object must lie "
                         f"inside the box, and n ({n}) be large enough to find its surface")
    box_lo, box_hi = surface.min(0).values, surface.max(0).values
    points, _ = _mixture(n, surface, box_lo, box_hi, g)
    points = torch.cat([points, surface[: n // 4]])
    d, grad = field.distance_and_gradient(points)
    return SDFSamples(points.float(), d.float(), grad.float(), box_lo.float(), box_hi.float())


def samples_from_mesh(mesh, n: int = 30_000, seed: int = 0, unsigned: bool = False) -> SDFSamples:
    """Exact labels from a triangle mesh (trimesh): closest surface points, sign from ``mesh.contains``.

    Signed labels need a watertight mesh; ``unsigned=True`` accepts any mesh and labels |s|.
    """
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh must be a non-empty trimesh.Trimesh")
    if not unsigned and not mesh.is_watertight:
        raise ValueError("the mesh is not watertight, so its inside is undefined: repair it or fit with unsigned=True")
    lo, hi = torch.tensor(mesh.bounds[0]), torch.tensor(mesh.bounds[1])
    g = torch.Generator().manual_seed(seed)
    surface, faces = trimesh.sample.sample_surface(mesh, 4 * n, seed=seed)
    surface_t = torch.from_numpy(np.asarray(surface))
    query, on_surface = _mixture(n, surface_t, lo, hi, g)
    closest, dist, _ = trimesh.proximity.closest_point(mesh, query.numpy())
    sign = np.ones(len(query)) if unsigned else np.where(mesh.contains(query.numpy()), -1.0, 1.0)
    direction = (query.numpy() - closest) / np.maximum(dist, 1e-12)[:, None]
    points = torch.cat([query, surface_t[on_surface]])
    distances = torch.from_numpy(np.concatenate([sign * dist, np.zeros(len(on_surface))]))
    normals = torch.from_numpy(np.concatenate([sign[:, None] * direction, mesh.face_normals[faces[on_surface.numpy()]]]))
    return SDFSamples(points.float(), distances.float(), normals.float(), lo.float(), hi.float())


def samples_from_points(points, normals, n: int = 30_000, seed: int = 0) -> SDFSamples:
    """Labels from a point cloud with outward normals: s(x) = ±‖x − p‖ for the nearest point p, sign of (x − p)·n_p.

    Exact at the points, an approximation away from them (the perception route: depth points plus normals).
    """
    from scipy.spatial import cKDTree

    points = torch.as_tensor(np.asarray(points), dtype=torch.float64)
    normals = torch.as_tensor(np.asarray(normals), dtype=torch.float64)
    if points.ndim != 2 or len(points) == 0 or normals.shape != points.shape:
        raise ValueError(f"need a non-empty (N, D) point set and normals of the same shape, got {tuple(points.shape)} and "
                         f"{tuple(normals.shape)}")
    check_points(points, points.shape[1], "points")
    check_points(normals, points.shape[1], "normals")
    normals = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    lo, hi = points.min(0).values, points.max(0).values
    if not (hi - lo).max() > 0:
        raise ValueError(f"the {len(points)} points coincide: a point cloud needs an extent to fit a distance field to")
    g = torch.Generator().manual_seed(seed)
    query, on_surface = _mixture(n, points, lo, hi, g)
    dist, index = cKDTree(points.numpy()).query(query.numpy())
    offset = query - points[index]
    sign = torch.where((offset * normals[index]).sum(-1) >= 0, 1.0, -1.0).double()
    direction = offset / torch.from_numpy(dist).clamp_min(1e-12).unsqueeze(-1)
    all_points = torch.cat([query, points[on_surface]])
    distances = torch.cat([sign * torch.from_numpy(dist), torch.zeros(len(on_surface), dtype=torch.float64)])
    grads = torch.cat([sign.unsqueeze(-1) * direction, normals[on_surface]])
    return SDFSamples(all_points.float(), distances.float(), grads.float(), lo.float(), hi.float())


@dataclass
class SDFFitConfig:
    """Network and training settings of :func:`fit_sdf`."""

    hidden: int = 64
    depth: int = 3
    fourier: int = 0
    fourier_scale: float = 1.0
    beta: float = 100.0
    steps: int = 2000
    batch_size: int = 4096
    lr: float = 3e-3
    lambda_mse: float = 1.0
    lambda_eik: float = 0.02
    unsigned: bool = False
    eval_every: int = 100
    patience: int = 8
    seed: int = 0

    def __post_init__(self):
        for name in ("hidden", "depth", "steps", "batch_size", "eval_every", "patience"):
            if getattr(self, name) < 1:
                raise ValueError(f"SDFFitConfig.{name} must be >= 1, got {getattr(self, name)}")
        finite = all(math.isfinite(getattr(self, name)) for name in ("lr", "lambda_mse", "lambda_eik"))
        if not (finite and self.lr > 0 and self.lambda_mse >= 0 and self.lambda_eik >= 0):  # (NaN fails too)
            raise ValueError(f"SDFFitConfig needs a finite lr > 0 and finite non-negative loss weights, got lr {self.lr}, "
                             f"lambda_mse {self.lambda_mse}, lambda_eik {self.lambda_eik}")


def sdf_metrics(field: DistanceField, samples: SDFSamples, band: float = 0.1) -> dict:
    """Accuracy in the influence band 0 <= s <= band × diagonal (the feasible side, where CASF's w(d) acts).

    Errors are relative to the bounding-box diagonal, angles in degrees; the same errors inside
    (−band × diagonal <= s < 0, where only the sign matters to a shaper) come as ``inside_*``.
    The sign accuracy counts band points on both sides farther than 0.5% of the diagonal from the surface;
    ``surface_max_error`` is the largest error within 2% of the diagonal of the surface — the margin by which
    to inflate a learned obstacle so that keeping φ >= margin keeps the true distance >= 0 there.
    """
    diag = samples.diagonal
    s = samples.distances
    with torch.no_grad():
        phi, grad = field.distance_and_gradient(samples.points)
    err = (phi - s).abs() / diag
    grad_norm = grad.norm(dim=-1)
    angle = torch.rad2deg(torch.arccos(((grad * samples.normals).sum(-1) / grad_norm.clamp_min(1e-12)).clamp(-1, 1)))
    outside, inside = (s >= 0) & (s <= band * diag), (s < 0) & (s >= -band * diag)
    signed = (s.abs() <= band * diag) & (s.abs() > 0.005 * diag)
    out = {"band_points": int(outside.sum())}
    for prefix, keep in (("", outside), ("inside_", inside)):
        if keep.any():
            out.update({f"{prefix}mean_abs_error": float(err[keep].mean()), f"{prefix}p95_abs_error": float(err[keep].quantile(0.95)),
                        f"{prefix}eikonal_error": float((grad_norm[keep] - 1).abs().mean()),
                        f"{prefix}normal_angle_deg": float(angle[keep].mean())})
    out["sign_accuracy"] = float(((phi[signed] > 0) == (s[signed] > 0)).float().mean())
    shell = s.abs() <= 0.02 * diag
    out["surface_max_error"] = float(err[shell].max()) if shell.any() else float("nan")
    return out


def fit_sdf(samples: SDFSamples, config: SDFFitConfig | None = None, validation: SDFSamples | None = None,
            progress: bool = True) -> tuple[NeuralSDF, dict]:
    """Train a NeuralSDF on ``samples``; early stopping on the band error of ``validation`` (default: 10% held out)."""
    cfg = config or SDFFitConfig()
    g = torch.Generator().manual_seed(cfg.seed)
    n = len(samples.points)
    if validation is None:
        perm = torch.randperm(n, generator=g)
        hold = perm[: max(1, n // 10)]
        validation = SDFSamples(samples.points[hold], samples.distances[hold], samples.normals[hold], samples.lo, samples.hi)
        train = perm[max(1, n // 10):]
    else:
        train = torch.arange(n)
    centre = (samples.lo + samples.hi) / 2
    scale = float((samples.hi - samples.lo).max()) / 2 * 1.2
    field = NeuralSDF(samples.points.shape[1], cfg.hidden, cfg.depth, cfg.fourier, cfg.fourier_scale, centre, scale, cfg.seed, cfg.beta)
    targets = samples.distances.abs() if cfg.unsigned else samples.distances
    opt = torch.optim.Adam(field.parameters(), lr=cfg.lr)
    best = (math.inf, copy.deepcopy(field.state_dict()), 0)
    stale = 0
    bar = tqdm(range(cfg.steps), disable=not progress, desc="fit SDF", unit="step")
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        index = train[torch.randint(len(train), (cfg.batch_size,), generator=g)]
        phi, grad = field.distance_and_gradient_with_graph(samples.points[index].clone())
        loss = cfg.lambda_mse * (phi - targets[index]).square().mean() + cfg.lambda_eik * (grad.norm(dim=-1) - 1).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
            score = sdf_metrics(field, validation)["mean_abs_error"]
            bar.set_postfix(loss=f"{loss.item():.2e}", band_err=f"{score:.2e}")
            if score < best[0]:
                best, stale = (score, copy.deepcopy(field.state_dict()), step + 1), 0
            else:
                stale += 1
                if stale >= cfg.patience:
                    break
    bar.close()
    field.load_state_dict(best[1])
    metrics = {**sdf_metrics(field, validation), "steps": best[2], "diagonal": samples.diagonal}
    return field.eval(), metrics
