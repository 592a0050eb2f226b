"""`edge-runtime run` on the real rig: the SO-101 follower, the external D455, a wrist camera.

Opening the rig tries every part the device map names (arm, camera, wrist camera, detector,
pi0.5 export) and, if any is missing, releases what did open (torque off) and reports all of them
on one line; `run` then exits 2. Episodes on the rig run through the same driver as the
simulator's (`edge_runtime.episode.run_real_episode`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hardware.calibration.extrinsics import ExtrinsicsError
from hardware.opencv_camera import ColorCameraUnavailable, OpenCVColorCamera
from hardware.realsense.d455 import CameraUnavailable, D455Camera, D455Config
from hardware.so101.arm import ArmUnavailable, SO101Arm, SO101Config
from hardware.so101.safety import ArmFault


class RigUnavailable(RuntimeError):
    pass


def arm_config(dmap) -> SO101Config:
    a = dmap.arm
    tuning = {
        k: getattr(a, k) for k in ("max_step_deg", "hold_s", "io_timeout_ms") if getattr(a, k) is not None
    }
    return SO101Config(
        port=a.port or "/dev/ttyACM0",
        id=a.id or "my_so101_follower",
        calibration_dir=Path(a.calibration_dir) if a.calibration_dir else None,
        **tuning,
    )


def camera_config(dmap) -> D455Config:
    c = dmap.camera
    if not c.serial or not c.extrinsics:
        raise RigUnavailable(f"{dmap.path}: camera.serial and camera.extrinsics are required for the D455")
    stream = {
        k: getattr(c, k)
        for k in ("width", "height", "fps", "timeout_ms", "hold_s")
        if getattr(c, k) is not None
    }
    return D455Config(serial=c.serial, extrinsics=Path(c.extrinsics), **stream)


@dataclass
class Rig:
    arm: SO101Arm | None = None
    camera: D455Camera | None = None
    wrist: OpenCVColorCamera | None = None
    detector: object | None = None

    def close(self) -> None:
        for part in (self.wrist, self.camera, self.arm):
            if part is not None:
                try:
                    part.disconnect()
                except Exception:
                    pass


def open_rig(run) -> Rig:
    """Connect every part; RigUnavailable lists everything that is missing, one part per line."""
    from .perception.grounding_dino import DetectorUnavailable

    dmap, rig, problems = run.dmap, Rig(), []
    if dmap.arm.backend != "so101" or dmap.camera.backend != "d455":
        raise RigUnavailable("the real rig needs arm.backend: so101 and camera.backend: d455 together")
    try:
        arm = SO101Arm(arm_config(dmap))
        arm.connect()
        rig.arm = arm
    except (ArmUnavailable, ArmFault) as exc:
        problems.append(f"arm: {exc}")
    try:
        cam = D455Camera(camera_config(dmap))
        cam.connect()
        rig.camera = cam
    except (CameraUnavailable, ExtrinsicsError, RigUnavailable) as exc:
        problems.append(f"camera: {exc}")
    if dmap.camera.wrist is not None:
        try:
            wrist = OpenCVColorCamera(dmap.camera.wrist)
            wrist.connect()
            rig.wrist = wrist
        except ColorCameraUnavailable as exc:
            problems.append(str(exc))
    if dmap.detector_options.model_dir is None:
        problems.append(
            "detector: the real rig needs workloads.detector.options.model_dir (a Grounding DINO export)"
        )
    else:
        try:
            rig.detector = run.model_detector()
        except DetectorUnavailable as exc:
            problems.append(str(exc))
    if dmap.policy_options.kind == "scripted":
        problems.append(
            "policy: the scripted policy only runs in simulation; set workloads.policy.options.kind: "
            "pi05 or lerobot-async"
        )
    else:
        try:
            run.load_policy()
        except Exception as exc:
            problems.append(str(exc))
    if problems:
        rig.close()
        lines = "\n".join(f"  - {' '.join(p.split())}" for p in problems)  # whole, one line each
        raise RigUnavailable(f"the real rig cannot start; {len(problems)} part(s) missing:\n{lines}")
    return rig
