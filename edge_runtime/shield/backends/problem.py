"""A one-off QP as a value, solved by the solver the shield's configuration names.

The program's own solve runs on persistent workspaces (`DaqpBackend`, `OsqpBackend`). Two solves
have shapes of their own and are built afresh each time: the least-violation re-solve (a slack per
row) and the chunk pass's SQP steps. They are `QPProblem`s, in the spirit of qpsolvers' `Problem`:

    min 1/2 x' P x + q' x   s.t.   lower[:b] <= x[:b] <= upper[:b],   lower[b:] <= A x <= upper[b:]

with b = len(lower) - len(A) boxed variables first (DAQP's layout; bounds past +-1e30 are none).
`solve_problem(problem, solver)` maps each solver's answer to a `SolveStatus`, so that
`solver: osqp` in the device map reaches every QP the shield solves, not only the per-step one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import SolveStatus

INF = 1e30
_DAQP_FLAGS = {1: SolveStatus.OPTIMAL, 2: SolveStatus.OPTIMAL, -1: SolveStatus.INFEASIBLE}


@dataclass(frozen=True)
class QPProblem:
    P: np.ndarray  # (n, n), symmetric positive (semi)definite
    q: np.ndarray  # (n,)
    A: np.ndarray  # (m, n)
    lower: np.ndarray  # (b + m,)
    upper: np.ndarray  # (b + m,)

    @property
    def n_box(self) -> int:
        return len(self.lower) - len(self.A)

    def __post_init__(self) -> None:
        n = len(self.q)
        if self.P.shape != (n, n) or (len(self.A) and self.A.shape[1] != n):
            raise ValueError(f"QPProblem: P {self.P.shape}, q ({n},), A {self.A.shape} do not agree")
        if self.lower.shape != self.upper.shape or not 0 <= self.n_box <= n:
            raise ValueError(f"QPProblem: {len(self.lower)} bounds for {n} variables and {len(self.A)} rows")


def solve_problem(problem: QPProblem, solver: str = "daqp") -> tuple[np.ndarray | None, SolveStatus, int]:
    """x (None unless the solver reports a solution), its status and the iterations it took."""
    if solver == "daqp":
        return _daqp(problem)
    if solver == "osqp":
        return _osqp(problem)
    raise ValueError(f"unknown QP solver {solver!r}; choose daqp or osqp")


def _daqp(p: QPProblem) -> tuple[np.ndarray | None, SolveStatus, int]:
    import daqp

    sense = np.zeros(len(p.upper), dtype=np.int32)
    x, _, flag, info = daqp.solve(p.P, p.q, p.A, p.upper, p.lower, sense)
    status = _DAQP_FLAGS.get(int(flag), SolveStatus.SOLVER_ERROR)
    return (np.asarray(x) if status.has_solution else None), status, int(info.get("iterations", 0))


def _osqp(p: QPProblem) -> tuple[np.ndarray | None, SolveStatus, int]:
    import osqp
    from scipy import sparse

    from .osqp_backend import osqp_status, quiet_stdout

    n, b = len(p.q), p.n_box
    rows = np.vstack((np.eye(b, n), p.A)) if b else p.A
    lower = np.where(p.lower <= -INF, -np.inf, p.lower)
    upper = np.where(p.upper >= INF, np.inf, p.upper)
    solver = osqp.OSQP()
    with quiet_stdout():
        solver.setup(
            P=sparse.triu(sparse.csc_matrix(p.P), format="csc"),
            q=p.q,
            A=sparse.csc_matrix(rows),
            l=lower,
            u=upper,
            verbose=False,
            eps_abs=1e-6,
            eps_rel=1e-6,
            polishing=True,
            max_iter=20000,  # the chunk pass's SQP steps are ill-conditioned (smoothness): thousands
        )
        res = solver.solve(raise_error=False)
    status = osqp_status(res.info.status)
    return (np.asarray(res.x) if status.has_solution else None), status, int(res.info.iter)
