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

    assert masked_frechet(detour, reference, clearance, delta=0.02) < 0.36
    assert discrete_frechet(arc_length_resample(detour), arc_length_resample(reference)) >= 0.35
    assert math.isnan(masked_frechet(detour, reference, lambda p: -np.ones(len(p))))


def test_violation_metrics():
    d = np.array([0.5, 0.1, -0.2, -0.05, 0.3])
    assert max_penetration_depth(d) == 0.2
    assert math.isclose(integrated_violation(d, dt=0.5), 0.125)
    assert max_penetration_depth(np.array([0.1, 0.2])) == 0.0 and integrated_violation(np.array([0.1]), 1.0) == 0.0
