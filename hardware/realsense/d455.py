"""The external RealSense D455 through pyrealsense2: color + depth aligned to color, in metres.

- Streams: color (RGB8) and depth (Z16) at the configured resolution and rate, from the device
  with the configured serial; depth is aligned to the color stream (`rs.align(rs.stream.color)`),
  so one pixel indexes both, and scaled by the device's depth unit into metres (0 = no depth).
- Intrinsics are read from the device's color stream (after alignment they are the depth's too).
  The D455 color stream's Brown-Conrady coefficients are small; the pinhole model ignores them.
- Extrinsics (camera pose in the robot base) come from a calibration file (`extrinsics.py`).
- Timestamps are the device's frame timestamps, in seconds.
- Frame timeout: a read waits `timeout_ms`; a missed frame returns the last one (stale) for up to
  `hold_s`, then `CameraStopped` is raised, and the loop ends: the arm holds, torque goes off.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hardware.calibration.extrinsics import ExtrinsicsError, load_extrinsics
from hardware.camera import CameraStopped, Extrinsics, Intrinsics, RGBDCamera, RGBDFrame


class CameraUnavailable(RuntimeError):
    """The camera cannot be opened (SDK missing, device not connected, bad configuration)."""


@dataclass(frozen=True)
class D455Config:
    serial: str
    extrinsics: Path
    width: int = 640
    height: int = 480
    fps: int = 30
    timeout_ms: int = 200
    hold_s: float = 0.5


def intrinsics_from_rs(intr) -> Intrinsics:
    """pyrealsense2.intrinsics -> ours (OpenCV convention; RealSense's ppx/ppy are cx/cy)."""
    return Intrinsics(
        float(intr.fx), float(intr.fy), float(intr.ppx), float(intr.ppy), int(intr.width), int(intr.height)
    )


def depth_to_metres(z16: np.ndarray, depth_scale: float) -> np.ndarray:
    """Raw Z16 depth units -> float32 metres; 0 stays 0 (no measurement)."""
    if z16.dtype != np.uint16:
        raise ValueError(f"expected uint16 Z16 depth, got {z16.dtype}")
    if not 0 < depth_scale < 1:
        raise ValueError(f"depth scale must be in (0, 1) metres per unit, got {depth_scale}")
    return z16.astype(np.float32) * np.float32(depth_scale)


def connected_devices(rs=None) -> list[tuple[str, str]]:
    """(name, serial) of every RealSense the SDK enumerates."""
    if rs is None:
        import pyrealsense2

        rs = pyrealsense2
    out = []
    for dev in rs.context().query_devices():
        out.append((dev.get_info(rs.camera_info.name), dev.get_info(rs.camera_info.serial_number)))
    return out


class StaleFramePolicy:
    """Serve the last frame through short dropouts; raise once they last longer than `hold_s`."""

    def __init__(self, hold_s: float, clock=time.monotonic) -> None:
        self.hold_s, self.clock = hold_s, clock
        self.last: RGBDFrame | None = None
        self._missing_since: float | None = None
        self.missed = 0

    def arrived(self, frame: RGBDFrame) -> RGBDFrame:
        self.last, self._missing_since = frame, None
        return frame

    def missing(self, why: str) -> RGBDFrame:
        self.missed += 1
        now = self.clock()
        if self._missing_since is None:
            self._missing_since = now
        if self.last is None or now - self._missing_since > self.hold_s:
            raise CameraStopped(f"no frame for {now - self._missing_since:.2f} s ({why})")
        return self.last


def missing_pyrealsense2(exc: ImportError) -> str:
    """What to install when pyrealsense2 does not import: the wheel, or the system library it
    loads (the wheel is there but libusb, which it links against, is not: a bare Debian)."""
    text = str(exc)
    if ".so" in text:
        lib = text.split(":", 1)[0].strip()
        return (
            f"pyrealsense2 is installed but cannot load {lib} ({text}): install it "
            "(Debian/Ubuntu: sudo apt-get install libusb-1.0-0)"
        )
    return "pyrealsense2 is not installed: pip install -e '.[robot]' (in the edge-runtime checkout)"


class D455Camera(RGBDCamera):
    """lerobot-shaped camera: connect, read, disconnect; a context manager."""

    def __init__(self, config: D455Config) -> None:
        self.config = config
        self.name = f"d455-{config.serial}"
        self.extrinsics: Extrinsics | None = None
        self.intrinsics: Intrinsics | None = None
        self.depth_scale: float | None = None
        self.policy = StaleFramePolicy(config.hold_s)
        self._pipeline = None
        self._wait = None  # (timeout_ms) -> (ok, frameset): the pipeline's, or any frame source
        self._align = None

    def connect(self, require_extrinsics: bool = True) -> None:
        """Open the streams; `require_extrinsics=False` is for calibrating them."""
        try:
            import pyrealsense2 as rs
        except ImportError as exc:
            raise CameraUnavailable(missing_pyrealsense2(exc)) from None
        problems = []
        found = connected_devices(rs)
        if self.config.serial not in {s for _, s in found}:
            listing = ", ".join(f"{n} (serial {s})" for n, s in found) or "none"
            problems.append(f"no RealSense with serial {self.config.serial}; connected: {listing}")
        try:
            self.extrinsics = load_extrinsics(self.config.extrinsics, expect_camera=self.config.serial)
        except ExtrinsicsError as exc:
            if require_extrinsics:
                problems.append(str(exc))
            self.extrinsics = Extrinsics(np.eye(3), np.zeros(3))  # camera frame, until calibrated
        if problems:
            raise CameraUnavailable("; ".join(problems))
        c = self.config
        cfg = rs.config()
        cfg.enable_device(c.serial)
        cfg.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        cfg.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(cfg)
        except RuntimeError as exc:
            raise CameraUnavailable(
                f"{self.name}: cannot start {c.width}x{c.height}@{c.fps}: {exc}"
            ) from None
        color = profile.get_stream(rs.stream.color).as_video_stream_profile()
        self._pipeline = pipeline
        self.attach(
            pipeline.try_wait_for_frames,
            float(profile.get_device().first_depth_sensor().get_depth_scale()),
            intrinsics_from_rs(color.get_intrinsics()),
            self.extrinsics,
        )

    def attach(
        self, wait_for_frames, depth_scale: float, intrinsics: Intrinsics, extrinsics: Extrinsics
    ) -> None:
        """Read from a frame source: the started pipeline, or (tests) a software device's syncer."""
        import pyrealsense2 as rs

        self._wait, self.depth_scale = wait_for_frames, depth_scale
        self.intrinsics, self.extrinsics = intrinsics, extrinsics
        self._align = rs.align(rs.stream.color)

    def read(self) -> RGBDFrame:
        if self._wait is None:
            raise CameraUnavailable(f"{self.name} is not connected")
        deadline = time.monotonic() + self.config.timeout_ms * 1e-3
        while True:  # a syncer may hand over a frameset before both streams are in it
            left_ms = max(1, int((deadline - time.monotonic()) * 1e3))
            ok, frames = self._wait(left_ms)
            if ok:
                aligned = self._align.process(frames)
                color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
                if color and depth:
                    break
            if time.monotonic() >= deadline:
                return self.policy.missing(f"no complete frameset within {self.config.timeout_ms} ms")
        frame = RGBDFrame(
            color=np.asanyarray(color.get_data()).copy(),
            depth=depth_to_metres(np.asanyarray(depth.get_data()), self.depth_scale),
            timestamp=color.get_timestamp() * 1e-3,
            intrinsics=self.intrinsics,
            extrinsics=self.extrinsics,
        )
        return self.policy.arrived(frame)

    @property
    def is_connected(self) -> bool:
        return self._wait is not None

    def disconnect(self) -> None:
        self._wait = None
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            finally:
                self._pipeline = None
