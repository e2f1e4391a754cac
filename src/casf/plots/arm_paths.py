"""An arm episode's end-effector paths per method among the obstacles: a 3-D view, a top and a side projection (matplotlib).

    plot_ee_trajectories({"none": p0, "casf": p1}, specs, "ee.png")   # paths (T, 3), world metres

Obstacle specs are those of :mod:`casf.robots.scene`.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from casf.plots.files import save_figure  # noqa: E402

OBSTACLE_COLOR = (0.85, 0.3, 0.25)
EXTRA_COLOR = (0.45, 0.55, 0.7)
REFERENCE_STYLE = {"color": "0.45", "linestyle": "--", "linewidth": 1.6}
METHOD_COLORS = [plt.get_cmap("tab10")(i) for i in (0, 1, 2, 3, 4, 5, 6, 8, 9)]  # tab10 without its grey
SURFACE = 24  # grid points around each obstacle surface


# ---- obstacle surfaces ----
def _frame(axis) -> np.ndarray:
    """A rotation (3, 3) whose third column is the unit ``axis`` (3,)."""
    z = np.asarray(axis, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross(np.eye(3)[np.argmin(np.abs(z))], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _round(radius: float, half: float) -> np.ndarray:
    """A sphere (half = 0) or a capsule along z of half-length ``half``, as a local grid (3, U, V)."""
    phi = np.linspace(0.0, 2 * np.pi, SURFACE)[:, None]  # (U, 1)
    theta = np.concatenate([np.linspace(0.0, np.pi / 2, SURFACE // 4), np.linspace(np.pi / 2, np.pi, SURFACE // 4)])
    shift = np.repeat([half, -half], SURFACE // 4)  # (V,) the upper cap moves up, the lower one down
    return np.stack(np.broadcast_arrays(radius * np.sin(theta) * np.cos(phi), radius * np.sin(theta) * np.sin(phi),
                                        radius * np.cos(theta) + shift))


def _prism(section: np.ndarray, half: float) -> np.ndarray:
    """A closed prism along z over the closed loop ``section`` (U, 2), capped, as a local grid (3, U, 4)."""
    scale = np.array([0.0, 1.0, 1.0, 0.0])  # bottom centre, bottom rim, top rim, top centre
    z = np.array([-half, -half, half, half])
    return np.stack(np.broadcast_arrays(section[:, :1] * scale, section[:, 1:] * scale, z))


def obstacle_surface(spec: dict) -> np.ndarray:
    """Points on an obstacle's surface (a sphere, box, cylinder or capsule spec) as a grid (3, U, V), world metres."""
    kind = spec.get("type")
    if kind == "sphere":
        local, rot, centre = _round(float(spec["radius"]), 0.0), np.eye(3), spec["center"]
    elif kind == "capsule":
        a, b = np.asarray(spec["a"], dtype=np.float64), np.asarray(spec["b"], dtype=np.float64)
        local, rot, centre = _round(float(spec["radius"]), np.linalg.norm(b - a) / 2), _frame(b - a), (a + b) / 2
    elif kind == "cylinder":
        phi = np.linspace(0.0, 2 * np.pi, SURFACE)
        circle = float(spec["radius"]) * np.stack([np.cos(phi), np.sin(phi)], axis=1)
        local, rot, centre = _prism(circle, float(spec["half_height"])), _frame(spec["axis"]), spec["center"]
    elif kind == "box":
        hx, hy, hz = (float(h) for h in spec["half_extents"])
        square = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
        local, rot, centre = _prism(square, hz), np.asarray(spec.get("rotation", np.eye(3)), dtype=np.float64), spec["center"]
    else:
        raise ValueError(f"obstacle type must be sphere, box, cylinder or capsule, got {spec!r}")
    return np.einsum("ij,juv->iuv", rot, local) + np.asarray(centre, dtype=np.float64)[:, None, None]


def _outline(points: np.ndarray) -> np.ndarray:
    """The convex hull (H, 2) of a projected surface (2, U, V): the silhouette of a convex shape."""
    from scipy.spatial import ConvexHull

    flat = points.reshape(2, -1).T
    return flat[ConvexHull(flat).vertices]


# ---- end-effector paths ----
def _finite_rows(path, name: str) -> np.ndarray:
    """The rows of ``path`` (T, 3) without NaN / inf (the padding after an episode ends)."""
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3:
        raise ValueError(f"paths[{name!r}] must have shape (T, 3), got {path.shape}")
    path = path[np.isfinite(path).all(axis=1)]
    if len(path) == 0:
        raise ValueError(f"paths[{name!r}] has no finite row")
    return path


def _equal_3d(ax, points: np.ndarray) -> None:
    """Limits of one cube around ``points`` (N, 3) and a cubic box: equal aspect in 3-D."""
    centre, half = (points.max(0) + points.min(0)) / 2, (points.max(0) - points.min(0)).max() / 2 * 1.05 + 1e-3
    ax.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[1] - half, centre[1] + half),
           zlim=(centre[2] - half, centre[2] + half), xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
    ax.set_box_aspect((1, 1, 1))


def plot_ee_trajectories(paths: dict[str, np.ndarray], obstacles: list[dict], out: str | Path, *, title: str = "",
                         reference: str = "none", extra_geoms: list[dict] = ()) -> Path:
    """End-effector paths per method among the obstacles: a 3-D view, a top (x–y) and a side (x–z) projection.

    Args:
        paths: method -> end-effector positions (T, 3), world metres; non-finite rows (after the episode ended) skipped.
        obstacles: obstacle specs (:func:`casf.robots.scene.load_obstacles`), drawn as translucent red surfaces.
        out: the PNG (150 dpi).
        title: the figure title.
        reference: the method drawn dashed grey (the unshaped policy), if present in ``paths``.
        extra_geoms: further shapes in the same spec format that are not obstacles (a table, a goal region), drawn
            blue-grey, or in the spec's own ``"color"``.
    Returns:
        ``out`` as a Path. Start of each path: a circle, its end: a cross.
    """
    clean = {name: _finite_rows(path, name) for name, path in paths.items()}
    if not clean:
        raise ValueError("paths is empty: nothing to plot")
    shapes = [(obstacle_surface(s), OBSTACLE_COLOR) for s in obstacles]
    shapes += [(obstacle_surface(s), s.get("color", EXTRA_COLOR)) for s in extra_geoms]
    fig = plt.figure(figsize=(16, 5.6), constrained_layout=True)
    grid = fig.add_gridspec(1, 3, width_ratios=(1.25, 1, 1))
    ax3 = fig.add_subplot(grid[0], projection="3d")
    views = [(fig.add_subplot(grid[1]), (0, 1), "top view"), (fig.add_subplot(grid[2]), (0, 2), "side view")]
    for surface, color in shapes:
        ax3.plot_surface(*surface, color=color, alpha=0.25, linewidth=0, shade=True)
        for ax, axes, _ in views:
            ax.add_patch(Polygon(_outline(surface[list(axes)]), closed=True, facecolor=color, alpha=0.3, edgecolor=color))
    colors = itertools.cycle(METHOD_COLORS)
    for name, path in clean.items():
        style = dict(REFERENCE_STYLE) if name == reference else {"color": next(colors), "linewidth": 2.0}
        ax3.plot(*path.T, label=name, **style)
        ax3.scatter(*path[0], marker="o", color=style["color"], s=30, depthshade=False)
        ax3.scatter(*path[-1], marker="X", color=style["color"], s=50, depthshade=False)
        for ax, (i, j), _ in views:
            ax.plot(path[:, i], path[:, j], **style)
            ax.plot(path[0, i], path[0, j], "o", color=style["color"], markersize=5)
            ax.plot(path[-1, i], path[-1, j], "X", color=style["color"], markersize=7)
    _equal_3d(ax3, np.concatenate([*clean.values(), *(s.reshape(3, -1).T for s, _ in shapes)]))
    names = "xyz"
    for ax, (i, j), label in views:
        ax.set(aspect="equal", xlabel=f"{names[i]} (m)", ylabel=f"{names[j]} (m)", title=f"{label} ({names[i]}–{names[j]})")
        ax.autoscale_view()
        ax.grid(alpha=0.3)
    markers = [Line2D([], [], marker="o", linestyle="", color="k", label="start"),
               Line2D([], [], marker="X", linestyle="", color="k", label="end")]
    handles, _ = ax3.get_legend_handles_labels()
    ax3.legend(handles=handles + markers, loc="upper left", fontsize=8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, out, dpi=150)

