"""How LASA rollouts are judged: clearance, the geometry's floor, the tracking references, the metrics per start and over the starts."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from casf.bench.lasa_protocol import LasaProtocol
from casf.data.lasa import LasaShape, linear_fade
from casf.eval.metrics import arc_length_resample, discrete_frechet, integrated_violation, masked_frechet, max_penetration_depth
from casf.fields import FieldStack


def clearance_function(obstacles: Sequence) -> Callable[[np.ndarray], np.ndarray]:
    """points (N, 2) -> the distance to the nearest obstacle (N,), in NumPy for the metrics."""
    stack = FieldStack(obstacles)
    return lambda points: stack(torch.as_tensor(points, dtype=torch.float64))[0].amin(-1).numpy()


def pressed_onto_boundary(path: np.ndarray, obstacles: Sequence, passes: int = 8) -> np.ndarray:
    """Points (..., D) — a path (T, 2), or rollouts (T, S, 2) — with every point inside the obstacles moved out
    along the normal of its deepest one, x ← x − d_k(x) n_k(x) (exact for a sphere; repeated for overlaps): not a
    controller — it knows the whole path and teleports — but the geometry's share of any masked F.D., the floor the
    methods are read against."""
    stack = FieldStack(obstacles)
    x = torch.as_tensor(path, dtype=torch.float64)
    for _ in range(passes):
        d, n = stack(x)  # (..., K), (..., K, D)
        k = d.argmin(-1, keepdim=True)  # (..., 1)
        depth = d.gather(-1, k).clamp_max(0.0)  # (..., 1)
        x = x - depth * n.gather(-2, k[..., None].expand(*k.shape, x.shape[-1])).squeeze(-2)
    return x.numpy()


def tracking_references(shape: LasaShape, protocol: LasaProtocol, starts: Tensor) -> dict[str, float]:
    """What the unshaped policy's Fréchet distance to the held-out demonstration is read against, no policy involved:
    the training demonstrations p_j moved to each rollout's start x₀ with an offset that fades to 0 at the goal,
    p_j + (1 − i/(T − 1)) (x₀ − p_j(0)) (:func:`~casf.data.lasa.linear_fade`), and their Fréchet distance to the
    held-out demonstration, means over the starts (S, 2) (and from the first start, the test demonstration's own):

    - ``tracking_reference_mean``: the moved demonstrations' index-aligned mean — a predictor that needs no learning;
    - ``tracking_reference_best``: the moved demonstration nearest the held-out one, chosen *with* it — an oracle.
    """
    truth = arc_length_resample(shape.demos[protocol.test_demo].numpy())
    lengths = {len(shape.demos[i]) for i in protocol.train_demos}
    if len(lengths) != 1:  # LASA's demonstrations share their length; the fade and the index-aligned mean need it
        raise ValueError(f"{shape.name}: tracking references need training demonstrations of one length, got {sorted(lengths)}")
    demos = torch.stack([shape.demos[i] for i in protocol.train_demos])  # (N, T, 2)
    x0 = starts.to(demos.dtype)[:, None, None, :]  # (S, 1, 1, 2)
    moved = (demos + linear_fade(demos.shape[1], demos.dtype) * (x0 - demos[:, :1])).numpy()  # (S, N, T, 2)
    frechet = lambda path: discrete_frechet(arc_length_resample(path), truth)  # noqa: E731
    mean = np.array([frechet(m.mean(0)) for m in moved])  # (S,)
    best = np.array([min(frechet(p) for p in m) for m in moved])  # (S,)
    return {"tracking_reference_mean": float(mean.mean()), "tracking_reference_best": float(best.mean()),
            "tracking_reference_mean_first_start": float(mean[0]), "tracking_reference_best_first_start": float(best[0])}


def trajectory_metrics(path: np.ndarray, unshaped: np.ndarray, truth: np.ndarray, clearance: Callable[[np.ndarray], np.ndarray],
                       goal: np.ndarray, dt: float, protocol: LasaProtocol) -> dict:
    """The JSON metrics of one rollout (T, 2) against the unshaped rollout and the ground truth."""
    d = clearance(path)
    goal_distance = float(np.linalg.norm(path[-1] - goal))
    mpd = max_penetration_depth(d)
    return {
        "masked_frechet": masked_frechet(path, unshaped, clearance, protocol.clear_margin),
        "masked_frechet_gt": masked_frechet(path, truth, clearance, protocol.clear_margin),
        "frechet_gt": discrete_frechet(arc_length_resample(path), arc_length_resample(truth)),
        "mpd": mpd,
        "int_violation": integrated_violation(d, dt),
        "min_clearance": float(d.min()),
        "goal_distance": goal_distance,
        "success": bool(goal_distance <= protocol.goal_tolerance and mpd == 0.0),
    }



def evaluate_rollouts(paths: np.ndarray, unshaped: np.ndarray, truth: np.ndarray, clearance, goal: np.ndarray, dt: float,
              protocol: LasaProtocol) -> dict:
    """Metrics of S rollouts (T, S, 2), each against the unshaped rollout from its start: means, spreads, worst cases."""
    per = [trajectory_metrics(paths[:, s], unshaped[:, s], truth, clearance, goal, dt, protocol) for s in range(paths.shape[1])]
    truth_length = float(np.linalg.norm(np.diff(truth, axis=0), axis=1).sum())
    early = 0
    for s, m in enumerate(per):
        travelled = np.linalg.norm(np.diff(paths[:, s], axis=0), axis=1).sum()
        early += int(m["goal_distance"] <= protocol.goal_tolerance and travelled < protocol.early_fraction * truth_length)
    mean = lambda key: float(np.nanmean([m[key] for m in per])) if not all(np.isnan(m[key]) for m in per) else float("nan")  # noqa: E731
    return {
        "masked_frechet": mean("masked_frechet"), "masked_frechet_std": float(np.nanstd([m["masked_frechet"] for m in per])),
        "masked_frechet_per_start": [m["masked_frechet"] for m in per],
        "masked_frechet_gt": mean("masked_frechet_gt"), "frechet_gt": mean("frechet_gt"),
        "frechet_gt_first_start": per[0]["frechet_gt"], "masked_frechet_first_start": per[0]["masked_frechet"],
        "mpd": max(m["mpd"] for m in per), "int_violation": mean("int_violation"),
        "min_clearance": min(m["min_clearance"] for m in per), "goal_distance": mean("goal_distance"),
        "success": float(np.mean([m["success"] for m in per])), "starts": len(per), "early_at_goal": early,
    }

