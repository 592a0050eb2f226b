"""DAQP (dual active set, exact): every solve from the problem's dense buffers."""

from __future__ import annotations

import numpy as np

from . import SolveStatus

# DAQP's exit flags: 1 optimal, 2 soft optimal, -1 primal infeasible, others are failures.
_FLAGS = {1: SolveStatus.OPTIMAL, 2: SolveStatus.OPTIMAL, -1: SolveStatus.INFEASIBLE}


def solve_dense(hdiag, target, a, upper, lower, sense) -> tuple[np.ndarray | None, SolveStatus, int]:
    """min 1/2 x' diag(hdiag) x - (hdiag * target)' x  s.t.  lower <= [x_box; a x] <= upper."""
    import daqp

    x, _, flag, info = daqp.solve(np.diag(hdiag), -hdiag * target, a, upper, lower, sense)
    status = _FLAGS.get(int(flag), SolveStatus.SOLVER_ERROR)
    return (np.asarray(x) if status.has_solution else None), status, int(info.get("iterations", 0))


class DaqpBackend:
    name = "daqp"

    def solve(self, p) -> tuple[np.ndarray | None, SolveStatus, int]:
        return solve_dense(p.hdiag, p.target, p.A, p.upper, p.lower, p.sense)

    def reset(self) -> None:
        """DAQP keeps no state between solves."""
