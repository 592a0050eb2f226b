"""The shield step compiled: input checks, guard poses, Jacobians, rows and QP data in one pass.

The arithmetic is the numpy path's (`Shield.assemble`: `ArmKinematics.points`, then
`separation_barriers`, then the row build), which stays as the reference that tests compare this
against. What changes is the cost: on 3-vectors, numpy spends most of a step creating arrays, so
these kernels (numba, compiled once and cached on disk) write into buffers the shield owns and
create nothing per step.

- Jacobians come from the joints' world anchors and axes (`MjData.xanchor`, `xaxis`, which
  `mj_kinematics` fills): column i of a guard's Jacobian is [a_i x (p - anchor_i); a_i] for a hinge
  on the guard's chain, [a_i; 0] for a slide. `mj_comPos` and `mj_jac` are not needed.
- Screening: when the nominal (u clipped to its box, every z at its nominal rate) already meets
  every row, it is the QP's unique optimum (no row active, the box separable), so the solver is not
  called. Otherwise DAQP solves, and `accept_solution` checks its answer as the program would.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# What `prepare_step` found: where the step goes next.
SCREENED = 0  # the nominal meets every row: it is the solution, finished in the kernel
NEEDS_SOLVE = 1  # rows are loaded; call the solver, then accept_solution
INVALID_INPUT = 2  # a joint, nominal or per-hazard input was non-finite or out of range
NON_FINITE = 3  # the rows came out non-finite (a degenerate state): hold and reset z

_BOX_CHECK = 1e-6  # the program's feasibility tolerance

# Every call of a compiled function pays for each argument it unboxes, so the inputs travel packed.
# params (8,): dt, max joint (rad), max command, max hazard speed, max hazard margin, alpha, z gain,
#   the configured margin. mode (4,): from a joint target, narrow to bounds, use the hazard
#   velocity, a velocity was given (to check). hazards (H, 16): centre, shape matrix (row-major),
#   velocity, uncertainty margin. guard_geom (K, 12): body-frame centre, body-frame inverse shape.
# jac_map (K, n): 0 where joint i does not move guard k, else +-(joint id + 1) (minus: a slide).
# out: u_nom (n) | command (n) | h (P) | corrected (1); active (P) is a bool array of its own.
# scratch: guard positions (K*3) | inverse shapes (K*9) | Jacobians (K*6*n) | 3x3 (9) | x (n_x).
PARAMS = ("dt", "max_joint", "max_command", "max_speed", "max_margin", "alpha", "z_gain", "margin")
HAZARD_WIDTH = 16
GUARD_WIDTH = 12


def out_size(n: int, n_rows: int) -> int:
    return 2 * n + n_rows + 1


def scratch_size(n: int, n_guards: int, n_x: int) -> int:
    return n_guards * (3 + 9 + 6 * n) + 9 + n_x


@njit(cache=True, nogil=True)
def _in_range(values: np.ndarray, bound: float) -> bool:
    for v in values.flat:
        if not abs(v) < bound:  # NaN fails too
            return False
    return True


@njit(cache=True, nogil=True)
def guard_frames(
    xpos, xmat, xanchor, xaxis, guard_body, jac_map, guard_geom, tmp, pos, inv_shape, jac
) -> None:
    """Every guard's world centre (K, 3), inverse shape R L R^T (K, 3, 3) and Jacobian (K, 6, n)
    from MuJoCo's body poses and joint anchors and axes (after `mj_kinematics`)."""
    n = jac.shape[2]
    for k in range(guard_body.shape[0]):
        b = guard_body[k]
        for r in range(3):
            acc = xpos[b, r]
            for c in range(3):
                acc += xmat[b, 3 * r + c] * guard_geom[k, c]
            pos[k, r] = acc
        for r in range(3):
            for c in range(3):
                acc = 0.0
                for m in range(3):
                    acc += xmat[b, 3 * r + m] * guard_geom[k, 3 + 3 * m + c]
                tmp[r, c] = acc
        for r in range(3):
            for c in range(3):
                acc = 0.0
                for m in range(3):
                    acc += tmp[r, m] * xmat[b, 3 * c + m]
                inv_shape[k, r, c] = acc
        for i in range(n):
            code = jac_map[k, i]
            if code == 0:
                continue  # stays zero: the joint does not move this guard
            j = abs(code) - 1
            ax0, ax1, ax2 = xaxis[j, 0], xaxis[j, 1], xaxis[j, 2]
            if code < 0:  # slide
                jac[k, 0, i], jac[k, 1, i], jac[k, 2, i] = ax0, ax1, ax2
                jac[k, 3, i], jac[k, 4, i], jac[k, 5, i] = 0.0, 0.0, 0.0
            else:
                r0 = pos[k, 0] - xanchor[j, 0]
                r1 = pos[k, 1] - xanchor[j, 1]
                r2 = pos[k, 2] - xanchor[j, 2]
                jac[k, 0, i] = ax1 * r2 - ax2 * r1
                jac[k, 1, i] = ax2 * r0 - ax0 * r2
                jac[k, 2, i] = ax0 * r1 - ax1 * r0
                jac[k, 3, i], jac[k, 4, i], jac[k, 5, i] = ax0, ax1, ax2


@njit(cache=True, nogil=True)
def pair_barrier(s, e, d0, d1, d2, z0, z1, z2):
    """One guard-hazard pair's separation barrier (`barrier.separation_barriers`): s = A_B^-1,
    e = A_O, d = hazard centre - guard centre, z the plane's unit vector. Returns h, |a|, a = s z,
    dh/da and dh/dz (w)."""
    a0 = s[0, 0] * z0 + s[0, 1] * z1 + s[0, 2] * z2
    a1 = s[1, 0] * z0 + s[1, 1] * z1 + s[1, 2] * z2
    a2 = s[2, 0] * z0 + s[2, 1] * z1 + s[2, 2] * z2
    norm_a = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    b0 = e[0, 0] * a0 + e[0, 1] * a1 + e[0, 2] * a2
    b1 = e[1, 0] * a0 + e[1, 1] * a1 + e[1, 2] * a2
    b2 = e[2, 0] * a0 + e[2, 1] * a1 + e[2, 2] * a2
    norm_b = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    num = d0 * a0 + d1 * a1 + d2 * a2 - norm_b - 1.0
    h = num / norm_a
    scale = num / norm_a**3
    g0 = (d0 - (e[0, 0] * b0 + e[0, 1] * b1 + e[0, 2] * b2) / norm_b) / norm_a - scale * a0
    g1 = (d1 - (e[1, 0] * b0 + e[1, 1] * b1 + e[1, 2] * b2) / norm_b) / norm_a - scale * a1
    g2 = (d2 - (e[2, 0] * b0 + e[2, 1] * b1 + e[2, 2] * b2) / norm_b) / norm_a - scale * a2
    w0 = s[0, 0] * g0 + s[0, 1] * g1 + s[0, 2] * g2
    w1 = s[1, 0] * g0 + s[1, 1] * g1 + s[1, 2] * g2
    w2 = s[2, 0] * g0 + s[2, 1] * g1 + s[2, 2] * g2
    return h, norm_a, a0, a1, a2, g0, g1, g2, w0, w1, w2


@njit(cache=True, nogil=True)
def joint_gradient(norm_a, a0, a1, a2, g0, g1, g2, w0, w1, w2, z0, z1, z2, jg, out) -> None:
    """dh/dq into out[:n] from `pair_barrier`'s terms at plane z and the guard's Jacobian jg
    (6, n): the twist [dh/dp_B; dh/dw_B] (barrier.separation_barriers) times jg."""
    t0, t1, t2 = -a0 / norm_a, -a1 / norm_a, -a2 / norm_a  # dh/dp_B
    t3 = (a1 * g2 - a2 * g1) + (w1 * z2 - w2 * z1)  # dh/dw_B
    t4 = (a2 * g0 - a0 * g2) + (w2 * z0 - w0 * z2)
    t5 = (a0 * g1 - a1 * g0) + (w0 * z1 - w1 * z0)
    for i in range(jg.shape[1]):
        out[i] = t0 * jg[0, i] + t1 * jg[1, i] + t2 * jg[2, i] + t3 * jg[3, i] + t4 * jg[4, i] + t5 * jg[5, i]


# A compiled kernel, exempt from the 80-line rule for functions: one call per control step, and
# every split would be a call numba does not inline across the buffers it shares.
@njit(cache=True, nogil=True)
def prepare_step(
    q, q_cmd, params, mode, bounds, hazards, xpos, xmat, xanchor, xaxis, guard_body, jac_map, guard_geom,
    box, hdiag, z, a_mat, lower, upper, target, f, zdot_nom, out, active, scratch,
):  # fmt: skip
    """Check the inputs, load the program's buffers and screen the nominal. Returns the step's
    code (SCREENED, NEEDS_SOLVE, INVALID_INPUT, NON_FINITE); on SCREENED, `out` holds the command
    and the row flags and z has been integrated one step."""
    n = q.shape[0]
    n_rows = z.shape[0]
    n_guards = guard_body.shape[0]
    n_x = target.shape[0]
    dt, max_joint, max_command, max_speed, max_margin = params[0], params[1], params[2], params[3], params[4]
    alpha, z_gain, margin = params[5], params[6], params[7]
    u_nom = out[:n]
    h = out[2 * n : 2 * n + n_rows]
    pos = scratch[: 3 * n_guards].reshape((n_guards, 3))
    at = 3 * n_guards
    inv_shape = scratch[at : at + 9 * n_guards].reshape((n_guards, 3, 3))
    at += 9 * n_guards
    jac = scratch[at : at + 6 * n * n_guards].reshape((n_guards, 6, n))
    at += 6 * n * n_guards
    tmp = scratch[at : at + 9].reshape((3, 3))
    x = scratch[at + 9 : at + 9 + n_x]

    if not _in_range(q, max_joint):
        return INVALID_INPUT
    for i in range(n):
        u_nom[i] = (q_cmd[i] - q[i]) / dt if mode[0] else q_cmd[i]
    if not _in_range(u_nom, max_command):
        return INVALID_INPUT
    for o in range(hazards.shape[0]):
        if mode[3] and not _in_range(hazards[o, 12:15], max_speed):
            return INVALID_INPUT
        if not abs(hazards[o, 15]) < max_margin:
            return INVALID_INPUT

    # The command box, narrowed to what the arm passes unchanged (BarrierProgram.narrow_command_box).
    narrow = mode[1] != 0 and _in_range(bounds, max_joint)
    if narrow:
        for i in range(n):
            if bounds[0, i] > bounds[1, i]:
                narrow = False
    for i in range(n):
        lo_i, hi_i = box[0, i], box[1, i]
        if narrow:
            a_lo = (bounds[0, i] - q[i]) / dt
            a_hi = (bounds[1, i] - q[i]) / dt
            new_lo, new_hi = max(lo_i, a_lo), min(hi_i, a_hi)
            if new_lo > new_hi:
                pick = min(max(min(max(0.0, lo_i), hi_i), a_lo), a_hi)
                new_lo = new_hi = pick
            lo_i, hi_i = new_lo, new_hi
        lower[i], upper[i] = lo_i, hi_i

    # Guards: world poses, inverse shape matrices R L R^T (L = the body-frame inverse shape) and
    # Jacobians (one row per guard x hazard; row p is guard p % K against hazard p // K).
    guard_frames(xpos, xmat, xanchor, xaxis, guard_body, jac_map, guard_geom, tmp, pos, inv_shape, jac)

    # Rows: the separation barrier and its derivatives (barrier.separation_barriers), then the
    # program's row (Shield.assemble): a_u = twist G, a_z = tangent dh/dz, bias = alpha (h - m) (+ v).
    finite = True
    for p in range(n_rows):
        g = p % n_guards
        o = p // n_guards
        s = inv_shape[g]
        e = hazards[o, 3:12].reshape((3, 3))
        z0, z1, z2 = z[p, 0], z[p, 1], z[p, 2]
        h_p, norm_a, a0, a1, a2, g0, g1, g2, w0, w1, w2 = pair_barrier(
            s, e, hazards[o, 0] - pos[g, 0], hazards[o, 1] - pos[g, 1], hazards[o, 2] - pos[g, 2], z0, z1, z2
        )
        joint_gradient(norm_a, a0, a1, a2, g0, g1, g2, w0, w1, w2, z0, z1, z2, jac[g], a_mat[p])
        bias = alpha * (h_p - (margin + max(0.0, hazards[o, 15])))  # hazard_input.row_margin, inlined
        if mode[2]:
            bias += (a0 * hazards[o, 12] + a1 * hazards[o, 13] + a2 * hazards[o, 14]) / norm_a
        radial = w0 * z0 + w1 * z1 + w2 * z2
        c = n + 3 * p
        a_mat[p, c] = w0 - radial * z0
        a_mat[p, c + 1] = w1 - radial * z1
        a_mat[p, c + 2] = w2 - radial * z2
        zdot_nom[p, 0] = z_gain * a_mat[p, c]
        zdot_nom[p, 1] = z_gain * a_mat[p, c + 1]
        zdot_nom[p, 2] = z_gain * a_mat[p, c + 2]
        lower[n + p] = -bias
        h[p] = h_p
        if not (np.isfinite(h_p) and np.isfinite(bias)):
            finite = False
    for i in range(n):
        target[i] = u_nom[i]
    for p in range(n_rows):
        for r in range(3):
            target[n + 3 * p + r] = zdot_nom[p, r]
    for i in range(n_x):
        f[i] = -hdiag[i] * target[i]
    for p in range(n_rows):
        for c in range(n_x):
            if not np.isfinite(a_mat[p, c]):
                finite = False
    if not finite:
        return NON_FINITE

    # Screening: the nominal, its command clipped to the box, meets every row -> it is the optimum.
    for i in range(n_x):
        x[i] = target[i]
    for i in range(n):
        x[i] = min(max(x[i], lower[i]), upper[i])
    for p in range(n_rows):
        row = 0.0
        for c in range(n_x):
            row += a_mat[p, c] * x[c]
        if row < lower[n + p]:
            return NEEDS_SOLVE
    accept_solution(x, a_mat, lower, upper, box, n, 1e-7, z, dt, zdot_nom, out, active)
    return SCREENED


@njit(cache=True, nogil=True)
def accept_solution(x, a_mat, lower, upper, box, n, active_tol, z, dt, zdot_out, out, active) -> int:
    """Check x as `BarrierProgram.solve` does (finite, in the box, on the right side of every row),
    then write the command and `corrected` into `out`, the row flags into `active`, restore the
    configured command `box` and move z one step on. Returns 1 when x was accepted, 0 when not
    (nothing written: the caller's failure policy still needs the step's box), -1 when accepted
    but z came out non-finite (reset it)."""
    n_rows = z.shape[0]
    for c in range(x.shape[0]):
        if not np.isfinite(x[c]):
            return 0
    for i in range(n):
        if not (x[i] >= lower[i] - _BOX_CHECK and x[i] <= upper[i] + _BOX_CHECK):
            return 0
    for p in range(n_rows):
        row = 0.0
        for c in range(x.shape[0]):
            row += a_mat[p, c] * x[c]
        lo = lower[n + p]
        if row < lo - _BOX_CHECK * (1.0 + abs(lo)):
            return 0
        active[p] = row - lo <= active_tol
    changed = 0.0
    for i in range(n):
        u = min(max(x[i], lower[i]), upper[i])  # inside the box exactly, not just within tolerance
        out[n + i] = u
        changed = max(changed, abs(u - out[i]))
    out[2 * n + n_rows] = 0.0 if changed <= 1e-6 else 1.0
    for i in range(n):
        lower[i], upper[i] = box[0, i], box[1, i]
    ok = 1
    for p in range(n_rows):
        zd0, zd1, zd2 = x[n + 3 * p], x[n + 3 * p + 1], x[n + 3 * p + 2]
        zdot_out[p, 0], zdot_out[p, 1], zdot_out[p, 2] = zd0, zd1, zd2
        radial = zd0 * z[p, 0] + zd1 * z[p, 1] + zd2 * z[p, 2]
        z[p, 0] += dt * (zd0 - radial * z[p, 0])
        z[p, 1] += dt * (zd1 - radial * z[p, 1])
        z[p, 2] += dt * (zd2 - radial * z[p, 2])
        norm = np.sqrt(z[p, 0] ** 2 + z[p, 1] ** 2 + z[p, 2] ** 2)
        z[p, 0] /= norm
        z[p, 1] /= norm
        z[p, 2] /= norm
        if not (np.isfinite(z[p, 0]) and np.isfinite(z[p, 1]) and np.isfinite(z[p, 2])):
            ok = -1
    return ok
