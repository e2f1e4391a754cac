"""Scripted demonstrations: the expert's end-effector plan, solved to joint targets by IK, replayed under physics.

    demos = generate_demos(robot, "pillar", count=50, seed=0)   # kept only where the replay succeeds
    save_demos(demos, "panda_pillar.safetensors"); load_demos(path)

Instance seeds are ``seed * 10_000 + k`` for k = 0, 1, … (attempts), so the benchmark's episode
seeds (100_000 + i) never coincide with a demonstration's for seeds below 10. Stored as
safetensors (flat arrays + episode ends) with a JSON beside them: robot, task, dt, seeds, features.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from casf.arm.episode import run_episode
from casf.arm.ik import ik_track
from casf.arm.tasks import TASKS, expert_path, sample_task
from casf.checkpoint import load_checkpoint, save_checkpoint
from casf.robots import Robot

DEMOS_KIND = "casf-arm-demos"
DT = 0.05  # s, the control period (20 Hz)
SEED_STRIDE = 10_000
START_NOISE = 0.02  # rad: every episode starts at home + N(0, START_NOISE²) per joint
POSTURE_NOISE = 0.3  # rad: the expert's null-space posture, home + N(0, POSTURE_NOISE²) per joint and seed


@dataclass
class ArmDemos:
    """Demonstrations of one (robot, task): per episode observations (T + 1, Q + F), targets (T, Q), its seed."""

    robot: str
    task: str
    dt: float
    observations: list[np.ndarray]
    targets: list[np.ndarray]
    seeds: list[int]
    attempts: int

    @property
    def dof(self) -> int:
        return self.targets[0].shape[1]


def task_origin(robot: Robot) -> np.ndarray:
    """Where every task is laid out from: the home end-effector position (3,)."""
    return robot.ee_point(robot.home[None])[0].numpy()


def start_configuration(robot: Robot, seed: int) -> np.ndarray:
    """The episode's start (Q,): home + N(0, START_NOISE²) per joint, from the seed."""
    return robot.home.numpy() + np.random.default_rng([7, seed]).normal(0.0, START_NOISE, robot.dof)


def expert_plans(robot: Robot, task: str, seeds: list[int], dt: float = DT) -> tuple[list, list[np.ndarray]]:
    """Instances and joint-target plans (T_k, Q) by IK from each seed's start, batched over seeds.

    Each seed's expert also draws the posture its redundant joints drift to (POSTURE_NOISE about
    home): the demonstrations then show the task from a family of arm postures, not one — what
    a policy needs once a constraint has pushed its elbow aside.
    """
    origin = task_origin(robot)
    instances = [sample_task(task, origin, s) for s in seeds]
    paths = [expert_path(inst, dt) for inst in instances]
    length = max(len(p) for p in paths)
    padded = np.stack([np.concatenate([p, np.repeat(p[-1:], length - len(p), 0)]) for p in paths])
    starts = torch.from_numpy(np.stack([start_configuration(robot, s) for s in seeds]))
    postures = torch.from_numpy(np.stack([robot.home.numpy() + np.random.default_rng([11, s]).normal(0.0, POSTURE_NOISE, robot.dof)
                                          for s in seeds]))
    q, _ = ik_track(robot, torch.from_numpy(padded), starts, posture=postures)
    return instances, [np.concatenate([starts[k, None].numpy(), q[k, 1: len(p)].numpy()]) for k, p in enumerate(paths)]


def generate_demos(robot: Robot, task: str, count: int = 50, seed: int = 0, dt: float = DT, max_attempts: int | None = None,
                   progress: Callable[[int, int], None] | None = None) -> ArmDemos:
    """``count`` successful demonstrations of ``task`` (attempts until then, at most ``max_attempts`` = 3 count)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    max_attempts = max_attempts or 3 * count
    observations, targets, seeds, attempt = [], [], [], 0
    while len(seeds) < count and attempt < max_attempts:
        batch = list(range(attempt, min(attempt + count, max_attempts)))
        instances, plans = expert_plans(robot, task, [seed * SEED_STRIDE + k for k in batch], dt)
        for instance, plan in zip(instances, plans):
            attempt += 1
            replay = iter(plan[1:])
            result = run_episode(robot, instance, [], lambda obs, q, replay=replay: next(replay), len(plan) - 1, dt, q0=plan[0])
            if result.success and len(seeds) < count:
                observations.append(result.observations[:-1])
                targets.append(result.targets)
                seeds.append(instance.seed)
            if progress:
                progress(len(seeds), attempt)
    if len(seeds) < count:
        raise RuntimeError(f"only {len(seeds)} of {attempt} expert replays of {task!r} on {robot.name} succeeded (wanted {count})")
    return ArmDemos(robot.name, task, dt, observations, targets, seeds, attempt)


def save_demos(demos: ArmDemos, path: str | Path) -> Path:
    ends = np.cumsum([len(t) for t in demos.targets])
    tensors = {"observations": torch.from_numpy(np.concatenate(demos.observations)),
               "targets": torch.from_numpy(np.concatenate(demos.targets)), "episode_ends": torch.from_numpy(ends)}
    meta = {"robot": demos.robot, "task": demos.task, "dt": demos.dt, "seeds": demos.seeds, "attempts": demos.attempts,
            "features": demos.observations[0].shape[1] - demos.dof}
    return save_checkpoint(path, tensors, meta, DEMOS_KIND)


def load_demos(path: str | Path) -> ArmDemos:
    """Demonstrations written by :func:`save_demos` (a clear error for a missing or foreign file)."""
    tensors, meta = load_checkpoint(path, DEMOS_KIND)
    ends = tensors["episode_ends"].numpy()
    starts = np.concatenate([[0], ends[:-1]])
    obs, tgt = tensors["observations"].numpy(), tensors["targets"].numpy()
    return ArmDemos(meta["robot"], meta["task"], float(meta["dt"]), [obs[a:b] for a, b in zip(starts, ends)],
                    [tgt[a:b] for a, b in zip(starts, ends)], list(meta["seeds"]), int(meta["attempts"]))
