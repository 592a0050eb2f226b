"""The arm interface every backend implements (lerobot's Robot shape)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from hardware.descriptions import SO101_ARM_JOINTS, SO101_GRIPPER_JOINT

# lerobot's SO-101 observation/action keys: "<motor>.pos", degrees for the arm joints,
# 0..100 for the gripper.
ARM_KEYS = tuple(f"{j}.pos" for j in SO101_ARM_JOINTS)
GRIPPER_KEY = f"{SO101_GRIPPER_JOINT}.pos"


class ArmFault(RuntimeError):
    """The arm cannot be controlled safely; its backend has turned torque off. The loop ends."""


@runtime_checkable
class Arm(Protocol):
    name: str

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None: ...

    def get_observation(self) -> dict[str, float]: ...

    def send_action(self, action: dict[str, float]) -> dict[str, float]: ...

    def disconnect(self) -> None: ...
