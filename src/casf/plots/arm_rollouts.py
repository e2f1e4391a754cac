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
from casf.plots.arm_figure import plot_ee_trajectories, plot_swept, write_video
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
    """Write the end-effector figure, a swept-robot figure per method and (``video``) a GIF per method."""
    folder.mkdir(parents=True, exist_ok=True)
    i = shown_episode(runs)
    obstacles = runs.obstacles[i]
    instance = sample_task(task, task_origin(robot), runs.seeds[i])
    stem = f"arm_{robot.name}_{task}_{Path(scenario).stem}"
    paths = {"unobstructed": runs.reference[i].ee, **{m: rs[i].ee for m, rs in runs.results.items()}}
    where = f"{robot.name} {task}, scenario {Path(scenario).stem}, seed {runs.seeds[i]}"
    yield plot_ee_trajectories(paths, obstacles, folder / f"{stem}_ee.png", reference="unobstructed", extra_geoms=instance.geoms,
                               title=where)
    scene = MujocoScene(robot, obstacles, visuals=instance.geoms)
    for method, results in runs.results.items():
        frames = _qpos(scene, results[i].q)
        yield plot_swept(scene.model, frames, folder / f"{stem}_{method}_swept.png", title=f"{where}: {method}",
                         caption=swept_caption(runs, i, method), method=method)
        if video:
            yield write_video(scene.model, frames, folder / f"{stem}_{method}.gif")


def swept_caption(runs, i: int, method: str) -> str:
    """The line under a swept figure: what the poses are, MuJoCo's verdict on the episode, and why it is the one shown."""
    if not runs.obstacles[i]:
        verdict = "no obstacle in this episode"
    else:
        closest = float(np.min(runs.results[method][i].clearance))
        verdict = (f"MuJoCo: collision, {-1000 * closest:.1f} mm deep" if closest < 0
                   else f"MuJoCo: {1000 * closest:.1f} mm clear at the closest")
    unshaped = runs.results.get("none")
    why = ("the first episode in which the unshaped policy collides" if unshaped and unshaped[i].clearance.min() < 0
           else "the first episode")
    return f"Six poses evenly spaced in time, the earlier fainter; {verdict}; {why}."
