"""The simulated world: physics stepping, the carried-until-touched hazard, still hazards, contacts."""

from __future__ import annotations

import mujoco
import numpy as np

from hardware.descriptions import SO101_ARM_JOINTS, SO101_GRIPPER_JOINT

from .motion import HazardMotion
from .scene import SceneSpec, build_model

ROBOT_BODIES = ("base", "shoulder", "upper_arm", "lower_arm", "wrist", "gripper", "moving_jaw_so101_v1")


class SimWorld:
    """One MuJoCo world. `step(targets, dt)` advances sim time by dt (no wall-clock pacing)."""

    def __init__(self, scene: SceneSpec, motion: HazardMotion | None = None) -> None:
        self.scene = scene
        self.model = build_model(scene)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in SO101_ARM_JOINTS])
        self.arm_dadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in SO101_ARM_JOINTS])
        self.gripper_qadr = m.jnt_qposadr[m.joint(SO101_GRIPPER_JOINT).id]
        self.arm_act = np.array([m.actuator(n).id for n in SO101_ARM_JOINTS])
        self.gripper_act = m.actuator(SO101_GRIPPER_JOINT).id
        self.hazard_body = m.body("hazard").id
        self.hazard_qadr = m.jnt_qposadr[m.joint("hazard_free").id]
        self.hazard_dadr = m.jnt_dofadr[m.joint("hazard_free").id]
        # Every hazard body, the carried one first; a still one rests where the scene put it.
        self.hazard_bodies = [self.hazard_body] + [m.body(f"hazard{i}").id for i in range(1, scene.n_hazards)]
        self._still_qadr = [m.jnt_qposadr[m.joint(f"hazard{i}_free").id] for i in range(1, scene.n_hazards)]
        self._still_rest = [np.array([*h.position, h.size[2]]) for h in scene.still]
        self.robot_bodies = {m.body(n).id for n in ROBOT_BODIES}
        # Geom ids, for the per-substep contact check (plain sets: it runs 25 times a step).
        self._hazard_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] in self.hazard_bodies}
        self._robot_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] in self.robot_bodies}
        start = np.array([*scene.hazard_position, scene.hazard_height])
        self.motion = motion or HazardMotion("stationary", start, np.array([1.0, 0.0]))
        self.carried = True
        self.touched = False

    @property
    def time(self) -> float:
        return float(self.data.time)

    def reset(self, q_arm: np.ndarray, gripper: float = 0.0) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.arm_qadr] = q_arm
        self.data.qpos[self.gripper_qadr] = gripper
        self.data.ctrl[self.arm_act] = q_arm
        self.data.ctrl[self.gripper_act] = gripper
        self.carried, self.touched = True, False
        self._carry(0.0)
        mujoco.mj_forward(self.model, self.data)

    def _carry(self, t: float) -> None:
        a = self.hazard_qadr
        self.data.qpos[a : a + 3] = self.motion.position(t)
        self.data.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
        d = self.hazard_dadr
        self.data.qvel[d : d + 3] = self.motion.velocity(t)
        self.data.qvel[d + 3 : d + 6] = 0.0

    def robot_hazard_contact(self) -> bool:
        hazard, robot = self._hazard_geoms, self._robot_geoms
        for a, b in self.data.contact.geom.tolist():
            if (a in hazard and b in robot) or (b in hazard and a in robot):
                return True
        return False

    def step(self, arm_targets: np.ndarray, gripper_target: float | None, dt: float) -> bool:
        """Hold the joint targets for dt seconds; return whether the robot touched the hazard."""
        self.data.ctrl[self.arm_act] = arm_targets
        if gripper_target is not None:
            self.data.ctrl[self.gripper_act] = gripper_target
        n = max(1, round(dt / self.model.opt.timestep))
        contact = False
        for _ in range(n):
            if self.carried:
                self._carry(self.data.time)
            mujoco.mj_step(self.model, self.data)
            if self.robot_hazard_contact():
                contact = True
                self.carried = False
        self.touched |= contact
        return contact

    def arm_q(self) -> np.ndarray:
        return self.data.qpos[self.arm_qadr].copy()

    def gripper_q(self) -> float:
        return float(self.data.qpos[self.gripper_qadr])

    def hazard_position(self) -> np.ndarray:
        """The hazard body's origin after the last step (its free joint's position)."""
        a = self.hazard_qadr
        return self.data.qpos[a : a + 3].copy()

    def commanded_hazard_position(self) -> np.ndarray:
        return self.motion.position(self.data.time)

    def hazard_positions(self) -> list[np.ndarray]:
        """Every hazard body's origin, the carried hazard first (`hazard_bodies`' order)."""
        return [self.hazard_position()] + [self.data.qpos[a : a + 3].copy() for a in self._still_qadr]

    def hazard_displacements(self) -> list[float]:
        """Per hazard, the sum over axes of |true - commanded| position (m), a still hazard's
        command being where it was put."""
        out = [float(np.abs(self.hazard_position() - self.commanded_hazard_position()).sum())]
        for a, rest in zip(self._still_qadr, self._still_rest, strict=True):
            out.append(float(np.abs(self.data.qpos[a : a + 3] - rest).sum()))
        return out

    def hazard_displacement(self) -> float:
        """The most displaced hazard's displacement (m): the collision criterion."""
        return max(self.hazard_displacements())

    def close(self) -> None:
        """Nothing to release: cameras own their renderers (hardware/sim/camera.py)."""
