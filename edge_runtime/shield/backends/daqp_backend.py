"""DAQP (dual active set, exact): one persistent workspace per program, updated every solve."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import SolveStatus

# DAQP's exit flags: 1 optimal, 2 soft optimal, -1 primal infeasible, others are failures.
_FLAGS = {1: SolveStatus.OPTIMAL, 2: SolveStatus.OPTIMAL, -1: SolveStatus.INFEASIBLE}


class DaqpBackend:
    """A `daqp.Model` set up once for the program's shape; each solve updates its data (the
    Hessian never changes) and starts from the previous active set, which DAQP keeps."""

    name = "daqp"

    def __init__(self) -> None:
        self._model: Any = None  # daqp.daqp, set up on the first solve
        self._f: np.ndarray | None = None
        self._cold = True
        self._sense = np.zeros(0)  # the rows' senses, shaped on the first solve

    def solve(self, p, f: np.ndarray | None = None) -> tuple[np.ndarray | None, SolveStatus, int]:
        """Solve the program `p`; `f` (= -hdiag * target) when the caller has it already."""
        if f is None:
            if self._f is None or self._f.shape != p.target.shape:
                self._f = np.empty_like(p.target)
            f = np.multiply(p.hdiag, p.target, out=self._f)
            np.negative(f, out=f)
        if self._model is None:
            import daqp

            self._sense = np.zeros_like(p.sense)
            model = daqp.Model()
            flag = model.setup(p.H, f, p.A, p.upper, p.lower, self._sense)
            flag = flag[0] if isinstance(flag, tuple) else flag
            if int(flag) < 0:
                return None, SolveStatus.SOLVER_ERROR, 0
            self._model = model
        else:
            if self._cold:  # an explicit all-inactive sense overrides the kept working set
                self._sense[:] = 0
                flag = self._model.update(f=f, A=p.A, bupper=p.upper, blower=p.lower, sense=self._sense)
            else:
                flag = self._model.update(f=f, A=p.A, bupper=p.upper, blower=p.lower)
            if int(flag) < 0:
                self._model = None
                return None, SolveStatus.SOLVER_ERROR, 0
        self._cold = False
        x, _, flag, info = self._model.solve()
        status = _FLAGS.get(int(flag), SolveStatus.SOLVER_ERROR)
        if not status.has_solution:
            self._cold = True  # a failed solve's working set is not a warm start
        return (x if status.has_solution else None), status, int(info["iterations"])

    def warm(self, p) -> None:
        """Set the workspace up now (start-up), not on the first solve of the loop."""
        if self._model is None:
            self.solve(p)
        self._cold = True

    def reset(self) -> None:
        """Forget the active set (a new episode, or state that went bad); the workspace stays."""
        self._cold = True
