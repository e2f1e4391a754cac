"""Manipulator figures: obstacle surfaces against the casf fields, the path figure, and MuJoCo renders of the panda."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: its OpenGL backend is chosen then

import numpy as np
import pytest
import torch

from casf.fields.spec import field_from_spec
from casf.plots.arm_figure import (
    _camera,
    _collision_twins,
    _render_poses,
    _renderer,
    default_camera,
    obstacle_surface,
    plot_ee_trajectories,
    render_overlay,
    write_video,
)

iio = pytest.importorskip("imageio.v3")
SPHERE = {"type": "sphere", "center": [0.45, -0.3, 0.45], "radius": 0.1}
SHAPES = [
    SPHERE,
    {"type": "box", "center": [0.4, 0.3, 0.2], "half_extents": [0.05, 0.1, 0.2],
     "rotation": [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]},
    {"type": "cylinder", "center": [0.3, 0.4, 0.3], "axis": [0.0, 1.0, 1.0], "radius": 0.04, "half_height": 0.1},
    {"type": "capsule", "a": [0.6, -0.1, 0.6], "b": [0.6, 0.1, 0.8], "radius": 0.03},
]


def red(image: np.ndarray) -> np.ndarray:
    """Pixels (H, W) in the obstacles' red (rgba 0.85, 0.3, 0.25, shaded)."""
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (r > 90) & (r - g > 50) & (r - b > 50)


@pytest.mark.parametrize("spec", SHAPES, ids=lambda s: s["type"])
def test_surface_lies_on_the_obstacle(spec):
    points = obstacle_surface(spec).reshape(3, -1).T  # (N, 3)
    d = field_from_spec(spec)(torch.as_tensor(points))
    assert d.abs().max() < 1e-9


def test_ee_figure_skips_nan_tails(tmp_path):
    t = np.linspace(0.0, 1.0, 40)[:, None]
    line = np.array([0.3, -0.4, 0.3]) + t * np.array([0.2, 0.8, 0.2])  # (T, 3)
    shaped = line + 0.1 * np.sin(np.pi * t) * np.array([0.0, 0.0, 1.0])
    shaped[30:] = np.nan  # the episode ended early
    paths = {"none": line, "casf": shaped, "cbf": np.where(t < 0.5, line * 0.95, np.nan)}
    table = {"type": "box", "center": [0.5, 0.0, -0.02], "half_extents": [0.4, 0.6, 0.02], "color": "tan"}
    out = plot_ee_trajectories(paths, SHAPES, tmp_path / "sub" / "ee", title="test", extra_geoms=[table])
    assert out == tmp_path / "sub" / "ee.png" and out.is_file()  # no suffix: PNG, and the path says so
    image = iio.imread(out)
    assert image.shape[:2] == (840, 2400)  # 16 x 5.6 inches at 150 dpi
    assert image[..., :3].std() > 20
    assert red(image).sum() > 1000  # the obstacles' silhouettes
    with pytest.raises(ValueError, match="no finite row"):
        plot_ee_trajectories({"none": np.full((5, 3), np.nan)}, SHAPES, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"shape \(T, 3\)"):
        plot_ee_trajectories({"none": line[:, :2]}, SHAPES, tmp_path / "x.png")


# ---- MuJoCo renders ----
@pytest.fixture(scope="module")
def scene():
    mujoco = pytest.importorskip("mujoco")
    from casf.robots import Robot
    from casf.robots.scene import MujocoScene

    try:
        _renderer(mujoco, mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
    except RuntimeError as err:  # no offscreen OpenGL on this machine
        pytest.skip(f"MuJoCo offscreen rendering unavailable: {err}")
    robot = Robot.load("panda")
    return MujocoScene(robot, [SPHERE]), robot


def trajectory(scene, steps: int) -> np.ndarray:
    """Full qpos vectors (steps, nq): the panda's home pose swinging its first and second joints."""
    mj_scene, robot = scene
    q = robot.home.numpy() + np.linspace(0.0, 1.0, steps)[:, None] * np.array([1.2, 0.4, 0.0, 0.5, 0.0, 0.0, 0.0])
    frames = np.tile(mj_scene.model.qpos0, (steps, 1))
    frames[:, mj_scene.qpos] = q
    return frames


def test_overlay_shows_ghosts_and_obstacle(scene, tmp_path):
    model = scene[0].model
    saved = (model.geom_rgba.copy(), model.vis.headlight.diffuse.copy(), model.vis.global_.offwidth)
    frames = trajectory(scene, 3)
    swept = iio.imread(render_overlay(model, frames, tmp_path / "swept.png", width=160, height=120))
    final = iio.imread(render_overlay(model, frames[-1:], tmp_path / "final.png", width=160, height=120, ghosts=1,
                                      camera=_camera(model, frames, 160, 120, None)))  # the same view, no ghosts
    assert swept.shape == (120, 160, 3)
    assert swept.std() > 20
    assert red(swept).sum() > 50  # the sphere
    assert (np.abs(swept.astype(int) - final).max(-1) > 10).sum() > 200  # the two earlier poses
    np.testing.assert_array_equal(model.geom_rgba, saved[0])  # the model is left as it was
    np.testing.assert_array_equal(model.vis.headlight.diffuse, saved[1])
    assert model.vis.global_.offwidth == saved[2]


def test_render_is_lit_and_framed(scene):
    model = scene[0].model
    frames = trajectory(scene, 10)[-1:]
    camera = default_camera(model, frames, aspect=160 / 120)
    assert set(camera) == {"lookat", "distance", "azimuth", "elevation"} and camera["distance"] > 0
    (rgb, robot), = _render_poses(model, frames, 160, 120, camera)
    assert robot.any() and rgb[robot].mean() > 110  # the headlight lights the (white) panda
    background = (rgb == rgb[:, :1]).all(-1) & (rgb == rgb[:, -1:]).all(-1)  # a vertical gradient: constant rows
    rows, cols = np.flatnonzero((~background).any(1)), np.flatnonzero((~background).any(0))
    assert rows.min() > 0 and cols.min() > 0 and rows.max() < 119 and cols.max() < 159  # nothing cut off
    assert max((rows.max() - rows.min()) / 120, (cols.max() - cols.min()) / 160) > 0.6  # and the scene fills the view
    assert rgb[background].mean() > 150  # a light background, not OpenGL's black


def test_collision_hulls_are_hidden_obstacles_not(scene):
    mujoco = pytest.importorskip("mujoco")
    model = scene[0].model
    names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in _collision_twins(model)}
    expected = {model.geom(g).name for g in range(model.ngeom) if model.geom(g).name.endswith("_collision")}
    assert names == expected and len(expected) == 8  # link0 ... link7; the obstacle stays
    tiny = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom name="table" size=".1" contype="0" conaffinity="0"/><geom name="obstacle" size=".1"/>'
        '<body><joint/><geom name="mesh" size=".1" contype="0" conaffinity="0"/><geom name="hull" size=".1"/></body>'
        "</worldbody></mujoco>")
    assert [tiny.geom(g).name for g in _collision_twins(tiny)] == ["hull"]  # world geoms are always drawn


def test_video_has_one_frame_per_pose(scene, tmp_path, monkeypatch):
    model = scene[0].model
    frames = trajectory(scene, 9)
    frames[7:] = np.nan  # after the episode ended
    out = write_video(model, frames, tmp_path / "rollout.gif", width=96, height=72, stride=2)
    video = iio.imread(out, index=None)
    assert video.shape[:3] == (4, 72, 96)  # rows 0, 2, 4, 6
    monkeypatch.setitem(__import__("sys").modules, "imageio_ffmpeg", None)
    with pytest.raises(ValueError, match="imageio-ffmpeg"):
        write_video(model, frames, tmp_path / "rollout.mp4")
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        write_video(model, frames, tmp_path / "rollout.avi")


def test_the_arm_benchmark_pictures_show_the_episode_where_the_unshaped_policy_collides(scene, tmp_path):
    """plot_arm_rollouts (`casf bench arm --plots`): the end-effector figure and one swept render per method, of the
    first episode in which "none" collides."""
    from types import SimpleNamespace

    from casf.plots.arm_rollouts import plot_arm_rollouts, shown_episode

    mj_scene, robot = scene
    q = trajectory(scene, 4)[:, mj_scene.qpos]  # (4, 7) joint rows
    ee = np.linspace([0.3, 0.0, 0.4], [0.5, -0.3, 0.5], 4)

    def episode(clearance):
        return SimpleNamespace(q=q, ee=ee, clearance=np.array(clearance))

    runs = SimpleNamespace(seeds=[3, 4], obstacles=[[SPHERE], [SPHERE]], reference=[episode([0.2]), episode([0.2])],
                           results={"none": [episode([0.1]), episode([-0.01])], "casf-barrier": [episode([0.1]), episode([0.05])]})
    assert shown_episode(runs) == 1 and shown_episode(SimpleNamespace(results={})) == 0
    figures = list(plot_arm_rollouts(robot, "hammer", "body", runs, tmp_path / "figs"))
    stem = "arm_panda_hammer_body"
    assert [f.name for f in figures] == [f"{stem}_ee.png", f"{stem}_none_swept.png", f"{stem}_casf-barrier_swept.png"]
    assert all(iio.imread(f).std() > 5 for f in figures)  # drawn, not blank


@pytest.mark.parametrize("method, robot_label", [("casf-barrier", "shaped by casf-barrier"), ("none", "unshaped policy")])
def test_the_swept_figure_has_a_title_a_key_and_a_caption(scene, tmp_path, monkeypatch, method, robot_label):
    import casf.plots.files as files
    from casf.plots.arm_figure import plot_swept

    drawn = []
    save = files.save_figure
    monkeypatch.setattr(files, "save_figure", lambda fig, out, dpi: drawn.append(fig) or save(fig, out, dpi))
    out = plot_swept(scene[0].model, trajectory(scene, 3), tmp_path / "s.png", title="panda hammer: m", caption="Six poses.",
                     method=method, width=400, height=300)
    (fig,) = drawn
    (ax,) = fig.axes
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert ax.get_title() == "panda hammer: m" and [t.get_text() for t in fig.texts] == ["Six poses."]
    assert labels[:2] == ["obstacle (not seen in training)", "task objects (no collision)"] and robot_label in labels[2]
    assert out.is_file() and red(iio.imread(out)[..., :3]).sum() > 50  # the render with its obstacle inside


def test_the_swept_caption_gives_mujocos_verdict_and_why_the_episode_is_shown():
    from types import SimpleNamespace

    from casf.plots.arm_rollouts import swept_caption

    def episode(clearance):
        return SimpleNamespace(clearance=np.array(clearance))

    runs = SimpleNamespace(obstacles=[[SPHERE], []], results={"none": [episode([0.1, -0.012]), episode([1.0])],
                                                              "casf-barrier": [episode([0.1, 0.0071]), episode([1.0])]})
    assert "collision, 12.0 mm deep" in swept_caption(runs, 0, "none")
    assert "7.1 mm clear at the closest; the first episode in which the unshaped policy collides" in swept_caption(runs, 0, "casf-barrier")
    assert "no obstacle in this episode; the first episode." in swept_caption(runs, 1, "none")  # never 1000 mm
