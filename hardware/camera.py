"""The RGB-D camera interface every backend implements (lerobot's Camera shape), and its frame."""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass

import numpy as np

from hardware.device import Device


class CameraStopped(RuntimeError):
    """Frames stopped arriving for longer than the camera's hold bound. The loop ends: the hazard
    estimate can no longer be kept current."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the color stream (depth is registered to it), OpenCV convention."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Extrinsics:
    """Camera pose in the robot base frame: p_base = rotation @ p_cam + translation.
    Camera axes are OpenCV's: x right, y down, z forward (optical axis)."""

    rotation: np.ndarray
    translation: np.ndarray


@dataclass(frozen=True)
class RGBDFrame:
    color: np.ndarray  # (H, W, 3) uint8, RGB
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, registered to color; 0 = none
    timestamp: float  # seconds (device clock, or sim time)
    intrinsics: Intrinsics
    extrinsics: Extrinsics


class RGBDCamera(Device):
    """Color with depth registered to it, and the camera's pose in the robot base."""

    @abstractmethod
    def read(self) -> RGBDFrame: ...
