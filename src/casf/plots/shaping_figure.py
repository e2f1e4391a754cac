"""`casf plot shaping`: one panel per method on a 2-D toy — streamlines, rollouts, obstacles, correction mask."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torch import Tensor  # noqa: E402

from casf.fields import Box, FieldStack, Sphere  # noqa: E402
from casf.methods import METHODS, make_handler  # noqa: E402
from casf.plots.fields2d import draw_obstacles, draw_shaped_field, rollout  # noqa: E402
from casf.plots.files import save_figure

EXTENT = (-2.0, 2.0, -2.0, 2.0)
GOAL = (1.7, 1.7)


def toy_obstacles() -> list:
    """Two circles and a rotated box between the starts (lower left) and the goal (upper right)."""
    angle = torch.tensor(0.5, dtype=torch.float64)
    rotation = torch.stack([torch.stack([angle.cos(), -angle.sin()]), torch.stack([angle.sin(), angle.cos()])])
    return [
        Sphere([[-0.4, -0.3], [0.9, 0.5]], [0.45, 0.35]),
        Box([0.0, 1.0], [0.45, 0.15], rotation=rotation),
    ]


def straight_to_goal(goal: tuple[float, float] = GOAL, speed: float = 1.0):
    """v(x) = speed · (g − x) / max(‖g − x‖, 0.1): straight lines to the goal, slowing within 0.1 of it."""
    g = torch.tensor(goal, dtype=torch.float64)

    def nominal(x: Tensor) -> Tensor:
        diff = g.to(x) - x
        return speed * diff / diff.norm(dim=-1, keepdim=True).clamp_min(0.1)

    return nominal


def plot_shaping(out: str | Path, methods=METHODS, resolution: int = 60) -> Path:
    """Write the figure to ``out`` and return its path."""
    obstacles = toy_obstacles()
    stack = FieldStack(obstacles)
    nominal = straight_to_goal()
    starts = torch.tensor([[-1.9, -1.9], [-1.9, -0.9], [-1.0, -1.9], [-1.9, 0.2], [0.2, -1.9]], dtype=torch.float64)
    cols = 3
    rows = -(-len(methods) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False, constrained_layout=True)
    image = None
    for ax, name in zip(axes.flat, methods):
        handler = make_handler(name, obstacles)
        image = draw_shaped_field(ax, handler, nominal, EXTENT, resolution, vmax=1.0)
        draw_obstacles(ax, stack, EXTENT)
        paths = rollout(handler, nominal, starts, dt=0.01, steps=600).numpy()
        ax.plot(paths[:, :, 0], paths[:, :, 1], color="tab:cyan", linewidth=1.8, zorder=4)
        ax.plot(starts[:, 0], starts[:, 1], "o", color="tab:cyan", markersize=4, zorder=5)
        ax.plot(*GOAL, marker="*", color="gold", markersize=14, markeredgecolor="k", zorder=5)
        ax.set(title=name, xlim=EXTENT[:2], ylim=EXTENT[2:], aspect="equal", xticks=[], yticks=[])
    for ax in list(axes.flat)[len(methods):]:
        ax.set_visible(False)
    fig.colorbar(image, ax=axes, shrink=0.6, label="correction ‖ṽ − v‖ (speed 1)")
    fig.suptitle("Constraint handlers on a straight-to-goal field: streamlines, Euler rollouts, correction mask")
    return save_figure(fig, out, dpi=110)
