"""Trajectory metrics of the benchmarks, as pure NumPy functions of arrays.

- arc-length resampling and the discrete Fréchet distance;
- masked Fréchet: both paths resampled to n points by arc length, index-aligned pairs
  kept where the reference is clear of the obstacles by more than δ, Fréchet on the rest;
- M.P.D. = max_t max(0, −d(x_t)); IntViolation = Σ_t max(0, −d(x_t)) Δt.
"""

from __future__ import annotations

import numpy as np


def arc_length_resample(path: np.ndarray, n: int = 300) -> np.ndarray:
    """``n`` points (n, D) equally spaced by arc length along the polyline ``path`` (T, D)."""
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[0] == 0:
        raise ValueError(f"path must have shape (T, D) with T >= 1, got {path.shape}")
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] == 0.0:
        return np.repeat(path[:1], n, axis=0)
    targets = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(targets, s, path[:, k]) for k in range(path.shape[1])], axis=1)


def discrete_frechet(p: np.ndarray, q: np.ndarray) -> float:
    """Discrete Fréchet distance between point sequences p (N, D) and q (M, D).

    c[i, j] = max(‖p_i − q_j‖, min(c[i−1, j], c[i−1, j−1], c[i, j−1])), swept along
    anti-diagonals (each depends only on the previous two), so the loop is N + M long.
    """
    p, q = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)
    if len(p) == 0 or len(q) == 0:
        return float("nan")
    n, m = len(p), len(q)
    dist = np.linalg.norm(p[:, None, :] - q[None, :, :], axis=-1)
    c = np.full((n, m), np.inf)
    for s in range(n + m - 1):
        i = np.arange(max(0, s - m + 1), min(n, s + 1))
        j = s - i
        if s == 0:
            c[0, 0] = dist[0, 0]
            continue
        up = np.where(i > 0, c[np.maximum(i - 1, 0), j], np.inf)
        left = np.where(j > 0, c[i, np.maximum(j - 1, 0)], np.inf)
        diag = np.where((i > 0) & (j > 0), c[np.maximum(i - 1, 0), np.maximum(j - 1, 0)], np.inf)
        c[i, j] = np.maximum(dist[i, j], np.minimum(np.minimum(up, left), diag))
    return float(c[-1, -1])


def masked_frechet(path: np.ndarray, reference: np.ndarray, clearance, delta: float = 0.02, n: int = 300) -> float:
    """Fréchet distance where the reference is clear: ``clearance`` maps points (n, D) to distances (n,).

    NaN when no index-aligned pair is kept (the reference never clear of the obstacles by δ).
    """
    p, r = arc_length_resample(path, n), arc_length_resample(reference, n)
    keep = np.asarray(clearance(r)) > delta
    return discrete_frechet(p[keep], r[keep]) if keep.any() else float("nan")


def max_penetration_depth(distances: np.ndarray) -> float:
    """M.P.D. = max_t max(0, −d_t) of the signed distances d_t along a path."""
    return float(np.maximum(0.0, -np.asarray(distances)).max(initial=0.0))


def integrated_violation(distances: np.ndarray, dt: float) -> float:
    """IntViolation = Σ_t max(0, −d_t) Δt."""
    return float(np.maximum(0.0, -np.asarray(distances)).sum() * dt)
