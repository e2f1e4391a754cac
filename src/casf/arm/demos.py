"""Scripted demonstrations: the expert's end-effector plan, solved to joint targets by IK, replayed under physics.

    demos = generate_demos(robot, "pillar", count=50, seed=0, perturbed=100)   # kept only where the replay succeeds
    save_demos(demos, "panda_pillar.safetensors"); load_demos(path)

Perturbed demonstrations (DART, Laskey et al. 2017): the expert's plan is executed with
Ornstein–Uhlenbeck noise on the commanded joints, η_j = a η_{j−1} + √(1 − a²) σ ε_j,
a = exp(−dt / τ), faded in over the first steps, while the recorded targets stay the clean plan.
The observations then show states off the plan, each labelled with the way back to it: what a
policy needs after a constraint has pushed the arm aside, which clean demonstrations never show.

Instance seeds are ``seed * 10_000 + k`` for k = 0, 1, … (attempts; perturbed ones from
``PERTURBED_OFFSET``), so the benchmark's episode seeds (100_000 + i) never coincide with a
demonstration's for seeds below 10. Stored as safetensors (flat arrays + episode ends) with a
JSON beside them: robot, task, dt, seeds, features, the number of perturbed episodes (stored last).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from casf.arm.episode import run_episode
from casf.arm.ik import ik_track
from casf.arm.tasks import TASKS, expert_path, sample_task
from casf.checkpoint import load_checkpoint, save_checkpoint
from casf.checks import require_number
from casf.robots import Robot

DEMOS_KIND = "casf-arm-demos"
DT = 0.05  # s, the control period (20 Hz)
SEED_STRIDE = 10_000
START_NOISE = 0.02  # rad: every episode starts at home + N(0, START_NOISE²) per joint
POSTURE_NOISE = 0.3  # rad: the expert's null-space posture, home + N(0, POSTURE_NOISE²) per joint and seed
PERTURBED_NOISE = 0.05  # rad: σ, the stationary std of the perturbed demonstrations' command noise per joint
PERTURBED_TIME = 1.0  # s: τ, its correlation time
PERTURBED_RAMP = 5  # control steps over which it fades in (each perturbed episode starts as the expert's)
PERTURBED_OFFSET = 5_000  # the perturbed instances' seeds: seed * SEED_STRIDE + PERTURBED_OFFSET + k


@dataclass(frozen=True)
class Recipe:
    """How a task's demonstrations are made and its policy trained: ``casf gen-demos``' and ``casf train arm``'s defaults.

    count: clean demonstrations kept; posture_noise: the std (rad) of the expert's null-space posture about
    home, per joint and seed; train_steps: the SFP's training steps (:func:`casf.arm.policy.arm_config`).
    """

    count: int = 50
    posture_noise: float = POSTURE_NOISE
    train_steps: int = 3000


# The Panda shelf's body obstacles push its elbow and wrist 0.6–0.9 rad away from the expert's posture (the oracle's
# avoiding path too), beyond the spread of 50 demonstrations at 0.3 rad: there the policy asked the hand for a tenth
# of its demonstrated speed and turned the redundant joints back towards the demonstrated posture (cosine 0.8–0.9,
# seed 200,000), and the episode ran out with the object 17–25 cm above the box while the barrier held the arm clear.
# Chosen on seeds 200,000+ (Panda shelf, body, 24 episodes; unobstructed / casf-barrier / casf-directional successes;
# the benchmark's hand tracking and anticipation): 50 demonstrations at 0.3 rad, 3,000 steps 24 / 9 / 13; 50 at 0.6
# 23 / 10 / 16; 150 at 0.3, 6,000 steps 24 / 15 / 19; 150 at 0.6, 3,000 steps 18 / 8 / 17 (under-trained); 150 at
# 0.6, 6,000 steps 24 / 20 / 22 (a second training seed 24 / 19 / 17); 100 at 0.9, 3,000 steps 11 / 15 / 15 (too
# wide to learn); a posture target redrawn once mid-episode (0.3 then 0.6 rad, 50 demonstrations) 17 / 6 / 10.
# The UR5e shelf (body-avoidable, the same 24-episode protocol) gains nothing from it: 24 / 22 / 24 with the default,
# 24 / 20 / 23 with 150 at 0.6 rad and 6,000 steps, so it keeps the default.
# Nor do the Panda's saw and hammer (the shelf's recipe, α0 0.01): saw 6 / 6 / 7 (the unobstructed policy breaks down),
# hammer 24 / 21 / 24 against 24 / 23 / 24 with the default.
RECIPES = {"panda": {"shelf": Recipe(count=150, posture_noise=0.6, train_steps=6000)}}


def recipe(robot: str, task: str) -> Recipe:
    """The :class:`Recipe` of ``robot``'s (a name) ``task`` (the defaults where :data:`RECIPES` has none)."""
    return RECIPES.get(robot, {}).get(task, Recipe())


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
    perturbed: int = 0  # the last ``perturbed`` episodes were executed with command noise (labels: the clean plan)
    posture_noise: float = POSTURE_NOISE

    @property
    def dof(self) -> int:
        return self.targets[0].shape[1]


def task_origin(robot: Robot) -> np.ndarray:
    """Where every task is laid out from: the home end-effector position (3,)."""
    return robot.ee_point(robot.home[None])[0].numpy()


def start_configuration(robot: Robot, seed: int) -> np.ndarray:
    """The episode's start (Q,): home + N(0, START_NOISE²) per joint, from the seed."""
    return robot.home.numpy() + np.random.default_rng([7, seed]).normal(0.0, START_NOISE, robot.dof)


def stack_padded(arrays: list[np.ndarray]) -> np.ndarray:
    """Arrays (T_k, ...) stacked to (K, max T_k, ...), each shorter one padded with its last row (a plan that holds its end)."""
    length = max(len(a) for a in arrays)
    return np.stack([np.concatenate([a, np.repeat(a[-1:], length - len(a), 0)]) for a in arrays])


def expert_plans(robot: Robot, task: str, seeds: list[int], dt: float = DT,
                 posture_noise: float = POSTURE_NOISE) -> tuple[list, list[np.ndarray]]:
    """Instances and joint-target plans (T_k, Q) by IK from each seed's start, batched over seeds.

    Each seed's expert also draws the posture its redundant joints drift to (home + N(0, posture_noise²)
    per joint): the demonstrations then show the task from a family of arm postures, not one — what
    a policy needs once a constraint has pushed its elbow aside. The benchmark's obstacles are placed on
    the plans at the default :data:`POSTURE_NOISE`, whatever the demonstrations were made with.
    """
    origin = task_origin(robot)
    instances = [sample_task(task, origin, s) for s in seeds]
    paths = [expert_path(inst, dt) for inst in instances]
    padded = stack_padded(paths)
    starts = torch.from_numpy(np.stack([start_configuration(robot, s) for s in seeds]))
    postures = torch.from_numpy(np.stack([robot.home.numpy() + np.random.default_rng([11, s]).normal(0.0, posture_noise, robot.dof)
                                          for s in seeds]))
    q, _ = ik_track(robot, torch.from_numpy(padded), starts, posture=postures)
    return instances, [np.concatenate([starts[k, None].numpy(), q[k, 1: len(p)].numpy()]) for k, p in enumerate(paths)]


def command_noise(dof: int, steps: int, seed: int, noise: float = PERTURBED_NOISE, dt: float = DT) -> np.ndarray:
    """The perturbation of one episode's commands (steps, dof): Ornstein–Uhlenbeck noise of stationary std
    ``noise`` and correlation time :data:`PERTURBED_TIME`, faded in over :data:`PERTURBED_RAMP` steps, from the seed."""
    rng = np.random.default_rng([13, seed])
    a = np.exp(-dt / PERTURBED_TIME)
    kicks = np.sqrt(1.0 - a * a) * noise * rng.standard_normal((steps, dof))
    eta = kicks.copy()
    for j in range(1, steps):  # a recursion over time, not over a batch
        eta[j] += a * eta[j - 1]
    return np.minimum(1.0, np.arange(steps) / PERTURBED_RAMP)[:, None] * eta


def generate_demos(robot: Robot, task: str, count: int | None = None, seed: int = 0, dt: float = DT,
                   max_attempts: int | None = None, progress: Callable[[int, int], None] | None = None, perturbed: int = 0,
                   noise: float = PERTURBED_NOISE, posture_noise: float | None = None) -> ArmDemos:
    """``count`` successful demonstrations of ``task`` (attempts until then, at most ``max_attempts`` = 3 count),
    then ``perturbed`` successful ones executed with :func:`command_noise` of std ``noise`` (at most 8 × perturbed
    attempts; success is judged on the perturbed execution, the recorded targets are the clean plan).
    ``count`` and ``posture_noise`` (the expert's null-space posture spread, rad) default to the task's :func:`recipe`."""
    chosen = recipe(robot.name, task)
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    count = chosen.count if count is None else count
    posture_noise = chosen.posture_noise if posture_noise is None else float(posture_noise)
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if perturbed < 0:
        raise ValueError(f"perturbed must be >= 0, got {perturbed}")
    noise, posture_noise = require_number(noise, "noise", positive=True), require_number(posture_noise, "posture_noise")
    replays = functools.partial(_kept_replays, robot, task, dt=dt, posture_noise=posture_noise)
    observations, targets, seeds, clean = replays(count, seed * SEED_STRIDE, max_attempts or 3 * count, noise=0.0, progress=progress)
    if len(seeds) < count:
        raise RuntimeError(f"only {len(seeds)} of {clean} expert replays of {task!r} on {robot.name} succeeded (wanted {count})")
    shifted = None if progress is None else (lambda kept, attempts: progress(count + kept, clean + attempts))
    obs_p, targets_p, seeds_p, noisy = replays(perturbed, seed * SEED_STRIDE + PERTURBED_OFFSET, 8 * perturbed, noise=noise,
                                               progress=shifted)
    if len(seeds_p) < perturbed:
        raise RuntimeError(f"only {len(seeds_p)} of {noisy} perturbed expert replays of {task!r} on {robot.name} "
                           f"succeeded (wanted {perturbed}; try a smaller noise than {noise} rad)")
    return ArmDemos(robot.name, task, dt, observations + obs_p, targets + targets_p, seeds + seeds_p, clean + noisy, perturbed,
                    posture_noise)


def _kept_replays(robot: Robot, task: str, count: int, first_seed: int, max_attempts: int, *, dt: float, noise: float,
                  posture_noise: float, progress: Callable[[int, int], None] | None) -> tuple[list, list, list, int]:
    """Replay the expert's plans from ``first_seed`` on (commands perturbed where ``noise`` > 0) until ``count``
    succeed or ``max_attempts`` are tried: the kept observations, targets (the clean plans), seeds, and the attempts."""
    observations, targets, seeds, attempt = [], [], [], 0
    while len(seeds) < count and attempt < max_attempts:
        batch = range(attempt, min(attempt + count, max_attempts))
        instances, plans = expert_plans(robot, task, [first_seed + k for k in batch], dt, posture_noise)
        for instance, plan in zip(instances, plans):
            attempt += 1
            commands = plan[1:] + command_noise(robot.dof, len(plan) - 1, instance.seed, noise, dt) if noise else plan[1:]
            replay = iter(commands)
            result = run_episode(robot, instance, [], lambda obs, q, replay=replay: next(replay), len(plan) - 1, dt, q0=plan[0])
            if result.success and len(seeds) < count:
                observations.append(result.observations[:-1])
                targets.append(plan[1:].copy())  # the clean plan: the way back from wherever the noise took the arm
                seeds.append(instance.seed)
            if progress:
                progress(len(seeds), attempt)
    return observations, targets, seeds, attempt


def save_demos(demos: ArmDemos, path: str | Path) -> Path:
    ends = np.cumsum([len(t) for t in demos.targets])
    tensors = {"observations": torch.from_numpy(np.concatenate(demos.observations)),
               "targets": torch.from_numpy(np.concatenate(demos.targets)), "episode_ends": torch.from_numpy(ends)}
    meta = {"robot": demos.robot, "task": demos.task, "dt": demos.dt, "seeds": demos.seeds, "attempts": demos.attempts,
            "features": demos.observations[0].shape[1] - demos.dof, "perturbed": demos.perturbed,
            "posture_noise": demos.posture_noise}
    return save_checkpoint(path, tensors, meta, DEMOS_KIND)


def load_demos(path: str | Path) -> ArmDemos:
    """Demonstrations written by :func:`save_demos` (a clear error for a missing or foreign file)."""
    if Path(path).is_file() and Path(path).suffix != ".safetensors":
        raise ValueError(f"{path} is not a demonstrations file: give the .safetensors `casf gen-demos` wrote")
    if not (Path(path) if Path(path).suffix == ".safetensors" else Path(f"{path}.safetensors")).is_file():  # as load_checkpoint reads it
        raise FileNotFoundError(f"demonstrations not found: {path} (make them with `casf gen-demos`)")
    tensors, meta = load_checkpoint(path, DEMOS_KIND)
    missing = [k for k in ("robot", "task", "dt", "seeds", "attempts") if k not in meta]
    if missing:
        raise ValueError(f"{path}: the demonstrations' JSON lacks {', '.join(missing)}")
    absent = [k for k in ("episode_ends", "observations", "targets") if k not in tensors]
    if absent:
        raise ValueError(f"{path}: the demonstrations lack the tensors {', '.join(absent)}")
    try:
        dt, seeds, attempts = float(meta["dt"]), [int(s) for s in meta["seeds"]], int(meta["attempts"])
        perturbed, posture = int(meta.get("perturbed", 0)), float(meta.get("posture_noise", POSTURE_NOISE))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: the demonstrations' JSON has a bad dt, seeds, attempts, perturbed or posture_noise "
                         f"({type(err).__name__}: {err})") from err
    if not dt > 0:
        raise ValueError(f"{path}: the demonstrations' dt must be > 0, got {meta['dt']}")
    ends = tensors["episode_ends"].numpy()
    starts = np.concatenate([[0], ends[:-1]])
    obs, tgt = tensors["observations"].numpy(), tensors["targets"].numpy()
    return ArmDemos(meta["robot"], meta["task"], dt, [obs[a:b] for a, b in zip(starts, ends)],
                    [tgt[a:b] for a, b in zip(starts, ends)], seeds, attempts, perturbed, posture)
