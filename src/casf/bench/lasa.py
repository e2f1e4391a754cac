"""LASA with obstacles: every shape's policy rolled out under every constraint handler, the rows of the paper's Table II.

The protocol is :mod:`casf.bench.lasa_protocol`; the policies :mod:`casf.bench.lasa_policies`, what they observe
:mod:`casf.bench.lasa_observe`; the metrics :mod:`casf.bench.lasa_metrics` and the table :mod:`casf.bench.lasa_table`.
This module runs them: closed-loop rollouts, one shape's evaluation (:func:`run_shape`), every shape (:func:`run_lasa`),
and re-exports the pieces as the benchmark's one import.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from casf.bench.lasa_metrics import (
    clearance_function,
    evaluate_rollouts,
    pressed_onto_boundary,
    tracking_references,
    trajectory_metrics,
)
from casf.bench.lasa_observe import observe, observe_path
from casf.bench.lasa_policies import policy_cache_path, shape_policy, trained_policy, training_paths
from casf.bench.lasa_protocol import (
    ENSEMBLE_STEPS,
    FLOAT32_MARGIN,
    METHOD_PARAMS,
    OBSERVATIONS,
    PROTOTYPE_FRACTIONS,
    SINGLE_POLICY_STEPS,
    STEPS_PER_ACTION,
    TUNING_GRIDS,
    LasaProtocol,
    default_obstacles,
    lasa_config,
    load_scenario,
    method_params,
    obstacle_fields,
    perturbed_starts,
)
from casf.bench.lasa_table import TABLE_METRICS, format_table
from casf.bench.report import npz_path
from casf.data.lasa import LasaShape, load_lasa
from casf.eval.geometry import exact_clearance
from casf.eval.metrics import masked_frechet
from casf.handler import ConstraintHandler
from casf.methods import make_handler
from casf.policy import FlowController, SFPConfig

__all__ = [
    "ENSEMBLE_STEPS", "FLOAT32_MARGIN", "METHOD_PARAMS", "OBSERVATIONS", "PROTOTYPE_FRACTIONS", "SINGLE_POLICY_STEPS",
    "STEPS_PER_ACTION", "TABLE_METRICS", "TUNING_GRIDS", "LasaProtocol", "ShapeRun", "clearance_function", "default_obstacles",
    "format_table", "lasa_config", "load_scenario", "method_params", "obstacle_fields", "observe", "observe_path",
    "perturbed_starts", "policy_cache_path", "pressed_onto_boundary", "protocol_rollouts", "rollout", "run_lasa", "run_shape",
    "save_trajectories", "shape_policy", "tracking_references", "trained_policy", "training_paths", "trajectory_metrics",
]


def rollout(policy: FlowController, handler: ConstraintHandler | None, starts: Tensor, dt: float, steps: int,
            goal: Tensor, tolerance: float, observation: str = "position-velocity", commanded: float = 0.0,
            world: Callable[[int], None] | None = None) -> Tensor:
    """Closed-loop rollouts of a point robot from starts (S, 2): positions (steps + 1, S, 2).

    ``world(i)`` (optional) is called before control step i: a scene that moves (:mod:`casf.bench.moving2d`).

    Each step observes (x, ẋ), x alone, or (x, ẋ, x₀) with x₀ the rollout's start, and executes the
    policy's (shaped) next position; a rollout within ``tolerance`` of the goal stops there. The observed
    velocity blends the backward difference of executed positions with what the policy commanded at its
    last step, before shaping:

        ẋ_obs = (1 − λ) (x − x_prev)/dt + λ v(a, t | h)/((T_p − 1) dt),    λ = ``commanded`` ∈ [0, 1]

    (v is per unit flow time; one step is 1/(T_p − 1) of it; x alone observed: λ has no effect). With
    λ > 0 a shaped detour is seen as the motion the policy meant, a history nearer the demonstrations.
    """
    policy.reset()
    origin = starts.float()  # x₀, observed when the policy sees its start
    pos, prev = origin, origin
    path = [pos]
    per_second = 1.0 / ((policy.config.pred_horizon - 1) * dt)  # v is per unit flow time
    with single_thread():
        for i in range(steps):
            if world is not None:
                world(i)
            v = policy.commanded_velocity
            action = policy.act(observe(pos, prev, dt, observation, None if v is None else per_second * v.float(), commanded,
                                        origin), pos, handler)
            done = ((pos - goal).norm(dim=-1, keepdim=True) < tolerance).float()
            prev, pos = pos, done * pos + (1.0 - done) * action
            path.append(pos)
    return torch.stack(path)


def protocol_rollouts(policy: FlowController, handler: ConstraintHandler | None, starts: Tensor, goal: Tensor, dt: float,
                      length: int, protocol: LasaProtocol) -> np.ndarray:
    """Positions (steps + 1, S, 2) of the protocol's closed-loop :func:`rollout` from ``starts`` (S, 2) towards ``goal``
    (2,): ``budget_factor`` × ``length`` (a demonstration's) steps of ``dt``, the protocol's observation and blend."""
    steps = int(round(protocol.budget_factor * length))
    return rollout(policy, handler, starts, dt, steps, goal, protocol.goal_tolerance, protocol.observation,
                   protocol.commanded_velocity).numpy()


@contextlib.contextmanager
def single_thread():
    """One torch thread while the batch is a handful of rollouts: faster than two, and no oversubscription."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)



@dataclass
class ShapeRun:
    """What one shape's evaluation produced: rows, paths per method (T, S, 2), and the scene for figures."""

    rows: list[dict]
    paths: dict[str, np.ndarray]
    truth: np.ndarray
    shape: LasaShape
    specs: list[dict]
    policy: FlowController
    params: dict[str, dict]
    observation: str  # what the policy observes (LasaProtocol.observation)
    starts: Tensor  # (S, 2) the rollouts' starts, the first the test demonstration's



def _tune(method: str, evaluate: Callable[[dict], dict]) -> tuple[dict, dict]:
    """The grid setting with zero violation on every start and the lowest mean masked F.D. (if none is safe, the
    lowest M.P.D.): (params, metrics)."""
    results = [(params, evaluate(params)) for params in TUNING_GRIDS[method]]
    safe = [r for r in results if r[1]["mpd"] == 0.0]
    if safe:
        return min(safe, key=lambda r: (np.nan_to_num(r[1]["masked_frechet"], nan=np.inf)))
    return min(results, key=lambda r: r[1]["mpd"])


def run_shape(name: str, methods: Sequence[str], protocol: LasaProtocol, config: SFPConfig, cache: Path,
              specs: list[dict] | None = None, params: dict[str, dict] | None = None, progress: bool = True) -> ShapeRun:
    """Train (or load) the shape's policy and evaluate every method from the test starts."""
    shape = load_lasa(name, protocol.downsample)
    specs = specs if specs is not None else default_obstacles(shape, protocol)
    obstacles = obstacle_fields(specs, name)
    clearance = exact_clearance(specs, name)  # the truth: shapely geometry, not the fields that shape
    truth = shape.demos[protocol.test_demo].numpy()
    starts, goal = perturbed_starts(shape, protocol, config.seed), shape.demos[protocol.test_demo][-1].float()
    inside = clearance(starts.numpy())
    if not inside.min() > 0.0:  # before training: from inside there is nothing to shape (a goal inside is only never reached)
        i = int(np.flatnonzero(~(inside > 0.0))[0])
        raise ValueError(f"{name}: start {i} ({starts[i, 0]:.3f}, {starts[i, 1]:.3f}) lies inside its obstacles "
                         f"(clearance {inside[i]:.3g}); move or shrink them")
    policy = shape_policy(shape, protocol, config, cache, progress)
    run = partial(protocol_rollouts, policy, starts=starts, goal=goal, dt=shape.dt, length=len(truth), protocol=protocol)
    paths = {"none": run(None)}
    evaluate = lambda p: evaluate_rollouts(p, paths["none"], truth, clearance, goal.numpy(), shape.dt, protocol)  # noqa: E731
    pressed = pressed_onto_boundary(paths["none"], obstacles)  # (T, S, 2)
    floor = float(np.nanmean([masked_frechet(pressed[:, s], paths["none"][:, s], clearance, protocol.clear_margin)
                              for s in range(len(starts))]))
    crosses = bool(clearance(truth).min() < 0.0)
    references = tracking_references(shape, protocol, starts)
    chosen = {**METHOD_PARAMS, **(params or {})}
    rows = []
    for method in methods:
        if protocol.tuning == "per-shape" and method in TUNING_GRIDS:
            tuned = {}

            def score(p, method=method):
                handler = make_handler(method, obstacle_fields(specs, name), **method_params(method, p, protocol)).float()
                tuned[json.dumps(p, sort_keys=True)] = path = run(handler)
                return evaluate(path)

            best, metrics = _tune(method, score)
            paths[method] = tuned[json.dumps(best, sort_keys=True)]
            chosen[method] = method_params(method, best, protocol)
        else:
            chosen[method] = method_params(method, chosen[method], protocol)
            if method != "none":
                paths[method] = run(make_handler(method, obstacle_fields(specs, name), **chosen[method]).float())
            metrics = evaluate(paths[method])
        tuning = "per-shape (tuned on the test set)" if protocol.tuning == "per-shape" and method in TUNING_GRIDS else "train"
        rows.append({"task": name, "method": method, **metrics, "masked_frechet_floor": floor, **references,
                     "params": chosen[method], "tuning": tuning,
                     "placement": protocol.placement, "test_demo_crosses_obstacle": crosses})
    if "cbf" in methods:  # paired: the same start under both, so which way round each went is compared like with like
        cbf = np.array(next(r for r in rows if r["method"] == "cbf")["masked_frechet_per_start"])
        for row in rows:
            row["starts_below_cbf"] = int((np.array(row["masked_frechet_per_start"]) < cbf).sum())
    return ShapeRun(rows, paths, truth, shape, specs, policy, chosen, protocol.observation, starts)



def save_trajectories(path: str | Path, runs: Sequence[ShapeRun]) -> Path:
    """Every rollout, the unshaped rollout and the ground truth per shape, as arrays "<shape>/<method>" in an .npz."""
    arrays = {}
    for run in runs:
        arrays[f"{run.shape.name}/ground_truth"] = run.truth
        arrays[f"{run.shape.name}/obstacles"] = np.array(json.dumps(run.specs))
        for method, path_ in run.paths.items():
            arrays[f"{run.shape.name}/{method}"] = path_
    path = npz_path(path)
    np.savez_compressed(path, **arrays)
    return path


def run_lasa(shapes: Sequence[str], methods: Sequence[str], protocol: LasaProtocol, config: SFPConfig, cache: Path,
             scenario: dict[str, list[dict]] | None = None, leave_one_out: bool = False,
             figure: Callable[[ShapeRun], Path] | None = None, progress: bool = True,
             log: Callable[[str], None] = print) -> list[ShapeRun]:
    """Every shape (and, with ``leave_one_out``, every held-out demonstration) through :func:`run_shape`; ``figure``
    draws each shape's first run as it comes (the command line's :func:`casf.plots.lasa_figure.plot_lasa_shape`) and
    returns the file written."""
    runs = []
    for name in shapes:
        folds = range(7) if leave_one_out else [protocol.test_demo]
        for test in folds:
            fold = protocol if not leave_one_out else LasaProtocol(**{**asdict(protocol), "test_demo": test,
                                                                      "train_demos": tuple(i for i in range(7) if i != test)})
            run = run_shape(name, methods, fold, config, cache, (scenario or {}).get(name), progress=progress)
            for row in run.rows:
                row["test_demo"] = test
            runs.append(run)
            if figure is not None and test == folds[0]:
                log(f"wrote {figure(run)}")
            cells = ", ".join(f"{r['method']} mFD {r['masked_frechet']:.3f} MPD {r['mpd']:.3f}" for r in run.rows)
            log(f"{name} (test demo {test}): {cells}")
    return runs
