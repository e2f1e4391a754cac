"""Trajectory metrics on hand-made curves with known answers."""

import math

import numpy as np
import pytest

from casf.eval import arc_length_resample, discrete_frechet, integrated_violation, masked_frechet, max_penetration_depth


def test_arc_length_resample_is_uniform_along_a_polyline():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]])  # length 4
    r = arc_length_resample(path, 5)
    assert np.allclose(r, [[0, 0], [1, 0], [1, 1], [1, 2], [1, 3]])
    assert np.allclose(arc_length_resample(np.zeros((3, 2)), 4), 0.0)
    with pytest.raises(ValueError, match="shape"):
        arc_length_resample(np.zeros(3))


def test_discrete_frechet_known_values():
    t = np.linspace(0, 1, 50)[:, None]
    line = np.hstack([t, 0 * t])
    assert discrete_frechet(line, line) == 0.0
    assert math.isclose(discrete_frechet(line, line + [0.0, 0.3]), 0.3)
    # the same curve traversed at another speed: only the sampling differs
    assert discrete_frechet(line, np.hstack([t**2, 0 * t])) < 0.05
    # a detour of height 1 in the middle
    bump = np.hstack([t, np.where(np.abs(t - 0.5) < 0.1, 1.0, 0.0)])
    assert math.isclose(discrete_frechet(line, bump), 1.0)
    # reversed direction: the far ends are matched first
    assert math.isclose(discrete_frechet(line, line[::-1]), 1.0)
    # symmetric
    q = np.random.default_rng(0).normal(size=(30, 2))
    assert math.isclose(discrete_frechet(line, q), discrete_frechet(q, line))


def test_masked_frechet_ignores_what_lies_by_the_obstacle():
    t = np.linspace(-1, 1, 400)[:, None]
    reference = np.hstack([t, 0 * t])
    detour = np.hstack([t, np.where(np.abs(t) < 0.3, 0.35, 0.0)])  # goes round a disc of radius 0.3 at 0

    def clearance(p):
        return np.linalg.norm(p, axis=-1) - 0.3

    masked = masked_frechet(detour, reference, clearance, delta=0.02)
    plain = discrete_frechet(arc_length_resample(detour), arc_length_resample(reference))
    assert plain >= 0.35 and masked < 0.25 and masked < plain - 0.1  # (what is left: the detour's longer arc shifts the pairs)
    assert math.isnan(masked_frechet(detour, reference, lambda p: -np.ones(len(p))))


def test_violation_metrics():
    d = np.array([0.5, 0.1, -0.2, -0.05, 0.3])
    assert max_penetration_depth(d) == 0.2
    assert math.isclose(integrated_violation(d, dt=0.5), 0.125)
    assert max_penetration_depth(np.array([0.1, 0.2])) == 0.0 and integrated_violation(np.array([0.1]), 1.0) == 0.0


def test_wilson_intervals_match_the_closed_form_values():
    from casf.eval.stats import wilson_interval

    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)  # the textbook values
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)  # not p ± z√(p(1−p)/n)
    assert wilson_interval(10, 10)[1] == 1.0
    lo, hi = wilson_interval(41, 50)
    assert lo < 0.82 < hi and hi - lo == pytest.approx(0.2104, abs=2e-3)
    for bad in ((3, 0), (-1, 5), (6, 5)):
        with pytest.raises(ValueError, match="successes"):
            wilson_interval(*bad)


def test_paired_bootstrap_interval_of_a_success_difference():
    from casf.eval.stats import paired_difference

    same = [1, 0, 1, 1, 0]
    assert paired_difference(same, same) == {"difference": 0.0, "lo": 0.0, "hi": 0.0}  # the pairs cancel exactly
    assert paired_difference([1] * 8, [0] * 8) == {"difference": 1.0, "lo": 1.0, "hi": 1.0}
    # 100 episodes: a alone succeeds in 20, b alone in 10: d = 0.1, normal approximation 0.1 ± 1.96 · 0.0539
    a = [1] * 20 + [0] * 10 + [1] * 40 + [0] * 30
    b = [0] * 20 + [1] * 10 + [1] * 40 + [0] * 30
    r = paired_difference(a, b)
    assert r["difference"] == pytest.approx(0.1)
    assert r["lo"] == pytest.approx(0.1 - 1.96 * 0.0539, abs=0.015) and r["hi"] == pytest.approx(0.1 + 1.96 * 0.0539, abs=0.015)
    assert paired_difference(a, b) == r  # seeded
    with pytest.raises(ValueError, match="same non-zero length"):
        paired_difference([1, 0], [1])
    with pytest.raises(ValueError, match="finite"):
        paired_difference([1.0, float("nan")], [0.0, 0.0])


def test_the_planar_truth_is_exact_and_independent_of_the_fields():
    """shapely's geometry against each spec type's closed form, and against the fields' exact distance."""
    import torch

    from casf.eval.geometry import exact_clearance
    from casf.fields.spec import field_from_spec

    specs = [{"type": "sphere", "center": [0.1, -0.2], "radius": 0.3},
             {"type": "sphere", "center": [[0.5, 0.5], [-0.6, 0.1]], "radius": [0.1, 0.2]},
             {"type": "capsule", "a": [-0.5, -0.5], "b": [0.2, -0.7], "radius": 0.05},
             {"type": "box", "center": [0.6, -0.4], "half_extents": [0.1, 0.2], "rotation": [[0.8, -0.6], [0.6, 0.8]]},
             {"type": "halfspace", "normal": [0.0, -2.0], "offset": -2.0},
             {"type": "inside_box", "lower": [-1.2, -1.2], "upper": [1.2, 1.3]}]
    x = np.random.default_rng(0).uniform(-1.5, 1.5, (5000, 2))
    for spec in specs:
        field = field_from_spec(spec)
        assert np.abs(exact_clearance([spec])(x) - field(torch.as_tensor(x)).numpy()).max() < 1e-12, spec["type"]
    clearance = exact_clearance(specs)
    assert clearance(x.reshape(50, 100, 2)).shape == (50, 100)
    assert abs(clearance(np.array([[0.4, -0.2]]))[0]) < 1e-15  # on the circle (fields cast to float32 read −1.2e−8)
    assert clearance(np.array([[0.6, -0.4]]))[0] == pytest.approx(-0.1)  # the rotated box's centre: its half width
    assert exact_clearance(specs[-1:])(np.array([[2.2, 2.3]]))[0] == pytest.approx(-np.sqrt(2.0))  # outside a corner
    with pytest.raises(ValueError, match=r"scene\[0\]: no exact planar geometry for 'cylinder'"):
        exact_clearance([{"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 1], "radius": 1, "half_height": 1}], "scene")
