"""Manipulator pictures: end-effector paths among the obstacles, the swept robot, rollout videos.

    plot_ee_trajectories({"none": p0, "casf": p1}, specs, "ee.png")   # paths (T, 3), world metres
    render_overlay(scene.model, qpos_frames, "swept.png")              # qpos_frames (T, nq) full qpos vectors
    write_video(scene.model, qpos_frames, "rollout.gif")

The path figure is matplotlib (3-D view, top and side projections), headless. The robot pictures are
MuJoCo offscreen renders (``mujoco.Renderer``). MuJoCo picks its OpenGL backend once, when it is first
imported, from ``MUJOCO_GL``: the rendering functions default it to ``egl`` (headless), which only takes
effect if nothing imported mujoco before; otherwise set ``MUJOCO_GL=egl`` in the environment.
Obstacle specs are those of :mod:`casf.robots.scene`.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon

from casf.plots.files import save_figure

OBSTACLE_COLOR = (0.85, 0.3, 0.25)
EXTRA_COLOR = (0.45, 0.55, 0.7)
REFERENCE_STYLE = {"color": "0.45", "linestyle": "--", "linewidth": 1.6}
METHOD_COLORS = [plt.get_cmap("tab10")(i) for i in (0, 1, 2, 3, 4, 5, 6, 8, 9)]  # tab10 without its grey
CAMERA_KEYS = ("lookat", "distance", "azimuth", "elevation")
BACKGROUND = ((236, 239, 243), (178, 184, 194))  # RGB at the top and the bottom of a rendered image
SURFACE = 24  # grid points around each obstacle surface
AZIMUTH, ELEVATION = 150.0, -20.0  # the default view (degrees): from the front left, slightly above
FRAMING = 1.1  # the default camera's margin: the scene fills 1 / FRAMING of the image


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


# ---- MuJoCo rendering ----
def _mujoco():
    """The mujoco module, ``MUJOCO_GL`` defaulting to ``egl`` (headless) before it is imported."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    return mujoco


def _qpos_rows(model, qpos_frames) -> np.ndarray:
    """The finite rows of ``qpos_frames`` (T, nq), checked against the model."""
    frames = np.atleast_2d(np.asarray(qpos_frames, dtype=np.float64))
    if frames.ndim != 2 or frames.shape[1] != model.nq:
        raise ValueError(f"qpos_frames must have shape (T, {model.nq}) (full qpos vectors), got {np.shape(qpos_frames)}")
    frames = frames[np.isfinite(frames).all(axis=1)]
    if len(frames) == 0:
        raise ValueError("qpos_frames has no finite row")
    return frames


def _geom_corners(model, data, shown: np.ndarray) -> np.ndarray:
    """World corners (G * 8, 3) of the ``shown`` geoms' bounding boxes (``geom_aabb``, in each geom's frame)."""
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T  # (8, 3)
    centre, half = model.geom_aabb[shown, :3], model.geom_aabb[shown, 3:]  # (G, 3) each
    local = centre[:, None] + signs * half[:, None]  # (G, 8, 3)
    rot = data.geom_xmat[shown].reshape(-1, 3, 3)
    return (np.einsum("gij,gkj->gki", rot, local) + data.geom_xpos[shown][:, None]).reshape(-1, 3)


def default_camera(model, qpos: np.ndarray | None = None, *, aspect: float = 4 / 3, azimuth: float = AZIMUTH,
                   elevation: float = ELEVATION) -> dict:
    """A free camera that frames every visible geom at the configurations ``qpos`` ((nq,) or (T, nq); default qpos0).

    It looks from ``azimuth`` and ``elevation`` (degrees) at the centre of the geoms' bounding boxes
    (``geom_aabb``) over all configurations, from the least distance d at which every box corner p lies in the
    view (image width / height = ``aspect``) with a margin of :data:`FRAMING`:
    |(p − lookat)·u| ≤ tan(fovy / 2) / FRAMING · ((p − lookat)·f + d) for the up axis u (for the right axis,
    tan(fovy / 2) times ``aspect``), f the viewing direction. Returns
    ``{"lookat": [x, y, z], "distance": d, "azimuth": deg, "elevation": deg}``.
    """
    mujoco = _mujoco()
    data = mujoco.MjData(model)
    rows = model.qpos0[None] if qpos is None else _qpos_rows(model, qpos)
    plane = model.geom_type == int(mujoco.mjtGeom.mjGEOM_PLANE)
    shown = np.flatnonzero((model.geom_group < 3) & (model.geom_rgba[:, 3] > 0) & ~plane)  # mjvOption's default groups
    if len(shown) == 0:
        raise ValueError("the model has no visible bounded geom to point a camera at")
    corners = []
    for row in rows:
        data.qpos[:] = row
        mujoco.mj_kinematics(model, data)
        corners.append(_geom_corners(model, data, shown))
    points = np.concatenate(corners)  # (N, 3)
    lookat = (points.max(0) + points.min(0)) / 2
    a, e = np.deg2rad(azimuth), np.deg2rad(elevation)
    forward = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])  # as mjv_updateCamera
    up = np.array([-np.sin(e) * np.cos(a), -np.sin(e) * np.sin(a), np.cos(e)])
    rel = points - lookat  # (N, 3)
    tan_y = np.tan(np.deg2rad(model.vis.global_.fovy) / 2) / FRAMING
    depth = rel @ forward
    distance = max(np.max(np.abs(rel @ up) / tan_y - depth), np.max(np.abs(rel @ np.cross(forward, up)) / (tan_y * aspect) - depth))
    return {"lookat": lookat.tolist(), "distance": float(distance), "azimuth": float(azimuth), "elevation": float(elevation)}


def _free_camera(mujoco, camera: dict):
    """A free ``mujoco.MjvCamera`` from a dict of :data:`CAMERA_KEYS`."""
    unknown = set(camera) - set(CAMERA_KEYS)
    if unknown:
        raise ValueError(f"camera keys must be among {CAMERA_KEYS}, got {sorted(unknown)}")
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = camera["lookat"]
    cam.distance, cam.azimuth, cam.elevation = (float(camera[k]) for k in CAMERA_KEYS[1:])
    return cam


def _collision_twins(model) -> np.ndarray:
    """Geom ids that collide and sit on a body other than the world beside a visual (non-colliding) geom.

    Drawn together, the two fight in the depth buffer; the visual mesh stands in for its collision hull.
    World-body geoms (the obstacles of :class:`casf.robots.scene.MujocoScene`) are always drawn.
    """
    colliding = (model.geom_contype | model.geom_conaffinity) > 0
    visual_bodies = np.unique(model.geom_bodyid[~colliding])
    return np.flatnonzero(colliding & np.isin(model.geom_bodyid, visual_bodies) & (model.geom_bodyid > 0))


@contextmanager
def _render_settings(model, width: int, height: int) -> Iterator[None]:
    """For the duration: an offscreen buffer of at least width × height, collision twins hidden, and, if the model
    has no light, a bright headlight (robosuite's robots bring none). The model is restored afterwards."""
    glob, light = model.vis.global_, model.vis.headlight
    saved = (glob.offwidth, glob.offheight, light.active, light.ambient.copy(), light.diffuse.copy(), model.geom_rgba.copy())
    glob.offwidth, glob.offheight = max(glob.offwidth, width), max(glob.offheight, height)
    model.geom_rgba[_collision_twins(model), 3] = 0.0  # alpha 0: mjv_updateScene leaves the geom out
    if model.nlight == 0:
        light.active = 1
        light.ambient[:] = 0.35
        light.diffuse[:] = 0.7
    try:
        yield
    finally:
        glob.offwidth, glob.offheight, light.active = saved[:3]
        light.ambient[:], light.diffuse[:], model.geom_rgba[:] = saved[3:]


def _renderer(mujoco, model, width: int, height: int):
    """A ``mujoco.Renderer``, or a RuntimeError that names the OpenGL backend mujoco chose when it was imported."""
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as err:  # mujoco.FatalError, or the backend's own error
        backend = getattr(getattr(mujoco, "GLContext", None), "__module__", "none")
        raise RuntimeError(f"MuJoCo could not open an offscreen OpenGL context with its backend {backend!r}, chosen from "
                           "MUJOCO_GL when mujoco was first imported: on a headless machine set MUJOCO_GL=egl in the "
                           "environment before anything imports mujoco") from err


def _camera(model, frames: np.ndarray, width: int, height: int, camera: dict | None) -> dict:
    """``camera``'s settings over :func:`default_camera` of ``frames`` (T, nq) from its azimuth and elevation."""
    view = {"azimuth": AZIMUTH, "elevation": ELEVATION, **(camera or {})}
    fitted = default_camera(model, frames, aspect=width / height, azimuth=view["azimuth"], elevation=view["elevation"])
    return {**fitted, **view}


def _render_poses(model, frames: np.ndarray, width: int, height: int, camera: dict) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Per row of ``frames`` (T, nq), seen by the free ``camera`` (all of :data:`CAMERA_KEYS`): the image (H, W, 3)
    uint8 on a grey gradient, and the mask (H, W) of the pixels that show a geom of a body that moves (not welded
    to the world)."""
    mujoco = _mujoco()
    cam = _free_camera(mujoco, camera)
    moving = np.append(model.body_weldid[model.geom_bodyid] != 0, False)  # (ngeom + 1,): index -1 is the background
    ramp = np.linspace(0.0, 1.0, height)[:, None, None]
    background = ((1 - ramp) * BACKGROUND[0] + ramp * BACKGROUND[1]).astype(np.uint8)  # (H, 1, 3)
    data = mujoco.MjData(model)
    with _render_settings(model, width, height), _renderer(mujoco, model, width, height) as renderer:
        for row in frames:
            data.qpos[:] = row
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, cam)
            rgb = renderer.render()
            renderer.enable_segmentation_rendering()
            seg = renderer.render()  # (H, W, 2): object id, object type; -1 for the background
            renderer.disable_segmentation_rendering()
            geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
            rgb = np.where((seg[..., 0] == -1)[..., None], background, rgb)
            yield rgb, moving[geom]


def render_overlay(model, qpos_frames: np.ndarray, out: str | Path, *, width: int = 640, height: int = 480,
                   camera: dict | None = None, ghosts: int = 6) -> Path:
    """The swept robot: ``ghosts`` evenly spaced poses of a trajectory in one MuJoCo render, the last one opaque.

    Each earlier pose is alpha-blended over the picture where its moving bodies show and the final pose does not,
    oldest first and faintest (α from 0.2 to 0.55), so the final pose stays in front and obstacles stay visible.

    Args:
        model: a ``mujoco.MjModel`` (e.g. ``MujocoScene(robot, specs).model``), restored after rendering.
        qpos_frames: full qpos vectors (T, nq); non-finite rows (after the episode ended) skipped.
        out: the PNG.
        width, height: image size in pixels.
        camera: free-camera settings (:data:`CAMERA_KEYS`, any subset) overriding :func:`default_camera` of the whole
            trajectory, which is fitted from the given azimuth and elevation.
        ghosts: how many poses, the final one included (fewer if T is smaller).
    """
    import imageio.v3 as iio

    frames = _qpos_rows(model, qpos_frames)
    if ghosts < 1:
        raise ValueError(f"ghosts must be at least 1, got {ghosts}")
    index = np.unique(np.linspace(0, len(frames) - 1, ghosts).round().astype(int))
    renders = list(_render_poses(model, frames[index], width, height, _camera(model, frames, width, height, camera)))
    image, final_mask = renders[-1]
    image = image.astype(np.float64)
    for (rgb, mask), alpha in zip(renders[:-1], np.linspace(0.2, 0.55, max(len(renders) - 1, 1))):
        paint = (mask & ~final_mask)[..., None]  # (H, W, 1)
        image = np.where(paint, (1 - alpha) * image + alpha * rgb, image)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(out, image.round().astype(np.uint8))
    return out


def write_video(model, qpos_frames: np.ndarray, out: str | Path, *, fps: int = 20, width: int = 480, height: int = 360,
                camera: dict | None = None, stride: int = 1) -> Path:
    """A rollout as a video: every ``stride``-th row of ``qpos_frames`` (T, nq) rendered by MuJoCo.

    ``out`` ending in ``.gif``: an animated GIF (imageio with Pillow); in ``.mp4``: H.264 through imageio-ffmpeg
    (``pip install imageio-ffmpeg``). The camera is :func:`default_camera` of the whole trajectory, overridden
    by ``camera``; it stays fixed over the video. Non-finite rows are skipped.
    """
    import imageio.v3 as iio

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"write_video writes .gif or .mp4, got {out.name!r}")
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as err:
            raise ValueError("writing .mp4 needs imageio-ffmpeg: pip install imageio-ffmpeg (or write a .gif)") from err
    if stride < 1 or fps < 1:
        raise ValueError(f"stride and fps must be at least 1, got stride={stride}, fps={fps}")
    frames = _qpos_rows(model, qpos_frames)[::stride]
    view = _camera(model, frames, width, height, camera)
    images = np.stack([rgb for rgb, _ in _render_poses(model, frames, width, height, view)])  # (N, H, W, 3)
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        iio.imwrite(out, images, extension=".gif", duration=1000 / fps, loop=0)
    else:
        iio.imwrite(out, images, plugin="FFMPEG", fps=fps, macro_block_size=8)
    return out
