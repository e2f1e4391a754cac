"""`casf plot robot`: the robot's collision surfaces with its covering spheres, and whole-body shaping at one pose.

Left: the collision hulls (what MuJoCo collides) at the home pose, the covering spheres coloured by
link, each link's range of radii in the legend. Right: one obstacle across the elbow's path; points
coloured by their influence w_i = exp(−κ d_i²); arrows: the velocity of the end-effector and of
the elbow under the unshaped joint velocity v (grey) and the whole-body barrier's M⁻¹ v (blue).
Matplotlib 3-D, so it renders headless.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from casf.fields import Sphere
from casf.plots.files import save_figure
from casf.robots import Robot
from casf.robots.body_points import collision_surface
from casf.shaping import PullbackCASF, gaussian_influence


def _draw_robot(ax, robot: Robot, q: torch.Tensor) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    rot, origin, _, _ = (t[0].numpy() for t in robot.frames(q[None]))
    for b in sorted(set(robot.point_link.tolist())):
        surface = collision_surface(robot.mujoco_model(), b)
        triangles = surface.vertices[surface.faces] @ rot[b].T + origin[b]
        ax.add_collection3d(Poly3DCollection(triangles, facecolor=(0.75, 0.78, 0.82, 0.25), edgecolor="none"))


def _sphere(ax, centre, radius, color, alpha: float = 0.45, resolution: int = 24) -> None:
    u, v = np.mgrid[0:2 * np.pi:resolution * 1j, 0:np.pi:resolution // 2 * 1j]
    ax.plot_surface(centre[0] + radius * np.cos(u) * np.sin(v), centre[1] + radius * np.sin(u) * np.sin(v),
                    centre[2] + radius * np.cos(v), color=color, alpha=alpha, linewidth=0)


def _equal_axes(ax, points: np.ndarray) -> None:
    centre, half = points.mean(0), (points.max(0) - points.min(0)).max() / 2 + 0.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(max(0.0, centre[2] - half), centre[2] + half)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def elbow_obstacle(robot: Robot, radius: float, clearance: float = 0.01) -> tuple[torch.Tensor, int]:
    """The centre of a sphere of ``radius`` right above the link at the middle of the chain (the elbow), ``clearance``
    above the elbow's highest covering sphere; and that link."""
    links = sorted(set(robot.point_link.tolist()))
    elbow = links[len(links) // 2]
    sel = robot.point_link == elbow
    points, radii = robot.body_points(robot.home[None])[0][sel], robot.point_radius[sel]
    top = int((points[:, 2] + radii).argmax())
    lift = radius + float(radii[top]) + clearance
    return points[top] + torch.tensor([0.0, 0.0, lift], dtype=points.dtype), elbow


def plot_robot(robot_name: str, out: str | Path, radius: float = 0.05) -> Path:
    """Write the two-panel figure for ``robot_name`` ("panda", "ur5e" or a model file) to ``out``."""
    import matplotlib.pyplot as plt

    robot = Robot.load(robot_name)
    q = robot.home.clone()
    x = robot.body_points(q[None])[0].numpy()
    fig = plt.figure(figsize=(13, 6.2))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    _draw_robot(ax, robot, q)
    links = robot.point_link.numpy()
    cmap = plt.get_cmap("tab10")
    for i, b in enumerate(sorted(set(links.tolist()))):
        sel = links == b
        r = robot.point_radius[torch.from_numpy(sel)]
        for centre, radius_j in zip(x[sel], r.tolist()):
            _sphere(ax, centre, radius_j, cmap(i % 10), alpha=0.12, resolution=12)
        ax.scatter(*x[sel].T, s=10, color=cmap(i % 10),
                   label=f"{robot.body_names[b]}: r = {100 * float(r.min()):.1f}–{100 * float(r.max()):.1f} cm")
    ax.legend(loc="upper left", fontsize=7, title="covering spheres", title_fontsize=7)
    ax.set_title(f"{robot.name}: {robot.num_points} spheres covering the collision hulls")
    _equal_axes(ax, x)

    centre, elbow = elbow_obstacle(robot, radius)
    shaper = PullbackCASF(robot, [Sphere(centre.tolist(), radius)], schedule="barrier")
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    _draw_robot(ax, robot, q)
    _sphere(ax, centre.numpy(), radius, (0.85, 0.3, 0.25))
    d = (torch.linalg.vector_norm(torch.from_numpy(x) - centre, dim=-1) - radius - robot.point_radius)
    w = gaussian_influence(d, shaper.kappa[0]).numpy()
    points = ax.scatter(*x.T, c=w, cmap="viridis", vmin=0, vmax=1, s=16)
    fig.colorbar(points, ax=ax, shrink=0.6, label="influence w_i")
    xs, jac = robot.points_and_jacobians(q[None])
    sel = robot.point_link == elbow
    drive = (jac[0, sel].mean(0).T @ (centre - xs[0, sel].mean(0)))  # joint velocity driving the elbow at the obstacle
    v = (drive / drive.norm())[None]
    shaped = shaper(q[None], v)
    toward = torch.nn.functional.normalize(centre - xs[0, sel].mean(0), dim=0)
    speeds = [float(toward @ (jac[0, sel].mean(0) @ vel[0])) for vel in (v, shaped)]
    ee, ee_jac = robot.ee_point_and_jacobian(q[None])
    for anchor, jacobian, label in ((ee[0], ee_jac[0], "end-effector"), (xs[0, sel].mean(0), jac[0, sel].mean(0), "elbow")):
        for vel, color in ((v[0], "0.4"), (shaped[0], "tab:blue")):
            arrow = (jacobian @ vel).numpy() * 0.4
            ax.quiver(*anchor.numpy(), *arrow, color=color, linewidth=2)
        ax.text(*anchor.numpy(), f" {label}", fontsize=8)
    ax.set_title(f"whole-body barrier (grey: v, blue: M⁻¹v)\nelbow approach speed {speeds[0]:.3f} → {speeds[1]:.3f} m/s per rad/s")
    _equal_axes(ax, x)
    fig.tight_layout()
    return save_figure(fig, out, dpi=110)
