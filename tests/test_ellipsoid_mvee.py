import numpy as np
import pytest
from conftest import random_rotation

from edge_runtime.shield import Ellipsoid, fit_mvee


def test_ellipsoid_rejects_bad_parameters():
    for axes in ([0.1, 0.0, 0.1], [0.1, -0.2, 0.1], [0.1, 1e-300, 0.1], [0.1, 1e3, 0.1]):
        with pytest.raises(ValueError, match="semi_axes must lie in"):
            Ellipsoid(np.zeros(3), np.eye(3), axes)
    with pytest.raises(ValueError, match="is beyond"):
        Ellipsoid([1e200, 0, 0], np.eye(3), [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="center must be finite"):
        Ellipsoid([0, np.nan, 0], np.eye(3), [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="proper rotation"):
        Ellipsoid(np.zeros(3), np.diag([1.0, 1.0, -1.0]), [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="shape"):
        Ellipsoid(np.zeros(2), np.eye(3), [0.1, 0.1, 0.1])


def test_an_ellipsoid_is_immutable_after_validation():
    center = np.array([0.1, 0.2, 0.3])
    e = Ellipsoid(center, np.eye(3), [0.1, 0.1, 0.1])
    center[0] = np.nan  # the caller's array is not the ellipsoid's
    assert np.all(np.isfinite(e.center))
    for arr in (e.center, e.rotation, e.semi_axes):
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = np.nan


def test_shape_matrices_and_transform(rng):
    rot = random_rotation(rng)
    e = Ellipsoid(rng.normal(size=3), rot, [0.3, 0.2, 0.1])
    assert np.allclose(e.shape_matrix @ e.inverse_shape_matrix, np.eye(3))
    pts = e.surface_points(200, rng)
    assert np.allclose(np.linalg.norm(e.normalized(pts), axis=1), 1.0)
    r2, t2 = random_rotation(rng), rng.normal(size=3)
    moved = e.transformed(r2, t2)
    assert np.allclose(np.linalg.norm(moved.normalized(pts @ r2.T + t2), axis=1), 1.0)
    assert e.inflated(0.01).contains(pts).all()
    assert not e.contains(e.center + 1.01 * (pts - e.center)).any()


def test_mvee_recovers_a_known_ellipsoid(rng):
    true = Ellipsoid(rng.normal(size=3), random_rotation(rng), [0.08, 0.05, 0.02])
    pts = true.surface_points(3000, rng)
    fit = fit_mvee(pts, tol=1e-8)
    assert fit.converged and fit.rank == 3
    assert np.allclose(fit.ellipsoid.center, true.center, atol=5e-4)
    assert np.allclose(np.sort(fit.ellipsoid.semi_axes), np.sort(true.semi_axes), rtol=1e-2)
    assert fit.ellipsoid.contains(pts, tol=1e-9).all()


def test_mvee_of_cube_corners_is_the_circumscribed_sphere():
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    fit = fit_mvee(corners, tol=1e-9)
    assert np.allclose(fit.ellipsoid.semi_axes, np.sqrt(3.0), rtol=1e-5)
    assert np.allclose(fit.ellipsoid.center, 0.0, atol=1e-7)


def test_mvee_contains_random_points_and_beats_bounding_sphere(rng):
    pts = rng.normal(size=(400, 3)) * [0.1, 0.03, 0.01]
    fit = fit_mvee(pts)
    assert fit.ellipsoid.contains(pts, tol=1e-9).all()
    radius = np.max(np.linalg.norm(pts - pts.mean(0), axis=1))
    assert fit.ellipsoid.volume < 4 / 3 * np.pi * radius**3


def test_mvee_degenerate_inputs(rng):
    # Planar square: a disc of radius sqrt(2) in-plane, min_semi_axis across it.
    square = np.array([[1, 1, 0], [1, -1, 0], [-1, 1, 0], [-1, -1, 0]], float)
    fit = fit_mvee(square, min_semi_axis=1e-3, tol=1e-9)
    assert fit.rank == 2
    assert np.allclose(np.sort(fit.ellipsoid.semi_axes), [1e-3, np.sqrt(2), np.sqrt(2)], rtol=1e-5)
    assert fit.ellipsoid.contains(square, tol=1e-9).all()
    # Collinear points with duplicates.
    line = np.outer(np.array([0.0, 0.5, 1.0, 1.0, 0.5]), [1.0, 2.0, 2.0])
    fit = fit_mvee(line, min_semi_axis=1e-3)
    assert fit.rank == 1 and fit.n_points == 5
    assert np.isclose(fit.ellipsoid.semi_axes.max(), 1.5)
    assert fit.ellipsoid.contains(line, tol=1e-9).all()
    # One point repeated.
    fit = fit_mvee(np.ones((7, 3)), min_semi_axis=2e-3)
    assert fit.rank == 0 and np.allclose(fit.ellipsoid.semi_axes, 2e-3)
    assert np.allclose(fit.ellipsoid.center, 1.0)


def test_mvee_iteration_bound_still_contains(rng):
    pts = rng.normal(size=(300, 3))
    fit = fit_mvee(pts, tol=1e-12, max_iter=3)
    assert not fit.converged and fit.iterations == 3
    assert fit.ellipsoid.contains(pts, tol=1e-9).all()


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((0, 3)), "at least one point"),
        (np.zeros((4, 2)), "shape"),
        (np.array([[0.0, np.nan, 0.0]]), "finite"),
        (np.array([[0.0, np.inf, 0.0]]), "finite"),
    ],
)
def test_mvee_bad_input(points, message):
    with pytest.raises(ValueError, match=message):
        fit_mvee(points)


def test_the_fit_on_hull_vertices_is_the_fit_on_every_point(monkeypatch, rng):
    """The iteration sees only the convex hull's vertices; the ellipsoid is the one of all points."""
    import edge_runtime.shield.mvee as mvee

    pts = rng.normal(size=(3000, 3)) * [0.04, 0.02, 0.01] + [0.3, 0.0, 0.1]
    on_hull = mvee.fit_mvee(pts).ellipsoid
    monkeypatch.setattr(mvee, "HULL_FROM", 10**9)
    on_all = mvee.fit_mvee(pts).ellipsoid
    assert np.allclose(on_hull.center, on_all.center, atol=1e-4)
    assert on_hull.volume == pytest.approx(on_all.volume, rel=1e-3)
    assert np.all(on_hull.contains(pts, tol=1e-9))  # every point, not only the hull's
