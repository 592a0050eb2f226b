"""One adapter per QP backend, behind one small interface (in the spirit of qpsolvers):

    adapter.solve(problem) -> (x or None, SolveStatus, iterations)

`problem` is the program's persistent buffers (Hessian diagonal, target, rows, bounds). An adapter
reports what its solver says, mapped to `SolveStatus`; the program then accepts x only after its
own residual check (`BarrierProgram.meets_constraints`).
"""

from __future__ import annotations

from enum import Enum
from typing import Protocol

import numpy as np


class SolveStatus(str, Enum):
    """A solve's outcome. A `str` enum: it compares equal to, and prints as, its value."""

    OPTIMAL = "optimal"
    INACCURATE = "inaccurate"  # the solver stopped short of its tolerance (OSQP "solved inaccurate")
    INFEASIBLE = "infeasible"
    SOLVER_ERROR = "solver_error"
    INVALID_INPUT = "invalid_input"  # set by the shield, before any solve

    def __str__(self) -> str:
        return self.value

    @property
    def has_solution(self) -> bool:
        """Whether x is worth a residual check."""
        return self in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE)


class SolverBackend(Protocol):
    """What the program asks of a backend: solve its loaded buffers, forget warm starts."""

    name: str

    def solve(self, p, f: np.ndarray | None = None) -> tuple[np.ndarray | None, SolveStatus, int]: ...

    def reset(self) -> None: ...
