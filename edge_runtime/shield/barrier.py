"""Rotating supporting-hyperplane barrier between a guarded ellipsoid B and a hazard O.

Conventions (pinned by tests/test_barrier.py):
- z is a unit vector in B's world-aligned normalized coordinates: y = p_B + A_B z lies on
  B's surface, and the tangent plane there has normal a = A_B^-1 z (pointing away from B).
- h = ((p_O - p_B)^T a - |A_O a| - 1) / |a| is the signed distance from that plane to O,
  positive when O lies entirely on the far side. Its maximum over z is the distance
  between the two ellipsoids when they are apart.
- Derivatives are world frame. The twist of B is [v; w]: v the linear velocity of B's
  center, w B's angular velocity (dR/dt = [w]x R). z is held in world coordinates, so
  rotating B turns A_B under a fixed z; z changes only through its own rate zdot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BarrierCoefficients:
    """h and its partial derivatives for P pairs (a single pair has P = 1 squeezed away).

    `twist` is [dh/dp_B, dh/dw_B] (6,), `z_rate` is dh/dz (3,), `hazard_position` is dh/dp_O.
    """

    h: np.ndarray | float
    twist: np.ndarray
    z_rate: np.ndarray
    hazard_position: np.ndarray


_NEXT = np.array([1, 2, 0])
_PREV = np.array([2, 0, 1])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (P, 3) arrays (np.cross costs ~15 us per call here)."""
    return a[:, _NEXT] * b[:, _PREV] - a[:, _PREV] * b[:, _NEXT]


def separation_barriers(
    centers: np.ndarray,
    inv_shapes: np.ndarray,
    hazard_centers: np.ndarray,
    hazard_shapes: np.ndarray,
    z: np.ndarray,
) -> BarrierCoefficients:
    """Evaluate h and its derivatives for P pairs at once.

    centers (P, 3) and inv_shapes (P, 3, 3) = A_B^-1 of the guarded ellipsoids, world frame;
    hazard_centers (P, 3) and hazard_shapes (P, 3, 3) = A_O; z (P, 3) unit vectors.
    """
    a = np.matvec(inv_shapes, z)
    norm_a = np.sqrt(np.vecdot(a, a))
    ao_a = np.matvec(hazard_shapes, a)
    norm_ao_a = np.sqrt(np.vecdot(ao_a, ao_a))
    d = hazard_centers - centers
    num = np.vecdot(d, a) - norm_ao_a - 1.0
    h = num / norm_a
    # dh/da, then the chain rule through a = A_B^-1 z (A_B symmetric) and through the
    # rotation of A_B: d(A^-1)/dt = [w]x A^-1 - A^-1 [w]x gives dh/dw = a x g + (dh/dz) x z.
    support = np.matvec(hazard_shapes, ao_a) / norm_ao_a[:, None]
    grad_a = (d - support) / norm_a[:, None] - (num / norm_a**3)[:, None] * a
    dh_dz = np.matvec(inv_shapes, grad_a)
    unit = a / norm_a[:, None]
    twist = np.empty((a.shape[0], 6))
    twist[:, :3] = -unit
    twist[:, 3:] = _cross(a, grad_a) + _cross(dh_dz, z)
    return BarrierCoefficients(h, twist, dh_dz, unit)


def separation_barrier(
    center: np.ndarray,
    inv_shape: np.ndarray,
    hazard_center: np.ndarray,
    hazard_shape: np.ndarray,
    z: np.ndarray,
) -> BarrierCoefficients:
    """One pair: `inv_shape` is A_B^-1 and `hazard_shape` is A_O, both world frame."""
    c = separation_barriers(
        np.asarray(center, dtype=float)[None],
        np.asarray(inv_shape, dtype=float)[None],
        np.asarray(hazard_center, dtype=float)[None],
        np.asarray(hazard_shape, dtype=float)[None],
        np.asarray(z, dtype=float)[None],
    )
    return BarrierCoefficients(float(np.asarray(c.h)[0]), c.twist[0], c.z_rate[0], c.hazard_position[0])


def max_separation(
    center: np.ndarray,
    shape: np.ndarray,
    hazard_center: np.ndarray,
    hazard_shape: np.ndarray,
    z0: np.ndarray | None = None,
    iterations: int = 200,
    step: float = 0.5,
) -> tuple[float, np.ndarray]:
    """Projected gradient ascent of h over the unit sphere of z; returns (h*, z*).

    Used at reset to start every z at (near) the best separating plane, and in tests.
    """
    inv_shape = np.linalg.inv(shape)
    if z0 is None:
        z0 = shape @ (hazard_center - center)
    z = np.asarray(z0, dtype=float)
    nz = np.linalg.norm(z)
    z = z / nz if nz > 0 else np.array([1.0, 0.0, 0.0])
    cur = separation_barrier(center, inv_shape, hazard_center, hazard_shape, z)
    for _ in range(iterations):
        g = cur.z_rate - (cur.z_rate @ z) * z
        gn = float(np.linalg.norm(g))
        if gn < 1e-12 or step < 1e-10:
            break
        trial = z + (step / gn) * g
        trial /= np.linalg.norm(trial)
        nxt = separation_barrier(center, inv_shape, hazard_center, hazard_shape, trial)
        if nxt.h > cur.h:
            z, cur = trial, nxt
            step = min(step * 1.5, 1.0)
        else:
            step *= 0.5
    return float(cur.h), z
