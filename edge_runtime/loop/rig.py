"""What an episode runs on, and the reset-time perception that both rigs share.

A `Rig` is an arm, the camera the hazard is fitted from and tracked on, and a detector: the
simulated one (`loop.sim_rig.SimRig`, one per episode, on that episode's world) or the real one
(`app.real_rig.RealRig`, one per run: the SO-101, the D455, Grounding DINO). `reset_perception`
names, detects, fits and seeds a tracker per hazard on either, in the same order and with the same
refusals, so that `run` on the bench and `evaluate` in simulation perceive the same way.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from hardware.arm import Arm
    from hardware.camera import RGBDFrame

    from ..perception.detector import Detector
    from ..perception.flow import FlowTracker
    from ..policy.observation import ImageFeed
    from ..shield import Ellipsoid
    from ..shield.guard_poser import GuardPoser
    from ..telemetry import Telemetry
    from .hazard_sources import HazardSource
    from .scheduler import ControlLoop


class FrameSource(Protocol):
    def read(self) -> RGBDFrame: ...


class Rig(Protocol):
    """The parts an episode is driven through. `arm_q` must be safe to call from a detection
    thread while the loop runs (the real rig answers from the loop's last reading, not the bus)."""

    realtime: bool
    hold_faults: tuple[type[BaseException], ...]  # what holding the arm at the end may raise

    @property
    def arm(self) -> Arm: ...

    def reset_frame(self, track: bool) -> RGBDFrame:
        """The frame the hazard is fitted from (`track`: a tracker will follow it)."""
        ...

    def arm_q(self) -> np.ndarray: ...

    def reset_detector(self) -> Detector: ...

    def redetector(self, hazard: int) -> AbstractContextManager[Detector]:
        """The detector that looks for hazard `hazard` again once its tracker has lost it."""
        ...

    def perception_done(self, tracking: bool) -> FrameSource | None:
        """Reset perception is over: the camera the trackers read in the loop (None: none is
        tracked, and what was opened for the reset is released)."""
        ...

    def bind_loop(self, loop: ControlLoop | None) -> None: ...

    def truth_sources(self, kind: str, radius: float, fits: list[Ellipsoid]) -> list[HazardSource] | None:
        """The simulator's ground-truth hazard sources (`oracle`, `frozen`, `fit`: the benchmark's
        ablations); None on a rig that has no ground truth (a real one)."""
        ...

    def image_feed(self) -> ImageFeed:
        """The cameras a learned policy reads (from the worker's thread) once perception is done."""
        ...


@dataclass
class Perception:
    """What reset-time perception produced for one episode: per hazard found (up to the detector's
    `max_hazards`), a fit, a tracker and a way to detect it again."""

    fits: list[Ellipsoid]  # best detection first; empty when perception refused
    trackers: list
    camera: FrameSource | None  # the camera the trackers read in the loop
    refused: str | None = None
    frame: RGBDFrame | None = None  # the reset frame the fits came from
    reacquire: list[Callable] = field(default_factory=list)  # per hazard, (frame) -> Ellipsoid | None
    phrase: str | None = None

    @property
    def fit(self) -> Ellipsoid | None:
        return self.fits[0] if self.fits else None


def reset_perception(
    rig: Rig,
    poser: GuardPoser,
    tel: Telemetry,
    namer,
    instruction: str,
    max_hazards: int,
    tracker_factory: Callable[[], FlowTracker] | None,
) -> Perception:
    """Name the hazard (`namer` None: "hazard"), detect up to `max_hazards` of it, fit each with
    the arm's own pixels left out, and seed one tracker per fit (`tracker_factory` None: fits only,
    nothing tracked). A refusal is a reason, not an exception: the episode then holds the arm."""
    from ..perception.detector import select_top
    from ..perception.fit import fit_hazard

    tracking = False
    try:
        frame = rig.reset_frame(track=tracker_factory is not None)
        phrase = "hazard"
        if namer is not None:
            t0 = time.perf_counter()
            phrase = namer.name_hazard(instruction, frame.color)
            tel.record_latency("namer", (time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        dets = select_top(rig.reset_detector().detect(frame.color, phrase), max_hazards)
        tel.record_latency("detector", (time.perf_counter() - t0) * 1e3)
        if not dets:
            return Perception([], [], None, f"no detection of {phrase!r} at reset")
        try:
            arm = poser.ellipsoids(rig.arm_q())  # the arm's own pixels are left out
            fits = [fit_hazard([(frame, d)], arm=arm).ellipsoid for d in dets]
        except ValueError as exc:
            return Perception([], [], None, str(exc))
        trackers: list[FlowTracker] = []
        for fit in fits:
            if tracker_factory is None:  # fits only
                break
            tracker = tracker_factory()
            try:
                tracker.reset(frame, fit)
            except ValueError as exc:  # seeds off the hazard (a fit of what is behind it)
                return Perception([], [], None, f"fit not tracked: {exc}")
            trackers.append(tracker)
        tracking = bool(trackers)
    finally:
        camera = rig.perception_done(tracking)
    reacquire = [
        _reacquire(rig, poser, tel, phrase, max_hazards, i, trackers, fits) for i in range(len(fits))
    ]
    return Perception(fits, trackers, camera, frame=frame, reacquire=reacquire, phrase=phrase)


def _reacquire(
    rig: Rig, poser: GuardPoser, tel: Telemetry, phrase: str, k: int, i: int, trackers: list, fits: list
) -> Callable:
    from ..perception.detector import select_top
    from ..perception.fit import nearest_fit

    def reacquire(latest: RGBDFrame):
        """Hazard i lost for long: detect it again in the latest frame and fit afresh the box whose
        fit lies nearest to where its tracker last had it."""
        arm = poser.ellipsoids(rig.arm_q())  # first: the arm as the frame saw it
        with rig.redetector(i) as found:
            t0 = time.perf_counter()
            again = select_top(found.detect(latest.color, phrase), k)
            tel.record_latency("detector", (time.perf_counter() - t0) * 1e3)
            last = trackers[i].ellipsoid().center if trackers else fits[i].center
            return nearest_fit(latest, again, last, arm)

    return reacquire


def no_estimate() -> None:
    raise RuntimeError("no hazard estimate (reset perception failed)")


__all__ = ["FrameSource", "Perception", "Rig", "no_estimate", "reset_perception"]
