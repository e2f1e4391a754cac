"""One episode of an arm task under physics: observe, command a joint target, step, judge.

The observation at control step t is [q_t (Q), the task's features (F)] (measured joints,
then :meth:`TaskProgress.features`); the controller returns the joint target for the next
period. The same loop replays the scripted expert (demonstrations) and runs the policies
(benchmark), so both are judged alike: task success from :class:`TaskProgress`, collisions
and clearance from MuJoCo — per control period its distance at the period's end, or the deepest
robot–obstacle contact the physics met at any of its sub-steps where that is lower.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from casf.arm.sim import ArmSim
from casf.arm.tasks import TaskInstance, TaskProgress

Controller = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (observation (O,), q (Q,)) -> joint target (Q,)


@dataclass
class EpisodeResult:
    """Arrays over the episode's control steps: q and observations (T + 1, ·), targets (T, Q), end-effector (T + 1, 3)."""

    q: np.ndarray
    observations: np.ndarray
    targets: np.ndarray
    ee: np.ndarray
    clearance: np.ndarray
    success: bool
    step_seconds: np.ndarray
    stopped: str = ""


def run_episode(robot, instance: TaskInstance, obstacles: list[dict], controller: Controller, steps: int, dt: float = 0.05,
                q0: np.ndarray | None = None, end_on_success: bool = False, sim: ArmSim | None = None) -> EpisodeResult:
    """Run ``steps`` control periods from ``q0`` (default the robot's home) and judge the episode.

    ``end_on_success`` stops at the first control step where the task reports success. A controller
    that returns a non-finite target ends the episode (``stopped`` says so).
    """
    sim = sim or ArmSim(robot, obstacles, visuals=instance.geoms, dt=dt, carried_object=instance.task == "shelf")
    q0 = robot.home.numpy() if q0 is None else np.asarray(q0, dtype=np.float64)
    sim.reset(q0)
    progress = TaskProgress(instance)
    progress.update(sim.ee())
    qs, obs, targets, ees, clear, times = [sim.q()], [], [], [sim.ee()], [sim.clearance()], []
    stopped = ""
    for _ in range(steps):
        obs.append(np.concatenate([qs[-1], progress.features()]))
        began = time.perf_counter()
        target = np.asarray(controller(obs[-1], qs[-1]), dtype=np.float64)
        times.append(time.perf_counter() - began)
        if not np.isfinite(target).all():
            stopped = "non-finite target"
            break
        sim.command(target)
        sim.step()
        targets.append(target)
        qs.append(sim.q())
        ees.append(sim.ee())
        clear.append(sim.period_clearance())
        progress.update(ees[-1])
        if progress.object is not None:
            sim.set_object(progress.object)
        if end_on_success and progress.success:
            break
    obs.append(np.concatenate([qs[-1], progress.features()]))
    return EpisodeResult(np.stack(qs), np.stack(obs), np.stack(targets) if targets else np.zeros((0, robot.dof)), np.stack(ees),
                         np.array(clear), progress.success, np.array(times), stopped)
