"""The runtime shield: ellipsoid geometry, the separation barrier, guards and the barrier program."""

from .barrier import BarrierCoefficients, max_separation, separation_barrier
from .config import ShieldConfig
from .ellipsoid import Ellipsoid
from .guards import GuardedEllipsoid, GuardSet, GuardSpec, fit_guards
from .kinematics import ArmKinematics
from .mvee import MVEEFit, fit_mvee
from .program import BarrierProgram, BarrierRow, QPSolution
from .result import ShieldResult
from .robot import RobotModel
from .shield import Shield

__all__ = [
    "ArmKinematics",
    "BarrierCoefficients",
    "BarrierProgram",
    "BarrierRow",
    "Ellipsoid",
    "GuardSet",
    "GuardSpec",
    "GuardedEllipsoid",
    "MVEEFit",
    "QPSolution",
    "RobotModel",
    "Shield",
    "ShieldConfig",
    "ShieldResult",
    "fit_guards",
    "fit_mvee",
    "max_separation",
    "separation_barrier",
]
