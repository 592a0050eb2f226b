"""A color-only camera through OpenCV's VideoCapture (the SO-101's wrist camera, a USB UVC device).

The wrist view feeds the policy only; depth and extrinsics are not needed for it.
"""

from __future__ import annotations

import glob
from typing import Any

import numpy as np

from hardware.device import Device


class ColorCameraUnavailable(RuntimeError):
    pass


class OpenCVColorCamera(Device):
    """A color-only UVC camera (the wrist camera the policy reads)."""

    def __init__(self, source: int | str, width: int = 640, height: int = 480) -> None:
        self.source, self.width, self.height = source, width, height
        self.name = f"opencv-{source}"
        self._cap: Any = None  # cv2.VideoCapture while connected

    @property
    def is_connected(self) -> bool:
        return self._cap is not None

    def connect(self) -> None:
        import os

        import cv2

        if (
            isinstance(self.source, str)
            and self.source.startswith("/dev/")
            and not os.path.exists(self.source)
        ):
            present = ", ".join(sorted(glob.glob("/dev/video*"))) or "none"
            raise ColorCameraUnavailable(
                f"wrist camera {self.source!r} does not exist; video devices: {present}"
            )
        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            present = ", ".join(sorted(glob.glob("/dev/video*"))) or "none"
            raise ColorCameraUnavailable(
                f"wrist camera {self.source!r} cannot be opened; video devices: {present}"
            )
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        self._cap = cap

    def read(self) -> np.ndarray:
        import cv2

        if self._cap is None:
            raise ColorCameraUnavailable(f"{self.name} is not connected")
        ok, bgr = self._cap.read()
        if not ok:
            raise ColorCameraUnavailable(f"{self.name}: no frame")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def disconnect(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
