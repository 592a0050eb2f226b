"""The external camera's pose in the robot base frame, as a YAML file written by calibration.

    camera: "123456789012"       # the serial it was calibrated for
    rotation: [[...], [...], [...]]   # p_base = rotation @ p_cam + translation (OpenCV camera axes)
    translation: [x, y, z]       # metres
    method: touch-marker | aruco-marker
    rms_mm: 2.1                  # fit residual
    pairs: 6
    created: 2026-12-13T10:00:00Z

Loading checks the file once: a missing key, a rotation that is not a rotation (orthonormal,
det +1), a translation that is not 3 finite numbers, or another camera's serial is an error that
names the file and the key.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import yaml

from bounded_yaml import YamlInputError, read_yaml_mapping
from hardware.camera import Extrinsics


class ExtrinsicsError(ValueError):
    pass


def load_extrinsics(path: Path, expect_camera: str | None = None) -> Extrinsics:
    path = Path(path)
    if not path.is_file():
        raise ExtrinsicsError(
            f"{path}: no camera extrinsics; calibrate first (README, Real robot: `edge-runtime calibrate`)"
        )
    try:
        data = read_yaml_mapping(path, ("camera", "rotation", "translation"))
    except YamlInputError as exc:
        raise ExtrinsicsError(str(exc)) from None
    if expect_camera is not None and str(data["camera"]) != str(expect_camera):
        raise ExtrinsicsError(
            f"{path}: camera: {data['camera']!r} is not the configured serial {expect_camera!r}"
        )
    try:
        r = np.array(data["rotation"], dtype=float)
        t = np.array(data["translation"], dtype=float)
    except (TypeError, ValueError):
        raise ExtrinsicsError(f"{path}: rotation/translation must be numbers") from None
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ExtrinsicsError(f"{path}: rotation: expected a 3x3 matrix, got shape {r.shape}")
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ExtrinsicsError(f"{path}: rotation: not a proper rotation (R^T R != I or det < 0)")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ExtrinsicsError(f"{path}: translation: expected 3 finite numbers, got {data['translation']!r}")
    return Extrinsics(rotation=r, translation=t)


def save_extrinsics(path: Path, camera: str, ext: Extrinsics, method: str, rms_mm: float, pairs: int) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "camera": str(camera),
        "rotation": np.round(ext.rotation, 9).tolist(),
        "translation": np.round(ext.translation, 6).tolist(),
        "method": method,
        "rms_mm": round(float(rms_mm), 3),
        "pairs": int(pairs),
        "created": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
