"""The barrier program: one QP over the command u and every z-rate.

    min  |u - u_nom|^2_W + sum_i |zdot_i - zdot_nom,i|^2_Wz
    s.t. a_u,i . u + a_z,i . zdot_i + bias_i >= 0      (one row per guard x hazard pair)
         u_min <= u <= u_max

Rows arrive through `BarrierRow` (what each guarded ellipsoid contributes); the program
stacks them into persistent buffers and solves through one adapter per backend (`backends/`):
DAQP (exact dual active set) or a persistent OSQP workspace (warm-started ADMM). The Hessian is
diagonal.

No solution is taken on a solver's word: it must be finite and meet the box and every row
(to `feasibility_tol`), or the solve counts as a solver error. An OSQP "solved inaccurate"
(`SolveStatus.INACCURATE`) is used only when it passes that check, and a failed OSQP solve drops
the workspace, so that a bad warm start cannot carry into the next step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .backends import SolverBackend, SolveStatus
from .backends.daqp_backend import DaqpBackend
from .backends.osqp_backend import OsqpBackend, quiet_stdout
from .backends.problem import QPProblem, solve_problem

SOLVERS = ("daqp", "osqp")
FAILURE_POLICIES = ("nominal", "hold", "least-violation")
BACKENDS: dict[str, type[SolverBackend]] = {"daqp": DaqpBackend, "osqp": OsqpBackend}
_INF = 1e30

__all__ = ["BarrierProgram", "BarrierRow", "QPSolution", "SolveStatus", "quiet_stdout"]


@dataclass
class BarrierRow:
    """One constraint row a_u . u + a_z . zdot + bias >= 0, with bias = alpha h (+ hazard term)."""

    a_u: np.ndarray
    a_z: np.ndarray
    bias: float


@dataclass(frozen=True)
class QPSolution:
    """What one solve produced, in the spirit of qpsolvers' Solution."""

    u: np.ndarray
    zdot: np.ndarray  # (P, 3)
    status: SolveStatus
    active: np.ndarray  # (P,) bool: rows at their bound
    solve_ms: float
    iterations: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "status", SolveStatus(self.status))  # "optimal" -> OPTIMAL

    @property
    def found(self) -> bool:
        """A solution that passed the residual check (its status is then OPTIMAL or INACCURATE)."""
        return self.status.has_solution


class BarrierProgram:
    """Persistent QP for `n_u` command entries and `n_rows` rows (each with its own 3-vector z)."""

    def __init__(
        self,
        n_u: int,
        n_rows: int,
        command_weight: float | np.ndarray,
        z_weight: float = 1.0,
        u_min: float | np.ndarray | None = None,
        u_max: float | np.ndarray | None = None,
        solver: str = "daqp",
        active_tol: float = 1e-7,
        feasibility_tol: float = 1e-6,
    ) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"unknown barrier solver {solver!r}; choose one of {SOLVERS}")
        w = np.asarray(command_weight, dtype=float)
        w = np.full(n_u, float(w)) if w.ndim == 0 else w
        if w.shape != (n_u,) or np.any(w <= 0) or not np.all(np.isfinite(w)):
            raise ValueError(f"command_weight must be {n_u} positive finite values, got {w}")
        if not (z_weight > 0 and math.isfinite(z_weight)):
            raise ValueError(f"z_weight must be positive, got {z_weight}")
        self.n_u, self.n_rows, self.solver = n_u, n_rows, solver
        self.n_x = n_u + 3 * n_rows
        self.hdiag = np.concatenate((2.0 * w, np.full(3 * n_rows, 2.0 * z_weight)))
        self.H = np.diag(self.hdiag)
        self.A = np.zeros((n_rows, self.n_x))
        self.lower = np.full(n_u + n_rows, -_INF)
        self.upper = np.full(n_u + n_rows, _INF)
        if u_min is not None:
            self.lower[:n_u] = np.broadcast_to(np.asarray(u_min, dtype=float), (n_u,))
        if u_max is not None:
            self.upper[:n_u] = np.broadcast_to(np.asarray(u_max, dtype=float), (n_u,))
        if np.any(self.lower[:n_u] > self.upper[:n_u]):
            raise ValueError("command bounds: u_min must not exceed u_max")
        self.full_box = (self.lower[:n_u].copy(), self.upper[:n_u].copy())  # the box before any narrowing
        self.sense = np.zeros(n_u + n_rows, dtype=np.int32)
        self.target = np.zeros(self.n_x)
        self.active_tol = active_tol
        self.feasibility_tol = feasibility_tol
        # Row i's z-rate block sits at A[i, n + 3i : n + 3i + 3].
        rows_idx = np.arange(n_rows)[:, None]
        self._a_z_index = (rows_idx, n_u + 3 * rows_idx + np.arange(3)[None, :])
        self.backend: SolverBackend = BACKENDS[solver]()

    @property
    def row_z_rates(self) -> np.ndarray:
        """The loaded rows' z-rate coefficients (P, 3): each row's own block of A."""
        return self.A[self._a_z_index]

    def load(
        self, u_nom: np.ndarray, zdot_nom: np.ndarray, a_u: np.ndarray, a_z: np.ndarray, bias: np.ndarray
    ) -> None:
        """Copy the step's nominal inputs and stacked rows (P, n), (P, 3), (P,) into the buffers."""
        n, p = self.n_u, self.n_rows
        if a_u.shape != (p, n) or a_z.shape != (p, 3) or np.shape(bias) != (p,):
            raise ValueError(
                f"barrier rows must be ({p}, {n}), ({p}, 3), ({p},); got "
                f"{a_u.shape}, {a_z.shape}, {np.shape(bias)}"
            )
        self.target[:n] = u_nom
        self.target[n:] = np.ravel(zdot_nom)
        self.A[:, :n] = a_u
        self.A[self._a_z_index] = a_z
        self.lower[n:] = -bias

    def load_rows(self, u_nom: np.ndarray, zdot_nom: np.ndarray, rows: list[BarrierRow]) -> None:
        """Stack rows contributed one by one (e.g. extra user barriers) and load them."""
        if len(rows) != self.n_rows:
            raise ValueError(f"expected {self.n_rows} barrier rows, got {len(rows)}")
        self.load(
            u_nom,
            zdot_nom,
            np.array([r.a_u for r in rows], dtype=float).reshape(self.n_rows, self.n_u),
            np.array([r.a_z for r in rows], dtype=float).reshape(self.n_rows, 3),
            np.array([r.bias for r in rows], dtype=float),
        )

    def solve(self) -> QPSolution:
        t0 = time.perf_counter()
        x, status, iters = self.backend.solve(self)
        if x is not None and not self.meets_constraints(self.A, x):
            x, status = None, SolveStatus.SOLVER_ERROR
            self.backend.reset()
        solve_ms = (time.perf_counter() - t0) * 1e3
        n = self.n_u
        if x is None:
            x = self.target.copy()
        active = (self.A @ x - self.lower[n:]) <= self.active_tol
        return QPSolution(x[:n].copy(), x[n:].reshape(-1, 3).copy(), status, active, solve_ms, iters)

    def meets_constraints(self, a: np.ndarray, x: np.ndarray) -> bool:
        """x is finite, inside the command box and on the right side of every row `a`."""
        n, tol = self.n_u, self.feasibility_tol
        if not (np.all(np.isfinite(x)) and self.command_in_box(x[:n])):
            return False
        rows = a @ x[: a.shape[1]]
        return bool(np.all(rows >= self.lower[n:] - tol * (1.0 + np.abs(self.lower[n:]))))

    def reset(self) -> None:
        """Forget warm starts (a new episode, or state that went bad)."""
        self.backend.reset()

    def narrow_command_box(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """For one solve: the command box intersected with [lo, hi]; where the two do not meet,
        [lo, hi] (the arm's own bound) wins, at its entry nearest the configured box."""
        n = self.n_u
        b_lo, b_hi = self.full_box
        new_lo, new_hi = np.maximum(b_lo, lo), np.minimum(b_hi, hi)
        empty = new_lo > new_hi
        if np.any(empty):
            pick = np.clip(np.clip(0.0, b_lo, b_hi), lo, hi)
            new_lo[empty] = new_hi[empty] = pick[empty]
        self.lower[:n], self.upper[:n] = new_lo, new_hi

    def restore_command_box(self) -> None:
        n = self.n_u
        self.lower[:n], self.upper[:n] = self.full_box

    def command_in_box(self, u: np.ndarray) -> bool:
        n, tol = self.n_u, self.feasibility_tol
        return bool(
            np.all(np.isfinite(u)) and np.all(u >= self.lower[:n] - tol) and np.all(u <= self.upper[:n] + tol)
        )

    def clip_command(self, u: np.ndarray) -> np.ndarray:
        """u inside the command box (what the `nominal` failure policy may send)."""
        n = self.n_u
        return np.clip(u, self.lower[:n], self.upper[:n])

    def solve_least_violation(self, penalty: float = 1e6) -> QPSolution:
        """Re-solve with one slack per row (quadratic penalty): always feasible within bounds."""
        t0 = time.perf_counter()
        n, p = self.n_u, self.n_rows
        hdiag = np.concatenate((self.hdiag, np.full(p, 2.0 * penalty)))
        a = np.hstack((self.A, np.eye(p)))
        target = np.concatenate((self.target, np.zeros(p)))
        # Slacks need no bound: a negative one would only tighten its row and add cost.
        problem = QPProblem(np.diag(hdiag), -hdiag * target, a, self.lower, self.upper)
        x, status, iters = solve_problem(problem, self.backend.name)
        if x is not None and not self.meets_constraints(a, x):
            x, status = None, SolveStatus.SOLVER_ERROR
        solve_ms = (time.perf_counter() - t0) * 1e3
        if x is None:
            return QPSolution(
                self.target[:n].copy(), np.zeros((p, 3)), status, np.zeros(p, dtype=bool), solve_ms, iters
            )
        active = (a @ x - self.lower[n:]) <= self.active_tol
        return QPSolution(
            x[:n].copy(), x[n : n + 3 * p].reshape(-1, 3).copy(), status, active, solve_ms, iters
        )
