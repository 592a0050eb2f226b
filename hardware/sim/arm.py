"""Simulated SO-101 behind the `Arm` interface: lerobot keys and units, sim time per action."""

from __future__ import annotations

import math

import numpy as np

from hardware.arm import ARM_KEYS, GRIPPER_KEY, Arm

from .world import SimWorld


class SimSO101Arm(Arm):
    """Each `send_action` holds the targets for one control period `dt` of sim time."""

    name = "sim-so101"

    def __init__(self, world: SimWorld, dt: float = 0.05) -> None:
        self.world = world
        self.dt = dt
        self._connected = False
        m = world.model
        jid = m.joint("gripper").id
        self._grip_lo, self._grip_hi = m.jnt_range[jid]
        self.last_contact = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def _require(self) -> None:
        if not self._connected:
            raise RuntimeError("sim-so101 is not connected; call connect() first")

    def get_observation(self) -> dict[str, float]:
        self._require()
        q = np.degrees(self.world.arm_q())
        obs = {k: float(v) for k, v in zip(ARM_KEYS, q, strict=True)}
        g = (self.world.gripper_q() - self._grip_lo) / (self._grip_hi - self._grip_lo)
        obs[GRIPPER_KEY] = float(100.0 * g)
        return obs

    def send_action(self, action: dict[str, float]) -> dict[str, float]:
        """Joint targets in degrees (and gripper 0..100); missing keys hold their last target."""
        self._require()
        ctrl = self.world.data.ctrl
        targets = ctrl[self.world.arm_act].copy()
        for i, key in enumerate(ARM_KEYS):
            if key in action:
                value = float(action[key])
                if not math.isfinite(value):
                    raise ValueError(f"action {key} is not finite: {value}")
                targets[i] = math.radians(value)
        grip = None
        if GRIPPER_KEY in action:
            grip = self._grip_lo + (self._grip_hi - self._grip_lo) * float(action[GRIPPER_KEY]) / 100.0
        self.last_contact = self.world.step(targets, grip, self.dt)
        sent = {k: math.degrees(v) for k, v in zip(ARM_KEYS, targets, strict=True)}
        if grip is not None:
            sent[GRIPPER_KEY] = float(action[GRIPPER_KEY])
        return sent
