"""The shield step: kinematics -> one row per guard x hazard -> the barrier program -> command."""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, Strict

from ..configuration import bounded, dataclass_from_dict
from .barrier import max_separation, separation_barriers
from .command_space import EndEffectorTwistSpace, JointVelocitySpace
from .ellipsoid import Ellipsoid
from .guards import SO101_DEFAULT_GUARDS, GuardedEllipsoid
from .kinematics import ArmKinematics, FramePoint
from .program import FAILURE_POLICIES, SOLVERS, BarrierProgram, QPSolution, SolveStatus
from .robot import RobotModel

COMMAND_SPACES = ("joint-velocity", "ee-twist")
STEPS = ("compiled", "numpy")
STATUSES = tuple(s.value for s in SolveStatus)
# Inputs past these are broken numbers, not commands: they get a hold, not a solve.
MAX_JOINT_RAD = 100.0
MAX_COMMAND = 1e6  # rad/s or m/s
MAX_HAZARD_SPEED = 100.0  # m/s
MAX_HAZARD_MARGIN = 10.0  # m
MAX_GUARDS = 64  # an arm's links, with room; each guard is one row per hazard


_Rate = bounded(0, 1000, open_lo=True)
_Weight = bounded(0, 1e6, open_lo=True)


@dataclass(frozen=True)
class ShieldConfig:
    """Barrier parameters; defaults are the paper's (W = I/25, Wz = I, alpha = 10, gain 10).
    The field bounds apply to configuration files (`from_dict`)."""

    alpha: _Rate = 10.0
    command_weight: _Weight = 1.0 / 25.0
    z_weight: _Weight = 1.0
    z_gain: bounded(0, 1000) = 10.0
    dt: bounded(0, 1, open_lo=True) = 0.05
    command_limit: bounded(0, 1000, open_lo=True) | None = None  # |u_i| <= limit (rad/s or m/s, rad/s)
    margin: bounded(0, 0.5) = 0.0  # every row keeps its plane this far (m) from the hazard, on top of h >= 0
    failure_policy: Literal["nominal", "hold", "least-violation"] = "least-violation"
    hazard_velocity: Annotated[bool, Strict()] = False
    solver: Literal["daqp", "osqp"] = "daqp"
    command_space: Literal["joint-velocity", "ee-twist"] = "joint-velocity"
    guards: Annotated[tuple[str, ...], Field(max_length=MAX_GUARDS)] = SO101_DEFAULT_GUARDS
    pinv_damping: bounded(0, 1) = 1e-3
    # "compiled": the step in one numba pass (step_kernel), joint-velocity command space only;
    # "numpy": the reference path it is tested against (and what ee-twist always runs).
    step: Literal["compiled", "numpy"] = "compiled"

    def __post_init__(self) -> None:
        for name in ("alpha", "command_weight", "z_weight", "dt"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"shield.{name} must be a positive number, got {value!r}")
        if not (math.isfinite(self.z_gain) and self.z_gain >= 0):
            raise ValueError(f"shield.z_gain must be non-negative, got {self.z_gain!r}")
        if self.command_limit is not None and not (
            isinstance(self.command_limit, (int, float)) and 0 < self.command_limit < 1e6
        ):
            raise ValueError(f"shield.command_limit must be a positive number, got {self.command_limit!r}")
        if not (isinstance(self.margin, (int, float)) and 0 <= self.margin < 1.0):
            raise ValueError(f"shield.margin must be in [0, 1) m, got {self.margin!r}")
        if self.failure_policy not in FAILURE_POLICIES:
            raise ValueError(
                f"shield.failure_policy {self.failure_policy!r} unknown; choose one of {FAILURE_POLICIES}"
            )
        if self.solver not in SOLVERS:
            raise ValueError(f"shield.solver {self.solver!r} unknown; choose one of {SOLVERS}")
        if self.command_space not in COMMAND_SPACES:
            raise ValueError(
                f"shield.command_space {self.command_space!r} unknown; choose one of {COMMAND_SPACES}"
            )
        if self.step not in STEPS:
            raise ValueError(f"shield.step {self.step!r} unknown; choose one of {STEPS}")
        if self.alpha * self.dt > 1.0:  # h_(k+1) >= (1 - alpha dt) h_k: past 1 the bound means nothing
            raise ValueError(
                f"shield.alpha {self.alpha!r} times the step {self.dt!r} s must be at most 1 "
                f"(alpha <= {1.0 / self.dt:g} at this rate)"
            )
        object.__setattr__(self, "guards", tuple(self.guards))
        if len(self.guards) > MAX_GUARDS:
            raise ValueError(f"shield.guards names {len(self.guards)} guards; at most {MAX_GUARDS}")
        repeated = sorted(g for g, n in Counter(self.guards).items() if n > 1)
        if repeated:  # the same guard twice is the same row twice, not more protection
            raise ValueError(f"shield.guards names {', '.join(repeated)} more than once: {list(self.guards)}")

    @classmethod
    def from_dict(cls, data: dict, where: str = "shield") -> ShieldConfig:
        return dataclass_from_dict(cls, data, where)


@dataclass(slots=True)
class ShieldResult:
    """The outcome of one filtered command (its arrays are its own: nothing later writes them)."""

    command: np.ndarray
    nominal: np.ndarray
    status: SolveStatus  # a str enum: compares equal to "optimal", "infeasible", ...
    fallback: str | None  # the failure policy applied, if any
    h: np.ndarray
    active: np.ndarray
    row_names: tuple[str, ...]
    corrected: bool
    solve_ms: float
    step_ms: float
    iterations: int

    @property
    def min_h(self) -> float:
        return float(np.min(self.h)) if self.h.size else math.inf


@dataclass
class ShieldStats:
    steps: int = 0
    corrected: int = 0
    infeasible: int = 0
    solver_errors: int = 0
    invalid_inputs: int = 0
    fallbacks: dict[str, int] = field(default_factory=dict)

    def record(self, result: ShieldResult) -> None:
        self.steps += 1
        self.corrected += result.corrected
        if result.fallback is None and result.status is SolveStatus.OPTIMAL:
            return  # the usual step: nothing else to count
        self.infeasible += int(result.status == "infeasible")
        self.solver_errors += int(result.status == "solver_error")
        self.invalid_inputs += int(result.status == "invalid_input")
        if result.fallback is not None:
            self.fallbacks[result.fallback] = self.fallbacks.get(result.fallback, 0) + 1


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
            self.space = JointVelocitySpace(kinematics.n)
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
        self._z_ready = False
        self._zdot_nom = np.zeros((n_rows, 3))
        self._h = np.zeros(n_rows)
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
        self._kernel: _CompiledStep | None = None
        if self.implementation == "compiled":
            self._kernel = _CompiledStep(self)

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
        self._z_ready = True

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
        self._z_ready = True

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
        self,
        q: np.ndarray,
        u_nom: np.ndarray,
        hazards: Sequence[Ellipsoid],
        hazard_velocities: Sequence[np.ndarray] | None = None,
        hazard_margins: Sequence[float] | None = None,
        hazard_margin_rates: Sequence[float] | None = None,
    ) -> ShieldResult:
        """Filter one command u_nom at joint state q. Never raises on bad numbers: invalid
        inputs give a hold (zero command) with status "invalid_input".

        `hazard_margins` (m, one per hazard) is each estimate's uncertainty radius: the rows then
        keep their planes that much farther from the hazard, on top of `config.margin`.
        `hazard_margin_rates` (m/s) is how fast each radius grows: the row then certifies
        dh/dt - d(delta)/dt >= -alpha (h - delta) (`margins_with_growth`)."""
        t0 = time.perf_counter()
        hazards = self._check_hazards(hazards)
        hazard_margins = self.margins_with_growth(hazard_margins, hazard_margin_rates)
        if self._kernel is not None:
            return self._kernel.step(q, u_nom, False, hazards, hazard_velocities, hazard_margins, None, t0)
        q = _as_floats(q)
        u_nom = _as_floats(u_nom)
        n = self.space.n
        if not (
            q is not None
            and u_nom is not None
            and q.shape == (self.kin.n,)
            and u_nom.shape == (n,)
            and np.all(np.abs(q) < MAX_JOINT_RAD)
            and np.all(np.abs(u_nom) < MAX_COMMAND)
            and _finite_rows(hazard_velocities, (self.n_hazards, 3), MAX_HAZARD_SPEED)
            and _finite_rows(hazard_margins, (self.n_hazards,), MAX_HAZARD_MARGIN)
        ):
            return self._hold(u_nom, SolveStatus.INVALID_INPUT, t0)
        self.assemble(q, u_nom, hazards, hazard_velocities, hazard_margins)
        if not self._loaded_finite:
            self._z_ready = False  # start again from the best planes at the next step
            return self._hold(u_nom, SolveStatus.SOLVER_ERROR, t0)
        return self.solve_loaded(u_nom, t0)

    def margins_with_growth(
        self, margins: Sequence[float] | None, rates: Sequence[float] | None
    ) -> Sequence[float] | None:
        """The margins the rows use when each grows at its rate: alpha (h - delta) - d(delta)/dt is
        alpha (h - (delta + d(delta)/dt / alpha)), so a growing margin enters the row exactly as a
        margin larger by rate / alpha (a shrinking one gets no credit). Bad rates give NaN
        margins, which the step refuses as invalid input."""
        if rates is None:
            return margins
        rate = _as_floats(rates)
        if rate is None or rate.shape != (self.n_hazards,):
            return [math.nan] * self.n_hazards
        base = np.zeros(self.n_hazards) if margins is None else _as_floats(margins)
        if base is None or base.shape != (self.n_hazards,):
            return margins  # the step reports the misshapen margins itself
        grown = base + np.maximum(rate, 0.0) / self.config.alpha
        return [float(m) if math.isfinite(m) else math.nan for m in grown]

    def _hold(self, u_nom: np.ndarray | None, status: SolveStatus, t0: float) -> ShieldResult:
        """A zero command: what the shield sends when it cannot certify anything."""
        n = self.space.n
        nominal = u_nom if u_nom is not None and u_nom.shape == (n,) else np.full(n, np.nan)
        sol = QPSolution(np.zeros(n), self._zdot_nom, status, np.zeros(len(self.row_names), bool), 0.0, 0)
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
        if not self._z_ready:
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
        use_velocity = cfg.hazard_velocity and hazard_velocities is not None
        for j, hz in enumerate(hazards):
            self._hz_centers[j * k : (j + 1) * k] = hz.center
            self._hz_shapes[j * k : (j + 1) * k] = hz.shape_matrix
            if use_velocity:
                self._hz_vel[j * k : (j + 1) * k] = hazard_velocities[j]
            extra = 0.0 if hazard_margins is None else max(0.0, float(hazard_margins[j]))
            self._margin[j * k : (j + 1) * k] = cfg.margin + extra
        if self.n_hazards > 1:
            g = self._guard_of_row
            pos, inv_shapes, gmap = pos[g], inv_shapes[g], gmap[g]
        c = separation_barriers(pos, inv_shapes, self._hz_centers, self._hz_shapes, self.z)
        a_u = np.vecmat(c.twist, gmap)
        # h - margin is the distance from the plane to the hazard grown by a margin-ball (its
        # Minkowski sum): the support function grows by exactly the margin in every direction.
        bias = cfg.alpha * (c.h - self._margin)
        if use_velocity:
            bias = bias + np.vecdot(c.hazard_position, self._hz_vel)
        # The z update keeps z on the unit sphere and discards zdot's radial part, so the row may
        # only count the tangent part of dh/dz (its radial part would be slack that never acts).
        z_rate = c.z_rate - np.vecdot(c.z_rate, self.z)[:, None] * self.z
        np.multiply(z_rate, cfg.z_gain, out=self._zdot_nom)
        self._h[:] = c.h
        self._loaded_finite = bool(np.isfinite(a_u.sum() + z_rate.sum() + bias.sum() + self._zdot_nom.sum()))
        self.program.load(u_nom, self._zdot_nom, a_u, z_rate, bias)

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
                sol = QPSolution(u, self._zdot_nom, sol.status, sol.active, sol.solve_ms, sol.iterations)
        if not self.program.command_in_box(sol.u):  # the last word: nothing leaves outside the box
            sol = QPSolution(
                np.zeros(n), self._zdot_nom, SolveStatus.SOLVER_ERROR, sol.active, sol.solve_ms, 0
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
                self._z_ready = False  # reset from the best planes at the next step
        corrected = not bool(np.max(np.abs(command - u_nom)) <= 1e-6)  # NaN nominal: corrected
        result = ShieldResult(
            command=command,
            nominal=np.array(u_nom, dtype=float),
            status=sol.status,
            fallback=fallback,
            h=self._h.copy(),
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
        hazards: Sequence[Ellipsoid],
        hazard_velocities: Sequence[np.ndarray] | None = None,
        hazard_margins: Sequence[float] | None = None,
        target_bounds: tuple[np.ndarray, np.ndarray] | None = None,
        hazard_margin_rates: Sequence[float] | None = None,
    ) -> tuple[np.ndarray, ShieldResult]:
        """Joint-position policies: u_nom = (q* - q)/dt, filtered, returned as q + dt u.

        `target_bounds` (lower, upper joint targets) is what the arm will pass unchanged this step
        (its own step bound and limits): the command box is narrowed to it, so that the arm never
        has to clip, and rescale, a certified command."""
        if self.config.command_space != "joint-velocity":
            raise ValueError("filter_joint_target needs command_space 'joint-velocity'")
        n, dt = self.kin.n, self.config.dt
        hazard_margins = self.margins_with_growth(hazard_margins, hazard_margin_rates)
        if self._kernel is not None:
            t0 = time.perf_counter()
            result = self._kernel.step(
                q, q_target, True, self._check_hazards(hazards), hazard_velocities, hazard_margins,
                target_bounds, t0,
            )  # fmt: skip
            return self._kernel.sent_target(result), result
        q, q_target = _as_floats(q), _as_floats(q_target)
        if q is None or q_target is None or q.shape != (n,) or q_target.shape != (n,):
            # Never broadcast: a (1,) target is not "every joint to this angle".
            result = self._hold(None, SolveStatus.INVALID_INPUT, time.perf_counter())
            base = q if q is not None and q.shape == (n,) else np.full(n, np.nan)
            return base + dt * result.command, result
        narrowed = False
        if target_bounds is not None and np.all(np.isfinite(q)):
            lo, hi = _pair(target_bounds)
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
            result = self.filter(q, u_nom, hazards, hazard_velocities, hazard_margins)
        finally:
            if narrowed:
                self.program.restore_command_box()
        base = q if np.all(np.isfinite(q)) else np.full_like(q, np.nan)
        return base + dt * result.command, result


def _as_floats(value) -> np.ndarray | None:
    """A float array, or None where the value is not numeric at all (strings, ragged lists)."""
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):  # OverflowError: a Python int past float range
        return None


def _pair(bounds) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(lower, upper) from a target-bounds argument, or (None, None) when it is not a pair."""
    try:
        lo, hi = bounds
    except (TypeError, ValueError):
        return None, None
    return _as_floats(lo), _as_floats(hi)


def _finite_rows(values, shape: tuple[int, ...], bound: float) -> bool:
    """An optional per-hazard input: absent, or of `shape`, finite and below `bound` in size."""
    if values is None:
        return True
    arr = _as_floats(values)
    return arr is not None and arr.shape == shape and bool(np.all(np.abs(arr) < bound))


def kernel_geometry(shield: Shield) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The guards packed for the compiled kernels: body ids (K,), body-frame centre and inverse
    shape (K, 12), and the joint map (K, n): 0 where joint i does not move guard k, else
    +-(MuJoCo joint id + 1), minus for a slide."""
    import mujoco

    kin = shield.kin
    model = kin.model
    guard_body = np.array([kin.body_id(g.body) for g in shield.guards], dtype=np.int64)
    guard_geom = np.array(
        [np.concatenate((g.local.center, g.local.inverse_shape_matrix.ravel())) for g in shield.guards]
    )
    jac_map = np.zeros((len(shield.guards), kin.n), dtype=np.int64)
    for g, body in enumerate(guard_body):
        chain, b = set(), int(body)
        while b > 0:
            chain.add(b)
            b = int(model.body_parentid[b])
        for i, name in enumerate(kin.joint_names):
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if int(model.jnt_bodyid[j]) in chain:
                slide = int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE)
                jac_map[g, i] = -(j + 1) if slide else j + 1
    return guard_body, guard_geom, jac_map


class _CompiledStep:
    """The shield's step through `step_kernel`: the shield's buffers and static geometry, packed
    once for the kernels, and the DAQP workspace set up at construction (never on the first
    loop step). Same inputs, outputs and failure handling as the numpy path."""

    def __init__(self, shield: Shield) -> None:
        import mujoco

        from . import step_kernel

        self.kernel = step_kernel
        self._mj_kinematics = mujoco.mj_kinematics
        self.shield = shield
        cfg = shield.config
        kin = shield.kin
        data = kin.data
        k, n, h_n = len(shield.guards), kin.n, shield.n_hazards
        n_rows, n_x = len(shield.row_names), shield.program.n_x
        self.n, self.n_rows, self.dt = n, n_rows, cfg.dt
        self.guard_body, self.guard_geom, self.jac_map = kernel_geometry(shield)
        values = {
            "dt": cfg.dt,
            "max_joint": MAX_JOINT_RAD,
            "max_command": MAX_COMMAND,
            "max_speed": MAX_HAZARD_SPEED,
            "max_margin": MAX_HAZARD_MARGIN,
            "alpha": cfg.alpha,
            "z_gain": cfg.z_gain,
            "margin": cfg.margin,
        }
        self.params = np.array([values[name] for name in step_kernel.PARAMS])
        self.mode = np.zeros(4, dtype=np.int64)
        self.bounds = np.zeros((2, n))
        self.hazards = np.zeros((h_n, step_kernel.HAZARD_WIDTH))
        self._hz_center = [self.hazards[j, 0:3] for j in range(h_n)]
        self._hz_shape = [self.hazards[j, 3:12].reshape(3, 3) for j in range(h_n)]
        self._hz_vel = [self.hazards[j, 12:15] for j in range(h_n)]
        self.box = np.array(shield.program.full_box)
        self.f = np.zeros(n_x)
        self.zdot = np.zeros((n_rows, 3))
        self.out = np.zeros(step_kernel.out_size(n, n_rows))
        self.u_nom, self.command = self.out[:n], self.out[n : 2 * n]
        self.active = np.zeros(n_rows, dtype=np.bool_)
        shield._h = self.out[2 * n : 2 * n + n_rows]  # the kernel writes h where the shield keeps it
        self.scratch = np.zeros(step_kernel.scratch_size(n, k, n_x))
        # MjData's arrays are views of its buffers: take them once, not per step.
        self.mj = (data.xpos, data.xmat, data.xanchor, data.xaxis)
        self.qpos = data.qpos
        self.use_velocity = bool(cfg.hazard_velocity)
        self.warm()

    def warm(self) -> None:
        """Compile (or load from the cache) and run both kernels and the solver once."""
        shield = self.shield
        program = shield.program
        z = shield.z.copy()
        q = np.clip(np.zeros(shield.kin.n), shield.kin.lower, shield.kin.upper)
        hazard = Ellipsoid.sphere((0.0, 0.0, -1.0), 0.05)
        self.step(q, q, True, (hazard,) * shield.n_hazards, None, None, None, time.perf_counter())
        program.backend.solve(program, self.f)
        self.kernel.accept_solution(
            program.target, program.A, program.lower, program.upper, self.box, self.n, program.active_tol,
            z.copy(), self.dt, self.zdot, self.out.copy(), self.active.copy(),
        )  # fmt: skip
        program.reset()
        shield.z[:] = z
        shield._z_ready = False
        shield.stats = ShieldStats()

    def sent_target(self, result: ShieldResult) -> np.ndarray:
        """q + dt u, from the q this step checked (NaN where it was not a valid joint state)."""
        return self.q_sent + self.dt * result.command

    def step(self, q, cmd, from_target, hazards, velocities, margins, bounds, t0) -> ShieldResult:
        shield = self.shield
        kin = shield.kin
        n = self.n
        program = shield.program
        q = _as_floats(q)
        cmd = _as_floats(cmd)
        q_ok = q is not None and q.shape == (n,)
        self.q_sent = q if q_ok else np.full(n, np.nan)
        if not (q_ok and cmd is not None and cmd.shape == (n,)):
            return shield._hold(None if from_target else cmd, SolveStatus.INVALID_INPUT, t0)
        mode = self.mode
        mode[0] = from_target
        mode[2] = self.use_velocity and velocities is not None
        mode[3] = velocities is not None
        hz = self.hazards
        h_n = shield.n_hazards
        if velocities is not None:
            if not hasattr(velocities, "__len__") or len(velocities) != h_n:
                return self._invalid(q, cmd, from_target, t0)
            for j in range(h_n):
                v = _as_floats(velocities[j])
                if v is None or v.shape != (3,):
                    return self._invalid(q, cmd, from_target, t0)
                self._hz_vel[j][:] = v
        if margins is not None:
            if not hasattr(margins, "__len__") or len(margins) != h_n:
                return self._invalid(q, cmd, from_target, t0)
            for j in range(h_n):
                m = margins[j]
                if type(m) is not float:
                    m = _as_floats(m)
                    if m is None or m.shape != ():
                        return self._invalid(q, cmd, from_target, t0)
                hz[j, 15] = m
        else:
            hz[:, 15] = 0.0
        mode[1] = 0
        if bounds is not None and from_target:
            lo, hi = _pair(bounds)
            if lo is not None and hi is not None and lo.shape == hi.shape == (n,):
                self.bounds[0], self.bounds[1] = lo, hi
                mode[1] = 1
        for j, ell in enumerate(hazards):
            self._hz_center[j][:] = ell.center
            self._hz_shape[j][:] = ell.shape_matrix
        if not shield._z_ready and self._valid(q, cmd, from_target):
            shield.reset(q, hazards)  # as the numpy path does: only from a state that will be solved
        self.qpos[kin.qpos_adr] = q
        self._mj_kinematics(kin.model, kin.data)
        xpos, xmat, xanchor, xaxis = self.mj
        k = self.kernel
        code = k.prepare_step(
            q, cmd, self.params, mode, self.bounds, hz, xpos, xmat, xanchor, xaxis, self.guard_body,
            self.jac_map, self.guard_geom, self.box, program.hdiag, shield.z, program.A, program.lower,
            program.upper, program.target, self.f, shield._zdot_nom, self.out, self.active, self.scratch,
        )  # fmt: skip
        if code == k.SCREENED:
            return self._result(SolveStatus.OPTIMAL, 0.0, 0, t0)
        if code != k.NEEDS_SOLVE:  # invalid or non-finite: the step's box is not needed any more
            program.lower[:n], program.upper[:n] = self.box
            if code == k.INVALID_INPUT:
                return self._invalid(q, cmd, from_target, t0)
            shield._z_ready = False  # non-finite rows: start again from the best planes next step
            return shield._hold(self.u_nom.copy(), SolveStatus.SOLVER_ERROR, t0)
        try:
            s0 = time.perf_counter()
            x, status, iters = program.backend.solve(program, self.f)
            accepted = 0
            if x is not None:
                accepted = k.accept_solution(
                    x, program.A, program.lower, program.upper, self.box, n, program.active_tol, shield.z,
                    self.dt, self.zdot, self.out, self.active,
                )  # fmt: skip
            solve_ms = (time.perf_counter() - s0) * 1e3
        except BaseException:
            program.lower[:n], program.upper[:n] = self.box
            raise
        if accepted == 0:  # no certified solution: the failure policy, on the loaded program
            if x is not None:
                program.reset()
            try:
                return shield.solve_loaded(self.u_nom.copy(), t0)
            finally:
                program.lower[:n], program.upper[:n] = self.box
        if accepted < 0:
            shield._z_ready = False  # reset from the best planes at the next step
        return self._result(status, solve_ms, iters, t0)

    def _nominal(self, q, cmd, from_target) -> np.ndarray:
        if not from_target:
            return cmd
        with np.errstate(invalid="ignore", over="ignore"):
            return (cmd - q) / self.dt

    def _valid(self, q, cmd, from_target) -> bool:
        """The kernel's own input checks, in numpy (for the rare step that starts from a reset)."""
        u = self._nominal(q, cmd, from_target)
        return bool(np.all(np.abs(q) < MAX_JOINT_RAD) and np.all(np.abs(u) < MAX_COMMAND))

    def _invalid(self, q, cmd, from_target, t0) -> ShieldResult:
        return self.shield._hold(self._nominal(q, cmd, from_target), SolveStatus.INVALID_INPUT, t0)

    def _result(self, status: SolveStatus, solve_ms: float, iters: int, t0: float) -> ShieldResult:
        shield = self.shield
        result = ShieldResult(
            command=self.command.copy(),
            nominal=self.u_nom.copy(),
            status=status,
            fallback=None,
            h=shield._h.copy(),
            active=self.active.copy(),
            row_names=shield.row_names,
            corrected=bool(self.out[-1]),
            solve_ms=solve_ms,
            step_ms=(time.perf_counter() - t0) * 1e3,
            iterations=iters,
        )
        shield.stats.record(result)
        return result
