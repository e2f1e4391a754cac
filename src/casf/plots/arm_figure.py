"""The swept robot and rollout videos: MuJoCo offscreen renders of an arm's trajectory, and the swept figure with its key.

    render_overlay(scene.model, qpos_frames, "swept.png")              # qpos_frames (T, nq) full qpos vectors
    plot_swept(scene.model, qpos_frames, "swept.png", title=..., caption=..., shaped=True)
    write_video(scene.model, qpos_frames, "rollout.gif")

The robot pictures are MuJoCo offscreen renders (``mujoco.Renderer``). MuJoCo picks its OpenGL backend once, when
it is first imported, from ``MUJOCO_GL``: the rendering functions default it to ``egl`` (headless), which only takes
effect if nothing imported mujoco before; otherwise set ``MUJOCO_GL=egl`` in the environment. The end-effector path
figure is :mod:`casf.plots.arm_paths` (re-exported here).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from casf.plots.arm_paths import obstacle_surface, plot_ee_trajectories

__all__ = ["CAMERA_KEYS", "default_camera", "obstacle_surface", "plot_ee_trajectories", "plot_swept", "render_overlay", "write_video"]

CAMERA_KEYS = ("lookat", "distance", "azimuth", "elevation")
BACKGROUND = ((236, 239, 243), (178, 184, 194))  # RGB at the top and the bottom of a rendered image
AZIMUTH, ELEVATION = 150.0, -20.0  # the default view (degrees): from the front left, slightly above
FRAMING = 1.1  # the default camera's margin: the scene fills 1 / FRAMING of the image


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

    image = _swept_image(model, qpos_frames, width, height, camera, ghosts)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(out, image)
    return out


def _swept_image(model, qpos_frames: np.ndarray, width: int, height: int, camera: dict | None, ghosts: int) -> np.ndarray:
    """The picture of :func:`render_overlay`, (H, W, 3) uint8."""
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
    return image.round().astype(np.uint8)


def plot_swept(model, qpos_frames: np.ndarray, out: str | Path, *, title: str, caption: str, method: str,
               width: int = 800, height: int = 600, camera: dict | None = None, ghosts: int = 6) -> Path:
    """The swept robot of :func:`render_overlay` as a figure that reads alone: ``title`` above, a key (the obstacles,
    the task's objects, the robot's last pose and its earlier ones, under ``method`` — shaped, or unshaped for
    "none"), and the ``caption`` line below. Returns ``out`` (PNG, 100 dpi)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from casf.plots.files import save_figure
    from casf.robots.scene import OBSTACLE_RGBA, VISUAL_RGBA

    image = _swept_image(model, qpos_frames, width, height, camera, ghosts)
    fig, ax = plt.subplots(figsize=(width / 100, height / 100 + 1.0), constrained_layout=True)
    ax.imshow(image)
    ax.set_axis_off()
    ax.set_title(title, fontsize=11)
    robot = "unshaped policy" if method == "none" else f"shaped by {method}"
    key = [Patch(facecolor=OBSTACLE_RGBA[:3], label="obstacle (not seen in training)"),
           Patch(facecolor=VISUAL_RGBA[:3], label="task objects (no collision)"),
           Patch(facecolor="0.9", edgecolor="0.3", label=f"robot, last pose ({robot})"),
           Patch(facecolor="0.9", edgecolor="0.3", alpha=0.35, label="earlier poses, fainter the earlier")]
    ax.legend(handles=key, loc="upper left", fontsize=8, framealpha=0.85)
    fig.text(0.5, 0.01, caption, ha="center", va="bottom", fontsize=8, wrap=True)
    return save_figure(fig, out, dpi=100)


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
