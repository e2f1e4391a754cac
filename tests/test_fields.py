"""Distance fields: exact values, analytic gradients against autograd, unit gradients, batching, bad input."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from casf import Box, Capsule, Cylinder, HalfSpace, InsideBox, Intersection, JointLimits, Negation, Sphere, Union
from casf.fields import FieldStack
from casf.fields.base import autograd_distance_and_gradient

F64 = torch.float64


def random_rotation(dim: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(dim, dim, generator=g, dtype=F64))
    return q * torch.sign(torch.diagonal(r))


def make_fields(dim: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(dim, generator=g, dtype=F64) * 0.5
    fields = {
        "sphere": Sphere(c, 0.7),
        "box": Box(c, [0.4 + 0.1 * i for i in range(dim)]),
        "rotated_box": Box(c, [0.3 + 0.2 * i for i in range(dim)], rotation=random_rotation(dim, seed)),
        "capsule": Capsule(c, c + torch.randn(dim, generator=g, dtype=F64), 0.3),
        "halfspace": HalfSpace(torch.randn(dim, generator=g, dtype=F64), 0.2),
        "inside_box": InsideBox(-torch.ones(dim), torch.ones(dim) * 1.5),
    }
    if dim >= 2:
        fields["cylinder"] = Cylinder(c, torch.randn(dim, generator=g, dtype=F64), 0.5, 0.4)
    return fields


@pytest.mark.parametrize("dim", [2, 3, 7])
@pytest.mark.parametrize("seed", [0, 1])
def test_analytic_gradient_matches_autograd_and_is_unit(dim, seed):
    x = torch.randn(512, dim, generator=torch.Generator().manual_seed(seed + 10), dtype=F64) * 1.5
    h = 1e-6
    steps = h * torch.eye(dim, dtype=F64)  # (D, D): central differences along each axis
    for name, field in make_fields(dim, seed).items():
        d, g = field.distance_and_gradient(x)
        d_ag, g_ag = autograd_distance_and_gradient(field._distance, x)
        assert torch.allclose(d, d_ag), name
        assert torch.allclose(g, g_ag, atol=1e-9), name
        # a check outside the field's own code paths (fields without an analytic gradient use autograd on both
        # sides above): central differences of the values, away from the few points within h of a kink
        g_fd = (field(x[:, None] + steps) - field(x[:, None] - steps)) / (2 * h)  # (B, D)
        smooth = (g_fd.norm(dim=-1) - 1.0).abs() < 1e-4
        assert smooth.float().mean() > 0.95, name
        assert torch.allclose(g[smooth], g_fd[smooth], atol=1e-6), name
        assert torch.allclose(g.norm(dim=-1), torch.ones(512, dtype=F64), atol=1e-12), name


@pytest.mark.parametrize("dim", [2, 3, 7])
def test_batch_last_kernels_equal_the_batch_first_ones(dim):
    """The shapers read every field through ``_components_t`` (batch last, its own kernel on the hot fields)."""
    x = torch.randn(257, dim, generator=torch.Generator().manual_seed(dim), dtype=F64) * 1.5
    fields = {**make_fields(dim, 0), "two_rotated_boxes": Box([[0.1] * dim, [-0.4] * dim], [0.3] * dim,
                                                              rotation=torch.stack([random_rotation(dim, 1), random_rotation(dim, 2)]))}
    for name, field in fields.items():
        d, g = field._components(x)  # (B, K), (B, K, D)
        dt, gt = field._components_t(x.T)  # (K, B), (K, D, B)
        assert torch.allclose(dt, d.T, atol=1e-14, rtol=0), name
        assert torch.allclose(gt, g.permute(1, 2, 0), atol=1e-14, rtol=0), name


def test_sphere_values():
    s = Sphere([1.0, 2.0, 3.0], 0.5)
    x = torch.tensor([[1.0, 2.0, 5.0], [1.0, 2.0, 3.25]], dtype=F64)
    assert torch.allclose(s(x), torch.tensor([1.5, -0.25], dtype=F64))


def test_box_matches_brute_force_surface_distance():
    box = Box([0.0, 0.0], [1.0, 0.5])
    t = torch.linspace(-1, 1, 4001, dtype=F64)
    surface = torch.cat([torch.stack([t, 0.5 * torch.ones_like(t)], -1), torch.stack([t, -0.5 * torch.ones_like(t)], -1),
                         torch.stack([torch.ones_like(t), 0.5 * t], -1), torch.stack([-torch.ones_like(t), 0.5 * t], -1)])
    x = torch.randn(300, 2, generator=torch.Generator().manual_seed(3), dtype=F64) * 1.5
    brute = torch.cdist(x, surface).min(-1).values
    inside = (x[:, 0].abs() < 1) & (x[:, 1].abs() < 0.5)
    brute = torch.where(inside, -brute, brute)
    assert torch.allclose(box(x), brute, atol=1e-3)


def test_rotated_box_is_the_axis_aligned_box_in_its_frame():
    rot = random_rotation(3, 4)
    c = torch.tensor([0.2, -0.1, 0.3], dtype=F64)
    box, aligned = Box(c, [0.3, 0.5, 0.7], rotation=rot), Box([0.0, 0.0, 0.0], [0.3, 0.5, 0.7])
    x = torch.randn(200, 3, dtype=F64)
    assert torch.allclose(box(c + x @ rot.T), aligned(x))


def test_cylinder_values():
    cyl = Cylinder([0.0, 0.0, 0.0], [0.0, 0.0, 2.0], radius=1.0, half_height=0.5)
    x = torch.tensor([[0.0, 0.0, 2.0], [3.0, 0.0, 0.0], [4.0, 0.0, 4.5], [0.0, 0.5, 0.25]], dtype=F64)
    assert torch.allclose(cyl(x), torch.tensor([1.5, 2.0, 5.0, -0.25], dtype=F64))


def test_capsule_is_a_union_of_spheres_along_its_segment():
    a, b = torch.tensor([0.0, 0.0, 0.0], dtype=F64), torch.tensor([1.0, 1.0, 0.0], dtype=F64)
    centres = a + torch.linspace(0, 1, 2001, dtype=F64)[:, None] * (b - a)
    x = torch.randn(200, 3, dtype=F64)
    brute = torch.cdist(x, centres).min(-1).values - 0.25
    assert torch.allclose(Capsule(a, b, 0.25)(x), brute, atol=1e-3)


def test_halfspace_and_bounds():
    h = HalfSpace([0.0, 2.0], 1.0)  # feasible where y >= 0.5
    assert torch.allclose(h(torch.tensor([[3.0, 1.5]], dtype=F64)), torch.tensor([1.0], dtype=F64))
    box = InsideBox([-1.0, -1.0], [1.0, 2.0])
    x = torch.tensor([[0.0, 0.0], [0.9, 1.5], [2.0, 0.0], [2.0, 3.0]], dtype=F64)
    assert torch.allclose(box(x), torch.tensor([1.0, 0.1, -1.0, -math.sqrt(2)], dtype=F64))
    d, n = box.components(x[:1])
    assert d.shape == (1, 4) and torch.allclose(d, torch.tensor([[1.0, 1.0, 1.0, 2.0]], dtype=F64))
    limits = JointLimits([-2.0, -1.0, 0.0], [2.0, 1.0, 3.0])
    assert torch.allclose(limits(torch.tensor([1.5, 0.0, 0.5], dtype=F64)), torch.tensor(0.5, dtype=F64))


def test_degenerate_points_give_deterministic_unit_gradients():
    cases = [  # (field, a point where the gradient is not defined, the fallback it takes)
        (Sphere([0.0, 0.0, 0.0], 1.0), torch.zeros(3), [1.0, 0.0, 0.0]),  # the centre: e_0
        (Box([0.0, 0.0], [1.0, 1.0]), torch.zeros(2), [1.0, 0.0]),  # equidistant faces: the first
        (Capsule([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.2), torch.tensor([0.5, 0.0, 0.0]), [0.0, 1.0, 0.0]),  # on the segment: ⊥ axis
        (Cylinder([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0, 2.0), torch.zeros(3), [1.0, 0.0, 0.0]),  # on the axis: ⊥ axis
        (InsideBox([-1.0, -1.0], [1.0, 1.0]), torch.zeros(2), [-1.0, 0.0]),  # equidistant walls: the first upper one
    ]
    for field, x, fallback in cases:
        for dtype in (torch.float32, F64):
            g = field.gradient(x.to(dtype))
            assert torch.equal(g, torch.tensor(fallback, dtype=dtype)), type(field)


@given(st.sampled_from([(), (5,), (3, 4)]), st.integers(0, 10_000))
def test_batch_shapes_agree_per_sample(batch, seed):
    fields = make_fields(3, seed % 7)
    x = torch.randn(*batch, 3, generator=torch.Generator().manual_seed(seed), dtype=F64)
    flat = x.reshape(-1, 3)
    for name, field in fields.items():
        d, g = field.distance_and_gradient(x)
        assert d.shape == batch and g.shape == (*batch, 3), name
        each = [field.distance_and_gradient(p[None]) for p in flat]  # every sample alone, in a batch of one
        assert torch.allclose(d.reshape(-1), torch.cat([e[0] for e in each])), name
        assert torch.allclose(g.reshape(-1, 3), torch.cat([e[1] for e in each])), name


def test_float32_and_float64_agree():
    x = torch.randn(256, 3, dtype=F64)
    for name, field in make_fields(3, 5).items():
        d64, g64 = field.distance_and_gradient(x)
        d32, g32 = field.distance_and_gradient(x.float())
        assert d32.dtype == torch.float32 and g32.dtype == torch.float32
        assert torch.allclose(d32.double(), d64, atol=1e-5), name
        near_medial = (g32.double() - g64).norm(dim=-1) > 1e-3  # argmax ties may flip on the medial axis
        assert near_medial.float().mean() < 0.02, name


def test_compositions():
    a, b = Sphere([0.0, 0.0], 0.5), Sphere([1.0, 0.0], 0.5)
    x = torch.randn(400, 2, dtype=F64)
    da, db = a(x), b(x)
    assert torch.allclose(Union([a, b])(x), torch.minimum(da, db))
    smooth = Union([a, b], smoothness=0.05)(x)
    assert (smooth <= torch.minimum(da, db) + 1e-12).all() and (smooth >= torch.minimum(da, db) - 0.05 * math.log(2) - 1e-12).all()
    assert torch.allclose(Intersection([a, b])(x), torch.maximum(da, db))
    assert torch.allclose(Negation(a)(x), -da)
    d, g = Union([a, b], smoothness=0.05).distance_and_gradient(x)
    _, g_ag = autograd_distance_and_gradient(Union([a, b], smoothness=0.05)._distance, x)
    assert torch.allclose(g, g_ag, atol=1e-10)
    assert Union([a, b]).num_components == 2 and Union([a, b], smoothness=0.1).num_components == 1


def test_field_stack_merges_spheres_without_changing_results():
    spheres = [Sphere([float(i), 0.0], 0.3) for i in range(5)]
    stack = FieldStack([*spheres, InsideBox([-1.0, -1.0], [6.0, 1.0])])
    assert len(stack.fields) == 2 and stack.num_components == 5 + 4
    x = torch.randn(50, 2, dtype=F64)
    d, n = stack(x)
    assert torch.allclose(d[:, :5], torch.stack([s(x) for s in spheres], -1))
    assert torch.allclose(n[:, 2], spheres[2].gradient(x))


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: Sphere([0.0, 0.0], -1.0), "radius must be non-negative"),
        (lambda: InsideBox([0.0, 2.0], [1.0, 1.0]), "lower must be < upper"),
        (lambda: JointLimits([0.0], [0.0, 1.0]), "same shape"),
        (lambda: Box([0.0, 0.0], [1.0, 0.0]), "half_extents must be positive"),
        (lambda: Box([0.0, 0.0], [1.0, 1.0], rotation=[[1.0, 1.0], [0.0, 1.0]]), "orthonormal"),
        (lambda: Cylinder([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 1.0, 1.0), "non-zero"),
        (lambda: Capsule([0.0, 0.0], [0.0, 0.0], 1.0), "must differ"),
        (lambda: Sphere([float("nan"), 0.0], 1.0), "finite"),
        (lambda: Union([]), "at least one"),
        (lambda: Union([Sphere([0.0], 1.0), Sphere([0.0, 0.0], 1.0)]), "one dimension"),
    ],
)
def test_bad_parameters_raise_clear_errors(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_bad_points_raise_clear_errors():
    s = Sphere([0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        s(torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"non-finite entry nan at index \(2, 1\)"):
        s(torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, float("nan")]]))
    with pytest.raises(ValueError, match="floating-point"):
        s(torch.zeros(4, 2, dtype=torch.int64))


def test_polygon_u_shape_values_signs_and_gradients():
    from casf.fields.polygon import Polygon

    u = Polygon([[0, 0], [3, 0], [3, 3], [2, 3], [2, 1], [1, 1], [1, 3], [0, 3]])
    x = torch.tensor([[1.5, 2.0], [0.5, 0.5], [-1.0, -1.0], [1.5, 0.5], [4.0, 1.5]], dtype=F64)
    d, g = u.distance_and_gradient(x)
    assert torch.allclose(d, torch.tensor([0.5, -0.5, math.sqrt(2), -0.5, 1.0], dtype=F64))  # the notch is outside
    assert torch.allclose(g[2], torch.tensor([-1.0, -1.0], dtype=F64) / math.sqrt(2))
    pts = torch.rand(2000, 2, generator=torch.Generator().manual_seed(0), dtype=F64) * 4 - 0.5
    d, g = u.distance_and_gradient(pts)
    _, g_ag = autograd_distance_and_gradient(u._distance, pts)
    assert torch.allclose(g, g_ag, atol=1e-9) and torch.allclose(g.norm(dim=-1), torch.ones(2000, dtype=F64))
    with pytest.raises(ValueError, match="V >= 3"):
        Polygon([[0, 0], [1, 1]])


def test_field_specs_build_fields_and_name_mistakes():
    from casf.fields.spec import field_from_spec

    assert isinstance(field_from_spec({"type": "sphere", "center": [0, 0], "radius": 0.3}), Sphere)
    assert isinstance(field_from_spec({"type": "inside_box", "lower": [0, 0], "upper": [1, 1]}), InsideBox)
    with pytest.raises(ValueError, match=r"Sshape\[0\]: unknown field type 'blob'"):
        field_from_spec({"type": "blob"}, "Sshape[0]")
    with pytest.raises(ValueError, match=r"missing \['radius'\]"):
        field_from_spec({"type": "sphere", "center": [0, 0]})
    with pytest.raises(ValueError, match="radius must be non-negative"):
        field_from_spec({"type": "sphere", "center": [0, 0], "radius": -1})


def test_convexity_flags_say_which_fields_the_tangent_bound_covers():
    convex = [Sphere([0.0, 0.0], 1.0), Box([0.0, 0.0], [1.0, 1.0]), InsideBox([-1.0, -1.0], [1.0, 1.0]),
              Intersection([Sphere([0.0, 0.0], 1.0), Sphere([0.5, 0.0], 1.0)])]
    assert all(f.convex for f in convex)
    assert not Negation(Sphere([0.0, 0.0], 1.0)).convex and Negation(HalfSpace([1.0, 0.0], 0.0)).convex
    assert not Union([Sphere([0.0, 0.0], 1.0)], smoothness=0.1).convex
    stack = FieldStack([Sphere([[0.0, 0.0], [1.0, 0.0]], 0.2), Union([Sphere([0.0, 0.0], 1.0), Negation(Sphere([0.0, 0.0], 3.0))])])
    assert stack.convex.tolist() == [True, True, True, False] and not stack.all_convex


def test_an_intersection_of_several_shapes_is_not_convex_and_its_steps_are_checked():
    """d = max(min(d_A, d_B), d_big) is min(d_A, d_B) near A and B: not convex, though every member's components are.

    Taken for convex, the barrier's tangent bound let one Euler step end inside B (d 0.161 → −0.081)."""
    from casf import CASF

    a, b, big = Sphere([0.0, 0.0], 0.3), Sphere([0.0, 0.62], 0.3), Sphere([0.0, 0.3], 10.0)
    box, far = InsideBox([-1.0, -1.0], [1.0, 1.0]), HalfSpace([0.0, 1.0], 10.0)
    two_shapes = Sphere([[0.0, 0.0], [0.0, 0.62]], 0.3)
    for members in ([Union([a, b]), big], [two_shapes, big], [box, far]):
        assert not Intersection(members).convex
    assert Intersection([a, big]).convex and Intersection([Negation(HalfSpace([[1.0, 0.0], [0.0, 1.0]], [0.0, 0.0])), a]).convex
    for field, x, v in ((Intersection([Union([a, b]), big]), [[0.35, 0.30]], [[-1.0, 0.5]]),
                        (Intersection([box, far]), [[0.9, -0.95]], [[1.0, 0.0]])):
        x = torch.tensor(x, dtype=F64)
        x1, h = CASF(field, schedule="barrier").euler_step(x, torch.tensor(v, dtype=F64), 1.0)
        assert field(x1).item() >= 0.1 * field(x).item() - 1e-12 and 0.0 < h.item() < 1.0
