"""The chunk pass: correct a whole action chunk before it runs, not only its next command.

The per-step barrier sees one command at a time, so it stops the arm in front of a hazard. The
chunk pass looks at the chunk's waypoints q_1..q_T (joint targets, one per control step) against
the hazard's predicted motion (the estimate moved along its velocity and its uncertainty radius
grown with time, `HazardEstimate.at`). Where a waypoint would bring a guard's barrier below its
margin, it solves one QP over all waypoints for the smallest smooth correction:

    min_d  sum_t |d_t|^2 + smoothness * sum_t |d_t - d_(t-1)|^2          (d_0 = 0 at the measured q)
    s.t.   h_tk + g_tk . d_t >= m_t + buffer    rows at risk: h_tk - m_t < activation
           |(q_t + d_t) - (q_(t-1) + d_(t-1))| <= step   (the shield's command box times dt)
           joint limits

h_tk is the separating-plane barrier of guard k at waypoint t, with its plane at the best
separating plane (found by batched projected ascent on z), and g_tk = dh/dq there (by the
envelope theorem, the partial derivative at the optimal z). The rows are linearized, so the pass
re-linearizes at the corrected waypoints and solves again (`sqp_iterations`). The smoothness term
spreads a correction over the neighbouring waypoints, so that the path keeps its shape and slides
around the hazard instead of piling up in front of it.

Limits: linearized rows can miss a constraint between waypoints and around strongly curved
separations; the pass sees only the estimate it was given. The per-step shield stays on and
certifies every command that is sent; the chunk pass only makes that certificate's job easier.
It runs where the chunk is computed (the policy worker), on its own kinematics, never in the step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from .barrier import separation_barriers
from .shield import Shield, ShieldConfig

_INF = 1e30


@dataclass(frozen=True)
class ChunkPassConfig:
    buffer: float = 0.005  # m: corrected waypoints keep this far above the margin
    activation: float = 0.05  # m: rows farther than this above their margin are left out
    smoothness: float = 4.0  # weight of the change of correction between waypoints
    sqp_iterations: int = 3
    plane_iterations: int = 30


@dataclass(slots=True)
class ChunkPassResult:
    """What the pass did to one chunk (status: clear, corrected, unresolved, solver_error)."""

    targets: np.ndarray
    status: str
    changed: bool
    min_margin_before: float  # min over waypoints and guards of h - margin (m), as planned
    min_margin_after: float  # the same after the correction (nonlinear, re-evaluated)
    rows: int
    ms: float


class ChunkPass:
    """Corrects joint-target chunks of one arm against one hazard estimate."""

    def __init__(self, shield_config: ShieldConfig, config: ChunkPassConfig | None = None) -> None:
        # Its own model and data: it runs in the policy worker while the step runs in the loop.
        self.shield = Shield.for_so101(replace(shield_config, step="numpy"))
        self.config = config or ChunkPassConfig()
        kin = self.shield.kin
        self.n, self.dt = kin.n, shield_config.dt
        self.lower, self.upper = kin.lower.copy(), kin.upper.copy()
        limit = shield_config.command_limit
        self.step = np.full(self.n, np.inf if limit is None else limit * self.dt)
        self.margin = shield_config.margin
        self._inv_axes = np.array([1.0 / g.local.semi_axes for g in self.shield.guards])
        self.k = len(self.shield.guards)

    # -- geometry --------------------------------------------------------------------------

    def _best_planes(self, pos, inv, hz_c, hz_s, z):
        """Projected ascent of h over z for every pair at once (warm-started)."""
        step = np.full(len(z), 0.5)
        cur = separation_barriers(pos, inv, hz_c, hz_s, z)
        for _ in range(self.config.plane_iterations):
            g = cur.z_rate - np.vecdot(cur.z_rate, z)[:, None] * z
            gn = np.sqrt(np.vecdot(g, g))
            moving = gn > 1e-12
            if not moving.any():
                break
            trial = z + (step / np.where(moving, gn, 1.0))[:, None] * g
            trial /= np.sqrt(np.vecdot(trial, trial))[:, None]
            nxt = separation_barriers(pos, inv, hz_c, hz_s, trial)
            better = moving & (nxt.h > cur.h)
            z = np.where(better[:, None], trial, z)
            step = np.where(better, np.minimum(step * 1.5, 1.0), step * 0.5)
            cur = separation_barriers(pos, inv, hz_c, hz_s, z)
        return cur, z

    def evaluate(self, waypoints: np.ndarray, hazards: list, z0: np.ndarray | None = None):
        """h (T, K), dh/dq (T, K, n) and the planes (T*K, 3) at each waypoint against its hazard."""
        t_n, k = len(waypoints), self.k
        pos = np.empty((t_n, k, 3))
        rot = np.empty((t_n, k, 3, 3))
        jac = np.empty((t_n, k, 6, self.n))
        for t, q in enumerate(waypoints):
            pos[t], rot[t], jac[t] = self.shield.guard_kinematics(q)
        inv = (rot * self._inv_axes[None, :, None, :]) @ rot.swapaxes(-1, -2)
        hz_c = np.repeat(np.array([h.center for h in hazards]), k, axis=0)
        hz_s = np.repeat(np.array([h.shape_matrix for h in hazards]), k, axis=0)
        pos, inv, jac = pos.reshape(-1, 3), inv.reshape(-1, 3, 3), jac.reshape(-1, 6, self.n)
        if z0 is None:
            z0 = np.matvec(np.linalg.inv(inv), hz_c - pos)
            z0 /= np.maximum(np.sqrt(np.vecdot(z0, z0)), 1e-12)[:, None]
        c, z = self._best_planes(pos, inv, hz_c, hz_s, z0)
        grad = np.vecmat(c.twist, jac)
        return c.h.reshape(t_n, k), grad.reshape(t_n, k, self.n), z

    # -- the pass --------------------------------------------------------------------------

    def correct(self, q0: np.ndarray, targets: np.ndarray, estimate) -> ChunkPassResult:
        """The chunk `targets` (T, n), planned from the measured `q0`, against `estimate` (a
        HazardEstimate at the time of q0); waypoint t is predicted t control periods ahead."""
        t0 = time.perf_counter()
        cfg = self.config
        x = np.array(targets, dtype=float)
        t_n = len(x)
        predicted = [estimate.at(t * self.dt, extrapolate=True) for t in range(t_n)]
        hazards = [p.ellipsoid for p in predicted]
        margins = np.array([self.margin + p.radius for p in predicted])
        h, grad, z = self.evaluate(x, hazards)
        slack = h - margins[:, None]
        before = float(slack.min())
        if before >= 0.0:
            return ChunkPassResult(x, "clear", False, before, before, 0, (time.perf_counter() - t0) * 1e3)
        status, rows = "unresolved", 0
        for _ in range(cfg.sqp_iterations):
            d, rows, ok = self._solve(np.asarray(q0, dtype=float), x, slack, grad, margins, h)
            if not ok:
                status = "solver_error"
                break
            x = x + d
            h, grad, z = self.evaluate(x, hazards, z)
            slack = h - margins[:, None]
            if slack.min() >= -1e-4:
                status = "corrected"
                break
        after = float(slack.min())
        return ChunkPassResult(
            x, status, bool(np.any(x != targets)), before, after, rows, (time.perf_counter() - t0) * 1e3
        )

    def _solve(self, q0, x, slack, grad, margins, h):
        import daqp

        cfg = self.config
        t_n, n = x.shape
        big_n = t_n * n
        # cost: |d|^2 + smoothness |D d|^2, D the first difference with d_0 = 0 before the chunk
        diff = np.eye(big_n) - np.eye(big_n, k=-n)
        hess = np.eye(big_n) + cfg.smoothness * diff.T @ diff
        # box: joint limits and, for the first waypoint, the step from the measured q
        lo = (self.lower[None] - x).ravel()
        hi = (self.upper[None] - x).ravel()
        d0 = x[0] - q0
        lo[:n] = np.maximum(lo[:n], np.minimum(-self.step - d0, 0.0))
        hi[:n] = np.minimum(hi[:n], np.maximum(self.step - d0, 0.0))
        lo, hi = np.minimum(lo, 0.0), np.maximum(hi, 0.0)  # the uncorrected chunk stays admissible
        rows_a, rows_lo, rows_hi = [], [], []
        for t, k in zip(*np.nonzero(slack < cfg.activation), strict=True):
            a = np.zeros(big_n)
            a[t * n : (t + 1) * n] = grad[t, k]
            rows_a.append(a)
            rows_lo.append(margins[t] + cfg.buffer - h[t, k])
            rows_hi.append(_INF)
        for t in range(1, t_n):
            dx = x[t] - x[t - 1]
            for j in range(n):
                a = np.zeros(big_n)
                a[t * n + j], a[(t - 1) * n + j] = 1.0, -1.0
                rows_a.append(a)
                rows_lo.append(min(-self.step[j] - dx[j], 0.0))
                rows_hi.append(max(self.step[j] - dx[j], 0.0))
        a_mat = np.array(rows_a)
        upper = np.concatenate([hi, np.minimum(rows_hi, _INF)])
        lower = np.concatenate([lo, np.maximum(rows_lo, -_INF)])
        upper, lower = np.where(np.isfinite(upper), upper, _INF), np.where(np.isfinite(lower), lower, -_INF)
        sense = np.zeros(len(upper), dtype=np.int32)
        sol, _, flag, _ = daqp.solve(hess, np.zeros(big_n), a_mat, upper, lower, sense)
        if int(flag) not in (1, 2):
            return np.zeros_like(x), len(rows_a), False
        return np.asarray(sol).reshape(t_n, n), len(rows_a), True
