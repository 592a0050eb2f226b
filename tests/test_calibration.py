"""Camera-to-base calibration: ArUco center in the camera, FK tip in the base, the rigid fit."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hardware.calibration import procedure as proc
from hardware.calibration.extrinsics import load_extrinsics
from hardware.camera import Intrinsics

INTR = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)


def render_marker(center_cam: np.ndarray, rot_cam: np.ndarray, length: float) -> np.ndarray:
    """An RGB image of the printed marker at a known pose: its corners projected, the image warped."""
    tile = proc.marker_image(0, 300)  # the marker with its white quiet zone (300 px black square)
    border = (tile.shape[0] - 300) // 2
    h = length / 2 * tile.shape[0] / 300  # the tile's outer half-size in metres
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    pts = (obj @ rot_cam.T + center_cam) @ INTR.matrix.T
    img_pts = (pts[:, :2] / pts[:, 2:]).astype(np.float32)
    n = tile.shape[0] - 1
    src = np.array([[0, 0], [n, 0], [n, n], [0, n]], np.float32)
    warped = cv2.warpPerspective(tile, cv2.getPerspectiveTransform(src, img_pts), (640, 480), borderValue=200)
    assert border > 0
    return cv2.cvtColor(warped, cv2.COLOR_GRAY2RGB)


def test_marker_center_is_found_in_the_camera_frame():
    center = np.array([0.05, -0.03, 0.6])
    rot = Rotation.from_euler("x", 160, degrees=True).as_matrix()  # facing the camera, tilted
    rgb = render_marker(center, rot, 0.04)
    got = proc.marker_center_in_camera(rgb, INTR, 0.04)
    assert np.linalg.norm(got - center) < 0.004
    with pytest.raises(proc.CalibrationError, match="no DICT_4X4_50 marker"):
        proc.marker_center_in_camera(np.full((480, 640, 3), 200, np.uint8), INTR, 0.04)


def test_rigid_fit_recovers_the_pose_and_reports_the_residual():
    rng = np.random.default_rng(1)
    r = Rotation.from_euler("xyz", [-120, 3, 40], degrees=True).as_matrix()
    t = np.array([0.35, -0.25, 0.45])
    base = rng.uniform([-0.1, -0.2, 0.0], [0.3, 0.2, 0.15], (8, 3))
    cam = (base - t) @ r  # p_cam = R^T (p_base - t)
    pairs = [proc.Pair(c + rng.normal(0, 0.001, 3), b) for c, b in zip(cam, base, strict=True)]
    ext, rms = proc.solve_rigid(pairs)
    assert np.allclose(ext.rotation, r, atol=0.02) and np.allclose(ext.translation, t, atol=0.005)
    assert 0.0005 < rms < 0.003
    with pytest.raises(proc.CalibrationError, match="at least 3"):
        proc.solve_rigid(pairs[:2])
    line = [proc.Pair(np.array([k, 0, 1.0]), np.array([k, 0, 0.0])) for k in (0.0, 0.1, 0.2)]
    with pytest.raises(proc.CalibrationError, match="collinear"):
        proc.solve_rigid(line)


def test_gripper_tip_forward_kinematics_agrees_with_the_shield_kinematics():
    from edge_runtime.bench.scenes import probe_shield

    kin = probe_shield().kin
    names = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")
    for q_deg in ([0, 0, 0, 0, 0], [40, -30, 50, 20, -60], [-90, 20, -40, 70, 10]):
        tip = proc.gripper_tip_in_base({f"{n}.pos": v for n, v in zip(names, q_deg, strict=True)})
        kin.update(np.radians(q_deg))
        assert np.allclose(tip, kin.end_effector()[0], atol=1e-9)


def test_touch_session_then_cli_solve_writes_extrinsics(tmp_path, capsys):
    """The whole procedure with a simulated rig: a camera looking at the table, a marker moved by hand."""
    from edge_runtime.app.cli import main
    from hardware.camera import Extrinsics, RGBDFrame

    r = Rotation.from_euler("xyz", [185, 8, 90], degrees=True).as_matrix()  # looking down at the table
    t = np.array([0.25, 0.0, 0.5])
    rng = np.random.default_rng(2)
    spots = [np.array([x, y, z]) for x, y, z in rng.uniform([0.18, -0.1, 0.0], [0.32, 0.1, 0.08], (6, 3))]
    state = {"k": 0}

    def read_frame():
        p_base = spots[state["k"]]
        center = r.T @ (p_base - t)
        rot = r.T @ Rotation.from_euler("z", 20 * state["k"], degrees=True).as_matrix()  # flat on the table
        return RGBDFrame(render_marker(center, rot, 0.04), np.zeros((480, 640), np.float32), 0.0, INTR,
                         Extrinsics(np.eye(3), np.zeros(3)))  # fmt: skip

    def read_joints():
        return {"tip": spots[state["k"]]}

    def prompt(text):
        if "Touch" in text:
            state["touched"] = True

    pairs_file = tmp_path / "ext.pairs.yaml"
    orig = proc.gripper_tip_in_base
    proc.gripper_tip_in_base = lambda joints: joints["tip"]  # the FK is tested above; here: the flow
    try:
        pairs = []
        for k in range(6):
            state["k"] = k
            pairs += proc.touch_marker_session(read_frame, read_joints, 1, 0.04, pairs_file, prompt)
    finally:
        proc.gripper_tip_in_base = orig
    proc.save_pairs(pairs_file, pairs)
    dmap = tmp_path / "rig.yaml"
    dmap.write_text(
        "arm: {backend: so101, port: /dev/ttyX}\n"
        f"camera: {{backend: d455, serial: '42', extrinsics: {tmp_path / 'ext.yaml'}}}\n"
        "workloads: {policy: {device: CPU, cadence: chunk}, barrier: {device: CPU, cadence: step}}\n"
    )
    assert main(["calibrate", "extrinsics", "--device-map", str(dmap), "--from-pairs", str(pairs_file)]) == 0
    assert "RMS residual" in capsys.readouterr().out
    ext = load_extrinsics(tmp_path / "ext.yaml", expect_camera="42")
    assert np.allclose(ext.rotation, r, atol=0.03) and np.linalg.norm(ext.translation - t) < 0.01
