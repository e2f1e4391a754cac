"""Neural SDF pictures: slices with the zero level highlighted, and the zero level set beside the true surface."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from casf.fields import DistanceField  # noqa: E402
from casf.plots.files import save_figure


def _evaluate(field: DistanceField, points: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return field(torch.as_tensor(points, dtype=torch.float32)).double().numpy()


def _slice(ax, field, lo, hi, axes: tuple[int, int], fixed: float, resolution: int, exact_lines=None, exact_field=None):
    """Filled contours of φ on the plane through ``fixed`` spanned by ``axes``; zero level black, the truth dashed red."""
    i, j = axes
    u, v = np.meshgrid(np.linspace(lo[i], hi[i], resolution), np.linspace(lo[j], hi[j], resolution))
    points = np.full((u.size, len(lo)), fixed)
    if len(lo) == 2:
        points = np.zeros((u.size, 2))
    else:
        points[:, 3 - i - j] = fixed
    points[:, i], points[:, j] = u.ravel(), v.ravel()
    phi = _evaluate(field, points).reshape(u.shape)
    bound = np.abs(phi).max()
    image = ax.contourf(u, v, phi, levels=24, cmap="RdBu", vmin=-bound, vmax=bound)
    ax.contour(u, v, phi, levels=[0.0], colors="black", linewidths=2.0)
    if exact_field is not None:
        ax.contour(u, v, _evaluate(exact_field, points).reshape(u.shape), levels=[0.0], colors="red", linewidths=1.0, linestyles="--")
    for line in exact_lines or []:
        ax.plot(line[:, i], line[:, j], "r--", linewidth=1.0)
    names = "xyz"
    ax.set(xlabel=names[i], ylabel=names[j], aspect="equal")
    return image


def _surface(ax, vertices, faces, title: str, color: str) -> None:
    ax.add_collection3d(Poly3DCollection(vertices[faces], facecolors=color, linewidths=0.0, alpha=0.9, shade=True))
    lo, hi = vertices.min(0), vertices.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[1] - half, centre[1] + half),
           zlim=(centre[2] - half, centre[2] + half), title=title)
    ax.set_box_aspect((1, 1, 1))


def plot_sdf(field: DistanceField, out: str | Path, lo, hi, mesh=None, exact_field: DistanceField | None = None,
             resolution: int = 120, title: str = "") -> Path:
    """Slices through the centre (3 planes in 3-D, the plane in 2-D) and, for meshes, marching cubes of φ = 0 beside the mesh."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    pad = 0.15 * (hi - lo).max()
    lo, hi = lo - pad, hi + pad
    centre = (lo + hi) / 2
    if len(lo) == 2:
        fig, ax = plt.subplots(figsize=(5.5, 5), constrained_layout=True)
        image = _slice(ax, field, lo, hi, (0, 1), 0.0, resolution, exact_field=exact_field)
        fig.colorbar(image, ax=ax, label="φ (learned)")
    else:
        fig = plt.figure(figsize=(15, 9.5), constrained_layout=True)
        for k, (axes, fixed_axis) in enumerate((((0, 1), 2), ((0, 2), 1), ((1, 2), 0))):
            ax = fig.add_subplot(2, 3, k + 1)
            lines = None
            if mesh is not None:
                normal = np.eye(3)[fixed_axis]
                section = mesh.section(plane_origin=centre, plane_normal=normal)
                lines = [] if section is None else [np.asarray(e) for e in section.discrete]
            image = _slice(ax, field, lo, hi, axes, centre[fixed_axis], resolution, lines)
            ax.set_title(f"slice {'xyz'[fixed_axis]} = {centre[fixed_axis]:.2f}")
        fig.colorbar(image, ax=fig.axes, shrink=0.5, location="right", label="φ (learned); black: φ = 0, red dashed: true surface")
        from skimage.measure import marching_cubes

        grid = [np.linspace(lo[d], hi[d], 64) for d in range(3)]
        xs = np.stack(np.meshgrid(*grid, indexing="ij"), -1).reshape(-1, 3)
        phi = _evaluate(field, xs).reshape(64, 64, 64)
        if phi.min() < 0 < phi.max():
            verts, faces, _, _ = marching_cubes(phi, 0.0, spacing=tuple((hi - lo) / 63))
            _surface(fig.add_subplot(2, 3, 5, projection="3d"), verts + lo, faces, "learned zero level set", "tab:blue")
        if mesh is not None:
            _surface(fig.add_subplot(2, 3, 4, projection="3d"), np.asarray(mesh.vertices), np.asarray(mesh.faces), "ground-truth mesh",
                     "tab:gray")
    fig.suptitle(title or "neural SDF")
    return save_figure(fig, out, dpi=90)
