"""The shield's step as one numba pass (`step_kernel`): its buffers and static geometry."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .config import MAX_COMMAND, MAX_HAZARD_MARGIN, MAX_HAZARD_SPEED, MAX_JOINT_RAD
from .ellipsoid import Ellipsoid
from .inputs import as_floats, bounds_pair
from .program import SolveStatus
from .result import ShieldResult, ShieldStats

# The Shield these serve is typed Any: shield.py imports this module, and the import graph has no
# circles, type-only ones included.
ShieldLike = Any


def kernel_geometry(shield: ShieldLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


class CompiledStep:
    """The shield's step through `step_kernel`: the shield's buffers and static geometry, packed
    once for the kernels, and the DAQP workspace set up at construction (never on the first
    loop step). Same inputs, outputs and failure handling as the numpy path."""

    def __init__(self, shield: ShieldLike) -> None:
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
        shield.state.h = self.out[2 * n : 2 * n + n_rows]  # the kernel writes h where the shield keeps it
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
        shield.state.z_ready = False
        shield.stats = ShieldStats()

    def sent_target(self, result: ShieldResult) -> np.ndarray:
        """q + dt u, from the q this step checked (NaN where it was not a valid joint state)."""
        return self.q_sent + self.dt * result.command

    def step(self, q, cmd, from_target, hazards, velocities, margins, bounds, t0) -> ShieldResult:
        shield = self.shield
        kin = shield.kin
        n = self.n
        program = shield.program
        q = as_floats(q)
        cmd = as_floats(cmd)
        q_ok = q is not None and q.shape == (n,)
        self.q_sent = q if q_ok else np.full(n, np.nan)
        if not (q_ok and cmd is not None and cmd.shape == (n,)):
            return shield.hold_result(None if from_target else cmd, SolveStatus.INVALID_INPUT, t0)
        if not self._load(from_target, hazards, velocities, margins, bounds):
            return self._invalid(q, cmd, from_target, t0)
        if not shield.state.z_ready and self._valid(q, cmd, from_target):
            shield.reset(q, hazards)  # as the numpy path does: only from a state that will be solved
        self.qpos[kin.qpos_adr] = q
        self._mj_kinematics(kin.model, kin.data)
        xpos, xmat, xanchor, xaxis = self.mj
        k = self.kernel
        code = k.prepare_step(
            q, cmd, self.params, self.mode, self.bounds, self.hazards, xpos, xmat, xanchor, xaxis,
            self.guard_body, self.jac_map, self.guard_geom, self.box, program.hdiag, shield.z, program.A,
            program.lower, program.upper, program.target, self.f, shield.state.zdot_nom, self.out,
            self.active, self.scratch,
        )  # fmt: skip
        if code == k.SCREENED:
            return self._result(SolveStatus.OPTIMAL, 0.0, 0, t0)
        if code != k.NEEDS_SOLVE:  # invalid or non-finite: the step's box is not needed any more
            program.lower[:n], program.upper[:n] = self.box
            if code == k.INVALID_INPUT:
                return self._invalid(q, cmd, from_target, t0)
            shield.state.z_ready = False  # non-finite rows: start again from the best planes next step
            return shield.hold_result(self.u_nom.copy(), SolveStatus.SOLVER_ERROR, t0)
        return self._solve(t0)

    def _load(self, from_target, hazards, velocities, margins, bounds) -> bool:
        """The step's inputs into the kernel's buffers; False where one is malformed."""
        n, h_n = self.n, self.shield.n_hazards
        mode = self.mode
        mode[0] = from_target
        mode[2] = self.use_velocity and velocities is not None
        mode[3] = velocities is not None
        hz = self.hazards
        if velocities is not None:
            if not hasattr(velocities, "__len__") or len(velocities) != h_n:
                return False
            for j in range(h_n):
                v = as_floats(velocities[j])
                if v is None or v.shape != (3,):
                    return False
                self._hz_vel[j][:] = v
        if margins is not None:
            if not hasattr(margins, "__len__") or len(margins) != h_n:
                return False
            for j in range(h_n):
                m = margins[j]
                if type(m) is not float:
                    m = as_floats(m)
                    if m is None or m.shape != ():
                        return False
                hz[j, 15] = m
        else:
            hz[:, 15] = 0.0
        mode[1] = 0
        if bounds is not None and from_target:
            lo, hi = bounds_pair(bounds)
            if lo is not None and hi is not None and lo.shape == hi.shape == (n,):
                self.bounds[0], self.bounds[1] = lo, hi
                mode[1] = 1
        for j, ell in enumerate(hazards):
            self._hz_center[j][:] = ell.center
            self._hz_shape[j][:] = ell.shape_matrix
        return True

    def _solve(self, t0: float) -> ShieldResult:
        """The loaded program solved, its answer certified by the kernel (or the failure policy)."""
        shield, program, k, n = self.shield, self.shield.program, self.kernel, self.n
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
            shield.state.z_ready = False  # reset from the best planes at the next step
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
        return self.shield.hold_result(self._nominal(q, cmd, from_target), SolveStatus.INVALID_INPUT, t0)

    def _result(self, status: SolveStatus, solve_ms: float, iters: int, t0: float) -> ShieldResult:
        shield = self.shield
        result = ShieldResult(
            command=self.command.copy(),
            nominal=self.u_nom.copy(),
            status=status,
            fallback=None,
            h=shield.state.h.copy(),
            active=self.active.copy(),
            row_names=shield.row_names,
            corrected=bool(self.out[-1]),
            solve_ms=solve_ms,
            step_ms=(time.perf_counter() - t0) * 1e3,
            iterations=iters,
        )
        shield.stats.record(result)
        return result
