"""`edge-runtime run` on the real rig: the SO-101 follower, the external D455, a wrist camera.

Opening the rig tries every part the device map names (arm, camera, wrist camera, detector,
pi0.5 export) and, if any is missing, releases what did open (torque off) and reports all of them
on one line; `run` then exits 2. An episode on the rig (`run_real_episode`) is assembled exactly as
a simulated one (`loop.assembly.EpisodeAssembly`: the same reset perception, hazard source,
shield, recovery, chunk pass and loop) on a `RealRig` instead of a `SimRig`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hardware.calibration.extrinsics import ExtrinsicsError
from hardware.opencv_camera import ColorCameraUnavailable, OpenCVColorCamera
from hardware.realsense.d455 import CameraUnavailable, D455Camera, D455Config
from hardware.so101.arm import ArmUnavailable, SO101Arm, SO101Config
from hardware.so101.safety import ArmFault

from ..loop.assembly import EpisodeHooks
from ..loop.episode_config import deployed_config
from ..loop.hazard_set import HazardSet
from ..policy.factory import episode_policy
from ..policy.observation import ImageFeed

if TYPE_CHECKING:
    from hardware.camera import RGBDFrame

    from ..loop.scheduler import ControlLoop
    from ..perception.detector import Detector
    from .session import Session


class RigUnavailable(RuntimeError):
    pass


def arm_config(dmap) -> SO101Config:
    a = dmap.arm
    tuning = {
        k: getattr(a, k)
        for k in ("max_step_deg", "hold_s", "io_timeout_ms", "setup_timeout_ms")
        if getattr(a, k) is not None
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
class RigParts:
    """What `open_rig` connected, kept for the whole run."""

    arm: SO101Arm | None = None
    camera: D455Camera | None = None
    wrist: OpenCVColorCamera | None = None
    detector: Detector | None = None

    def close(self) -> None:
        for part in (self.wrist, self.camera, self.arm):
            if part is not None:
                try:
                    part.disconnect()
                except Exception:
                    pass


class RealRig:
    """One episode's view of the connected parts, as a `loop.rig.Rig`. The camera is read once per
    flow update (on the loop's thread); the policy takes that same frame rather than a read of its
    own, and where the arm is comes from the loop's last reading once the loop runs (a detection
    thread must not share the servo bus with it)."""

    realtime = True
    hold_faults: tuple[type[BaseException], ...] = (ArmFault,)

    def __init__(self, parts: RigParts) -> None:
        if parts.camera is None or parts.arm is None or parts.detector is None:
            raise RigUnavailable("the real rig is not connected (its arm, camera or detector is missing)")
        self.arm, self.camera, self.wrist, self.detector = (
            parts.arm,
            parts.camera,
            parts.wrist,
            parts.detector,
        )
        self._latest: np.ndarray | None = None
        self._loop: ControlLoop | None = None

    def read(self) -> RGBDFrame:
        frame = self.camera.read()
        self._latest = frame.color
        return frame

    def reset_frame(self, track: bool) -> RGBDFrame:
        return self.read()

    def arm_q(self) -> np.ndarray:
        if self._loop is not None and self._loop.q is not None:
            return self._loop.q
        obs = self.arm.get_observation()
        return np.radians([obs[key] for key in self.arm.joint_keys])

    def reset_detector(self) -> Detector:
        return self.detector

    @contextmanager
    def redetector(self, hazard: int) -> Iterator[Detector]:
        yield self.detector

    def perception_done(self, tracking: bool) -> RealRig | None:
        return self if tracking else None

    def bind_loop(self, loop: ControlLoop | None) -> None:
        self._loop = loop

    def truth_sources(self, kind: str, radius: float, fits: list) -> None:
        """A real rig has no ground truth: only perception's sources run on it."""
        return None

    def image_feed(self) -> ImageFeed:
        def latest() -> np.ndarray:
            if self._latest is None:
                raise RuntimeError("no camera frame yet")
            return self._latest

        def images() -> list[np.ndarray]:
            return [latest()] + ([self.wrist.read()] if self.wrist is not None else [])

        return ImageFeed(latest, images)


def open_rig(run) -> RigParts:
    """Connect every part; RigUnavailable lists everything that is missing, one part per line."""
    from ..perception.grounding_dino import DetectorUnavailable

    dmap, rig, problems = run.dmap, RigParts(), []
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
            rig.detector = run.models.model_detector()
        except DetectorUnavailable as exc:
            problems.append(str(exc))
    if dmap.policy_options.kind == "scripted":
        problems.append(
            "policy: the scripted policy only runs in simulation; set workloads.policy.options.kind: "
            "pi05 or lerobot-async"
        )
    else:
        try:
            run.models.load_policy()
        except Exception as exc:
            problems.append(str(exc))
    if problems:
        rig.close()
        lines = "\n".join(f"  - {' '.join(p.split())}" for p in problems)  # whole, one line each
        raise RigUnavailable(f"the real rig cannot start; {len(problems)} part(s) missing:\n{lines}")
    return rig


def run_real_episode(run: Session, parts: RigParts, index: int, steps: int) -> dict:
    """One episode on the real rig: the simulated `deployed` configuration's perception, hazard
    source, shield, recovery and loop; the arm holds its last safe command at the end."""
    rig, dmap, tel = RealRig(parts), run.dmap, run.tel
    assembly, cfg = run.assembly, deployed_config(dmap)
    task = dmap.policy_options.task
    perception = assembly.perceive(rig, cfg, run.models.namer(), dmap.namer_options.instruction or task or "")
    if perception.refused is not None:
        tel.event("fault", "perception", f"{perception.refused}; the arm holds this episode")
        return {"episode": index, "steps": 0, "hazard": None}
    source = assembly.source(rig, cfg, perception)
    shield = assembly.shield_for(cfg, len(source) if isinstance(source, HazardSet) else 1)
    kin = shield.kin if shield is not None else run.shield.kin
    try:
        policy = episode_policy(task, (kin.lower, kin.upper), run.models.pi05, run.models.remote)
    except ValueError as exc:
        raise RigUnavailable(f"{dmap.path}: no policy for the real rig ({exc})") from None
    recovery = assembly.recovery_for(cfg, shield)
    read_faults = rig.arm.read_faults
    try:
        hooks, cameras = EpisodeHooks(run.attach_loop), rig.image_feed()
        ran = assembly.run_episode(rig, cfg, shield, policy, source, steps, recovery, hooks, cameras)
    finally:
        held = rig.arm.read_faults - read_faults
        if held:
            tel.count("arm_read_faults", held)
            tel.event("fault", "arm", f"{held} reads failed or were implausible; the arm held at each")
    tel.count("episodes")
    if ran.forced:
        raise KeyboardInterrupt
    return {"episode": index, "steps": ran.loop.steps_done, "hazard": perception.phrase}
