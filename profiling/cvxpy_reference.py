"""The paper's formulation of the barrier program: a CVXPY Parameter problem solved by OSQP.

Built once per (n_u, n_rows); every solve only assigns parameters, as the paper's loop does.
It is the speed reference in `profile --workload barrier` and the oracle in the tests.
"""

from __future__ import annotations

import time

import cvxpy as cp
import numpy as np

from edge_runtime.shield.program import BarrierProgram, quiet_stdout


class CvxpyBarrierQP:
    def __init__(self, program: BarrierProgram, eps: float = 1e-7) -> None:
        n, p = program.n_u, program.n_rows
        self.n, self.p = n, p
        self.u = cp.Variable(n)
        self.zd = cp.Variable((p, 3))
        self.u_nom = cp.Parameter(n)
        self.zd_nom = cp.Parameter((p, 3))
        self.a_u = cp.Parameter((p, n))
        self.a_z = cp.Parameter((p, 3))
        self.bias = cp.Parameter(p)
        w_u = np.sqrt(program.hdiag[:n] / 2.0)
        w_z = float(np.sqrt(program.hdiag[n] / 2.0)) if p else 1.0
        objective = cp.sum_squares(cp.multiply(w_u, self.u - self.u_nom)) + cp.sum_squares(
            w_z * (self.zd - self.zd_nom)
        )
        cons = [self.a_u @ self.u + cp.sum(cp.multiply(self.a_z, self.zd), axis=1) + self.bias >= 0]
        lo, hi = program.lower[:n], program.upper[:n]
        if np.any(lo > -1e29):
            cons.append(self.u >= lo)
        if np.any(hi < 1e29):
            cons.append(self.u <= hi)
        self.problem = cp.Problem(cp.Minimize(objective), cons)
        self.settings = {"eps_abs": eps, "eps_rel": eps, "polishing": True, "max_iter": 20000}

    def solve(self, program: BarrierProgram) -> tuple[np.ndarray, str, float]:
        """Solve what `program` has loaded; returns (u, CVXPY status, solve ms incl. CVXPY)."""
        n = self.n
        self.u_nom.value = program.target[:n]
        self.zd_nom.value = program.target[n:].reshape(self.p, 3)
        self.a_u.value = program.A[:, :n]
        self.a_z.value = program.row_z_rates
        self.bias.value = -program.lower[n:]
        t0 = time.perf_counter()
        with quiet_stdout():
            self.problem.solve(solver=cp.OSQP, warm_start=True, **self.settings)
        ms = (time.perf_counter() - t0) * 1e3
        u = self.u.value if self.u.value is not None else np.full(n, np.nan)
        return np.asarray(u), self.problem.status, ms
