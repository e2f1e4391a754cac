"""Drawing blocks for 2-D shaped fields: obstacles, streamlines, the correction mask, rollouts.

NumPy and matplotlib live here, at the edge; every quantity is computed by the
torch handlers on a batched grid.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from casf.fields import FieldStack
from casf.handler import ConstraintHandler
from casf.integrators import integrate


def grid(extent: tuple[float, float, float, float], resolution: int) -> tuple[np.ndarray, np.ndarray, Tensor]:
    """Meshgrid arrays (H, W) and the points as a (H·W, 2) float64 tensor."""
    x0, x1, y0, y1 = extent
    xs, ys = np.meshgrid(np.linspace(x0, x1, resolution), np.linspace(y0, y1, resolution))
    return xs, ys, torch.from_numpy(np.stack([xs.ravel(), ys.ravel()], -1))


def draw_obstacles(ax, stack: FieldStack, extent, resolution: int = 300) -> None:
    """Fill where any constraint is violated (min_k d_k < 0) and outline its boundary."""
    xs, ys, pts = grid(extent, resolution)
    with torch.no_grad():
        d = stack(pts)[0].amin(-1).reshape(xs.shape).numpy()
    ax.contourf(xs, ys, d, levels=[-1e9, 0.0], colors=["0.35"], zorder=3)
    ax.contour(xs, ys, d, levels=[0.0], colors=["k"], linewidths=1.0, zorder=3)


def draw_shaped_field(ax, handler: ConstraintHandler, nominal: Callable[[Tensor], Tensor], extent, resolution: int = 60,
                      vmax: float | None = None):
    """Streamlines of ṽ = handler(x, v(x)) over the correction mask ‖ṽ − v‖; returns the mask's image."""
    xs, ys, pts = grid(extent, resolution)
    with torch.no_grad():
        v = nominal(pts)
        u = handler(pts, v)
    correction = (u - v).norm(dim=-1).reshape(xs.shape).numpy()
    image = ax.pcolormesh(xs, ys, correction, cmap="magma", shading="auto", vmin=0.0, vmax=vmax, zorder=0)
    uu, vv = u[:, 0].reshape(xs.shape).numpy(), u[:, 1].reshape(xs.shape).numpy()
    ax.streamplot(xs, ys, uu, vv, color="white", linewidth=0.6, density=1.1, arrowsize=0.7, zorder=1)
    return image


def rollout(handler: ConstraintHandler, nominal: Callable[[Tensor], Tensor], starts: Tensor, dt: float, steps: int) -> Tensor:
    """Euler rollouts of ẋ = handler(x, v(x)) from starts (S, 2): the path (steps + 1, S, 2)."""
    with torch.no_grad():
        states = integrate(lambda x, t: handler(x, nominal(x)), starts, 0.0, dt * steps, steps)
        return torch.stack([starts, *states])
