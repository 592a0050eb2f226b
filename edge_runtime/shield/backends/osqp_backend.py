"""OSQP (ADMM): one persistent workspace per program, warm-started, rebuilt after any failure."""

from __future__ import annotations

import contextlib
import io
from typing import Any

import numpy as np

from . import SolveStatus

_INF = 1e30


class _Discard(io.TextIOBase):
    def write(self, text: str) -> int:
        return len(text)


_DISCARD = _Discard()


def quiet_stdout() -> contextlib.AbstractContextManager:
    """Python-level stdout discarded (OSQP prints through it), without allocating per call."""
    return contextlib.redirect_stdout(_DISCARD)


def _bounds(b: np.ndarray, n: int) -> np.ndarray:
    """OSQP's constraint order is [rows; box], with infinite bounds as +-inf."""
    out = np.concatenate((b[n:], b[:n]))
    out[out <= -_INF] = -np.inf
    out[out >= _INF] = np.inf
    return out


def osqp_status(text: str) -> SolveStatus:
    """OSQP's status text as a `SolveStatus`."""
    if text == "solved":
        return SolveStatus.OPTIMAL
    if text == "solved inaccurate":
        return SolveStatus.INACCURATE
    if "infeasible" in text:
        return SolveStatus.INFEASIBLE
    return SolveStatus.SOLVER_ERROR


class OsqpBackend:
    name = "osqp"

    def __init__(self) -> None:
        self._solver: Any = None  # osqp.OSQP, set up on the first solve

    def reset(self) -> None:
        self._solver = None  # the next solve sets up a fresh workspace

    def _setup(self, p) -> None:
        import osqp
        from scipy import sparse

        n = p.n_u
        # Rows then the box on u; the box block never changes, the rows are copied in per solve.
        self._a_full = np.vstack((p.A, np.hstack((np.eye(n), np.zeros((n, p.n_x - n))))))
        mask = self._a_full != 0
        mask[: p.n_rows, :n] = True
        for i in range(p.n_rows):
            mask[i, n + 3 * i : n + 3 * i + 3] = True
        pattern = sparse.csc_matrix(mask.astype(float))
        rows, cols = pattern.nonzero()
        order = np.lexsort((rows, cols))  # CSC order: by column, then row
        self._rows, self._cols = rows[order], cols[order]
        solver = osqp.OSQP()
        with quiet_stdout():
            solver.setup(
                P=sparse.diags(p.hdiag, format="csc"),
                q=-p.hdiag * p.target,
                A=pattern.tocsc(),
                l=_bounds(p.lower, n),
                u=_bounds(p.upper, n),
                verbose=False,
                eps_abs=1e-8,
                eps_rel=1e-8,
                polishing=True,
                warm_starting=True,
                max_iter=4000,
            )
        self._solver = solver

    def solve(self, p, f: np.ndarray | None = None) -> tuple[np.ndarray | None, SolveStatus, int]:
        """Solve the program `p`; `f` (= -hdiag * target) when the caller has it already."""
        if self._solver is None:
            self._setup(p)
        self._a_full[: p.n_rows] = p.A
        n = p.n_u
        # OSQP prints "Polishing not needed" through Python's sys.stdout: keep it off the loop's.
        with quiet_stdout():
            self._solver.update(
                q=-p.hdiag * p.target if f is None else f,
                Ax=self._a_full[self._rows, self._cols],
                l=_bounds(p.lower, n),
                u=_bounds(p.upper, n),
            )
            res = self._solver.solve(raise_error=False)
        iters = int(res.info.iter)
        status = osqp_status(res.info.status)
        if not status.has_solution:
            self.reset()
        return (np.asarray(res.x) if status.has_solution else None), status, iters
