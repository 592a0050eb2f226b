"""What one filtered command came to, and the counts over a run."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .program import SolveStatus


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
