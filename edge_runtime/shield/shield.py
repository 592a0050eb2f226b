"""The shield step: kinematics -> one row per guard x hazard -> the barrier program -> command."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .barrier import max_separation, separation_barriers
from .command_space import EndEffectorTwistSpace, JointVelocitySpace
from .compiled_step import CompiledStep
from .config import MAX_COMMAND, MAX_HAZARD_MARGIN, MAX_HAZARD_SPEED, MAX_JOINT_RAD, ShieldConfig
from .ellipsoid import Ellipsoid
from .guards import GuardedEllipsoid
from .hazard_input import HazardLike, row_margin, split_inputs
from .inputs import as_floats, bounds_pair, finite_rows
from .kinematics import ArmKinematics, FramePoint
from .program import BarrierProgram, QPSolution, SolveStatus
from .result import ShieldResult, ShieldStats
from .robot import RobotModel


@dataclass
class StepState:
    """What a filtered step leaves for the next, whichever implementation ran it (the numpy step
    here, the compiled one in `compiled_step`): whether the separating planes z are ready to warm
    start from, their nominal rates, and each row's h (the kernel writes it in place)."""

    z_ready: bool
    zdot_nom: np.ndarray  # (rows, 3)
    h: np.ndarray  # (rows,)


class Shield:
    """Filters commands so that every guarded ellipsoid stays clear of every hazard."""

    def __init__(
        self,
        kinematics: ArmKinematics,
        guards: Sequence[GuardedEllipsoid],
        config: ShieldConfig | None = None,
        n_hazards: int = 1,
    ) -> None:
        self.config = config or ShieldConfig()
        self.kin = kinematics
        self.guards = list(guards)
        if not self.guards:
            raise ValueError("a shield needs at least one guarded ellipsoid")
        if n_hazards < 1:
            raise ValueError(f"n_hazards must be >= 1, got {n_hazards}")
        self.n_hazards = n_hazards
        cfg = self.config
        if cfg.command_space == "joint-velocity":
            self.space: JointVelocitySpace | EndEffectorTwistSpace = JointVelocitySpace(kinematics.n)
        else:
            self.space = EndEffectorTwistSpace(cfg.pinv_damping)
        self._frames = kinematics.frame_set(
            [FramePoint(kinematics.body_id(g.body), g.local.center, g.local.rotation) for g in self.guards]
        )
        self._inv_axes = np.array([1.0 / g.local.semi_axes for g in self.guards])
        self.row_names = tuple(
            f"{g.name}/hazard{j}" if n_hazards > 1 else g.name for j in range(n_hazards) for g in self.guards
        )
        n_rows = len(self.row_names)
        limit = cfg.command_limit
        self.program = BarrierProgram(
            self.space.n,
            n_rows,
            command_weight=cfg.command_weight,
            z_weight=cfg.z_weight,
            u_min=None if limit is None else -limit,
            u_max=None if limit is None else limit,
            solver=cfg.solver,
        )
        self.z = np.tile([1.0, 0.0, 0.0], (n_rows, 1))  # replaced by reset() before first use
        self.state = StepState(False, np.zeros((n_rows, 3)), np.zeros(n_rows))
        k = len(self.guards)
        self._hz_centers = np.zeros((n_rows, 3))
        self._hz_shapes = np.zeros((n_rows, 3, 3))
        self._hz_vel = np.zeros((n_rows, 3))
        self._margin = np.zeros(n_rows)
        self._guard_of_row = np.tile(np.arange(k), n_hazards)
        self._loaded_finite = True
        self.stats = ShieldStats()
        self.robot: RobotModel | None = None  # what `for_robot` built it from (a twin needs it)
        self.implementation = (
            "compiled" if cfg.step == "compiled" and cfg.command_space == "joint-velocity" else "numpy"
        )
        self._kernel: CompiledStep | None = None
        if self.implementation == "compiled":
            self._kernel = CompiledStep(self)

    @classmethod
    def for_robot(cls, robot: RobotModel, config: ShieldConfig | None = None, n_hazards: int = 1) -> Shield:
        """The shield of an arm described by `robot` (its model, joints and fitted guards)."""
        config = config or ShieldConfig()
        kin = ArmKinematics(robot.mjcf, robot.joints, robot.ee_site)
        shield = cls(kin, robot.guards.select(config.guards), config, n_hazards)
        shield.robot = robot
        return shield

    # -- geometry -----------------------------------------------------------------

    def guard_kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of every guard's world center (K, 3), axes (K, 3, 3) and Jacobian (K, 6, n)."""
        self.kin.update(np.asarray(q, dtype=float))
        pos, rot, jac = self.kin.points(self._frames)
        return pos.copy(), rot.copy(), jac.copy()

    def set_z(self, z: np.ndarray) -> None:
        """Set every row's auxiliary vector (e.g. to replay a recorded state); rows are renormalized."""
        z = np.asarray(z, dtype=float)
        if z.shape != self.z.shape or not np.all(np.isfinite(z)):
            raise ValueError(f"z must be finite with shape {self.z.shape}, got {z.shape}")
        self.z[:] = z / np.linalg.norm(z, axis=1, keepdims=True)
        self.state.z_ready = True

    def guard_poses(self, q: np.ndarray) -> list[Ellipsoid]:
        """World-frame guarded ellipsoids at joint state q (for display and tests)."""
        pos, rot, _ = self.guard_kinematics(q)
        return [Ellipsoid(p, r, g.local.semi_axes) for p, r, g in zip(pos, rot, self.guards, strict=True)]

    def reset(self, q: np.ndarray, hazards: Sequence[Ellipsoid]) -> None:
        """Start every z at the best separating plane for the current state."""
        hazards = self._check_hazards(hazards)
        self.program.reset()
        worlds = self.guard_poses(q)
        i = 0
        for hz in hazards:
            for ell in worlds:
                _, self.z[i] = max_separation(ell.center, ell.shape_matrix, hz.center, hz.shape_matrix)
                i += 1
        self.state.z_ready = True

    def _check_hazards(self, hazards: Sequence[Ellipsoid]) -> Sequence[Ellipsoid]:
        if isinstance(hazards, Ellipsoid):
            hazards = (hazards,)
        if len(hazards) != self.n_hazards:
            raise ValueError(f"shield built for {self.n_hazards} hazard(s), got {len(hazards)}")
        if not all(isinstance(h, Ellipsoid) for h in hazards):
            raise TypeError("hazards must be Ellipsoid instances (validated at construction)")
        return hazards

    # -- the step -----------------------------------------------------------------

    def filter(
        self, q: np.ndarray, u_nom: np.ndarray, hazards: Sequence[HazardLike | Ellipsoid]
    ) -> ShieldResult:
        """Filter one command u_nom at joint state q against each hazard. Never raises on bad
        numbers: invalid inputs give a hold (zero command) with status "invalid_input".

        A hazard's `margin` (m) is its estimate's uncertainty radius: its rows keep their planes
        that much farther from it, on top of `config.margin`. Its `margin_rate` (m/s) is how fast
        that radius grows: the row then certifies dh/dt - d(delta)/dt >= -alpha (h - delta)
        (`margins_with_growth`)."""
        t0 = time.perf_counter()
        ellipsoids, hazard_velocities, hazard_margins, rates = split_inputs(hazards)
        return self._filter(
            q, u_nom, ellipsoids, hazard_velocities, self.margins_with_growth(hazard_margins, rates), t0
        )

    def _filter(self, q, u_nom, hazards, hazard_velocities, hazard_margins, t0: float) -> ShieldResult:
        hazards = self._check_hazards(hazards)
        if self._kernel is not None:
            return self._kernel.step(q, u_nom, False, hazards, hazard_velocities, hazard_margins, None, t0)
        qf, uf = as_floats(q), as_floats(u_nom)
        n = self.space.n
        if not (
            qf is not None
            and uf is not None
            and qf.shape == (self.kin.n,)
            and uf.shape == (n,)
            and np.all(np.abs(qf) < MAX_JOINT_RAD)
            and np.all(np.abs(uf) < MAX_COMMAND)
            and finite_rows(hazard_velocities, (self.n_hazards, 3), MAX_HAZARD_SPEED)
            and finite_rows(hazard_margins, (self.n_hazards,), MAX_HAZARD_MARGIN)
        ):
            return self.hold_result(uf, SolveStatus.INVALID_INPUT, t0)
        self.assemble(qf, uf, hazards, hazard_velocities, hazard_margins)
        if not self._loaded_finite:
            self.state.z_ready = False  # start again from the best planes at the next step
            return self.hold_result(uf, SolveStatus.SOLVER_ERROR, t0)
        return self.solve_loaded(uf, t0)

    def margins_with_growth(
        self, margins: Sequence[float] | None, rates: Sequence[float] | None
    ) -> Sequence[float] | None:
        """The margins the rows use when each grows at its rate: alpha (h - delta) - d(delta)/dt is
        alpha (h - (delta + d(delta)/dt / alpha)), so a growing margin enters the row exactly as a
        margin larger by rate / alpha (a shrinking one gets no credit). Bad rates give NaN
        margins, which the step refuses as invalid input."""
        if rates is None:
            return margins
        rate = as_floats(rates)
        if rate is None or rate.shape != (self.n_hazards,):
            return [math.nan] * self.n_hazards
        base = np.zeros(self.n_hazards) if margins is None else as_floats(margins)
        if base is None or base.shape != (self.n_hazards,):
            return margins  # the step reports the misshapen margins itself
        grown = base + np.maximum(rate, 0.0) / self.config.alpha
        return [float(m) if math.isfinite(m) else math.nan for m in grown]

    def hold_result(self, u_nom: np.ndarray | None, status: SolveStatus, t0: float) -> ShieldResult:
        """A zero command: what the shield sends when it cannot certify anything."""
        n = self.space.n
        nominal = u_nom if u_nom is not None and u_nom.shape == (n,) else np.full(n, np.nan)
        sol = QPSolution(
            np.zeros(n), self.state.zdot_nom, status, np.zeros(len(self.row_names), bool), 0.0, 0
        )
        return self._finish(sol, nominal, "hold", t0, integrate=False)

    def assemble(
        self,
        q: np.ndarray,
        u_nom: np.ndarray,
        hazards: Sequence[Ellipsoid],
        hazard_velocities: Sequence[np.ndarray] | None = None,
        hazard_margins: Sequence[float] | None = None,
    ) -> None:
        """Kinematics and barrier coefficients for one step, loaded into the program
        (inputs already validated by `filter`; exposed so a benchmark can time it alone)."""
        if not self.state.z_ready:
            self.reset(q, hazards)
        cfg = self.config
        kin = self.kin
        kin.update(q)
        if cfg.command_space == "ee-twist":
            self.space.prepare(kin.end_effector()[2])
        pos, rot, jac = kin.points(self._frames)
        inv_shapes = (rot * self._inv_axes[:, None, :]) @ rot.transpose(0, 2, 1)
        gmap = self.space.map(jac)
        k = len(self.guards)
        velocities = hazard_velocities if cfg.hazard_velocity else None
        for j, hz in enumerate(hazards):
            self._hz_centers[j * k : (j + 1) * k] = hz.center
            self._hz_shapes[j * k : (j + 1) * k] = hz.shape_matrix
            if velocities is not None:
                self._hz_vel[j * k : (j + 1) * k] = velocities[j]
            extra = 0.0 if hazard_margins is None else float(hazard_margins[j])
            self._margin[j * k : (j + 1) * k] = row_margin(cfg.margin, extra)
        if self.n_hazards > 1:
            g = self._guard_of_row
            pos, inv_shapes, gmap = pos[g], inv_shapes[g], gmap[g]
        c = separation_barriers(pos, inv_shapes, self._hz_centers, self._hz_shapes, self.z)
        a_u = np.vecmat(c.twist, gmap)
        # h - margin is the distance from the plane to the hazard grown by a margin-ball (its
        # Minkowski sum): the support function grows by exactly the margin in every direction.
        bias = cfg.alpha * (c.h - self._margin)
        if velocities is not None:
            bias = bias + np.vecdot(c.hazard_position, self._hz_vel)
        # The z update keeps z on the unit sphere and discards zdot's radial part, so the row may
        # only count the tangent part of dh/dz (its radial part would be slack that never acts).
        z_rate = c.z_rate - np.vecdot(c.z_rate, self.z)[:, None] * self.z
        np.multiply(z_rate, cfg.z_gain, out=self.state.zdot_nom)
        self.state.h[:] = c.h
        self._loaded_finite = bool(
            np.isfinite(a_u.sum() + z_rate.sum() + bias.sum() + self.state.zdot_nom.sum())
        )
        self.program.load(u_nom, self.state.zdot_nom, a_u, z_rate, bias)

    def solve_loaded(self, u_nom: np.ndarray, t0: float) -> ShieldResult:
        """Solve the loaded program, apply the failure policy, integrate z."""
        cfg = self.config
        n = self.space.n
        sol = self.program.solve()
        fallback = None
        if not sol.found:
            fallback = cfg.failure_policy
            relaxed = self.program.solve_least_violation() if fallback == "least-violation" else None
            if relaxed is not None and not relaxed.found:
                fallback = "hold"  # the relaxed solve failed too: never pass the nominal on
            if relaxed is not None and relaxed.found:
                sol = QPSolution(
                    relaxed.u,
                    relaxed.zdot,
                    sol.status,
                    relaxed.active,
                    sol.solve_ms + relaxed.solve_ms,
                    sol.iterations + relaxed.iterations,
                )
            elif fallback != "least-violation":
                u = self.program.clip_command(u_nom) if fallback == "nominal" else np.zeros(n)
                sol = QPSolution(u, self.state.zdot_nom, sol.status, sol.active, sol.solve_ms, sol.iterations)
        if not self.program.command_in_box(sol.u):  # the last word: nothing leaves outside the box
            sol = QPSolution(
                np.zeros(n), self.state.zdot_nom, SolveStatus.SOLVER_ERROR, sol.active, sol.solve_ms, 0
            )
            fallback = "hold"
        return self._finish(sol, u_nom, fallback, t0, integrate=True)

    def _finish(self, sol: QPSolution, u_nom, fallback, t0, integrate: bool) -> ShieldResult:
        command = self.program.clip_command(sol.u)  # inside the box exactly, not just within tolerance
        if integrate:
            z, dt = self.z, self.config.dt
            zdot = sol.zdot
            z += dt * (zdot - np.vecdot(zdot, z)[:, None] * z)
            z /= np.sqrt(np.vecdot(z, z))[:, None]
            if not np.all(np.isfinite(z)):
                self.state.z_ready = False  # reset from the best planes at the next step
        corrected = not bool(np.max(np.abs(command - u_nom)) <= 1e-6)  # NaN nominal: corrected
        result = ShieldResult(
            command=command,
            nominal=np.array(u_nom, dtype=float),
            status=sol.status,
            fallback=fallback,
            h=self.state.h.copy(),
            active=sol.active,
            row_names=self.row_names,
            corrected=corrected,
            solve_ms=sol.solve_ms,
            step_ms=(time.perf_counter() - t0) * 1e3,
            iterations=sol.iterations,
        )
        self.stats.record(result)
        return result

    def filter_joint_target(
        self,
        q: np.ndarray,
        q_target: np.ndarray,
        hazards: Sequence[HazardLike | Ellipsoid],
        target_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, ShieldResult]:
        """Joint-position policies: u_nom = (q* - q)/dt, filtered, returned as q + dt u.

        `target_bounds` (lower, upper joint targets) is what the arm will pass unchanged this step
        (its own step bound and limits): the command box is narrowed to it, so that the arm never
        has to clip, and rescale, a certified command."""
        if self.config.command_space != "joint-velocity":
            raise ValueError("filter_joint_target needs command_space 'joint-velocity'")
        n, dt = self.kin.n, self.config.dt
        hazards, hazard_velocities, margins, rates = split_inputs(hazards)
        hazard_margins = self.margins_with_growth(margins, rates)
        if self._kernel is not None:
            t0 = time.perf_counter()
            result = self._kernel.step(
                q, q_target, True, self._check_hazards(hazards), hazard_velocities, hazard_margins,
                target_bounds, t0,
            )  # fmt: skip
            return self._kernel.sent_target(result), result
        qf, target = as_floats(q), as_floats(q_target)
        if qf is None or target is None or qf.shape != (n,) or target.shape != (n,):
            # Never broadcast: a (1,) target is not "every joint to this angle".
            result = self.hold_result(None, SolveStatus.INVALID_INPUT, time.perf_counter())
            base = qf if qf is not None and qf.shape == (n,) else np.full(n, np.nan)
            return base + dt * result.command, result
        q, q_target = qf, target
        narrowed = False
        if target_bounds is not None and np.all(np.isfinite(q)):
            lo, hi = bounds_pair(target_bounds)
            if (
                lo is not None
                and hi is not None
                and lo.shape == hi.shape == (n,)
                and np.all(np.abs(lo) < MAX_JOINT_RAD)
                and np.all(np.abs(hi) < MAX_JOINT_RAD)
                and np.all(lo <= hi)
            ):  # bounds that make no sense are the arm's to enforce; the shield keeps its own box
                self.program.narrow_command_box((lo - q) / dt, (hi - q) / dt)
                narrowed = True
        try:
            with np.errstate(invalid="ignore", over="ignore"):
                u_nom = (q_target - q) / dt
            result = self._filter(q, u_nom, hazards, hazard_velocities, hazard_margins, time.perf_counter())
        finally:
            if narrowed:
                self.program.restore_command_box()
        base = q if np.all(np.isfinite(q)) else np.full_like(q, np.nan)
        return base + dt * result.command, result
