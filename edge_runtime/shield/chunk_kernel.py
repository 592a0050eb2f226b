"""The chunk pass's geometry compiled: every waypoint's guard frames, best separating planes and
barrier gradients in one call.

The arithmetic is `ChunkPass`'s numpy reference (`ChunkPass.evaluate_numpy`: guard kinematics,
then projected ascent of h over each plane's unit vector z, then dh/dq = twist . Jacobian), and
the per-pair pieces are the shield step's own (`step_kernel.guard_frames`, `pair_barrier`,
`joint_gradient`). What
changes is the cost: numpy spends most of the pass creating small arrays in the plane search, where
this loops over 3-vectors in registers, stops each pair's search on its own, and evaluates each
trial plane once.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .step_kernel import guard_frames, joint_gradient, pair_barrier


@njit(cache=True, nogil=True)
def _initial_plane(s, d0, d1, d2):
    """z along A_B d (s = A_B^-1, inverted by cofactors): the plane facing the hazard's centre."""
    c00 = s[1, 1] * s[2, 2] - s[1, 2] * s[2, 1]
    c01 = s[0, 2] * s[2, 1] - s[0, 1] * s[2, 2]
    c02 = s[0, 1] * s[1, 2] - s[0, 2] * s[1, 1]
    c10 = s[1, 2] * s[2, 0] - s[1, 0] * s[2, 2]
    c11 = s[0, 0] * s[2, 2] - s[0, 2] * s[2, 0]
    c12 = s[0, 2] * s[1, 0] - s[0, 0] * s[1, 2]
    c20 = s[1, 0] * s[2, 1] - s[1, 1] * s[2, 0]
    c21 = s[0, 1] * s[2, 0] - s[0, 0] * s[2, 1]
    c22 = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
    z0 = c00 * d0 + c01 * d1 + c02 * d2  # the determinant (> 0) drops out in the normalization
    z1 = c10 * d0 + c11 * d1 + c12 * d2
    z2 = c20 * d0 + c21 * d1 + c22 * d2
    norm = np.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
    if not norm > 1e-12:  # the centres coincide: any plane starts the search
        return 1.0, 0.0, 0.0
    return z0 / norm, z1 / norm, z2 / norm


@njit(cache=True, nogil=True)
def chunk_barriers(
    xpos, xmat, xanchor, xaxis, guard_body, jac_map, guard_geom, hz_center, hz_shape, z, warm, iterations,
    h, grad, tmp, pos, inv_shape, jac,
):  # fmt: skip
    """Waypoint t's MuJoCo frames are xpos[t], xmat[t], xanchor[t], xaxis[t]; its hazard is
    hz_center[t], hz_shape[t] (A_O). z (T*K, 3) is the planes, read as the start when `warm`,
    written back at the optimum. Writes h (T, K) and grad (T, K, n) = dh/dq at the optimal plane
    (the envelope theorem: z's own change does not enter). tmp, pos, inv_shape, jac: scratch."""
    n_t = xpos.shape[0]
    n_guards = guard_body.shape[0]
    for t in range(n_t):
        guard_frames(
            xpos[t], xmat[t], xanchor[t], xaxis[t], guard_body, jac_map, guard_geom, tmp, pos, inv_shape, jac
        )
        e = hz_shape[t]
        for k in range(n_guards):
            p = t * n_guards + k
            s = inv_shape[k]
            d0 = hz_center[t, 0] - pos[k, 0]
            d1 = hz_center[t, 1] - pos[k, 1]
            d2 = hz_center[t, 2] - pos[k, 2]
            if warm:
                z0, z1, z2 = z[p, 0], z[p, 1], z[p, 2]
            else:
                z0, z1, z2 = _initial_plane(s, d0, d1, d2)
            r, z0, z1, z2 = _best_plane(s, e, d0, d1, d2, z0, z1, z2, iterations)
            h_c, norm_a, a0, a1, a2, g0, g1, g2, w0, w1, w2 = r
            joint_gradient(norm_a, a0, a1, a2, g0, g1, g2, w0, w1, w2, z0, z1, z2, jac[k], grad[t, k])
            h[t, k] = h_c
            z[p, 0], z[p, 1], z[p, 2] = z0, z1, z2


@njit(cache=True, nogil=True)
def _best_plane(s, e, d0, d1, d2, z0, z1, z2, iterations, level=np.inf):
    """Projected ascent of the pair's barrier over the plane normal z from (z0, z1, z2): the
    barrier terms at the best plane found, and that plane. It stops early at a plane whose h
    reaches `level` (the ascent never lowers h, so a proof of h >= level needs no more)."""
    best = pair_barrier(s, e, d0, d1, d2, z0, z1, z2)
    step = 0.5
    for _ in range(iterations):
        if best[0] >= level:
            break
        w0, w1, w2 = best[8], best[9], best[10]
        radial = w0 * z0 + w1 * z1 + w2 * z2
        u0, u1, u2 = w0 - radial * z0, w1 - radial * z1, w2 - radial * z2
        un = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        if un <= 1e-12:
            break
        y0, y1, y2 = z0 + step / un * u0, z1 + step / un * u1, z2 + step / un * u2
        yn = np.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        y0, y1, y2 = y0 / yn, y1 / yn, y2 / yn
        r = pair_barrier(s, e, d0, d1, d2, y0, y1, y2)
        if r[0] > best[0]:
            z0, z1, z2 = y0, y1, y2
            best = r
            step = min(step * 1.5, 1.0)
        else:
            step *= 0.5
    return best, z0, z1, z2


@njit(cache=True, nogil=True)
def pose_barriers(
    xpos, xmat, xanchor, xaxis, guard_body, jac_map, guard_geom, hz_center, hz_shape, iterations,
    h, tmp, pos, inv_shape, jac,
):  # fmt: skip
    """One pose (MuJoCo frames xpos, xmat, xanchor, xaxis) against R hazard rows (hz_center[r],
    hz_shape[r]): h[r, k] at each pair's best plane, searched from its initial plane as
    `chunk_barriers` does (the same numbers), with the guard frames computed once and no
    gradients: the planner's validity check."""
    guard_frames(xpos, xmat, xanchor, xaxis, guard_body, jac_map, guard_geom, tmp, pos, inv_shape, jac)
    n_guards = guard_body.shape[0]
    for r in range(hz_center.shape[0]):
        e = hz_shape[r]
        for k in range(n_guards):
            s = inv_shape[k]
            d0 = hz_center[r, 0] - pos[k, 0]
            d1 = hz_center[r, 1] - pos[k, 1]
            d2 = hz_center[r, 2] - pos[k, 2]
            z0, z1, z2 = _initial_plane(s, d0, d1, d2)
            best, _, _, _ = _best_plane(s, e, d0, d1, d2, z0, z1, z2, iterations)
            h[r, k] = best[0]


@njit(cache=True, nogil=True)
def pose_clear(
    xpos, xmat, xanchor, xaxis, guard_body, jac_map, guard_geom, hz_center, hz_shape, margins, floor,
    iterations, tmp, pos, inv_shape, jac,
):  # fmt: skip
    """Whether every pair of `pose_barriers` has h - margins[r] >= floor: the same answer as
    min(pose_barriers - margins) >= floor, from as few trial planes as prove it (most pairs are
    far apart and pass at their first plane). The planner's validity check."""
    guard_frames(xpos, xmat, xanchor, xaxis, guard_body, jac_map, guard_geom, tmp, pos, inv_shape, jac)
    n_guards = guard_body.shape[0]
    for r in range(hz_center.shape[0]):
        e = hz_shape[r]
        level = margins[r] + floor
        for k in range(n_guards):
            s = inv_shape[k]
            d0 = hz_center[r, 0] - pos[k, 0]
            d1 = hz_center[r, 1] - pos[k, 1]
            d2 = hz_center[r, 2] - pos[k, 2]
            z0, z1, z2 = _initial_plane(s, d0, d1, d2)
            best, _, _, _ = _best_plane(s, e, d0, d1, d2, z0, z1, z2, iterations, level)
            if best[0] < level:
                return False
    return True
