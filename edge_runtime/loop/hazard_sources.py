"""Where the loop's hazard estimate comes from, with its uncertainty.

Every source is a callable returning a `HazardEstimate`; the control loop calls it at the hazard
cadence and, between calls, moves the estimate along its velocity and grows its radius
(`HazardEstimate.at`). The shield keeps every guard's plane `radius` farther from the ellipsoid.

- `OracleSource`: the simulator's exact pose and shape (not deployable; the benchmark's reference);
- `FrozenSource`: one estimate kept for the whole episode;
- `FitTrueMotionSource`: the reset-time fit moved by the hazard's true displacement;
- `FlowSource`: the reset-time fit carried by the optical-flow tracker (what `run` deploys);
- `HazardSet`: one source per hazard in view (up to the detector's `max_hazards`), one camera
  frame per call shared by its flow sources; the loop ages each estimate on its own.

Their uncertainty (`HazardEstimate`, `UncertaintyConfig`) is `hazard_estimate`'s.
"""

from __future__ import annotations

import copy
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ..perception.geometry import project, project_ellipsoid
from ..shield import Ellipsoid
from .hazard_estimate import (
    NO_COURSE,
    Course,
    HazardEstimate,
    InnovationBound,
    TrackCourse,
    UncertaintyConfig,
)

if TYPE_CHECKING:
    from hardware.camera import RGBDFrame

# At most this many frames are kept while a detection runs (at 20 Hz, 1.6 s of detector latency).
CATCH_UP_FRAMES = 32


class OracleSource:
    """Exact shape and pose of hazard `index` (0: the moving one) from the simulator, every call."""

    stride = 1

    def __init__(self, world, local: Ellipsoid, index: int = 0) -> None:
        self.world, self.local, self.index = world, local, index

    def __call__(self) -> HazardEstimate:
        w, i = self.world, self.index
        rot = w.data.xmat[w.hazard_bodies[i]].reshape(3, 3)
        vel = w.motion.velocity(w.time) if w.carried and i == 0 else np.zeros(3)
        return HazardEstimate(self.local.transformed(rot, w.hazard_positions()[i]), vel)


class FrozenSource:
    stride = 1

    def __init__(self, ellipsoid: Ellipsoid, radius: float = 0.0) -> None:
        self.estimate = HazardEstimate(ellipsoid, np.zeros(3), radius)

    def __call__(self) -> HazardEstimate:
        return self.estimate


class FitTrueMotionSource:
    """The reset fit, moved by the hazard's true displacement since reset."""

    stride = 1

    def __init__(self, world, fit: Ellipsoid, radius: float = 0.0, index: int = 0) -> None:
        self.world, self.fit, self.radius, self.index = world, fit, radius, index
        self.start = world.hazard_positions()[index]

    def __call__(self) -> HazardEstimate:
        w, i = self.world, self.index
        vel = w.motion.velocity(w.time) if w.carried and i == 0 else np.zeros(3)
        moved = self.fit.transformed(np.eye(3), w.hazard_positions()[i] - self.start)
        return HazardEstimate(moved, vel, self.radius)


@dataclass
class PendingDetection:
    """A detection and fit begun on `frame`: on a thread of its own (in real time), or done inline
    and taken up once the frame time reaches `ready_t` (off the clock, what the detector takes)."""

    frame: RGBDFrame
    ready_t: float
    fit: Ellipsoid | None = None
    worker: threading.Thread | None = None
    # In real time the thread also restarts a copy of the tracker on the fit and carries it through
    # the frames measured so far, so that the loop's own catch-up is a frame or two, not a second's.
    tracker: object | None = None
    carried: list = field(default_factory=list)  # (timestamp, TrackResult) of the frames it took
    refused: str | None = None  # why the copy could not start on the fit

    def ready(self, now: float) -> bool:
        if self.worker is not None:
            return not self.worker.is_alive()
        return now >= self.ready_t - 1e-9


class FlowSource:
    """The flow tracker on a camera stream: one tracker update per call.

    A frame the tracker cannot trust is not given to it and counts as a rejected measurement:
    depth that is mostly invalid (NaN, zero) in the frame, or an image identical to the previous
    one while the arm moved (a frozen stream with fresh timestamps). `on_fault(reason)` reports it.

    A hazard that leaves the camera's view is not lost beside the arm: a detection of the whole
    frame that finds nothing while the estimate's outline (or its centre carried along the last
    velocity) reaches past the image border means it went out through that border. Its estimate
    is then kept where it left, at the radius it had reached (at most `max_radius`), instead of
    growing until the arm holds for good; the tracker rests, detection goes on, and the hazard is
    taken back from a fresh fit when it is seen again. The view is the monitored field: what the
    camera cannot see, the shield cannot keep the arm from (docs/perception.md). `on_left_view`
    reports it."""

    def __init__(
        self,
        tracker,
        camera,
        stride: int,
        uncertainty: UncertaintyConfig,
        on_update=None,
        arm_q: Callable[[], np.ndarray | None] | None = None,
        on_fault: Callable[[str], None] | None = None,
        reacquire: Callable[[object], Ellipsoid | None] | None = None,
        on_left_view: Callable[[str], None] | None = None,
        reacquire_every_s: float = 0.5,
        reacquire_in_background: bool = False,
        reacquire_latency_s: float = 0.0,
    ) -> None:
        self.tracker, self.camera, self.stride = tracker, camera, stride
        self.uncertainty = uncertainty
        self.on_update = on_update  # (TrackResult) -> None, for telemetry
        self.on_fault = on_fault
        self.arm_q = arm_q  # where the arm is: a frozen image is one that stays while the arm moves
        self.last_accepted_t: float | None = None
        self._last_view: np.ndarray | None = None
        self._last_q: np.ndarray | None = None
        self._last_t: float | None = None
        # the newest frame measured (the dashboard's camera panel shows it)
        self.last_frame: RGBDFrame | None = None
        self.faults = 0
        self.accepted = 0  # measurements accepted since the reset
        # A lost hazard (a measurement rejected and the tracker's own search empty) is looked for
        # again by detection and a fresh fit (`reacquire(frame) -> Ellipsoid | None`), at most
        # every reacquire_every_s. In real time the detection and fit (tens to hundreds of ms) run
        # on a thread of their own while the loop keeps stepping on the aged estimate; off the
        # clock they run inline, so that an episode's outcome does not depend on the machine, and
        # the fit is taken up `reacquire_latency_s` of frame time after the frame it was made on
        # (what the detector would have taken).
        self.reacquire, self.reacquire_every_s = reacquire, reacquire_every_s
        self.reacquire_in_background = reacquire_in_background
        self.reacquire_latency_s = reacquire_latency_s
        self._pending: PendingDetection | None = None  # one detection at a time
        # The frames measured while a detection runs: a fit made on an old frame is carried to the
        # newest one through them, a step at a time (see `_catch_up`).
        self._since_detection: deque = deque(maxlen=CATCH_UP_FRAMES)
        self._frames_lock = threading.Lock()  # the detection thread copies what the loop appends
        self.caught_up = 0  # frames tracked through after a delayed fit
        self._course: Course = NO_COURSE  # the course after this call's accepted measurement
        self._last_reacquire_t = -math.inf
        self.reacquired = 0
        self.implausible_fits = 0  # fresh fits refused: farther than the hazard could have moved
        self.refused_fits = 0  # fresh fits the tracker could not start from (occluded, out of view)
        self.on_left_view = on_left_view
        self.left_view = 0  # times the hazard was found gone out of the camera's view
        self._out_of_view: float | None = None  # the radius kept while the hazard is out of view
        self.innovation = InnovationBound(uncertainty.innovation_window)
        self.course = TrackCourse(uncertainty.course_window_s, turns=uncertainty.course_turns)

    def _fault(self, frame) -> str | None:
        """Why this frame cannot be tracked on, or None."""
        depth = frame.depth[::8, ::8]
        if np.count_nonzero(np.isfinite(depth) & (depth > 0)) < 0.5 * depth.size:
            return "invalid depth: under half the frame has a finite, positive depth"
        view = frame.color[::8, ::8]
        got = None if self.arm_q is None else self.arm_q()  # None: not measured yet
        q = None if got is None else np.array(got, dtype=float)
        frozen = (
            self._last_view is not None
            and q is not None
            and self._last_q is not None
            and float(np.max(np.abs(q - self._last_q))) > 0.01
            and np.array_equal(view, self._last_view)
        )
        self._last_view, self._last_q = view.copy(), q
        return "frozen image: unchanged while the arm moved" if frozen else None

    def _should_reacquire(self, t: float) -> bool:
        if self.reacquire is None or self.last_accepted_t is None:
            return False
        if self._pending is not None:
            return False
        return t - self._last_reacquire_t >= self.reacquire_every_s

    def _detect_again(self, frame) -> Ellipsoid | None:
        if self.reacquire is None:
            return None
        try:
            return self.reacquire(frame)
        except ValueError:  # refused fit, or the hazard outside the image
            return None

    def _implausible(self, frame, fit: Ellipsoid) -> str | None:
        """Why a fresh fit cannot be the hazard, or None. Lost for `lost_s`, the hazard is within
        the fit's error and the stale growth of the estimate it left (max_speed at least); a fit
        farther away is of something else (an arm link in front of the hazard, a second object),
        and restarting from it would move the barrier's row off the hazard. The estimate keeps
        growing instead; as it does, the bound widens, so a hazard that really moved that far is
        taken back once it could have."""
        if self.last_accepted_t is None:
            return None
        u = self.uncertainty
        lost_s = max(0.0, frame.timestamp - self.last_accepted_t)
        reach = 2.0 * u.fit_radius + u.growth(self.tracker.velocity, stale=True) * lost_s
        jump = float(np.linalg.norm(np.asarray(fit.center) - self.tracker.ellipsoid().center))
        if jump <= reach:
            return None
        return (
            f"implausible fit: {jump * 1e3:.0f} mm from the estimate lost {lost_s:.2f} s ago "
            f"(at most {reach * 1e3:.0f} mm is possible)"
        )

    def _refuse(self, why: str) -> None:
        self.refused_fits += 1
        if self.on_fault is not None:
            self.on_fault(f"fit not tracked: {why}")

    def _restart_from(self, frame, fit: Ellipsoid | None) -> bool:
        """On a plausible fit, the tracker starts over from it (at the frame it was made on)."""
        if fit is None or not self._plausible(frame, fit):
            return False
        try:
            self.tracker.reset(frame, fit)
        except ValueError as e:
            self._refuse(str(e))
            return False
        self._restarted(frame)
        return True

    def _plausible(self, frame, fit: Ellipsoid) -> bool:
        why = self._implausible(frame, fit)
        if why is None:
            return True
        self.implausible_fits += 1
        if self.on_fault is not None:
            self.on_fault(why)
        return False

    def _restarted(self, frame) -> None:
        """The tracker started over on `frame`: its velocity is unknown again."""
        self.reacquired += 1
        self.accepted = 0
        self._out_of_view = None
        self.innovation.clear()
        self.course.clear()
        self._book(frame.timestamp, self.tracker.ellipsoid().center, self.tracker.velocity)

    def _detect_in_background(self, pending: PendingDetection) -> None:
        """The detection thread: detect and fit, then start a copy of the tracker on the fit and
        carry it through the frames the loop has measured meanwhile (the copy shares nothing that
        changes: a reset rebinds every attribute)."""
        fit = self._detect_again(pending.frame)
        if fit is None:
            return
        carried = copy.copy(self.tracker)
        try:
            carried.reset(pending.frame, fit)
        except ValueError as e:
            pending.refused, pending.fit = str(e), fit
            return
        with self._frames_lock:
            frames = list(self._since_detection)
        pending.carried = [(f.timestamp, carried.update(f)) for f in frames]
        pending.tracker, pending.fit = carried, fit

    def _reacquire(self, frame) -> bool:
        """Detect and fit the hazard again, inline (off the clock) or started on a thread; True
        when the tracker restarted from a fit now."""
        self._last_reacquire_t = frame.timestamp
        with self._frames_lock:
            self._since_detection.clear()
        if self.reacquire_in_background:
            pending = PendingDetection(frame, frame.timestamp)
            pending.worker = threading.Thread(
                target=self._detect_in_background, args=(pending,), name="hazard-reacquire", daemon=True
            )
            pending.worker.start()
            self._pending = pending
            return False
        fit = self._detect_again(frame)
        if self.reacquire_latency_s <= 0:
            if fit is None:
                self._absent(frame)
            return self._restart_from(frame, fit)
        self._pending = PendingDetection(frame, frame.timestamp + self.reacquire_latency_s, fit)
        return False

    def close(self, timeout_s: float = 10.0) -> None:
        """Wait for a detection still running on its thread: what it detects in (a renderer, a
        model) is let go once the episode ends."""
        if self._pending is not None and self._pending.worker is not None:
            self._pending.worker.join(timeout=timeout_s)
        self._pending = None
        with self._frames_lock:
            self._since_detection.clear()

    def _collect_reacquired(self, now: float) -> bool:
        """True when a fit has finished (on its thread, or its latency passed off the clock),
        restarted the tracker on the frame it was made on, and been carried up to now."""
        pending = self._pending
        if pending is None or not pending.ready(now):
            return False
        self._pending = None
        with self._frames_lock:
            frames = list(self._since_detection)
            self._since_detection.clear()
        if self.last_accepted_t is not None and self.last_accepted_t > pending.frame.timestamp:
            return False  # the tracker found the hazard again meanwhile: the fit is older news
        if pending.fit is None:
            self._absent(pending.frame)
        if pending.tracker is None and pending.refused is None:  # inline: restart and carry here
            if not self._restart_from(pending.frame, pending.fit):
                return False
            self._catch_up(frames)
            return True
        if pending.fit is None or not self._plausible(pending.frame, pending.fit):
            return False
        if pending.refused is not None:
            self._refuse(pending.refused)
            return False
        self.tracker.adopt(pending.tracker)
        self._restarted(pending.frame)
        for t, r in pending.carried:
            self._took(t, r)
        self.caught_up += len(pending.carried)
        carried_to = pending.carried[-1][0] if pending.carried else pending.frame.timestamp
        self._catch_up([f for f in frames if f.timestamp > carried_to])
        return True

    def _absent(self, frame) -> None:
        """A detection of `frame` found no hazard: if the estimate reaches past the image border,
        the hazard left the view, and its radius stops growing (see the class docstring)."""
        if self._out_of_view is not None or self.last_accepted_t is None:
            return
        where = self._past_border(frame)
        if where is None:
            return  # lost inside the view (behind the arm): the estimate keeps growing
        u = self.uncertainty
        age = max(0.0, (self._last_t or frame.timestamp) - self.last_accepted_t)
        grown = u.fit_radius + u.growth(self.tracker.velocity, True, self.innovation.rate) * age
        self._out_of_view = min(grown, u.max_radius)
        self.left_view += 1
        if self.on_left_view is not None:
            c = self.tracker.ellipsoid().center
            self.on_left_view(
                f"hazard out of the camera's view ({where}); kept at ({c[0]:.3f}, {c[1]:.3f}, "
                f"{c[2]:.3f}) m with radius {self._out_of_view * 1e3:.0f} mm until it is seen again"
            )

    def _past_border(self, frame) -> str | None:
        """Which image border the estimate reaches past (its outline now, or its centre carried
        along the last velocity for the time it has been lost), or None when it lies inside."""
        intr, ext = frame.intrinsics, frame.extrinsics
        e = self.tracker.ellipsoid()
        outline = project_ellipsoid(e.center, e.rotation, e.semi_axes, intr, ext)
        if outline is None:
            return "behind the image plane"
        lost_s = max(0.0, frame.timestamp - self.last_accepted_t)
        ahead = e.center + np.asarray(self.tracker.velocity, dtype=float) * lost_s
        (uv_ahead,), (z_ahead,) = project(ahead, intr, ext)
        uv, axes, _ = outline
        reach = float(np.max(axes))
        for name, past in (
            ("left edge", min(uv[0] - reach, uv_ahead[0]) < 0),
            ("right edge", max(uv[0] + reach, uv_ahead[0]) > intr.width),
            ("top edge", min(uv[1] - reach, uv_ahead[1]) < 0),
            ("bottom edge", max(uv[1] + reach, uv_ahead[1]) > intr.height),
        ):
            if past:
                return name
        return "behind the camera" if z_ahead <= 0 else None

    def _catch_up(self, frames: list) -> None:
        """Track from the fit's frame through the frames measured since, one stride at a time.

        A detection takes hundreds of milliseconds; in that time a hazard at walking pace moves
        further than one flow step can follow, and a single step from the fit's frame to the
        newest one locks onto whatever the old points now lie on (an arm link passing in front).
        Measured: on seed 2127 at 0.15 m/s such a step spanned 0.55 s, landed 99 mm from the
        hazard and was taken as a fresh, 10 mm measurement. Step by step, each span is the one the
        tracker is built for, and a step it rejects leaves the estimate aged from its last
        accepted frame, as any lost measurement does."""
        for f in frames:
            self._track(f)
            self.caught_up += 1

    def _track(self, frame) -> tuple[bool, np.ndarray]:
        """One tracker update on a frame with no fault, booked; (accepted, velocity)."""
        r = self.tracker.update(frame)
        self._took(frame.timestamp, r)
        return r.accepted, r.velocity

    def _took(self, t: float, r) -> None:
        """Book one tracker result on the frame of time t."""
        if self.on_update is not None:
            self.on_update(r)
        if r.accepted:
            self._book(t, r.center, r.velocity)
        else:
            self.innovation.gap()

    def _book(self, t: float, center: np.ndarray, velocity: np.ndarray) -> None:
        """Count an accepted measurement of the frame of time t (centre, velocity after it)."""
        self.accepted += 1
        self.last_accepted_t = t
        u = self.uncertainty
        if u.enabled:
            self.innovation.update(center, velocity, t, u.extrapolate, score=self.accepted >= 2)
            if u.extrapolate:  # the course is only used along with the velocity
                self._course = self.course.add(t, center)

    def __call__(self) -> HazardEstimate | None:
        """The estimate from a new frame; None when the camera has no frame newer than the last
        one (it runs slower than the stride): the loop keeps, and ages, the estimate it has."""
        return self.measure(self.camera.read())

    def measure(self, frame) -> HazardEstimate | None:
        """`__call__` on a frame already read (several hazards share one camera read)."""
        if self._last_t is not None and frame.timestamp <= self._last_t:
            return None
        self._last_t = frame.timestamp
        self.last_frame = frame
        self._course = NO_COURSE
        self._collect_reacquired(frame.timestamp)
        fault = self._fault(frame)
        if fault is None and self._out_of_view is not None:
            # Out of view, the tracker's template search over a window grown for a hazard lost
            # this long matches what is in view instead (measured: an arm link 0.5 m away, NCC
            # 0.63); the hazard comes back by detection and a fresh fit alone.
            accepted, velocity = False, self.tracker.velocity
            self.innovation.gap()
        elif fault is None:
            accepted, velocity = self._track(frame)
            if self._pending is not None:
                with self._frames_lock:
                    self._since_detection.append(frame)
        else:
            self.faults += 1
            if self.on_fault is not None:
                self.on_fault(fault)
            accepted, velocity = False, self.tracker.velocity
            self.innovation.gap()
        if not accepted and fault is None and self._should_reacquire(frame.timestamp):
            accepted = self._reacquire(frame)
            velocity = self.tracker.velocity
        if self.last_accepted_t is None:
            self.last_accepted_t = frame.timestamp
        age = max(0.0, frame.timestamp - self.last_accepted_t)
        u = self.uncertainty
        if not u.enabled:
            return HazardEstimate(self.tracker.ellipsoid(), velocity if accepted else np.zeros(3))
        if accepted:
            self._out_of_view = None
        elif self._out_of_view is not None:
            return HazardEstimate(
                self.tracker.ellipsoid(), np.zeros(3), self._out_of_view, 0.0, u.max_radius, 0.0, True
            )
        # Until two measurements after the reset one have been accepted, the hazard's velocity is
        # unknown: it may be moving at up to max_speed already. A held estimate has no fresh
        # velocity: extrapolating an old one would compound the error, so it moves nowhere and its
        # radius grows at the worst case (with the old speed in it).
        stale = not accepted or self.accepted < 3
        course = self._course if accepted else NO_COURSE
        growth = u.growth(velocity, stale, self.innovation.rate)
        return HazardEstimate(
            self.tracker.ellipsoid(),
            np.zeros(3) if stale else velocity,
            u.fit_radius,
            growth,
            u.max_radius,
            age,
            stale,
            None if stale else course.drift,  # the course is kept only when the loop extrapolates
            0.0 if stale else course.spread,
            None if stale else course.turn,
        )


class HazardSource(Protocol):
    """The loop's hazard workload for one hazard: called at each hazard update, it gives the
    estimate now, or None when there is no new measurement (the loop ages the one it holds)."""

    stride: int  # control steps between its measurements when the hazard is still

    def __call__(self) -> HazardEstimate | None: ...
