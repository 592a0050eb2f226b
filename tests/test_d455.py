"""The D455 backend at its true boundary: librealsense's own enumeration, alignment and frames.

No camera is attached here. Enumeration is the real SDK's (it finds none); frames come from a
librealsense software device (depth + color sensors with intrinsics, depth units and a
depth-to-color extrinsic), so `rs.align` and the unit conversion are the SDK's, not ours.
"""

from __future__ import annotations

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2", exc_type=ImportError)  # libusb missing: skip

from hardware.calibration.extrinsics import ExtrinsicsError, load_extrinsics, save_extrinsics  # noqa: E402
from hardware.camera import Extrinsics  # noqa: E402
from hardware.realsense.d455 import (  # noqa: E402
    CameraStopped,
    CameraUnavailable,
    D455Camera,
    D455Config,
    StaleFramePolicy,
    connected_devices,
    depth_to_metres,
    intrinsics_from_rs,
)

W, H = 64, 48


def _intr(fx=50.0, width=W, height=H):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = width, height, fx, fx, width / 2, height / 2
    i.model, i.coeffs = rs.distortion.none, [0.0] * 5
    return i


class SoftwareD455:
    """Depth (Z16, 1 mm units) and color (RGB8) sensors, 6 cm apart along x, into a syncer."""

    def __init__(self, baseline=0.06, width=W, height=H, fx=50.0):
        self.width, self.height, self.fx = width, height, fx
        self.dev = rs.software_device()
        self.depth_s, self.color_s = self.dev.add_sensor("Depth"), self.dev.add_sensor("Color")
        self.dprof = self.depth_s.add_video_stream(self._stream(rs.stream.depth, 0, 2, rs.format.z16))
        self.cprof = self.color_s.add_video_stream(self._stream(rs.stream.color, 1, 3, rs.format.rgb8))
        self.depth_s.add_read_only_option(rs.option.depth_units, 0.001)
        ext = rs.extrinsics()
        ext.rotation, ext.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [baseline, 0.0, 0.0]
        self.dprof.register_extrinsics_to(self.cprof, ext)
        self.dev.create_matcher(rs.matchers.default)
        self.sync = rs.syncer()
        self.depth_s.open(self.dprof)
        self.color_s.open(self.cprof)
        self.depth_s.start(self.sync)
        self.color_s.start(self.sync)
        self.n = 0

    def _stream(self, kind, uid, bpp, fmt):
        s = rs.video_stream()
        s.type, s.index, s.uid, s.fps, s.bpp, s.fmt = kind, 0, uid, 30, bpp, fmt
        s.width, s.height, s.intrinsics = self.width, self.height, _intr(self.fx, self.width, self.height)
        return s

    def push(self, depth_mm: np.ndarray, color: np.ndarray) -> None:
        self.n += 1
        for sensor, prof, data, bpp in (
            (self.depth_s, self.dprof, depth_mm, 2),
            (self.color_s, self.cprof, color, 3),
        ):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = data, bpp, self.width * bpp
            f.timestamp, f.domain, f.frame_number = (
                1000.0 * self.n / 30,
                rs.timestamp_domain.hardware_clock,
                self.n,
            )
            f.profile = prof.as_video_stream_profile()
            sensor.on_video_frame(f)


def _camera(tmp_path, **kw) -> D455Camera:
    return D455Camera(D455Config(serial="123", extrinsics=tmp_path / "ext.yaml", timeout_ms=100, **kw))


def test_frames_are_aligned_to_color_in_metres_with_device_timestamps(tmp_path):
    sw = SoftwareD455()
    cam = _camera(tmp_path)
    pose = Extrinsics(np.eye(3), np.array([0.1, 0.2, 0.3]))
    cam.attach(sw.sync.try_wait_for_frames, 0.001, intrinsics_from_rs(_intr()), pose)
    depth = np.zeros((H, W), np.uint16)
    depth[20:28, 30:34] = 1500  # a patch at 1.5 m
    color = np.zeros((H, W, 3), np.uint8)
    color[..., 0] = 200
    sw.push(depth, color)
    sw.push(depth, color)  # the syncer pairs depth and color once the next frames arrive
    frame = cam.read()
    assert frame.depth.dtype == np.float32 and frame.color.shape == (H, W, 3) and frame.color[0, 0, 0] == 200
    ys, xs = np.nonzero(frame.depth)
    assert np.allclose(frame.depth[ys, xs], 1.5)
    # Aligned to color: the patch moves by fx * baseline / z = 50 * 0.06 / 1.5 = 2 px.
    assert xs.min() - 30 == pytest.approx(2, abs=1) and (ys.min(), ys.max()) == (20, 27)
    assert min(abs(frame.timestamp - k / 30) for k in (1, 2)) < 1e-6  # the device clock, in seconds
    assert frame.intrinsics.fx == 50.0 and np.allclose(frame.extrinsics.translation, [0.1, 0.2, 0.3])


def test_missed_frames_serve_the_last_one_then_stop(tmp_path):
    sw = SoftwareD455()
    cam = _camera(tmp_path, hold_s=0.25)
    cam.attach(
        sw.sync.try_wait_for_frames, 0.001, intrinsics_from_rs(_intr()), Extrinsics(np.eye(3), np.zeros(3))
    )
    with pytest.raises(CameraStopped):  # nothing ever arrived: nothing to hold
        cam.read()
    for _ in range(2):
        sw.push(np.full((H, W), 800, np.uint16), np.zeros((H, W, 3), np.uint8))
    assert cam.read().depth.max() == pytest.approx(0.8)  # (aligned: a border has no depth)
    stale = [cam.read() for _ in range(2)]  # nothing new: the last good frame is served
    assert stale[-1] is cam.policy.last and cam.policy.missed >= 1
    with pytest.raises(CameraStopped, match="no frame for"):
        for _ in range(10):
            cam.read()


def test_stale_policy_bound():
    now = [0.0]
    p = StaleFramePolicy(0.5, clock=lambda: now[0])
    frame = object()
    p.arrived(frame)
    assert p.missing("x") is frame
    now[0] = 0.6
    with pytest.raises(CameraStopped):
        p.missing("x")


def test_units_and_intrinsics_conversion():
    z = np.array([[0, 1000, 65535]], np.uint16)
    assert depth_to_metres(z, 0.001).tolist() == [[0.0, 1.0, pytest.approx(65.535)]]
    with pytest.raises(ValueError, match="uint16"):
        depth_to_metres(z.astype(np.int32), 0.001)
    with pytest.raises(ValueError, match="depth scale"):
        depth_to_metres(z, 1.5)
    i = intrinsics_from_rs(_intr(fx=381.5))
    assert (i.fx, i.cx, i.cy, i.width, i.height) == (381.5, 32.0, 24.0, W, H)


def test_no_device_names_the_serial_and_lists_what_is_connected(tmp_path):
    assert connected_devices() == []  # the SDK's own enumeration: nothing on this machine
    with pytest.raises(
        CameraUnavailable, match=r"no RealSense with serial 123; connected: none.*no camera extrinsics"
    ):
        _camera(tmp_path).connect()


def test_extrinsics_file_round_trip_and_errors(tmp_path):
    from scipy.spatial.transform import Rotation

    r = Rotation.from_euler("xyz", [100, 5, -30], degrees=True).as_matrix()
    path = tmp_path / "ext.yaml"
    save_extrinsics(path, "123", Extrinsics(r, np.array([0.4, -0.1, 0.5])), "touch-marker", 2.5, 6)
    ext = load_extrinsics(path, expect_camera="123")
    assert np.allclose(ext.rotation, r, atol=1e-8) and np.allclose(ext.translation, [0.4, -0.1, 0.5])
    with pytest.raises(ExtrinsicsError, match="is not the configured serial '999'"):
        load_extrinsics(path, expect_camera="999")
    text = path.read_text()
    path.write_text(text.replace("camera:", "kamera:"))
    with pytest.raises(ExtrinsicsError, match="missing key 'camera'"):
        load_extrinsics(path)
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera: '1'\nrotation: [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\ntranslation: [0, 0, 0]\n")
    with pytest.raises(ExtrinsicsError, match="not a proper rotation"):
        load_extrinsics(bad)
    bad.write_text("camera: '1'\nrotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\ntranslation: [0, .nan, 0]\n")
    with pytest.raises(ExtrinsicsError, match="translation"):
        load_extrinsics(bad)
    with pytest.raises(ExtrinsicsError, match="calibrate first"):
        load_extrinsics(tmp_path / "none.yaml")
