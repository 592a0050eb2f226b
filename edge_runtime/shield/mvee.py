"""Minimum-volume enclosing ellipsoid (MVEE) of a point set.

Khachiyan's first-order method with Todd-Yildirim away steps, run in the affine hull of
the points, so planar, collinear and duplicate inputs fit without a singular matrix: the
missing directions get `min_semi_axis`. The result is scaled so that every input point is
contained exactly, whatever the tolerance at which the iteration stopped. The iteration runs on
the vertices of the points' convex hull only: the smallest ellipsoid around a set is the smallest
around its hull, and a depth fit's thousands of points have a few dozen hull vertices (each
iteration costs a pass over its points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .ellipsoid import Ellipsoid, proper_rotation

HULL_FROM = 64  # below this many points the iteration is cheap as it is


@dataclass(frozen=True)
class MVEEFit:
    ellipsoid: Ellipsoid
    iterations: int
    converged: bool
    rank: int
    n_points: int


def _khachiyan(points: np.ndarray, tol: float, max_iter: int) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Return (center, shape M) with (y-c)^T M (y-c) <= ~1, iterations, converged."""
    m, d = points.shape
    lifted = np.vstack([points.T, np.ones(m)])  # (d+1, m)
    u = np.full(m, 1.0 / m)
    converged = False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        x = (lifted * u) @ lifted.T
        dist = np.einsum("ij,ji->i", lifted.T, np.linalg.solve(x, lifted))
        j = int(np.argmax(dist))
        support = u > 0
        k = int(np.flatnonzero(support)[np.argmin(dist[support])])
        eps_plus = dist[j] / (d + 1) - 1.0
        eps_minus = 1.0 - dist[k] / (d + 1)
        if eps_plus <= tol and eps_minus <= tol:
            converged = True
            break
        if eps_plus >= eps_minus:
            step = (dist[j] - d - 1.0) / ((d + 1.0) * (dist[j] - 1.0))
            u *= 1.0 - step
            u[j] += step
        else:
            step = (dist[k] - d - 1.0) / ((d + 1.0) * (dist[k] - 1.0))
            step = max(step, -u[k] / (1.0 - u[k]))
            u *= 1.0 - step
            u[k] += step
            u[u < 0] = 0.0
    center = points.T @ u
    cov = (points.T * u) @ points - np.outer(center, center)
    shape = np.linalg.inv(cov) / d
    return center, shape, it, converged


def _hull_vertices(coords: np.ndarray) -> np.ndarray:
    """The points on the convex hull of `coords` (full rank in its own dimension), or all of them
    where there are few or qhull cannot tell (points all but flat)."""
    if coords.shape[0] < HULL_FROM:
        return coords
    try:
        return coords[ConvexHull(coords).vertices]
    except (QhullError, ValueError):
        return coords


def fit_mvee(
    points,
    tol: float = 1e-6,
    max_iter: int = 5000,
    min_semi_axis: float = 1e-4,
) -> MVEEFit:
    """Fit the minimum-volume ellipsoid enclosing `points` (N x 3, metres)."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"MVEE points must have shape (N, 3), got {pts.shape}")
    if pts.shape[0] == 0:
        raise ValueError("MVEE needs at least one point, got none")
    if not np.all(np.isfinite(pts)):
        raise ValueError("MVEE points must be finite (found NaN or inf)")
    if tol <= 0 or max_iter < 1 or min_semi_axis <= 0:
        raise ValueError("MVEE tol, max_iter and min_semi_axis must be positive")
    unique = np.unique(pts, axis=0)
    mean = unique.mean(axis=0)
    centered = unique - mean
    # thin unless there are fewer points than dimensions: a full U would be N x N
    _, sing, vt = np.linalg.svd(centered, full_matrices=centered.shape[0] < 3)
    scale = max(float(sing[0]) if sing.size else 0.0, 1e-12)
    rank = int(np.sum(sing > max(1e-9 * scale, 1e-12)))
    basis = vt.T  # columns: principal directions, the first `rank` span the affine hull
    if rank == 0:
        ell = Ellipsoid(mean, np.eye(3), np.full(3, min_semi_axis))
        return MVEEFit(ell, 0, True, 0, pts.shape[0])

    coords = centered @ basis[:, :rank]
    if rank == 1:
        lo, hi = coords[:, 0].min(), coords[:, 0].max()
        c_low = np.array([(lo + hi) / 2.0])
        axes_low = np.array([(hi - lo) / 2.0])
        rot_low = np.eye(1)
        iterations, converged = 0, True
    else:
        c_low, shape, iterations, converged = _khachiyan(_hull_vertices(coords), tol, max_iter)
        # Exact containment: scale by the largest normalized distance of any point.
        diff = coords - c_low
        worst = float(np.max(np.einsum("ij,jk,ik->i", diff, shape, diff)))
        shape = shape / max(worst, 1e-300)
        evals, rot_low = np.linalg.eigh(shape)
        axes_low = 1.0 / np.sqrt(evals)

    center = mean + basis[:, :rank] @ c_low
    axes = np.full(3, min_semi_axis)
    axes[:rank] = np.maximum(axes_low, min_semi_axis)
    rotation = np.zeros((3, 3))
    rotation[:, :rank] = basis[:, :rank] @ rot_low
    rotation[:, rank:] = basis[:, rank:]
    ell = Ellipsoid(center, proper_rotation(rotation), axes)
    return MVEEFit(ell, iterations, converged, rank, pts.shape[0])
