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

Uncertainty (`UncertaintyConfig`): an accepted flow measurement (or the fit, at reset) has radius
`fit_radius`; from then on the radius grows with the estimate's age, at a rate that bounds how far
the hazard can have gone from where the estimate puts it:
- tracked (the last measurement was accepted): `growth_mps` plus `speed_error` times the estimated
  speed (the velocity estimate's own error), plus the full speed when the center is not moved along
  the velocity (`extrapolate` off);
- stale (the last measurement was rejected, or the camera gave a frozen image or invalid depth):
  at least `max_speed`, the fastest the hazard is assumed to move.
There is no cap a moving hazard could outrun: once the radius passes `max_radius` the loop stops
following the policy and holds (the barrier program still backs the arm away if the grown hazard
reaches it), and says why. The rate is also the barrier row's margin growth (the row keeps
dh/dt - d(delta)/dt >= -alpha (h - delta), docs/shield.md).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Protocol, runtime_checkable

import numpy as np
from pydantic import Strict

from .configuration import bounded, dataclass_from_dict
from .shield import Ellipsoid


@dataclass(frozen=True)
class HazardEstimate:
    ellipsoid: Ellipsoid
    velocity: np.ndarray  # m/s, world frame
    radius: float = 0.0  # m: uncertainty of the center at the time of the measurement
    growth_mps: float = 0.0  # m/s: how fast the radius grows with the estimate's age
    max_radius: float = math.inf  # m: past this the estimate is too uncertain to move by
    age_s: float = 0.0  # how old the underlying measurement was when this estimate was made
    stale: bool = False  # the last measurement was rejected: the radius grows at the worst case
    drift: np.ndarray | None = None  # m/s: mean motion over the recent track (None: the velocity)
    spread: float = 0.0  # m: how far the recent track strayed from that mean motion

    def at(self, elapsed_s: float, extrapolate: bool) -> HazardEstimate:
        """The estimate `elapsed_s` after it was made: center moved along the velocity (if asked),
        radius grown; the growth rate is kept (the barrier row's margin rate)."""
        ell = self.ellipsoid
        if extrapolate and elapsed_s > 0 and np.any(self.velocity):
            ell = ell.transformed(np.eye(3), self.velocity * elapsed_s)
        return HazardEstimate(
            ell,
            self.velocity,
            self.current_radius(elapsed_s),
            self.growth_mps,
            self.max_radius,
            0.0,
            self.stale,
            self.drift,
            self.spread,
        )

    def course(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the hazard is expected at `times` (s from now) over a horizon longer than a step:
        centres (T, 3) along the mean motion of the recent track, and how much wider than the
        estimate's radius each must be (T,). The velocity is the hazard's motion now: followed for
        a second, a circling hazard's tangent leaves its circle, and a shuttling one's passes the
        end it will turn at. The mean motion does not; the track's spread about it, reached at the
        rate the velocity leaves it, covers the turns it averages out."""
        times = np.asarray(times, dtype=float)
        c = self.ellipsoid.center
        if self.drift is None:
            return c[None] + times[:, None] * self.velocity[None], np.zeros(len(times))
        leave = float(np.linalg.norm(np.asarray(self.velocity) - self.drift))
        return c[None] + times[:, None] * self.drift[None], np.minimum(self.spread, leave * times)

    def current_radius(self, elapsed_s: float = 0.0) -> float:
        return float(self.radius + self.growth_mps * (self.age_s + max(0.0, elapsed_s)))

    @property
    def too_uncertain(self) -> bool:
        return self.radius > self.max_radius


@dataclass(frozen=True)
class UncertaintyConfig:
    enabled: Annotated[bool, Strict()] = True
    fit_radius: bounded(0, 0.5) = 0.01  # m
    growth_mps: bounded(0, 2) = 0.02  # m/s: the growth floor while tracked
    speed_error: bounded(0, 10) = 0.5  # the velocity estimate's error, as a share of the speed
    max_speed: bounded(0, 5) = 0.5  # m/s: the fastest the hazard may move (growth once stale)
    max_radius: bounded(0, 1) = 0.15  # m: past this the arm holds
    # measurements whose prediction errors bound the growth (0: the speed_error model alone)
    innovation_window: Annotated[int, Strict()] = 3
    # s of accepted measurements the planner's and chunk pass's course is the mean motion of (0: the velocity)
    course_window_s: bounded(0, 10) = 0.5
    extrapolate: Annotated[bool, Strict()] = (
        True  # move the center along the velocity estimate between updates
    )

    def __post_init__(self) -> None:
        for name, hi in (
            ("fit_radius", 0.5),
            ("growth_mps", 2),
            ("speed_error", 10),
            ("max_speed", 5),
            ("course_window_s", 10),
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= hi):
                raise ValueError(f"uncertainty.{name} must be a number in [0, {hi}], got {v!r}")
        if not (isinstance(self.max_radius, (int, float)) and 0 < self.max_radius <= 1):
            raise ValueError(f"uncertainty.max_radius must be in (0, 1] m, got {self.max_radius!r}")
        w = self.innovation_window
        if not (isinstance(w, int) and not isinstance(w, bool) and 0 <= w <= 1000):
            raise ValueError(f"uncertainty.innovation_window must be an integer in [0, 1000], got {w!r}")

    def growth(self, velocity: np.ndarray, stale: bool, innovation_mps: float = 0.0) -> float:
        """How fast the radius grows (m/s) for an estimate with this velocity. A stale estimate's
        center is not moved along its velocity, so its radius must cover the whole speed.
        `innovation_mps` is how fast the recent predictions went wrong (`InnovationBound`): a
        hazard that turns or brakes outruns a velocity error taken as a share of its speed."""
        speed = float(np.linalg.norm(velocity))
        moved = self.extrapolate and not stale
        rate = self.growth_mps + self.speed_error * speed + (0.0 if moved else speed)
        rate = max(rate, self.growth_mps + innovation_mps)
        return max(rate, self.max_speed) if stale else rate

    @classmethod
    def from_dict(cls, data: dict, where: str = "uncertainty") -> UncertaintyConfig:
        return dataclass_from_dict(cls, data, where)


class InnovationBound:
    """The largest recent prediction error of the estimate, as a rate (m/s).

    Each accepted measurement is compared with where the previous estimate put the hazard at that
    moment (moved along its velocity when the loop extrapolates); the error over the time between
    them is how fast that prediction went wrong. The largest of the last `window` is the rate the
    radius must grow at to have covered them: for a hazard on a straight line it is the noise,
    for one that circles or turns it is the turn the velocity cannot predict (a 25 mm circle at
    0.5 m/s turns a radian per 50 ms step; its centre leaves the straight line by 23 mm)."""

    def __init__(self, window: int) -> None:
        self.rates = np.zeros(max(window, 1))
        self.window = window
        self._n = 0
        self._last: tuple[np.ndarray, np.ndarray, float] | None = None  # centre, velocity, time

    def clear(self) -> None:
        """Forget the history (a fresh fit: its error is the fit's, not a prediction's)."""
        self.rates[:] = 0.0
        self._n = 0
        self._last = None

    def update(
        self, center: np.ndarray, velocity: np.ndarray, t: float, extrapolated: bool, score: bool = True
    ) -> float:
        """Add the accepted measurement at time t (its centre, and the tracker's velocity after
        it); the bound after it. `extrapolated`: the loop moves an estimate along its velocity
        between measurements. The prediction is scored whether or not the estimate was stale (a
        stale one moved nowhere and grew at the speed bound instead), so that the first tracked
        estimate has a history; `score=False` only keeps the measurement (the first after a fit,
        whose velocity is not yet known). After a rejected measurement (`gap`) nothing is scored."""
        if self.window == 0:
            return 0.0
        if self._last is not None and score:
            c0, v0, t0 = self._last
            dt = t - t0
            if dt > 0:
                err = center - c0 - (v0 * dt if extrapolated else 0.0)
                self.rates[self._n % self.window] = math.sqrt(float(err @ err)) / dt
                self._n += 1
        self._last = (np.array(center, dtype=float), np.array(velocity, dtype=float), t)
        return self.rate

    def gap(self) -> None:
        """A measurement was rejected: the held estimate is no prediction to score."""
        self._last = None

    @property
    def rate(self) -> float:
        return float(self.rates.max()) if self.window else 0.0


class TrackCourse:
    """The recent accepted centres of one hazard: their mean motion and spread (`HazardEstimate.course`)."""

    def __init__(self, window_s: float, capacity: int = 64) -> None:
        self.window_s = window_s
        self.times = np.full(capacity, -math.inf)
        self.centers = np.zeros((capacity, 3))
        self._n = 0

    def clear(self) -> None:
        self.times[:] = -math.inf
        self._n = 0

    def add(self, t: float, center: np.ndarray) -> tuple[np.ndarray | None, float]:
        """Add an accepted centre; (mean velocity, spread) over the window up to t, or (None, 0)
        when the window holds too little track (under half of it) to average."""
        if self.window_s <= 0:
            return None, 0.0
        i = self._n % len(self.times)
        self.times[i], self.centers[i] = t, center
        self._n += 1
        inside = self.times >= t - self.window_s - 1e-9
        first = int(np.argmin(np.where(inside, self.times, math.inf)))
        span = t - self.times[first]
        if span < 0.5 * self.window_s:
            return None, 0.0
        drift = (self.centers[i] - self.centers[first]) / span
        line = self.centers[i][None] + (self.times[inside] - t)[:, None] * drift[None]
        spread = float(np.sqrt(np.max(np.sum((self.centers[inside] - line) ** 2, axis=1))))
        return drift, spread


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


class FlowSource:
    """The flow tracker on a camera stream: one tracker update per call.

    A frame the tracker cannot trust is not given to it and counts as a rejected measurement:
    depth that is mostly invalid (NaN, zero) in the frame, or an image identical to the previous
    one while the arm moved (a frozen stream with fresh timestamps). `on_fault(reason)` reports it."""

    def __init__(
        self,
        tracker,
        camera,
        stride: int,
        uncertainty: UncertaintyConfig,
        on_update=None,
        arm_q: Callable[[], np.ndarray] | None = None,
        on_fault: Callable[[str], None] | None = None,
        reacquire: Callable[[object], Ellipsoid | None] | None = None,
        reacquire_every_s: float = 0.5,
        reacquire_in_background: bool = False,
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
        self.last_frame = None  # the newest frame measured (the dashboard's camera panel shows it)
        self.faults = 0
        self.accepted = 0  # measurements accepted since the reset
        # A hazard lost for longer than the radius limit allows is looked for again by detection
        # and a fresh fit (`reacquire(frame) -> Ellipsoid | None`), at most every reacquire_every_s.
        # In real time the detection and fit (tens to hundreds of ms) run on a thread of their own
        # while the loop keeps stepping on the aged estimate; off the clock they run inline, so
        # that an episode's outcome does not depend on the machine.
        self.reacquire, self.reacquire_every_s = reacquire, reacquire_every_s
        self.reacquire_in_background = reacquire_in_background
        self._pending: tuple[object, threading.Thread, dict] | None = None
        self._last_reacquire_t = -math.inf
        self.reacquired = 0
        self.implausible_fits = 0  # fresh fits refused: farther than the hazard could have moved
        self.innovation = InnovationBound(uncertainty.innovation_window)
        self.course = TrackCourse(uncertainty.course_window_s)

    def _fault(self, frame) -> str | None:
        """Why this frame cannot be tracked on, or None."""
        depth = frame.depth[::8, ::8]
        if np.count_nonzero(np.isfinite(depth) & (depth > 0)) < 0.5 * depth.size:
            return "invalid depth: under half the frame has a finite, positive depth"
        view = frame.color[::8, ::8]
        q = None if self.arm_q is None else np.array(self.arm_q(), dtype=float)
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
        u = self.uncertainty
        lost_for = t - self.last_accepted_t
        limit_s = max(0.0, u.max_radius - u.fit_radius) / max(u.max_speed, 1e-3)
        return lost_for >= limit_s and t - self._last_reacquire_t >= self.reacquire_every_s

    def _detect_again(self, frame) -> Ellipsoid | None:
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

    def _restart_from(self, frame, fit: Ellipsoid | None) -> bool:
        """On a plausible fit, the tracker starts over from it (at the frame it was made on)."""
        if fit is None:
            return False
        why = self._implausible(frame, fit)
        if why is not None:
            self.implausible_fits += 1
            if self.on_fault is not None:
                self.on_fault(why)
            return False
        try:
            self.tracker.reset(frame, fit)
        except ValueError:
            return False
        self.reacquired += 1
        self.accepted = 0  # its velocity is unknown again
        self.innovation.clear()
        self.course.clear()
        return True

    def _reacquire(self, frame) -> bool:
        """Detect and fit the hazard again, inline (off the clock) or started on a thread; True
        when the tracker restarted from a fit now."""
        self._last_reacquire_t = frame.timestamp
        if not self.reacquire_in_background:
            return self._restart_from(frame, self._detect_again(frame))
        if self._pending is None:
            out: dict = {}
            worker = threading.Thread(
                target=lambda: out.update(fit=self._detect_again(frame)), name="hazard-reacquire", daemon=True
            )
            worker.start()
            self._pending = (frame, worker, out)
        return False

    def close(self, timeout_s: float = 10.0) -> None:
        """Wait for a detection still running on its thread: what it detects in (a renderer, a
        model) is let go once the episode ends."""
        if self._pending is not None:
            self._pending[1].join(timeout=timeout_s)
            self._pending = None

    def _collect_reacquired(self) -> object | None:
        """The frame of a background fit that has finished and restarted the tracker, else None."""
        if self._pending is None or self._pending[1].is_alive():
            return None
        frame, _, out = self._pending
        self._pending = None
        return frame if self._restart_from(frame, out.get("fit")) else None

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
        fault = self._fault(frame)
        if fault is None:
            r = self.tracker.update(frame)
            if self.on_update is not None:
                self.on_update(r)
            accepted, velocity = r.accepted, r.velocity
        else:
            self.faults += 1
            if self.on_fault is not None:
                self.on_fault(fault)
            accepted, velocity = False, self.tracker.velocity
        u = self.uncertainty
        fitted_at = frame.timestamp
        found = self._collect_reacquired()
        if found is not None:
            accepted, velocity, fitted_at = True, self.tracker.velocity, found.timestamp
        elif not accepted and fault is None and self._should_reacquire(frame.timestamp):
            accepted = self._reacquire(frame)
            velocity = self.tracker.velocity
        self.accepted += int(accepted)
        if self.last_accepted_t is None or accepted:
            self.last_accepted_t = fitted_at
        age = max(0.0, frame.timestamp - self.last_accepted_t)
        if not u.enabled:
            return HazardEstimate(self.tracker.ellipsoid(), velocity if accepted else np.zeros(3))
        # Until two measurements after the reset one have been accepted, the hazard's velocity is
        # unknown: it may be moving at up to max_speed already.
        stale = not accepted or self.accepted < 3
        # A held estimate has no fresh velocity: extrapolating an old one would compound the error,
        # so it moves nowhere and its radius grows at the worst case (with the old speed in it).
        ellipsoid = self.tracker.ellipsoid()
        moved = np.zeros(3) if stale else velocity
        drift, spread = None, 0.0
        if accepted:
            innovation = self.innovation.update(
                ellipsoid.center, velocity, frame.timestamp, u.extrapolate, score=self.accepted >= 2
            )
            if u.extrapolate:  # the course is only used along with the velocity
                drift, spread = self.course.add(frame.timestamp, ellipsoid.center)
        else:
            self.innovation.gap()
            innovation = self.innovation.rate
        growth = u.growth(velocity, stale, innovation)
        return HazardEstimate(
            ellipsoid,
            moved,
            u.fit_radius,
            growth,
            u.max_radius,
            age,
            stale,
            None if stale or not u.extrapolate else drift,
            0.0 if stale or not u.extrapolate else spread,
        )


@runtime_checkable
class FrameMeasured(Protocol):
    """A source that can measure a frame it is handed (so that several share one camera read)."""

    camera: object

    def measure(self, frame) -> HazardEstimate | None: ...


class HazardSet:
    """Several hazards' sources as one workload: a list with one estimate per hazard (None where
    that hazard has no new measurement). Flow sources on the same camera share one frame per call:
    a frame costs a read (a render, in simulation), and every tracker must see the same instant."""

    def __init__(self, sources: list, camera=None) -> None:
        if not sources:
            raise ValueError("a HazardSet needs at least one source")
        self.sources, self.camera = list(sources), camera
        self.last_frame = None  # the newest frame of `camera` its sources measured
        self.stride = min(getattr(s, "stride", 1) for s in self.sources)
        # which sources measure a frame of this camera: decided once, not on the 20 Hz path
        self._framed = [
            camera is not None and isinstance(s, FrameMeasured) and s.camera is camera for s in self.sources
        ]

    def __len__(self) -> int:
        return len(self.sources)

    def close(self) -> None:
        for s in self.sources:
            if isinstance(s, FlowSource):
                s.close()

    def __call__(self) -> list[HazardEstimate | None]:
        frame = None
        out = []
        for s, framed in zip(self.sources, self._framed, strict=True):
            if framed:
                if frame is None:
                    frame = self.last_frame = self.camera.read()
                out.append(s.measure(frame))
            else:
                out.append(s())
        return out
