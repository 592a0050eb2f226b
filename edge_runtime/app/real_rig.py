"""`edge-runtime run` on the real rig: the SO-101 follower, the external D455, a wrist camera.

Opening the rig tries every part the device map names (arm, camera, wrist camera, detector,
pi0.5 export) and, if any is missing, releases what did open (torque off) and reports all of them
on one line; `run` then exits 2. Episodes on the rig run through the same driver as the
simulator's (`run_real_episode`, below, built from `edge_runtime.loop.episode`'s parts).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hardware.calibration.extrinsics import ExtrinsicsError
from hardware.opencv_camera import ColorCameraUnavailable, OpenCVColorCamera
from hardware.realsense.d455 import CameraUnavailable, D455Camera, D455Config
from hardware.so101.arm import ArmUnavailable, SO101Arm, SO101Config
from hardware.so101.safety import ArmFault

from ..loop.assembly import (
    flow_tracker,
    hazard_left_view,
    loop_config,
    make_recovery,
    perception_fault,
    recovery_progress,
)
from ..loop.episode import DT
from ..loop.hazard_set import HazardSet
from ..loop.hazard_sources import FlowSource
from ..loop.plan_worker import PlanWorker
from ..loop.scheduler import ControlLoop
from ..policy.chunk_pass_policy import ChunkPassPolicy
from ..robots import so101
from ..shield.chunk_pass import ChunkPass
from ..shield.guard_poser import GuardPoser

if TYPE_CHECKING:
    from ..perception.detector import Detector
    from ..policy.chunk import PolicyChunk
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
class Rig:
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


def open_rig(run) -> Rig:
    """Connect every part; RigUnavailable lists everything that is missing, one part per line."""
    from ..perception.grounding_dino import DetectorUnavailable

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


def run_real_episode(run: Session, rig: Rig, index: int, steps: int) -> dict:
    """One episode on the real rig: the same perception, hazard source, shield, recovery and loop
    as the simulated `deployed` configuration; the arm holds its last safe command at the end."""
    from hardware.so101.safety import ArmFault

    from ..perception.detector import select_top
    from ..perception.fit import fit_hazard, nearest_fit
    from ..policy.pi05.joint_policy import Pi05JointPolicy

    d455, robot, detector = rig.camera, rig.arm, rig.detector
    if d455 is None or robot is None or detector is None:
        raise RigUnavailable("the real rig is not connected (its arm, camera or detector is missing)")
    dmap, tel = run.dmap, run.tel
    task = dmap.policy_options.task
    frame = d455.read()
    namer = run.namer()
    t0 = time.perf_counter()
    phrase = namer.name_hazard(dmap.namer_options.instruction or task, frame.color)
    tel.record_latency("namer", (time.perf_counter() - t0) * 1e3)
    k = dmap.detector_options.max_hazards
    t0 = time.perf_counter()
    dets = select_top(detector.detect(frame.color, phrase), k)
    tel.record_latency("detector", (time.perf_counter() - t0) * 1e3)
    if not dets:
        tel.event("fault", "perception", f"no detection of {phrase!r} at reset; the arm holds")
        return {"episode": index, "steps": 0, "hazard": None}
    poser = GuardPoser.of(run.shield_for(1))  # the arm's own pixels are left out of each fit
    obs = robot.get_observation()
    arm = poser.ellipsoids(np.radians([obs[key] for key in robot.joint_keys]))
    trackers = []
    for det in dets:  # a hazard each: fitted and tracked on its own
        tracker = flow_tracker(dmap)
        try:
            tracker.reset(frame, fit_hazard([(frame, det)], arm=arm).ellipsoid)
        except ValueError as exc:  # a refused fit, or seeds off the hazard: nothing to shield by
            tel.event("fault", "perception", f"hazard fit at reset refused: {exc}; the arm holds")
            return {"episode": index, "steps": 0, "hazard": None}
        trackers.append(tracker)
    latest = {"rgb": frame.color}
    loop: ControlLoop  # built below; the callbacks read it once the episode runs

    class _Tee:
        """The D455 read once per flow update; the policy reads the same frame."""

        def read(self):
            f = d455.read()
            latest["rgb"] = f.color
            return f

    def on_update(r) -> None:
        if not r.accepted:
            tel.event("flow_hold", "flow", r.reason)

    def reacquire_for(tracker):
        def reacquire(latest):
            """The hazard lost for long: the detector again on the latest frame, and a fresh fit
            of the box whose fit lies nearest to where this hazard's tracker last had it."""
            arm = poser.ellipsoids(loop.q)  # first: the arm as the frame saw it
            t0 = time.perf_counter()
            again = select_top(detector.detect(latest.color, phrase), k)
            tel.record_latency("detector", (time.perf_counter() - t0) * 1e3)
            return nearest_fit(latest, again, tracker.ellipsoid().center, arm)

        return reacquire

    camera = _Tee()
    sources = [
        FlowSource(
            tracker,
            camera,
            dmap.flow_stride,
            dmap.uncertainty,
            on_update,
            arm_q=lambda: loop.q,
            on_fault=lambda why: perception_fault(tel, why),
            on_left_view=lambda why: hazard_left_view(tel, why),
            reacquire=reacquire_for(tracker),
            reacquire_in_background=True,  # a Grounding DINO call takes about half a second
        )
        for tracker in trackers
    ]
    source = sources[0] if len(sources) == 1 else HazardSet(sources, camera)
    shield = run.shield_for(len(sources))

    def images() -> list[np.ndarray]:
        return [latest["rgb"]] + ([rig.wrist.read()] if rig.wrist is not None else [])

    kin = shield.kin
    policy: Callable[[np.ndarray], PolicyChunk | np.ndarray]
    if run.remote is not None:  # the policy on another machine; the shield stays here
        from ..policy.lerobot_async import LerobotAsyncPolicy

        policy = LerobotAsyncPolicy(run.remote, task, lambda: latest["rgb"])
    elif (
        run.pi05 is not None and task is not None
    ):  # the session loaded both (it refuses pi0.5 without a task)
        policy = Pi05JointPolicy(run.pi05, task, images, (kin.lower, kin.upper))
    else:
        raise RigUnavailable(f"{dmap.path}: no policy for the real rig (pi0.5 not loaded, no policy server)")
    cfg = loop_config(dmap, True, dmap.flow_stride, dmap.uncertainty.enabled)
    recovery = None
    if dmap.recovery.enabled:
        planner = None
        if dmap.planner.enabled:
            planner = PlanWorker(None, True, DT, process=run.plan_process(shield))
        recovery = make_recovery(dmap, shield, planner)
    passes: list[dict] = []  # the chunk pass's records (bounded by the episode's chunks)
    if dmap.chunk_pass.enabled and shield is not None:
        policy = ChunkPassPolicy(
            policy,
            ChunkPass(shield.config, dmap.chunk_pass, shield.robot or so101()),
            lambda: loop,
            passes,
            recovery_progress(recovery),
            cfg.prefetch,
        )
    loop = ControlLoop(
        robot,
        shield,
        policy,
        source,
        tel,
        cfg,
        worker=run.worker,
        recovery=recovery,
        halt=run.halt_switch,
        view=run.scene_view,
        end=run.end_switch,
    )
    run.scene_view.bind_episode(source, shield)
    run.attach_loop(loop)
    read_faults = robot.read_faults
    try:
        loop.run(steps)
    finally:
        try:
            loop.hold()
        except ArmFault:
            pass
        loop.close()
        held = robot.read_faults - read_faults
        if held:
            tel.count("arm_read_faults", held)
            tel.event("fault", "arm", f"{held} reads failed or were implausible; the arm held at each")
    tel.count("episodes")
    return {"episode": index, "steps": loop.steps_done, "hazard": phrase}
