"""The shield's parameters and the bounds on what it is handed (past them: a hold, not a solve)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Annotated, Literal

from pydantic import Field, Strict

from ..configuration import bounded, check_bounds, dataclass_from_dict
from .guards import SO101_DEFAULT_GUARDS
from .program import SolveStatus

COMMAND_SPACES = ("joint-velocity", "ee-twist")
STEPS = ("compiled", "numpy")
STATUSES = tuple(s.value for s in SolveStatus)
# Inputs past these are broken numbers, not commands: they get a hold, not a solve.
MAX_JOINT_RAD = 100.0
MAX_COMMAND = 1e6  # rad/s or m/s
MAX_HAZARD_SPEED = 100.0  # m/s
MAX_HAZARD_MARGIN = 10.0  # m
MAX_GUARDS = 64  # an arm's links, with room; each guard is one row per hazard


_Rate = Annotated[float, bounded(0, 1000, open_lo=True)]
_Weight = Annotated[float, bounded(0, 1e6, open_lo=True)]


@dataclass(frozen=True)
class ShieldConfig:
    """Barrier parameters; defaults are the paper's (W = I/25, Wz = I, alpha = 10, gain 10).
    The field bounds apply to configuration files (`from_dict`)."""

    alpha: _Rate = 10.0
    command_weight: _Weight = 1.0 / 25.0
    z_weight: _Weight = 1.0
    z_gain: Annotated[float, bounded(0, 1000)] = 10.0
    dt: Annotated[float, bounded(0, 1, open_lo=True)] = 0.05
    # |u_i| <= limit (rad/s or m/s, rad/s)
    command_limit: Annotated[float, bounded(0, 1000, open_lo=True)] | None = None
    # every row keeps its plane this far (m) from the hazard, on top of h >= 0
    margin: Annotated[float, bounded(0, 0.5)] = 0.0
    failure_policy: Literal["nominal", "hold", "least-violation"] = "least-violation"
    hazard_velocity: Annotated[bool, Strict()] = False
    solver: Literal["daqp", "osqp"] = "daqp"
    command_space: Literal["joint-velocity", "ee-twist"] = "joint-velocity"
    guards: Annotated[tuple[str, ...], Field(max_length=MAX_GUARDS)] = SO101_DEFAULT_GUARDS
    pinv_damping: Annotated[float, bounded(0, 1)] = 1e-3
    # "compiled": the step in one numba pass (step_kernel), joint-velocity command space only;
    # "numpy": the reference path it is tested against (and what ee-twist always runs).
    step: Literal["compiled", "numpy"] = "compiled"

    def __post_init__(self) -> None:
        object.__setattr__(self, "guards", tuple(self.guards))
        check_bounds(self, "shield")
        if self.alpha * self.dt > 1.0:  # h_(k+1) >= (1 - alpha dt) h_k: past 1 the bound means nothing
            raise ValueError(
                f"shield.alpha {self.alpha!r} times the step {self.dt!r} s must be at most 1 "
                f"(alpha <= {1.0 / self.dt:g} at this rate)"
            )
        repeated = sorted(g for g, n in Counter(self.guards).items() if n > 1)
        if repeated:  # the same guard twice is the same row twice, not more protection
            raise ValueError(f"shield.guards names {', '.join(repeated)} more than once: {list(self.guards)}")

    @classmethod
    def from_dict(cls, data: dict, where: str = "shield") -> ShieldConfig:
        return dataclass_from_dict(cls, data, where)
