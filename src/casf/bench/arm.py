"""The whole-body benchmark: joint-space SFPs under MuJoCo physics, every method, obstacles the policy never saw.

Episode i has seed 100_000 + i (the i-th seed that admits a placement of the scenario): the task
instance, the start (:func:`casf.arm.demos.start_configuration`) and the obstacle are functions of it, the same under
every method. The policy streams joint targets; the handler shapes every integrator step in joint
space (whole body, joint limits fused; ``ee-casf`` the end-effector alone); the arm tracks the
targets under physics. MuJoCo judges: collision = any step with a negative distance between a
robot collision geom and an obstacle. Deviation is measured against the unobstructed rollout of
the same seed (no obstacle, no shaping).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from casf.arm.avoidability import avoidable_placements
from casf.arm.demos import DT, expert_plans, start_configuration, task_origin
from casf.arm.episode import EpisodeResult, run_episode
from casf.arm.handlers import arm_handler, method_params
from casf.arm.scenarios import place_obstacles
from casf.arm.tasks import expert_path, sample_task
from casf.bench.lasa_metrics import clearance_function
from casf.bench.report import npz_path
from casf.eval import stats
from casf.eval.metrics import masked_frechet
from casf.methods import ROBOT_METHODS
from casf.policy import StreamingFlowPolicy
from casf.robots import Robot
from casf.robots.scene import scene_fields

FIRST_SEED = 100_000
BUDGET = 1.3  # episode length / the expert's plan length
MARGIN = 0.01  # m kept by the shaped commands (the arm trails them under physics)
MAX_SEEDS = 2000  # seeds scanned for placements by default (the UR5e hammer's body-avoidable admits ~1 in 60)


@dataclass
class ArmEpisodes:
    """Per method the episodes' results; the seeds, obstacles and the unobstructed reference rollouts."""

    seeds: list[int]
    obstacles: list[list[dict]]
    results: dict[str, list[EpisodeResult]]
    reference: list[EpisodeResult]


def episode_seeds(robot: Robot, task: str, scenario: str, episodes: int, max_seeds: int = MAX_SEEDS,
                  first_seed: int = FIRST_SEED, progress: bool = False) -> tuple[list[int], list[list[dict]]]:
    """The first ``episodes`` seeds from ``first_seed`` whose scenario admits a placement, with their obstacles
    (``progress``: a bar of the placements found, the seeds scanned beside it)."""
    seeds, obstacles, seed = [], [], first_seed
    with tqdm(total=episodes, desc=f"placing {scenario}", disable=not progress, leave=False) as bar:
        while len(seeds) < episodes:
            if seed - first_seed >= max_seeds:
                raise ValueError(f"only {len(seeds)} of the {max_seeds} seeds from {first_seed} admit a {scenario!r} placement "
                                 f"for {task!r} on {robot.name}: ask for at most {len(seeds)} episodes, or scan more seeds (--max-seeds)")
            batch = list(range(seed, min(seed + episodes, first_seed + max_seeds)))
            for s, placed in zip(batch, place_obstacles(robot, task, scenario, batch)):
                if placed is not None and len(seeds) < episodes:
                    seeds.append(s)
                    obstacles.append(placed)
                    bar.update()
            seed += len(batch)
            bar.set_postfix(scanned=seed - first_seed)
    return seeds, obstacles


def policy_controller(policy: StreamingFlowPolicy, handler) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The streaming policy as an episode controller: observation (O,), q (Q,) -> the next joint target (Q,), float64."""
    policy.reset()

    def control(obs: np.ndarray, q: np.ndarray) -> np.ndarray:
        with torch.inference_mode():  # bookkeeping-free torch (~15 % of a shaped control step at batch 1)
            action = policy.act(torch.from_numpy(obs)[None], torch.from_numpy(q)[None], handler)
        return action[0].numpy()

    return control


def episode_steps(robot: Robot, task: str, seed: int, dt: float = DT) -> int:
    """BUDGET × the expert's number of control steps for this seed (its end-effector path; no IK needed)."""
    return round(BUDGET * (len(expert_path(sample_task(task, task_origin(robot), seed), dt)) - 1))


def run_method(robot: Robot, task: str, policy: StreamingFlowPolicy, method: str, seeds: Sequence[int],
               obstacles: Sequence[list[dict]], steps: Sequence[int], margin: float = MARGIN, progress: bool = True,
               track: float | None = None) -> list[EpisodeResult]:
    """Every episode under one method (``track``: the barrier variants' hand tracking τ, None for the task's choice)."""
    origin = task_origin(robot)
    out = []
    for seed, placed, n in tqdm(list(zip(seeds, obstacles, steps)), desc=method, disable=not progress, leave=False):
        handler = arm_handler(method, placed, robot, task, margin, track)
        instance = sample_task(task, origin, seed)
        out.append(run_episode(robot, instance, placed, policy_controller(policy, handler), n, q0=start_configuration(robot, seed)))
    return out


def episode_metrics(result: EpisodeResult, reference: EpisodeResult, obstacles: list[dict], robot: Robot, dt: float) -> dict:
    """One episode's numbers: MuJoCo clearance, success, end-effector path, deviation from the reference, limits, jerk."""
    clearance = clearance_function(scene_fields(obstacles)) if obstacles else (lambda x: np.full(len(x), np.inf))

    t = min(len(result.q), len(reference.q))
    lower, upper = robot.joint_limits.lower.numpy(), robot.joint_limits.upper.numpy()
    jerk = np.diff(result.q, n=3, axis=0) / dt**3
    return {
        "collision": bool(result.clearance.min() < 0), "min_clearance": float(result.clearance.min()),
        "success": bool(result.success), "path_length": float(np.linalg.norm(np.diff(result.ee, axis=0), axis=1).sum()),
        "deviation": float(masked_frechet(result.ee, reference.ee, clearance, delta=0.02)),
        "joint_rms": float(np.sqrt(np.mean(np.sum((result.q[:t] - reference.q[:t]) ** 2, axis=1)))),
        "joint_limit_violations": int(((result.q < lower) | (result.q > upper)).any(axis=1).sum()),
        "jerk": float(np.mean(np.linalg.norm(jerk, axis=1))) if len(jerk) else 0.0,
        "step_ms": float(1000 * result.step_seconds.mean()) if len(result.step_seconds) else 0.0,
        "step_ms_max": float(1000 * result.step_seconds.max()) if len(result.step_seconds) else 0.0,
        "ee_min_distance": float(clearance(result.ee).min()),
    }


PAIRED_KEYS = ("success", "collision")
# What the CASF variants are compared with, episode by episode: the unobstructed run of the same seed
# (the success target is relative to it), the unshaped policy, the end-effector filter and the baselines.
BASELINES = ("reference", "none", "ee-casf", "projection", "cbf")


def summarise(rows: list[dict], seeds: Sequence[int], avoidable: Sequence[bool | None] | None = None) -> dict:
    """The benchmark's columns over episodes, the success and collision rates' 95 % Wilson intervals, and
    the per-episode success and collision (``per_episode``: lists over the seeds, for paired comparisons).

    ``avoidable``: per episode the oracle's verdict on its obstacle (:mod:`casf.arm.avoidability`; None where
    it has none); then also ``avoidable_rate`` and the success rate over the avoidable episodes alone.
    """
    def mean(key):
        values = [r[key] for r in rows if np.isfinite(r[key])]
        return float(np.mean(values)) if values else float("nan")

    flags = {key: [bool(r[key]) for r in rows] for key in PAIRED_KEYS}
    judged = {}
    if avoidable is not None and all(a is not None for a in avoidable):
        kept = [r["success"] for r, a in zip(rows, avoidable) if a]
        judged = {"avoidable_rate": float(np.mean(avoidable)),
                  "success_rate_avoidable": float(np.mean(kept)) if kept else None}
        flags["avoidable"] = [bool(a) for a in avoidable]
    return {"episodes": len(rows), "collision_rate": mean("collision"), **judged,
            "collision_ci95": list(stats.wilson_interval(sum(flags["collision"]), len(rows))),
            "success_ci95": list(stats.wilson_interval(sum(flags["success"]), len(rows))),
            "per_episode": {"seed": list(seeds), **flags},
            "max_penetration": float(max(0.0, -min(r["min_clearance"] for r in rows))),
            "min_clearance": float(min(r["min_clearance"] for r in rows)), "success_rate": mean("success"),
            "path_length": mean("path_length"), "deviation": mean("deviation"), "joint_rms": mean("joint_rms"),
            "joint_limit_violations": int(sum(r["joint_limit_violations"] for r in rows)), "jerk": mean("jerk"),
            "step_ms": mean("step_ms"), "step_ms_max": float(max(r["step_ms_max"] for r in rows)),
            "ee_min_distance": float(min(r["ee_min_distance"] for r in rows))}


def run_arm(robot: Robot, task: str, scenario: str, policy: StreamingFlowPolicy, episodes: int = 50,
            methods: Sequence[str] = ROBOT_METHODS, margin: float = MARGIN, dt: float = 0.05,
            log: Callable[[str], None] = print, progress: bool = True, track: float | None = None,
            max_seeds: int = MAX_SEEDS) -> tuple[list[dict], ArmEpisodes]:
    """The benchmark rows (the unobstructed reference first, then one per method) and every episode;
    ``track`` overrides the barrier variants' hand tracking τ (None: the task's choice, casf.arm.handlers.TRACK);
    ``max_seeds``: how many seeds from FIRST_SEED may be scanned for placements."""
    seeds, obstacles = episode_seeds(robot, task, scenario, episodes, max_seeds, progress=progress)
    # the oracle's verdict per episode; body-avoidable kept only the seeds it avoids (no second run of the oracle)
    avoidable = ([True] * len(seeds) if scenario == "body-avoidable"
                 else avoidable_placements(robot, expert_plans(robot, task, seeds)[1], obstacles))
    steps = [episode_steps(robot, task, s) for s in seeds]
    policy = policy.float().eval()  # the network in float32; the integration and shaping in float64 (the commands' dtype)
    reference = run_method(robot, task, policy, "none", seeds, [[] for _ in seeds], steps, progress=progress)
    free = summarise([episode_metrics(r, r, [], robot, dt) for r in reference], seeds, avoidable)
    rows = [{"robot": robot.name, "task": task, "scenario": "free (reference)", "method": "none", **free, "margin": 0.0,
             "with_obstacles": False}]
    log(f"unobstructed reference: success {free['success_rate']:.2f} over {len(seeds)} episodes" + _avoidable_note(free))
    results = {}
    for method in methods:
        began = time.perf_counter()
        results[method] = run_method(robot, task, policy, method, seeds, obstacles, steps, margin, progress, track)
        per_episode = [episode_metrics(r, ref, obs, robot, dt) for r, ref, obs in zip(results[method], reference, obstacles)]
        row = {"robot": robot.name, "task": task, "scenario": scenario, "method": method, **summarise(per_episode, seeds, avoidable),
               "margin": margin if method != "none" else 0.0,
               "params": method_params(robot.name, task, method, track), "seconds": time.perf_counter() - began,
               "substep_budget_ms": None if policy.substep_budget is None else 1000.0 * policy.substep_budget,
               "with_obstacles": any(obstacles)}
        rows.append(row)
        log(f"{method:>17}: collisions {row['collision_rate']:.2f}, success {row['success_rate']:.2f}, "
            f"min clearance {_mm(row, 'min_clearance')} mm, deviation {row['deviation']:.3f} m, "
            f"step {row['step_ms']:.1f} ms (worst {row['step_ms_max']:.0f} ms; {row['seconds']:.0f} s)" + _avoidable_note(row))
    return rows, ArmEpisodes(seeds, obstacles, results, reference)


def _mm(row: dict, key: str) -> str:
    """A row's clearance or penetration in mm, or "n/a" where its episodes had no obstacle (MuJoCo's clearance is then
    a stand-in 1 m, not a distance to anything)."""
    return f"{1000 * row[key]:.1f}" if row.get("with_obstacles", True) else "n/a"


def _avoidable_note(row: dict) -> str:
    """", avoidable 11 of 50: success 0.91" where the oracle judged every episode's obstacle, else ""."""
    if "avoidable_rate" not in row:
        return ""
    count = sum(row["per_episode"]["avoidable"])
    rate = row["success_rate_avoidable"]
    return f"; avoidable {count} of {row['episodes']}" + ("" if rate is None else f": success {rate:.2f}")


def paired_comparisons(rows: list[dict]) -> list[dict]:
    """Every CASF variant against the unobstructed reference and every baseline that ran, on the same seeds:
    the paired difference in success and in collision with 95 % bootstrap intervals (:mod:`casf.eval.stats`)."""
    per_episode = {("reference" if r["scenario"] == "free (reference)" else r["method"]): r["per_episode"] for r in rows}
    methods = [m for m in per_episode if m.startswith("casf")]
    return stats.paired_comparisons(per_episode, methods, BASELINES, PAIRED_KEYS)


def format_table(rows: list[dict]) -> str:
    """The rows as a Markdown table; with a column of the success over the avoidable episodes where the oracle judged them."""
    judged = any("avoidable_rate" in r for r in rows)
    extra = " success where avoidable |" if judged else ""
    lines = [("| robot | task | scenario | method | collision rate | max penetration (mm) | min clearance (mm) | success |"
              f"{extra} EE path (m) | deviation (m) | joint RMS (rad) | limit violations | step (ms) |"),
             "| --- " * (13 + judged) + "|"]
    for r in rows:
        avoid = ""
        if judged:
            rate = r.get("success_rate_avoidable")
            avoid = f" {rate:.2f} ({sum(r['per_episode']['avoidable'])}) |" if rate is not None else " – |"
        lines.append(f"| {r['robot']} | {r['task']} | {r['scenario']} | {r['method']} | {r['collision_rate']:.2f} | "
                     f"{_mm(r, 'max_penetration')} | {_mm(r, 'min_clearance')} | {r['success_rate']:.2f} |{avoid} "
                     f"{r['path_length']:.2f} | {r['deviation']:.3f} | {r['joint_rms']:.3f} | {r['joint_limit_violations']} | "
                     f"{r['step_ms']:.1f} |")
    return "\n".join(lines)


def save_trajectories(path, robot: Robot, task: str, scenario: str, runs: ArmEpisodes) -> Path:
    """``"<method>/q"`` (episodes, T, Q), NaN after an episode ends; also the reference, seeds and obstacles (JSON)."""
    import json

    def padded(results: list[EpisodeResult]) -> np.ndarray:
        t = max(len(r.q) for r in results)
        out = np.full((len(results), t, robot.dof), np.nan)
        for i, r in enumerate(results):
            out[i, : len(r.q)] = r.q
        return out

    arrays = {f"{m}/q": padded(rs) for m, rs in runs.results.items()}
    arrays["reference/q"] = padded(runs.reference)
    path = npz_path(path)
    np.savez_compressed(path, **arrays, robot=robot.name, task=task, scenario=scenario, seeds=np.array(runs.seeds),
                        obstacles=json.dumps(runs.obstacles))
    return path
