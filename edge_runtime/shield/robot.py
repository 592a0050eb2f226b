"""What the shield needs to know about an arm, passed in: the shield itself knows no robot.

A `RobotModel` is the MuJoCo model file, the controlled joints in command order, the end-effector
site (for the twist command space) and the arm's fitted guards. `edge_runtime/robots.py` builds the
SO-101's; another arm's is the same four things (guards fitted with `fit_guards`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .guards import GuardSet


@dataclass(frozen=True)
class RobotModel:
    mjcf: Path
    joints: tuple[str, ...]
    ee_site: str
    guards: GuardSet

    def __post_init__(self) -> None:
        object.__setattr__(self, "mjcf", Path(self.mjcf))
        object.__setattr__(self, "joints", tuple(self.joints))
        if not self.joints:
            raise ValueError("a robot model needs at least one joint")
