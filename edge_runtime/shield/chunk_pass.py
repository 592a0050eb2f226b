"""The chunk pass: correct a whole action chunk before it runs, not only its next command.

The per-step barrier sees one command at a time, so it stops the arm in front of a hazard. The
chunk pass looks at the chunk's waypoints q_1..q_T (joint targets, one per control step; q_t is
reached t periods after the measured q_0) against the hazard's predicted motion: the estimate's
centre moved along its velocity, its uncertainty radius grown with time (`PredictedHazard`, as
`HazardEstimate.at`). Where a waypoint would bring a guard's barrier below its margin, it solves
for the smallest smooth correction d of all waypoints at once:

    min_d  sum_t |d_t|^2 + smoothness * sum_t |d_t - d_(t-1)|^2          (d_0 = 0 at the measured q)
    s.t.   h_tk + g_tk . d_t >= m_t + buffer    rows at risk: h_tk - m_t < activation
           |(q_t + d_t) - (q_(t-1) + d_(t-1))| <= step   (the shield's command box times dt)
           joint limits

h_tk is the separating-plane barrier of guard k at waypoint t, with its plane at the best
separating plane (projected ascent on z, per pair), and g_tk = dh/dq there (by the envelope
theorem, the partial derivative at the optimal z). The rows are linearized, so the pass
re-linearizes at the corrected waypoints and solves again (`sqp_iterations`).

Two modes, in turn:
- steer: each d_t restricted to the directions across the chunk's travel at q_t (d_t = P_t y_t,
  P_t = I - u_t u_t^T, u_t the path's unit tangent there). The chunk keeps its progress along its
  own path and goes around the hazard. Used when it clears every row.
- brake: otherwise the full correction above, which may also hold the arm back along its path;
  with no way around in the chunk it is all that is left (PACS-like braking). If even that cannot
  reach the margin within the step bounds (the arm already inside it), the barrier rows share one
  slack s >= 0 at a high cost, so the chunk moves out as far as the bounds allow.
- yield: a hazard moving faster than `steer_max_speed` is neither steered around nor braked for
  here. The chunk goes on unchanged (status "yield") and the per-step shield brakes for it step
  by step, so that a stall shows up, and its detour starts, as without the pass. Measured on the
  development seeds: steering around a moving hazard sometimes won seconds and sometimes circled
  it into a second detour, and braking for it at chunk level held the arm back just enough to
  delay the stall and its detour.

Limits: linearized rows can miss a constraint between waypoints and around strongly curved
separations; steering is local (around within one chunk) and can circle a goal that lies behind
the hazard, which `policy/chunk_pass_policy.py` watches for; the pass sees only the estimate it
was given. The per-step shield stays on and certifies every command that is sent; the chunk pass
only makes that certificate's job easier. It runs where the chunk is computed (the policy
worker), on its own kinematics, never in the step.

The geometry (kinematics, plane search, gradients) runs compiled (`chunk_kernel`); the numpy
version (`kernel="numpy"`) stays as the reference the tests compare it against.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Annotated, Literal

import numpy as np
from pydantic import Strict

from ..configuration import bounded, check_bounds, count, dataclass_from_dict
from .backends.problem import QPProblem, solve_problem
from .barrier import separation_barriers
from .compiled_step import kernel_geometry
from .config import ShieldConfig
from .hazard_input import row_margin
from .robot import RobotModel
from .shield import Shield

_INF = 1e30
RELAX_WEIGHT = 1e4  # cost of the relaxed QP's slack against a correction of 1 rad^2


@dataclass(frozen=True)
class ChunkPassConfig:
    """The device map's `chunk_pass` section (present: enabled). `guidance` also projects pi0.5's
    predicted clean chunk inside its flow loop at the flow times in `flow_times` (t = 1 is noise,
    t = 0 the chunk; `policy/pi05/guidance.py`)."""

    enabled: Annotated[bool, Strict()] = False
    buffer: Annotated[float, bounded(0, 0.1)] = 0.02  # m: corrected waypoints keep this far above the margin
    # m: rows farther above their margin are left out
    activation: Annotated[float, bounded(0, 0.5, open_lo=True)] = 0.05
    # weight of the change of correction between waypoints
    smoothness: Annotated[float, bounded(0, 1000)] = 4.0
    sqp_iterations: Annotated[int, count(1, 20)] = 3
    plane_iterations: Annotated[int, count(1, 200)] = 30
    kernel: Literal["compiled", "numpy"] = "compiled"  # numpy: the reference the tests compare
    # m/s: a hazard faster than this is yielded to (brake only)
    steer_max_speed: Annotated[float, bounded(0, 10)] = 0.025
    guidance: Annotated[bool, Strict()] = False
    flow_times: tuple[Annotated[float, bounded(0, 1)], Annotated[float, bounded(0, 1)]] = (0.3, 0.6)
    # s: a tracked hazard's predicted radius grows at most this long (a device map's default: the
    # flow cadence's longest stride)
    remeasure_s: Annotated[float, bounded(0, 10)] = 0.25

    def __post_init__(self) -> None:
        check_bounds(self, "chunk_pass")
        lo, hi = self.flow_times
        if not lo <= hi:
            raise ValueError(
                f"chunk_pass.flow_times must be [lo, hi] with 0 <= lo <= hi <= 1, got {self.flow_times!r}"
            )

    @classmethod
    def from_dict(cls, data: dict, where: str = "chunk_pass") -> ChunkPassConfig:
        return dataclass_from_dict(cls, data, where)


@dataclass(slots=True)
class ChunkPassResult:
    """What the pass did to one chunk (status: clear, corrected, unresolved, solver_error, or
    yield: at risk from a hazard moving faster than `steer_max_speed`, left to the per-step
    shield) and how: mode "steer" (corrected across its direction of travel only: the chunk goes
    around and keeps its progress), "brake" (no way around in the chunk: the full correction,
    which may hold the arm back along its path), "yield", or "" for a clear chunk."""

    targets: np.ndarray
    status: str
    changed: bool
    min_margin_before: float  # min over waypoints and guards of h - margin (m), as planned
    min_margin_after: float  # the same after the correction (nonlinear, re-evaluated)
    rows: int
    ms: float
    mode: str = ""


@dataclass(frozen=True)
class PredictedHazard:
    """The hazard at each waypoint: centres (T, 3), one shape matrix A_O, margins (T,) = the
    shield's margin plus the uncertainty radius grown to that waypoint's time."""

    centers: np.ndarray
    shape_matrix: np.ndarray
    margins: np.ndarray

    @classmethod
    def at_times(
        cls, estimate, times: np.ndarray, margin: float, remeasure_s: float = math.inf, cap: float = math.inf
    ) -> PredictedHazard:
        """The hazard `times` (s) after the estimate's time: centres on its course
        (`HazardEstimate.course`: the mean motion of the recent track, else the velocity), radii
        grown with the course's spread and the estimate's growth, at most `cap`. A tracked estimate
        is measured again within `remeasure_s`, which resets its radius: it grows at most that long
        (a stale one grows all the way)."""
        times = np.asarray(times, dtype=float)
        centers, wider = estimate.course(times)
        aging = times if estimate.stale else np.minimum(times, remeasure_s)
        radii = np.minimum(cap, estimate.radius + wider + estimate.growth_mps * (estimate.age_s + aging))
        return cls(centers, estimate.ellipsoid.shape_matrix, row_margin(margin, radii))

    @classmethod
    def along(
        cls, estimate, n_waypoints: int, dt: float, margin: float, remeasure_s: float = math.inf
    ) -> PredictedHazard:
        """A chunk's hazard: waypoint t (0-based) is reached (t + 1) periods after the estimate's
        time; past the estimate's `max_radius` the arm holds, so no radius is wider."""
        times = dt * np.arange(1, n_waypoints + 1)
        return cls.at_times(estimate, times, margin, remeasure_s, estimate.max_radius)


class ChunkPass:
    """Corrects joint-target chunks of one arm against one hazard estimate."""

    def __init__(
        self, shield_config: ShieldConfig, config: ChunkPassConfig | None, robot: RobotModel
    ) -> None:
        # Its own model and data: it runs in the policy worker while the step runs in the loop.
        self.shield = Shield.for_robot(robot, replace(shield_config, step="numpy"))
        self.config = config or ChunkPassConfig()
        kin = self.shield.kin
        self.n, self.dt = kin.n, shield_config.dt
        self.solver = shield_config.solver  # the per-step shield's QP solver, for the SQP's steps too
        self.lower, self.upper = kin.lower.copy(), kin.upper.copy()
        limit = shield_config.command_limit
        self.step = np.full(self.n, np.inf if limit is None else limit * self.dt)
        self.margin = shield_config.margin
        self._inv_axes = np.array([1.0 / g.local.semi_axes for g in self.shield.guards])
        self.k = len(self.shield.guards)
        self._geometry = kernel_geometry(self.shield)
        self._scratch = (
            np.empty((3, 3)), np.empty((self.k, 3)), np.empty((self.k, 3, 3)), np.zeros((self.k, 6, self.n))
        )  # fmt: skip
        self._frames: dict[int, tuple] = {}  # per chunk length: stacked MuJoCo frames, outputs
        self._pose_h: dict[int, np.ndarray] = {}  # per hazard row count: `evaluate_pose`'s output
        self._qp: dict[int, tuple] = {}  # per chunk length: Hessian and step-difference rows
        if self.config.kernel == "compiled":  # load the compiled kernel now, not on the first chunk
            q = np.clip(np.zeros(self.n), self.lower, self.upper)
            far = PredictedHazard(np.array([[5.0, 5.0, 5.0]]), np.eye(3) * 0.01, np.array([self.margin]))
            # every signature the runtime calls with: a one-waypoint chunk broadcasts its shapes to a
            # contiguous array, a longer one to a strided one; the planner's pose checks
            self.evaluate(q[None], far)
            far2 = PredictedHazard(
                np.repeat(far.centers, 2, axis=0), far.shape_matrix, np.repeat(far.margins, 2)
            )
            self.evaluate(np.repeat(q[None], 2, axis=0), far2)
            shapes = np.repeat(far.shape_matrix[None], 1, axis=0)
            self.evaluate_pose(q, far.centers, shapes)
            self.pose_is_clear(q, far.centers, shapes, far.margins, 0.0)

    # -- geometry --------------------------------------------------------------------------

    def _best_planes(self, pos, inv, hz_c, hz_s, z):
        """Projected ascent of h over z for every pair at once (warm-started); numpy reference."""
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

    def evaluate(self, waypoints: np.ndarray, hazard: PredictedHazard, z0: np.ndarray | None = None):
        """h (T, K), dh/dq (T, K, n) and the planes (T*K, 3) at each waypoint against its hazard."""
        if self.config.kernel == "numpy":
            return self.evaluate_numpy(waypoints, hazard, z0)
        from . import chunk_kernel

        t_n = len(waypoints)
        if hazard.centers.shape != (t_n, 3) or (z0 is not None and np.shape(z0) != (t_n * self.k, 3)):
            # the compiled kernel indexes these per waypoint without bounds checks
            raise ValueError(
                f"chunk pass: {t_n} waypoints need hazard centres ({t_n}, 3) and planes ({t_n * self.k}, 3), "
                f"got {hazard.centers.shape} and {None if z0 is None else np.shape(z0)}"
            )
        if t_n not in self._frames:
            d = self.shield.kin.data
            self._frames[t_n] = tuple(np.empty((t_n, *a.shape)) for a in (d.xpos, d.xmat, d.xanchor, d.xaxis))
        xpos, xmat, xanchor, xaxis = self._frames[t_n]
        kin = self.shield.kin
        data, model = kin.data, kin.model
        for t, q in enumerate(waypoints):
            data.qpos[kin.qpos_adr] = q
            _mj_kinematics(model, data)
            xpos[t], xmat[t], xanchor[t], xaxis[t] = data.xpos, data.xmat, data.xanchor, data.xaxis
        h = np.empty((t_n, self.k))
        grad = np.empty((t_n, self.k, self.n))
        z = np.empty((t_n * self.k, 3)) if z0 is None else np.array(z0, dtype=float)
        shapes = np.broadcast_to(hazard.shape_matrix, (t_n, 3, 3))
        body, geom, jac_map = self._geometry
        chunk_kernel.chunk_barriers(
            xpos, xmat, xanchor, xaxis, body, jac_map, geom, hazard.centers, shapes, z, z0 is not None,
            self.config.plane_iterations, h, grad, *self._scratch,
        )  # fmt: skip
        return h, grad, z

    def evaluate_pose(self, q: np.ndarray, centers: np.ndarray, shapes: np.ndarray) -> np.ndarray:
        """h (R, K) of one pose against R hazard rows (centres (R, 3), shape matrices (R, 3, 3)):
        the same numbers as `evaluate` of R copies of q, with the kinematics and the guard frames
        computed once and no gradients (the planner's validity check)."""
        from . import chunk_kernel

        r_n = len(centers)
        if r_n not in self._pose_h:
            self._pose_h[r_n] = np.empty((r_n, self.k))
        h = self._pose_h[r_n]
        kin = self.shield.kin
        data = kin.data
        data.qpos[kin.qpos_adr] = q
        _mj_kinematics(kin.model, data)
        body, geom, jac_map = self._geometry
        chunk_kernel.pose_barriers(
            data.xpos, data.xmat, data.xanchor, data.xaxis, body, jac_map, geom, centers, shapes,
            self.config.plane_iterations, h, *self._scratch,
        )  # fmt: skip
        return h

    def pose_is_clear(
        self, q: np.ndarray, centers: np.ndarray, shapes: np.ndarray, margins: np.ndarray, floor: float
    ) -> bool:
        """Whether min over rows and guards of `evaluate_pose(q, ...) - margins[:, None]` is at
        least `floor`, each pair's plane search stopping once it proves its part."""
        from . import chunk_kernel

        kin = self.shield.kin
        data = kin.data
        data.qpos[kin.qpos_adr] = q
        _mj_kinematics(kin.model, data)
        body, geom, jac_map = self._geometry
        return chunk_kernel.pose_clear(
            data.xpos, data.xmat, data.xanchor, data.xaxis, body, jac_map, geom, centers, shapes,
            margins, floor, self.config.plane_iterations, *self._scratch,
        )  # fmt: skip

    def evaluate_numpy(self, waypoints: np.ndarray, hazard: PredictedHazard, z0: np.ndarray | None = None):
        t_n, k = len(waypoints), self.k
        pos: np.ndarray = np.empty((t_n, k, 3))
        rot: np.ndarray = np.empty((t_n, k, 3, 3))
        jac: np.ndarray = np.empty((t_n, k, 6, self.n))
        for t, q in enumerate(waypoints):
            pos[t], rot[t], jac[t] = self.shield.guard_kinematics(q)
        inv = (rot * self._inv_axes[None, :, None, :]) @ rot.swapaxes(-1, -2)
        hz_c = np.repeat(hazard.centers, k, axis=0)
        hz_s = np.broadcast_to(hazard.shape_matrix, (t_n * k, 3, 3))
        pos, inv, jac = pos.reshape(-1, 3), inv.reshape(-1, 3, 3), jac.reshape(-1, 6, self.n)
        if z0 is None:
            z0 = np.matvec(np.linalg.inv(inv), hz_c - pos)
            norm = np.sqrt(np.vecdot(z0, z0))
            z0 = np.where((norm > 1e-12)[:, None], z0 / np.maximum(norm, 1e-12)[:, None], [1.0, 0.0, 0.0])
        c, z = self._best_planes(pos, inv, hz_c, hz_s, z0)
        grad = np.vecmat(c.twist, jac)
        return c.h.reshape(t_n, k), grad.reshape(t_n, k, self.n), z

    # -- the pass --------------------------------------------------------------------------

    def predict(self, estimate, n_waypoints: int) -> PredictedHazard:
        return PredictedHazard.along(estimate, n_waypoints, self.dt, self.margin, self.config.remeasure_s)

    def correct(self, q0: np.ndarray, targets: np.ndarray, estimate) -> ChunkPassResult:
        """The chunk `targets` (T, n), planned from the measured `q0`, against `estimate` (a
        HazardEstimate at the time of q0); waypoint t is reached t + 1 control periods ahead."""
        t0 = time.perf_counter()
        x = np.array(targets, dtype=float)
        hazard = self.predict(estimate, len(x))
        speed = float(np.linalg.norm(estimate.velocity))
        steer = speed <= self.config.steer_max_speed
        return self.project(np.asarray(q0, dtype=float), x, hazard, t0, steer=steer)

    def project(
        self,
        q0: np.ndarray,
        targets: np.ndarray,
        hazard: PredictedHazard,
        t0: float | None = None,
        bounds: tuple[np.ndarray, np.ndarray] | None = None,
        steer: bool = True,
    ) -> ChunkPassResult:
        """The smallest smooth correction of `targets` that clears `hazard` (the QP above).
        `bounds` (lo, hi): joint ranges narrower than the arm's limits that targets must keep
        (a policy's representable action range). `steer`: try going around first."""
        t0 = time.perf_counter() if t0 is None else t0
        lower, upper = self.lower, self.upper
        if bounds is not None:
            lower, upper = np.maximum(lower, bounds[0]), np.minimum(upper, bounds[1])
        x = np.array(targets, dtype=float)
        h, grad, z = self.evaluate(x, hazard)
        slack = h - hazard.margins[:, None]
        before = float(slack.min())
        if before >= 0.0:
            return ChunkPassResult(x, "clear", False, before, before, 0, (time.perf_counter() - t0) * 1e3)
        if not steer:  # a moving hazard: the per-step shield brakes for it, step by step
            return ChunkPassResult(
                x, "yield", False, before, before, 0, (time.perf_counter() - t0) * 1e3, "yield"
            )
        limits = (lower, upper)
        lateral = self._lateral_basis(q0, x)
        status, y, rows, after = self._sqp(q0, x, hazard, limits, (h, grad, z), lateral)
        mode = "steer"
        if status != "corrected":
            status, y, rows, after = self._sqp(q0, x, hazard, limits, (h, grad, z), None)
            mode = "brake"
        return ChunkPassResult(
            y, status, bool(np.any(y != targets)), before, after, rows, (time.perf_counter() - t0) * 1e3, mode
        )

    def _sqp(self, q0, x, hazard, limits, first, basis):
        """Re-linearized QPs from the chunk x; `basis`: corrections restricted to its columns."""
        h, grad, z = first
        margins = hazard.margins
        slack = h - margins[:, None]
        status, rows = "unresolved", 0
        for _ in range(self.config.sqp_iterations):
            d, rows, ok = self._solve(q0, x, slack, grad, margins, h, limits, basis=basis)
            if not ok:  # no step reaches the margin in time (the arm is already inside it)
                d, rows, ok = self._solve(q0, x, slack, grad, margins, h, limits, basis=basis, relax=True)
            if not ok:
                status = "solver_error"
                break
            x = x + d
            h, grad, z = self.evaluate(x, hazard, z)
            slack = h - margins[:, None]
            if slack.min() >= -1e-4:
                status = "corrected"
                break
        return status, x, rows, float(slack.min())

    def _lateral_basis(self, q0: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Block-diagonal (T*n, T*n): at each waypoint the projector across the chunk's direction
        of travel there (central differences, q0 before the first), identity where it stands."""
        t_n, n = x.shape
        path = np.vstack((q0[None], x, x[-1:]))
        travel = path[2:] - path[:-2]
        norm = np.sqrt(np.vecdot(travel, travel))
        unit = np.where((norm > 1e-6)[:, None], travel / np.maximum(norm, 1e-12)[:, None], 0.0)
        blocks = np.eye(n)[None] - unit[:, :, None] * unit[:, None, :]
        basis = np.zeros((t_n * n, t_n * n))
        for t in range(t_n):
            basis[t * n : (t + 1) * n, t * n : (t + 1) * n] = blocks[t]
        return basis

    def _static_qp(self, t_n: int) -> tuple[np.ndarray, np.ndarray]:
        """Per chunk length: the Hessian I + s D^T D and the rows D of the step differences
        (d_0 = 0 before the chunk)."""
        if t_n not in self._qp:
            n, big_n = self.n, t_n * self.n
            diff = np.eye(big_n) - np.eye(big_n, k=-n)
            hess = np.eye(big_n) + self.config.smoothness * diff.T @ diff
            self._qp[t_n] = (hess, diff[n:].copy())
        return self._qp[t_n]

    def _solve(self, q0, x, slack, grad, margins, h, limits, basis=None, relax: bool = False):
        """One QP of the SQP. `basis` B: the correction is d = B y (y the variables), with the
        box on d as rows. `relax`: the barrier rows share one slack s >= 0 at cost
        RELAX_WEIGHT * s^2, so that a chunk that cannot reach its margin within the step bounds
        still moves as far out as it can (the per-step shield's own fallback does the same)."""
        cfg = self.config
        t_n, n = x.shape
        big_n = t_n * n
        hess, diff_rows = self._static_qp(t_n)
        # box: joint limits and, for the first waypoint, the step from the measured q
        lo = (limits[0][None] - x).ravel()
        hi = (limits[1][None] - x).ravel()
        d0 = x[0] - q0
        lo[:n] = np.maximum(lo[:n], np.minimum(-self.step - d0, 0.0))
        hi[:n] = np.minimum(hi[:n], np.maximum(self.step - d0, 0.0))
        lo, hi = np.minimum(lo, 0.0), np.maximum(hi, 0.0)  # the uncorrected chunk stays admissible
        ts, ks = np.nonzero(slack < cfg.activation)
        barrier = np.zeros((len(ts), t_n, n))
        barrier[np.arange(len(ts)), ts] = grad[ts, ks]  # row r: g_tk in waypoint t's columns
        barrier = barrier.reshape(len(ts), big_n)
        b_lo = margins[ts] + cfg.buffer - h[ts, ks]
        dx = (x[1:] - x[:-1]).ravel()
        step = np.tile(self.step, t_n - 1)
        s_lo, s_hi = np.minimum(-step - dx, 0.0), np.maximum(step - dx, 0.0)
        rows = np.vstack((barrier, diff_rows))
        row_lo, row_hi = np.concatenate((b_lo, s_lo)), np.concatenate((np.full(len(ts), _INF), s_hi))
        if basis is not None:  # in y: H -> B'HB (+ a little, for the directions B drops), box as rows
            hess = basis.T @ hess @ basis + 1e-6 * np.eye(big_n)
            rows = np.vstack((basis, rows @ basis))
            row_lo, row_hi = np.concatenate((lo, row_lo)), np.concatenate((hi, row_hi))
            lo, hi = np.full(big_n, -_INF), np.full(big_n, _INF)
        n_x = big_n
        if relax:
            first = big_n if basis is not None else 0  # where the barrier rows start
            slack_col = np.zeros((len(rows), 1))
            slack_col[first : first + len(ts)] = 1.0
            rows = np.hstack((rows, slack_col))
            hess = np.block(
                [[hess, np.zeros((big_n, 1))], [np.zeros((1, big_n)), np.full((1, 1), RELAX_WEIGHT)]]
            )
            lo, hi = np.append(lo, 0.0), np.append(hi, _INF)
            n_x += 1
        upper = np.concatenate((hi, row_hi))
        lower = np.concatenate((lo, row_lo))
        upper, lower = np.where(np.isfinite(upper), upper, _INF), np.where(np.isfinite(lower), lower, -_INF)
        sol, _, _ = solve_problem(QPProblem(hess, np.zeros(n_x), rows, lower, upper), self.solver)
        if sol is None:
            return np.zeros_like(x), len(rows), False
        y = sol[:big_n]
        d = basis @ y if basis is not None else y
        return d.reshape(t_n, n), len(rows), True


def _mj_kinematics(model, data) -> None:
    import mujoco

    mujoco.mj_kinematics(model, data)
