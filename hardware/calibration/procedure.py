"""Camera-to-base calibration by touching a printed ArUco marker with the gripper.

Each pair gives one point in both frames: the marker's center in the camera (OpenCV's ArUco
detection + solvePnP with the D455's intrinsics) and the gripper tip touching that center in the
base frame (the arm's joint angles through the SO-101 model's forward kinematics). With six or
more pairs spread over the workspace (different heights help), the rigid transform that maps
camera points onto base points is the least-squares rotation (Kabsch, via SciPy) and translation.
The fit residual is reported; above `MAX_RMS_MM` the result is refused.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from hardware.camera import Extrinsics, Intrinsics, RGBDFrame

ARUCO_DICT = "DICT_4X4_50"
MAX_RMS_MM = 10.0


class CalibrationError(ValueError):
    pass


@dataclass(frozen=True)
class Pair:
    camera: np.ndarray  # (3,) marker center in the camera frame, metres
    base: np.ndarray  # (3,) gripper tip in the base frame, metres


def solve_rigid(pairs: list[Pair]) -> tuple[Extrinsics, float]:
    """Least-squares p_base = R p_cam + t over the pairs; returns the pose and the RMS residual (m)."""
    from scipy.spatial.transform import Rotation

    if len(pairs) < 3:
        raise CalibrationError(f"need at least 3 pairs, got {len(pairs)}")
    cam = np.array([p.camera for p in pairs], float)
    base = np.array([p.base for p in pairs], float)
    cc, bc = cam - cam.mean(0), base - base.mean(0)
    if np.linalg.matrix_rank(cc, tol=1e-3) < 2:
        raise CalibrationError("the marker positions are (nearly) collinear: spread them over the table")
    rot, _ = Rotation.align_vectors(bc, cc)
    r = rot.as_matrix()
    t = base.mean(0) - r @ cam.mean(0)
    residual = base - (cam @ r.T + t)
    return Extrinsics(r, t), float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def marker_image(marker_id: int = 0, pixels: int = 600) -> np.ndarray:
    """The marker to print (a white border is added: detection needs a quiet zone)."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ARUCO_DICT))
    img = cv2.aruco.generateImageMarker(d, marker_id, pixels)
    return cv2.copyMakeBorder(
        img, pixels // 6, pixels // 6, pixels // 6, pixels // 6, cv2.BORDER_CONSTANT, value=255
    )


def marker_center_in_camera(
    rgb: np.ndarray, intrinsics: Intrinsics, marker_length: float, marker_id: int | None = None
) -> np.ndarray:
    """The marker's center in the camera frame (metres), from its four corners and its printed size."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ARUCO_DICT))
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # corners to a fraction of a pixel
    corners, ids, _ = cv2.aruco.ArucoDetector(d, params).detectMarkers(gray)
    if ids is None or len(ids) == 0:
        raise CalibrationError(f"no {ARUCO_DICT} marker in the image")
    found = [i for i, v in enumerate(ids.ravel()) if marker_id is None or v == marker_id]
    if len(found) != 1:
        raise CalibrationError(
            f"expected one marker{'' if marker_id is None else f' id {marker_id}'}, "
            f"found ids {ids.ravel().tolist()}"
        )
    h = marker_length / 2
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float32)
    ok, _rvec, tvec = cv2.solvePnP(
        obj, corners[found[0]].reshape(4, 2), intrinsics.matrix, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if not ok:
        raise CalibrationError("solvePnP failed on the marker corners")
    return tvec.ravel()


def gripper_tip_in_base(joints_deg: dict[str, float], model_path: Path | None = None) -> np.ndarray:
    """Forward kinematics of the SO-101 model's `gripperframe` site (between the fingertips)."""
    import mujoco

    from hardware.descriptions import SO101_ARM_JOINTS, SO101_EE_SITE, so101_mjcf

    model = mujoco.MjModel.from_xml_path(str(so101_mjcf(model_path)))
    data = mujoco.MjData(model)
    for j in SO101_ARM_JOINTS:
        data.qpos[model.jnt_qposadr[model.joint(j).id]] = np.radians(joints_deg[f"{j}.pos"])
    mujoco.mj_kinematics(model, data)
    return data.site(SO101_EE_SITE).xpos.copy()


def save_pairs(path: Path, pairs: list[Pair]) -> None:
    Path(path).write_text(
        yaml.safe_dump(
            [{"camera": p.camera.round(6).tolist(), "base": p.base.round(6).tolist()} for p in pairs]
        )
    )


def load_pairs(path: Path) -> list[Pair]:
    try:
        rows = yaml.safe_load(Path(path).read_text())
        return [
            Pair(np.array(r["camera"], float).reshape(3), np.array(r["base"], float).reshape(3)) for r in rows
        ]
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: cannot read calibration pairs ({exc})") from None


def touch_marker_session(
    read_frame: Callable[[], RGBDFrame],
    read_joints: Callable[[], dict[str, float]],
    n_pairs: int,
    marker_length: float,
    pairs_file: Path,
    prompt: Callable[[str], str] = input,
    attempts: int = 3,
) -> list[Pair]:
    """The interactive loop (arm torque off, moved by hand); every pair is saved as it is taken."""
    pairs: list[Pair] = []
    misses = 0
    while len(pairs) < n_pairs:
        k = len(pairs) + 1
        prompt(f"[{k}/{n_pairs}] Put the marker at a new spot, keep the arm out of view, press Enter ")
        frame = read_frame()
        try:
            cam = marker_center_in_camera(frame.color, frame.intrinsics, marker_length)
        except CalibrationError as exc:
            misses += 1
            if misses >= attempts:
                raise CalibrationError(
                    f"{exc} ({misses} times in a row: is the marker in view and flat?)"
                ) from None
            print(f"  {exc}; try again")
            continue
        misses = 0
        prompt(f"[{k}/{n_pairs}] Touch the marker's center with the closed gripper's tip, press Enter ")
        pairs.append(Pair(cam, gripper_tip_in_base(read_joints())))
        save_pairs(pairs_file, pairs)
        print(f"  camera {np.round(cam, 3).tolist()} m, base {np.round(pairs[-1].base, 3).tolist()} m")
    return pairs
