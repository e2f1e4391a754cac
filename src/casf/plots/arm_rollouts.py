"""The arm benchmark's pictures: one episode's end-effector paths per method, swept-robot renders, GIFs.

The episode shown is the first in which the unshaped policy collides (else the first): the one
where the methods differ.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from casf.arm.demos import task_origin
from casf.arm.tasks import sample_task
from casf.plots.arm_figure import plot_ee_trajectories, render_overlay, write_video
from casf.robots import Robot
from casf.robots.scene import MujocoScene


def shown_episode(runs) -> int:
    """The index of the first episode in which "none" collides (0 if it never does or was not run)."""
    unshaped = runs.results.get("none", [])
    hits = [i for i, r in enumerate(unshaped) if r.clearance.min() < 0]
    return hits[0] if hits else 0


def _qpos(scene: MujocoScene, q: np.ndarray) -> np.ndarray:
    """Full qpos rows (T, nq) of the scene model for joint rows q (T, Q)."""
    out = np.tile(scene.model.qpos0, (len(q), 1))
    out[:, scene.qpos] = q
    return out


def plot_arm_rollouts(robot: Robot, task: str, scenario: str, runs, folder: Path, video: bool = False) -> Iterator[Path]:
    """Write the end-effector figure, a swept-robot overlay per method and (``video``) a GIF per method."""
    folder.mkdir(parents=True, exist_ok=True)
    i = shown_episode(runs)
    obstacles = runs.obstacles[i]
    instance = sample_task(task, task_origin(robot), runs.seeds[i])
    stem = f"arm_{robot.name}_{task}_{Path(scenario).stem}"
    paths = {"unobstructed": runs.reference[i].ee, **{m: rs[i].ee for m, rs in runs.results.items()}}
    yield plot_ee_trajectories(paths, obstacles, folder / f"{stem}_ee.png", reference="unobstructed", extra_geoms=instance.geoms,
                               title=f"{robot.name} {task}, scenario {Path(scenario).stem}, seed {runs.seeds[i]}")
    scene = MujocoScene(robot, obstacles, visuals=instance.geoms)
    for method, results in runs.results.items():
        frames = _qpos(scene, results[i].q)
        yield render_overlay(scene.model, frames, folder / f"{stem}_{method}_swept.png")
        if video:
            yield write_video(scene.model, frames, folder / f"{stem}_{method}.gif")
