"""Neural SDFs: accuracy against analytic teachers, signs, files, gradients, bad input, and shaping with them."""

import numpy as np
import pytest
import torch

from casf import Box, Sphere
from casf.bench.sdf import shaping_comparison
from casf.bench.sdf_scenes import u_shape
from casf.fields.neural import NeuralSDF
from casf.fields.sdf_fit import SDFFitConfig, fit_sdf, samples_from_field, samples_from_mesh, samples_from_points

SMALL = SDFFitConfig(hidden=64, depth=3, steps=1200, batch_size=2048, eval_every=100, patience=4)


def fitted(field, lo, hi, config=SMALL, n=12_000):
    train = samples_from_field(field, lo, hi, n, seed=0)
    held_out = samples_from_field(field, lo, hi, n // 4, seed=1)
    return fit_sdf(train, config, held_out, progress=False)


@pytest.fixture(scope="module")
def sphere_fit():
    return fitted(Sphere([0.1, -0.1, 0.0], 0.4), [-0.6] * 3, [0.6] * 3)


@pytest.mark.parametrize("which", ["sphere", "box"])
def test_analytic_teachers_meet_the_accuracy_bounds(which, sphere_fit):
    if which == "sphere":
        _, metrics = sphere_fit
    else:
        _, metrics = fitted(Box([0.0, 0.0, 0.0], [0.4, 0.3, 0.2]), [-0.5] * 3, [0.5] * 3)
    assert metrics["mean_abs_error"] <= 0.01 and metrics["p95_abs_error"] <= 0.03, metrics
    assert metrics["eikonal_error"] <= 0.05 and metrics["normal_angle_deg"] <= 5.0, metrics
    assert metrics["sign_accuracy"] >= 0.99, metrics


def test_signs_inside_and_outside(sphere_fit):
    field, _ = sphere_fit
    inside = torch.tensor([[0.1, -0.1, 0.0], [0.3, -0.1, 0.1]])
    outside = torch.tensor([[0.6, 0.5, 0.5], [-0.5, -0.1, 0.0]])
    assert (field(inside) < 0).all() and (field(outside) > 0).all()


def test_save_load_round_trip_and_float64(tmp_path, sphere_fit):
    field, _ = sphere_fit
    path = field.save(tmp_path / "f.safetensors")
    loaded = NeuralSDF.load(path)
    x = torch.rand(100, 3) - 0.5
    assert torch.equal(field(x), loaded(x))
    d64 = loaded(x.double())
    assert d64.dtype == torch.float64 and torch.allclose(d64.float(), field(x), atol=1e-6)
    path.with_suffix(".json").write_text('{"format": "casf-neural-sdf", "version": 1, "hparams": {"dim": 3, "hidden": 16}}')
    with pytest.raises(ValueError, match="has shape|missing"):
        NeuralSDF.load(path)


def test_gradient_matches_finite_differences(sphere_fit):
    field, _ = sphere_fit
    f, _ = sphere_fit
    x = torch.rand(20, 3, dtype=torch.float64) - 0.5
    f64 = f.double()
    _, grad = f64.distance_and_gradient(x)
    eps = 1e-6
    fd = torch.stack([(f64(x + eps * e) - f64(x - eps * e)) / (2 * eps) for e in torch.eye(3, dtype=torch.float64)], -1)
    assert torch.allclose(grad, fd, atol=1e-5)
    f.float()


def test_point_cloud_labels_follow_the_normals():
    g = torch.Generator().manual_seed(0)
    directions = torch.nn.functional.normalize(torch.randn(4000, 3, generator=g), dim=-1)
    samples = samples_from_points(0.5 * directions, directions, n=4000)
    exact = Sphere([0.0, 0.0, 0.0], 0.5)(samples.points.double()).float()
    near = (samples.distances.abs() < 0.05) & (samples.distances.abs() > 1e-3)  # off the surface points (s = 0)
    assert (torch.sign(samples.distances[near]) == torch.sign(exact[near])).float().mean() > 0.97
    assert (samples.distances[near] - exact[near]).abs().mean() < 0.01


def test_bad_inputs():
    import trimesh

    with pytest.raises(ValueError, match="non-empty"):
        samples_from_points(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        samples_from_points(np.array([[0.0, np.nan, 0.0], [1.0, 0.0, 0.0]]), np.ones((2, 3)))
    box = trimesh.creation.box()
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2])
    with pytest.raises(ValueError, match="not watertight"):
        samples_from_mesh(open_box, n=100)
    assert samples_from_mesh(open_box, n=200, unsigned=True).distances.min() >= 0
    with pytest.raises(ValueError, match="does not exist"):
        NeuralSDF.load("/nonexistent/field.safetensors")


def test_learned_non_convex_obstacle_shapes_as_safely_as_the_exact_one():
    exact = u_shape()
    field, metrics = fitted(exact, [-0.6, -0.6], [0.6, 0.6], SDFFitConfig(hidden=64, depth=3, steps=1500, batch_size=2048))
    result = shaping_comparison(exact, field, margin=metrics["surface_max_error"] * metrics["diagonal"], starts=64)
    assert result["mpd_exact"] == 0.0 and result["mpd_learned"] == 0.0, result
    # not by stopping: as many rollouts reach the goal round the learned U as round the exact one, one fewer at most
    # (measured 8 of 64 round the learned one, 6 round the exact one)
    assert result["reached_exact"] > 0.0 and 64 * result["reached_learned"] >= 64 * result["reached_exact"] - 1.0, result
    x = torch.stack([torch.linspace(-0.3, 0.3, 7), torch.full((7,), -0.9)], -1)  # unshaped, the same field: into the U
    crossed = torch.stack([x + s * (torch.tensor([0.0, 0.9]) - x) for s in torch.linspace(0, 1, 200)])
    assert exact(crossed.double()).min() < -0.1


def test_sdf_figures_are_written(tmp_path, sphere_fit):
    import trimesh

    from casf.plots.sdf_figure import plot_sdf

    field, _ = sphere_fit
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    mesh.apply_translation([0.1, -0.1, 0.0])
    out = plot_sdf(field, tmp_path / "sphere.png", [-0.3, -0.5, -0.4], [0.5, 0.3, 0.4], mesh=mesh, resolution=30)
    assert out.stat().st_size > 10_000
    flat = NeuralSDF(2, hidden=8, depth=1)
    assert plot_sdf(flat, tmp_path / "u.png", [-0.5, -0.5], [0.5, 0.5], exact_field=u_shape(), resolution=30).is_file()


def test_every_scene_source_is_labelled_by_its_exact_geometry(tmp_path):
    """`scene:<name>` sources and mesh files: the box scene's labels, from trimesh's closest points and containment, equal
    the box's analytic signed distance; the sphere scene and the U shape are labelled by their exact fields; a mesh file
    and a point cloud of the same object load through the same door."""
    import trimesh

    from casf.bench.sdf import load_source
    from casf.bench.sdf_scenes import MESH_SCENES, SCENES, scene_mesh

    def box_sdf(x, half):  # the analytic signed distance of an axis-aligned box centred at 0
        q = x.abs() - half
        return q.clamp_min(0).norm(dim=-1) + q.max(dim=-1).values.clamp_max(0)

    half = torch.tensor([0.3, 0.2, 0.15], dtype=torch.float64)
    samples, mesh, exact = load_source("scene:box", 2000, 0)
    assert exact is None and mesh.is_watertight and (samples.distances < 0).any() and (samples.distances > 0).any()
    torch.testing.assert_close(samples.distances.double(), box_sdf(samples.points.double(), half), atol=1e-6, rtol=0)
    samples, mesh, exact = load_source("scene:sphere", 500, 0)  # labelled by its exact field: ‖x‖ − 0.4
    assert mesh is None and exact is not None
    torch.testing.assert_close(samples.distances.double(), samples.points.double().norm(dim=-1) - 0.4, atol=1e-6, rtol=0)
    samples, mesh, exact = load_source("scene:u-shape", 500, 0)  # 2-D: 0.1 deep in a wall, 0.25 clear in the notch
    assert samples.points.shape[1] == 2 and mesh is None
    wall, notch = exact(torch.tensor([[-0.4, 0.0], [0.0, 0.2]])).tolist()
    assert (wall, notch) == pytest.approx((-0.1, 0.25))
    assert all(scene_mesh(name).is_watertight for name in MESH_SCENES) and set(MESH_SCENES) < set(SCENES)

    scene_mesh("box").export(tmp_path / "box.stl")
    from_file, mesh, _ = load_source(str(tmp_path / "box.stl"), 500, 0)
    assert isinstance(mesh, trimesh.Trimesh)
    torch.testing.assert_close(from_file.distances.double(), box_sdf(from_file.points.double(), half), atol=1e-6, rtol=0)
    points, faces = trimesh.sample.sample_surface(scene_mesh("box"), 4000, seed=0)
    np.savez(tmp_path / "cloud.npz", points=points, normals=scene_mesh("box").face_normals[faces])
    cloud, _, _ = load_source(str(tmp_path / "cloud.npz"), 500, 0)
    inside = box_sdf(cloud.points.double(), half) < -0.02
    assert bool((cloud.distances[inside] < 0).all())  # the normals give the inside its sign
    with pytest.raises(ValueError, match="no such file"):
        load_source(str(tmp_path / "nowhere.stl"), 10, 0)
