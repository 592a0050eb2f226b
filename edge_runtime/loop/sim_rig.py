"""The simulated rig: one episode's MuJoCo world, its SO-101, its external camera and a detector
(a model, or the simulator's segmentation as an oracle), plus the ground-truth hazard sources only
a simulator can offer (the benchmark's `oracle`, `frozen` and `fit` configurations)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

import numpy as np

from hardware.sim.arm import SimSO101Arm
from hardware.sim.camera import SegmentationRenderer, SimRGBDCamera
from hardware.sim.world import SimWorld

from ..bench.scenes import hazard_local_ellipsoid
from ..policy.observation import ImageFeed
from .hazard_sources import FitTrueMotionSource, FrozenSource, HazardSource, OracleSource

if TYPE_CHECKING:
    from hardware.camera import RGBDFrame
    from hardware.sim.render_process import ProcessSimCamera, RenderServer

    from ..perception.detector import Detector
    from ..shield import Ellipsoid
    from .scheduler import ControlLoop


class SimRig:
    """One episode's simulated rig. In real time the trackers read a camera that renders in the
    run's render process at the rate the tracker may ask for (`stream_fps`); off the clock they
    read the reset camera itself, in this process (making a renderer's context costs a second)."""

    hold_faults: tuple[type[BaseException], ...] = ()

    def __init__(
        self,
        world: SimWorld,
        period: float,
        realtime: bool,
        model_detector: Detector | None = None,
        stream_fps: float = 20.0,
        render_server: RenderServer | None = None,
    ) -> None:
        self.world, self.realtime = world, realtime
        self.arm = SimSO101Arm(world, dt=period)
        self.model_detector = model_detector
        self.stream_fps, self.render_server = stream_fps, render_server
        self.reset_cam: SimRGBDCamera | None = None
        self.stream: ProcessSimCamera | None = None
        self.loop_camera: SimRGBDCamera | ProcessSimCamera | None = None
        self.segmenter: SegmentationRenderer | None = None  # the oracle's re-detections in real time
        m = world.model
        self.groups = [[g for g in range(m.ngeom) if m.geom_bodyid[g] == b] for b in world.hazard_bodies]

    def reset_frame(self, track: bool) -> RGBDFrame:
        if track and self.realtime:
            from hardware.sim.render_process import ProcessSimCamera

            # The loop's camera first: its renderer makes its context (seconds) while the hazard is
            # fitted here.
            self.stream = ProcessSimCamera(self.world, fps=self.stream_fps, server=self.render_server)
            self.stream.connect()
            if self.model_detector is None:
                self.segmenter = SegmentationRenderer(self.world)
        self.reset_cam = SimRGBDCamera(self.world)
        self.reset_cam.connect()
        return self.reset_cam.read()

    def arm_q(self) -> np.ndarray:
        return self.world.arm_q()

    def reset_detector(self) -> Detector:
        from ..perception.detector import SegmentationOracleDetector

        if self.model_detector is not None:
            return self.model_detector
        if self.reset_cam is None:
            raise RuntimeError("the oracle detector reads the reset camera: read the reset frame first")
        return SegmentationOracleDetector(self.reset_cam.read_segmentation, self.groups)

    @contextmanager
    def redetector(self, hazard: int) -> Iterator[Detector]:
        """The oracle reads segmentation from a renderer: off the clock the loop's own (this runs
        inline on the thread that owns it); in real time the episode's segmentation renderer, made
        before the loop started (`SegmentationRenderer`)."""
        from ..perception.detector import SegmentationOracleDetector

        if self.model_detector is not None:
            yield self.model_detector
            return
        if self.segmenter is not None:
            yield SegmentationOracleDetector(self.segmenter.read_segmentation, [self.groups[hazard]])
            return
        if self.reset_cam is None or self.loop_camera is not self.reset_cam:
            # real-time tracking always has its segmentation renderer; off the clock the loop
            # reads the reset camera: anything else would make a renderer on the loop's time
            raise RuntimeError("a re-detection with no renderer of its own (reset_frame(track=True) first)")
        yield SegmentationOracleDetector(self.reset_cam.read_segmentation, [self.groups[hazard]])

    def perception_done(self, tracking: bool) -> SimRGBDCamera | ProcessSimCamera | None:
        keep_cam = tracking and not self.realtime
        if self.reset_cam is not None and not keep_cam:
            self.reset_cam.disconnect()
        if self.stream is not None and not tracking:
            self.stream.disconnect()
            self.stream = None
        self.loop_camera = self.stream if self.stream is not None else (self.reset_cam if keep_cam else None)
        return self.loop_camera

    def bind_loop(self, loop: ControlLoop | None) -> None:
        """Nothing to bind: the world answers where the arm is from any thread."""

    def publish_frame(self) -> None:
        """After each step: hand the streaming camera the world's new state (it renders at its own
        rate, in its process); nothing where the loop reads no streaming camera."""
        if self.stream is not None and self.loop_camera is self.stream:
            self.stream.publish()

    def truth_sources(self, kind: str, radius: float, fits: list[Ellipsoid]) -> list[HazardSource]:
        """The simulator's own hazards: the true pose every step (`oracle`), the reset pose held
        (`frozen`), or each reset fit carried along the true motion of the body nearest it (`fit`)."""
        world, bodies = self.world, self.world.hazard_bodies
        if kind == "oracle":
            return [
                OracleSource(world, hazard_local_ellipsoid(world.model, b), i) for i, b in enumerate(bodies)
            ]
        if kind == "frozen":
            starts = world.hazard_positions()
            return [
                FrozenSource(hazard_local_ellipsoid(world.model, b).transformed(np.eye(3), starts[i]), radius)
                for i, b in enumerate(bodies)
            ]
        if kind == "fit":
            starts = world.hazard_positions()
            return [
                FitTrueMotionSource(
                    world,
                    fit,
                    radius,
                    int(np.argmin([np.linalg.norm(fit.center[:2] - p[:2]) for p in starts])),
                )
                for fit in fits
            ]
        raise ValueError(f"hazard source {kind!r} is not a simulator truth source")

    def image_feed(self) -> ImageFeed:
        """A learned policy's images, read from the policy worker's thread: the streaming camera's
        newest frame (the render process's, shared memory), or, off the clock, one frame of the
        reset camera read here and now, on the thread that owns its renderer (a render from
        another thread would wait on its GL context for good)."""
        cam = self.loop_camera
        if cam is None:

            def missing() -> np.ndarray:
                raise RuntimeError("no camera frame for the policy (reset perception failed)")

            return ImageFeed(missing, lambda: [missing()])
        streaming = cam is self.stream  # the render process's frames: read from any thread
        held = None if streaming else cam.read().color

        def latest() -> np.ndarray:
            return cam.read().color if streaming or held is None else held

        return ImageFeed(latest, lambda: [latest()])

    def close(self) -> None:
        if self.loop_camera is not None:
            self.loop_camera.disconnect()
        if self.segmenter is not None:
            self.segmenter.close()
            self.segmenter = None
        self.world.close()
