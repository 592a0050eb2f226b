"""The guards' world poses at a joint state, for readers off the control thread.

The shield's kinematics belong to the loop thread; the camera panel (drawing the guards) and the
hazard fit (leaving the arm's own pixels out) pose the guards from other threads, each on a MjData
of its own.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from .ellipsoid import Ellipsoid
from .kinematics import ArmKinematics
from .robot import RobotModel


class GuardPoser:
    """Every guard's world pose at a joint state, on a MjData of its own."""

    def __init__(self, model: mujoco.MjModel, qpos_adr: np.ndarray, guards: Sequence) -> None:
        self.model, self.data = model, mujoco.MjData(model)
        self.qpos_adr = np.asarray(qpos_adr, dtype=int)
        self.bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, g.body) for g in guards]
        self.local = [g.local for g in guards]

    @classmethod
    def of(cls, shield) -> GuardPoser:
        return cls(shield.kin.model, shield.kin.qpos_adr, shield.guards)

    @classmethod
    def for_robot(cls, robot: RobotModel, guards: Sequence[str]) -> GuardPoser:
        """The named guards of `robot`, without building a shield (no program, no kernel)."""
        kin = ArmKinematics(robot.mjcf, robot.joints, robot.ee_site)
        return cls(kin.model, kin.qpos_adr, robot.guards.select(tuple(guards)))

    def poses(self, q: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(center, rotation, semi-axes) of every guard, world frame."""
        self.data.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        out = []
        for b, loc in zip(self.bodies, self.local, strict=True):
            xmat = self.data.xmat[b].reshape(3, 3)
            out.append((self.data.xpos[b] + xmat @ loc.center, xmat @ loc.rotation, loc.semi_axes))
        return out

    def ellipsoids(self, q: np.ndarray) -> list[Ellipsoid]:
        """The guards at q as world-frame ellipsoids."""
        return [Ellipsoid(c, r, a) for c, r, a in self.poses(q)]
