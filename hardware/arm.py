"""The arm interface every backend implements (lerobot's Robot shape)."""

from __future__ import annotations

from abc import abstractmethod

import numpy as np

from hardware.descriptions import SO101_ARM_JOINTS, SO101_GRIPPER_JOINT
from hardware.device import Device

# lerobot's SO-101 observation/action keys: "<motor>.pos", degrees for the arm joints,
# 0..100 for the gripper.
ARM_KEYS = tuple(f"{j}.pos" for j in SO101_ARM_JOINTS)
GRIPPER_KEY = f"{SO101_GRIPPER_JOINT}.pos"


class ArmFault(RuntimeError):
    """The arm cannot be controlled safely; its backend has turned torque off. The loop ends."""


class Arm(Device):
    """Observations and actions are lerobot's: "<motor>.pos" keys. `joint_keys` are the keys of the
    joints a controller commands (the gripper is not one); the loop takes them from the arm."""

    joint_keys: tuple[str, ...] = ARM_KEYS

    @abstractmethod
    def get_observation(self) -> dict[str, float]: ...

    @abstractmethod
    def send_action(self, action: dict[str, float]) -> dict[str, float]:
        """Send joint targets; returns what was actually sent (after the backend's own limits)."""

    def next_target_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The box (rad, per commanded joint) the next `send_action` passes unchanged, where the
        backend clips or rate-limits targets (the shield then certifies inside it); None: no box."""
        return None
