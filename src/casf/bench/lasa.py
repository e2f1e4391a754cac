"""LASA with obstacles: one streaming flow policy per shape, every constraint handler, the paper's Table II.

Protocol (REFERENCE §4): positions min–max normalised per shape to [−1, 1], every
10th sample kept (101 per demonstration, Δt = 10 × the LASA time step); train on
demonstrations 0–5, test from the start of demonstration 6; one circular obstacle
of radius 0.3 centred on demonstration 6 at half its arc length (or a scenario
file); closed-loop rollouts for 1.2 × the demonstration's length, stopped at the
goal. The robot is a point that reaches each commanded position.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from casf.data import make_windows
from casf.data.lasa import LasaShape, load_lasa, position_velocity
from casf.eval.metrics import arc_length_resample, discrete_frechet, integrated_violation, masked_frechet, max_penetration_depth
from casf.fields import FieldStack
from casf.fields.spec import field_from_spec
from casf.handler import ConstraintHandler
from casf.methods import make_handler
from casf.policy import SFPConfig, StreamingFlowPolicy, load_policy, save_policy, train_policy

CACHE_VERSION = 1  # bump when data preparation changes, so cached policies retrain


@dataclass(frozen=True)
class LasaProtocol:
    """The evaluation protocol; every benchmark JSON records it."""

    downsample: int = 10
    train_demos: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    test_demo: int = 6
    obstacle_radius: float = 0.3
    budget_factor: float = 1.2
    goal_tolerance: float = 0.05
    clear_margin: float = 0.02  # δ of the masked Fréchet distance


# One rule for all shapes, chosen by `casf bench lasa-sweep` on the training demonstrations (0–5) of the
# 9 paper shapes: zero penetration on every training rollout, then the lowest mean masked Fréchet distance.
METHOD_PARAMS: dict[str, dict] = {
    "none": {},
    "projection": {"margin": 0.0},
    "cbf": {"gamma": 5.0},
    "casf": {"kappa": 50.0, "alpha": 20.0, "beta": 0.0},
    "casf-barrier": {"kappa": 20.0, "alpha": 0.1, "beta": 0.0},
    "casf-directional": {"kappa": 50.0, "alpha": 0.05, "beta": 0.0},
}


def lasa_config(**overrides) -> SFPConfig:
    """The default SFP for one LASA shape: obs = (x, ẋ) × 2, chunks of 16 positions, 8 executed."""
    base = dict(obs_dim=4, action_dim=2, obs_horizon=2, pred_horizon=16, action_horizon=8, hidden=256, depth=3, steps=2000,
                batch_size=256, lr=1e-3, warmup_steps=100)
    return SFPConfig(**{**base, **overrides})


def episodes(shape: LasaShape, demos: Sequence[int]) -> tuple[list[Tensor], list[Tensor]]:
    """Observations [x, ẋ] (T, 4) and actions = positions (T, 2), float32, for the given demonstrations."""
    return [position_velocity(shape.demos[i], shape.dt).float() for i in demos], [shape.demos[i].float() for i in demos]


def policy_cache_path(shape: LasaShape, protocol: LasaProtocol, config: SFPConfig, cache: Path) -> Path:
    """Where the policy for (shape, data protocol, config) is cached: a hash of everything that defines it."""
    key = json.dumps({"shape": shape.name, "downsample": protocol.downsample, "train": protocol.train_demos,
                      "config": config.to_dict(), "version": CACHE_VERSION}, sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    return cache / "lasa" / f"{shape.name}-{digest}" / "policy.safetensors"


def trained_policy(shape: LasaShape, protocol: LasaProtocol, config: SFPConfig, cache: Path, progress: bool = True) -> StreamingFlowPolicy:
    """The cached policy, or a newly trained one (then cached)."""
    path = policy_cache_path(shape, protocol, config, cache)
    if path.is_file():
        return load_policy(path)
    torch.manual_seed(config.seed)
    obs, actions = episodes(shape, protocol.train_demos)
    policy = StreamingFlowPolicy(config)
    policy.fit_normalizers(torch.cat(obs), torch.cat(actions))
    data = make_windows(obs, actions, config.obs_horizon, config.pred_horizon)
    result = train_policy(policy, data, progress=progress)
    save_policy(result.policy, path, {"task": "lasa", "shape": shape.name, "protocol": asdict(protocol),
                                      "final_loss": float(np.mean(result.losses[-50:])), "train_seconds": result.seconds})
    return result.policy


def default_obstacles(shape: LasaShape, protocol: LasaProtocol) -> list[dict]:
    """One sphere of radius ``obstacle_radius`` centred on the test demonstration at half its arc length."""
    centre = arc_length_resample(shape.demos[protocol.test_demo].numpy(), 201)[100]
    return [{"type": "sphere", "center": centre.tolist(), "radius": protocol.obstacle_radius}]


def load_scenario(path: str | Path) -> dict[str, list[dict]]:
    """A scenario file {"<Shape>": [field spec, ...]}, checked."""
    try:
        scenario = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read scenario {path}: {err}") from err
    if not isinstance(scenario, dict) or not all(isinstance(v, list) for v in scenario.values()):
        raise ValueError(f"{path}: a scenario maps shape names to lists of field specs")
    for shape, specs in scenario.items():
        for i, spec in enumerate(specs):
            field_from_spec(spec, f"{path}: {shape}[{i}]")
    return scenario


def rollout(policy: StreamingFlowPolicy, handler: ConstraintHandler | None, starts: Tensor, dt: float, steps: int,
            goal: Tensor, tolerance: float) -> Tensor:
    """Closed-loop rollouts of a point robot from starts (S, 2): positions (steps + 1, S, 2).

    Each step observes (x, ẋ) with ẋ the backward difference of executed positions,
    and executes the policy's (shaped) next position; a rollout within ``tolerance``
    of the goal stops there.
    """
    policy.reset()
    pos, prev = starts.float(), starts.float()
    path = [pos]
    with single_thread():
        for _ in range(steps):
            action = policy.act(torch.cat([pos, (pos - prev) / dt], dim=-1), pos, handler)
            done = ((pos - goal).norm(dim=-1, keepdim=True) < tolerance).float()
            prev, pos = pos, done * pos + (1.0 - done) * action
            path.append(pos)
    return torch.stack(path)


@contextlib.contextmanager
def single_thread():
    """One torch thread while the batch is a handful of rollouts: faster than two, and no oversubscription."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def clearance_function(obstacles: Sequence) -> Callable[[np.ndarray], np.ndarray]:
    """points (N, 2) -> the distance to the nearest obstacle (N,), in NumPy for the metrics."""
    stack = FieldStack(obstacles)
    return lambda points: stack(torch.as_tensor(points, dtype=torch.float64))[0].amin(-1).numpy()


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


@dataclass
class ShapeRun:
    """What one shape's evaluation produced: rows, paths per method, and the scene for figures."""

    rows: list[dict]
    paths: dict[str, np.ndarray]
    truth: np.ndarray
    shape: LasaShape
    specs: list[dict]
    policy: StreamingFlowPolicy


def run_shape(name: str, methods: Sequence[str], protocol: LasaProtocol, config: SFPConfig, cache: Path,
              specs: list[dict] | None = None, params: dict[str, dict] | None = None, progress: bool = True) -> ShapeRun:
    """Train (or load) the shape's policy and evaluate every method from the test demonstration's start."""
    shape = load_lasa(name, protocol.downsample)
    policy = trained_policy(shape, protocol, config, cache, progress)
    specs = specs if specs is not None else default_obstacles(shape, protocol)
    obstacles = [field_from_spec(s, f"{name}[{i}]") for i, s in enumerate(specs)]
    clearance = clearance_function(obstacles)

    truth = shape.demos[protocol.test_demo].numpy()
    start, goal = shape.demos[protocol.test_demo][:1].float(), shape.demos[protocol.test_demo][-1].float()
    steps = int(round(protocol.budget_factor * len(truth)))
    params = {**METHOD_PARAMS, **(params or {})}
    paths = {}
    for method in ["none", *[m for m in methods if m != "none"]]:
        handler = make_handler(method, obstacles, **params[method]).float()
        paths[method] = rollout(policy, handler, start, shape.dt, steps, goal, protocol.goal_tolerance)[:, 0].numpy()
    rows = [{"task": name, "method": m, **trajectory_metrics(paths[m], paths["none"], truth, clearance, goal.numpy(), shape.dt, protocol)}
            for m in methods]
    return ShapeRun(rows, paths, truth, shape, specs, policy)


TABLE_METRICS = (
    ("masked_frechet", "masked F.D. vs unshaped SFP"),
    ("masked_frechet_gt", "masked F.D. vs ground truth"),
    ("mpd", "M.P.D."),
    ("int_violation", "IntViolation (Δt = 10 × LASA dt, s)"),
    ("min_clearance", "min clearance"),
    ("goal_distance", "final distance to goal"),
    ("success", "success"),
)


def format_table(rows: list[dict]) -> str:
    """The paper's Table II layout: one block per metric, a row per method, a column per shape (and the mean).

    Several rows of one (shape, method) — leave-one-out folds — are averaged.
    """
    shapes = list(dict.fromkeys(r["task"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    width = max(10, *(len(s) for s in shapes))
    lines = []
    for key, title in TABLE_METRICS:
        lines.append(f"{title}")
        lines.append(f"  {'method':<17}" + "".join(f"{s[:width]:>{width + 1}}" for s in shapes) + f"{'mean':>{width + 1}}")
        for m in methods:
            values = [float(np.mean([float(r[key]) for r in rows if r["task"] == s and r["method"] == m])) for s in shapes]
            mean = np.nanmean(values) if not all(np.isnan(values)) else float("nan")
            lines.append(f"  {m:<17}" + "".join(f"{v:>{width + 1}.4f}" for v in [*values, mean]))
        lines.append("")
    return "\n".join(lines)


def save_trajectories(path: str | Path, runs: Sequence[ShapeRun]) -> Path:
    """Every rollout, the unshaped rollout and the ground truth per shape, as arrays "<shape>/<method>" in an .npz."""
    arrays = {}
    for run in runs:
        arrays[f"{run.shape.name}/ground_truth"] = run.truth
        arrays[f"{run.shape.name}/obstacles"] = np.array(json.dumps(run.specs))
        for method, path_ in run.paths.items():
            arrays[f"{run.shape.name}/{method}"] = path_
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def run_lasa(shapes: Sequence[str], methods: Sequence[str], protocol: LasaProtocol, config: SFPConfig, cache: Path,
             scenario: dict[str, list[dict]] | None = None, leave_one_out: bool = False, plots: Path | None = None,
             progress: bool = True, log: Callable[[str], None] = print) -> list[ShapeRun]:
    """Every shape (and, with ``leave_one_out``, every held-out demonstration) through :func:`run_shape`."""
    from casf.plots.lasa_figure import plot_lasa_shape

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
            if plots is not None and test == folds[0]:
                log(f"wrote {plot_lasa_shape(run, plots / f'lasa_{name}.png', METHOD_PARAMS)}")
            log(f"{name} (test demo {test}): " + ", ".join(f"{r['method']} mFD {r['masked_frechet']:.3f} MPD {r['mpd']:.3f}" for r in run.rows))
    return runs
