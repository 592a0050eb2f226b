"""The separation barrier: value, sign and frame conventions, and every derivative."""

import numpy as np
import pytest
from conftest import random_rotation, rotvec_matrix

from edge_runtime.shield import Ellipsoid, max_separation, separation_barrier


def _h(guard: Ellipsoid, hazard: Ellipsoid, z: np.ndarray) -> float:
    return separation_barrier(
        guard.center, guard.inverse_shape_matrix, hazard.center, hazard.shape_matrix, z
    ).h


def _random_pair(rng):
    guard = Ellipsoid(rng.normal(scale=0.1, size=3), random_rotation(rng), rng.uniform(0.02, 0.08, 3))
    hazard = Ellipsoid(
        guard.center + rng.normal(scale=0.3, size=3), random_rotation(rng), rng.uniform(0.02, 0.06, 3)
    )
    z = rng.normal(size=3)
    return guard, hazard, z / np.linalg.norm(z)


def test_sphere_pair_matches_closed_form():
    guard = Ellipsoid.sphere([0, 0, 0], 0.05)
    hazard = Ellipsoid.sphere([0.3, 0, 0], 0.1)
    c = separation_barrier(
        guard.center, guard.inverse_shape_matrix, hazard.center, hazard.shape_matrix, np.array([1.0, 0, 0])
    )
    assert np.isclose(c.h, 0.3 - 0.05 - 0.1)
    # Sign: moving the guard toward the hazard decreases h; moving the hazard away increases it.
    assert c.twist[0] < 0 and np.isclose(c.twist[0], -1.0)
    assert np.isclose(c.hazard_position[0], 1.0)
    # The plane facing away from the hazard certifies nothing.
    assert _h(guard, hazard, np.array([-1.0, 0, 0])) < 0


@pytest.mark.parametrize("seed", range(8))
def test_derivatives_against_central_differences(seed):
    rng = np.random.default_rng(seed)
    guard, hazard, z = _random_pair(rng)
    c = separation_barrier(guard.center, guard.inverse_shape_matrix, hazard.center, hazard.shape_matrix, z)
    eps = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        moved = lambda d: Ellipsoid(guard.center + d, guard.rotation, guard.semi_axes)  # noqa: E731
        fd = (_h(moved(e), hazard, z) - _h(moved(-e), hazard, z)) / (2 * eps)
        assert np.isclose(c.twist[i], fd, rtol=1e-5, atol=1e-7), "dh/dp_B"
        hz = lambda d: Ellipsoid(hazard.center + d, hazard.rotation, hazard.semi_axes)  # noqa: E731
        fd = (_h(guard, hz(e), z) - _h(guard, hz(-e), z)) / (2 * eps)
        assert np.isclose(c.hazard_position[i], fd, rtol=1e-5, atol=1e-7), "dh/dp_O"
        # z is a free 3-vector here (the program integrates its tangent part).
        fd = (_h(guard, hazard, z + e) - _h(guard, hazard, z - e)) / (2 * eps)
        assert np.isclose(c.z_rate[i], fd, rtol=1e-5, atol=1e-7), "dh/dz"
        # World angular velocity: R(t) = exp([w]x t) R, z held fixed in world coordinates.
        rot = lambda d: Ellipsoid(guard.center, rotvec_matrix(d) @ guard.rotation, guard.semi_axes)  # noqa: E731
        fd = (_h(rot(e), hazard, z) - _h(rot(-e), hazard, z)) / (2 * eps)
        assert np.isclose(c.twist[3 + i], fd, rtol=1e-5, atol=1e-7), "dh/dw_B"


def _sampled_distance(a: Ellipsoid, b: Ellipsoid, rng, n=40000) -> float:
    pa, pb = a.surface_points(n, rng), b.surface_points(n, rng)
    # Refine: nearest pair via a few alternating projections from the best sampled pair.
    from scipy.spatial import cKDTree

    d, _j = cKDTree(pb).query(pa)
    return float(d.min())


@pytest.mark.parametrize("seed", range(5))
def test_max_over_z_is_the_separating_distance(seed):
    rng = np.random.default_rng(100 + seed)
    guard = Ellipsoid(np.zeros(3), random_rotation(rng), rng.uniform(0.03, 0.08, 3))
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    hazard = Ellipsoid(d * rng.uniform(0.2, 0.3), random_rotation(rng), rng.uniform(0.02, 0.06, 3))
    h_star, z_star = max_separation(
        guard.center, guard.shape_matrix, hazard.center, hazard.shape_matrix, iterations=2000
    )
    sampled = _sampled_distance(guard, hazard, rng)
    assert h_star > 0
    # h* is a lower bound on the true distance, and matches it to sampling resolution.
    assert h_star <= sampled + 1e-6
    assert sampled - h_star < 2e-3
    assert np.isclose(np.linalg.norm(z_star), 1.0)


def test_overlapping_ellipsoids_have_negative_best_h(rng):
    guard = Ellipsoid(np.zeros(3), random_rotation(rng), [0.05, 0.04, 0.03])
    hazard = Ellipsoid([0.04, 0, 0], random_rotation(rng), [0.03, 0.03, 0.03])
    h_star, _ = max_separation(guard.center, guard.shape_matrix, hazard.center, hazard.shape_matrix)
    assert h_star < 0
