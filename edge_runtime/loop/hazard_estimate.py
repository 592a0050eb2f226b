"""The loop's hazard estimate and the uncertainty it carries.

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
from dataclasses import dataclass
from typing import Annotated, NamedTuple

import numpy as np
from pydantic import Strict

from ..configuration import bounded, check_bounds, count, dataclass_from_dict
from ..shield import Ellipsoid


@dataclass(frozen=True)
class Turn:
    """A hazard turning about a vertical axis: the axis' table position (x, y) and the turn rate
    (rad/s, counter-clockwise seen from above), fitted to the recent track (`TrackCourse`)."""

    pivot: np.ndarray
    rate: float

    def positions(self, center: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Where a hazard at `center` now is `times` (s) later, carried on around the axis: (T, 3)."""
        rel = center[:2] - self.pivot
        ang = self.rate * np.asarray(times, dtype=float)
        cos, sin = np.cos(ang), np.sin(ang)
        out = np.empty((len(ang), 3))
        out[:, 0] = self.pivot[0] + cos * rel[0] - sin * rel[1]
        out[:, 1] = self.pivot[1] + sin * rel[0] + cos * rel[1]
        out[:, 2] = center[2]
        return out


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
    spread: float = 0.0  # m: how far the recent track strayed from that mean motion (or turn)
    turn: Turn | None = None  # the recent track turns about this axis (None: a straight course)

    @property
    def margin(self) -> float:
        """The shield's extra margin for this hazard (`shield.hazard_input.HazardLike`)."""
        return self.radius

    @property
    def margin_rate(self) -> float:
        return self.growth_mps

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
            self.turn,
        )

    def course(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the hazard is expected at `times` (s from now) over a horizon longer than a step:
        centres (T, 3), and how much wider than the estimate's radius each must be (T,). The
        velocity is the hazard's motion now: followed for a second, a circling hazard's tangent
        leaves its circle, and a shuttling one's passes the end it will turn at. A track that
        turns steadily about an axis (`turn`) is carried on around it, widened by how far the
        track strayed from that circle. Otherwise the course is the mean motion over a window of
        about a turn, which stays near a fast circling hazard (over half a turn it is the chord,
        and leaves it too); the track's spread about it, reached at the rate the velocity leaves
        it, covers the turns it averages out."""
        times = np.asarray(times, dtype=float)
        c = self.ellipsoid.center
        if self.turn is not None:
            speed = float(np.linalg.norm(self.velocity))
            return self.turn.positions(c, times), np.minimum(self.spread, speed * np.abs(times))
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
    fit_radius: Annotated[float, bounded(0, 0.5)] = 0.01  # m
    growth_mps: Annotated[float, bounded(0, 2)] = 0.02  # m/s: the growth floor while tracked
    # the velocity estimate's error, as a share of the speed
    speed_error: Annotated[float, bounded(0, 10)] = 0.5
    # m/s: the fastest the hazard may move (growth once stale)
    max_speed: Annotated[float, bounded(0, 5)] = 0.5
    max_radius: Annotated[float, bounded(0, 1, open_lo=True)] = 0.15  # m: past this the arm holds
    # measurements whose prediction errors bound the growth (0: the speed_error model alone)
    innovation_window: Annotated[int, count(0, 1000)] = 3
    # s of accepted measurements the planner's and chunk pass's course is the mean motion of (0: the
    # velocity): about one turn of a circling hazard (25 mm at 0.15 m/s is 1.05 s). Over half a
    # turn the mean is the chord's 0.1 m/s, which the planner's 1.5 s carries 150 mm off the circle.
    course_window_s: Annotated[float, bounded(0, 10)] = 1.0
    # carry a track that lies on an arc on around its circle (off: its mean motion): at 0.05 m/s a
    # 25 mm circle takes 3.1 s, and over the 1 s window its mean motion is 0.042 m/s, straight on
    course_turns: Annotated[bool, Strict()] = True
    # move the center along the velocity estimate between updates
    extrapolate: Annotated[bool, Strict()] = True

    def __post_init__(self) -> None:
        check_bounds(self, "uncertainty")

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
        # the last measurement's centre, velocity and time (None: none to score against); the
        # buffers are kept so that an update on the loop's path allocates nothing
        self._center, self._velocity, self._error = np.zeros(3), np.zeros(3), np.zeros(3)
        self._last_t: float | None = None

    def clear(self) -> None:
        """Forget the history (a fresh fit: its error is the fit's, not a prediction's)."""
        self.rates[:] = 0.0
        self._n = 0
        self._last_t = None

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
        if self._last_t is not None and score:
            dt = t - self._last_t
            if dt > 0:
                err = np.subtract(center, self._center, out=self._error)
                if extrapolated:
                    err -= dt * self._velocity
                self.rates[self._n % self.window] = math.sqrt(float(err @ err)) / dt
                self._n += 1
        self._center[:], self._velocity[:], self._last_t = center, velocity, t
        return self.rate

    def gap(self) -> None:
        """A measurement was rejected: the held estimate is no prediction to score."""
        self._last_t = None

    @property
    def rate(self) -> float:
        return float(self.rates.max()) if self.window else 0.0


class Course(NamedTuple):
    """The recent track's course: its mean motion (None: too little track), how far the track
    strayed from it (or from the circle it turns on), and that turn (None: a straight course)."""

    drift: np.ndarray | None
    spread: float
    turn: Turn | None = None


NO_COURSE = Course(None, 0.0)

# A turn is fitted only where the track strays at least this far from its straight mean motion
# (a tracked straight hazard strays under 1 mm past its first second; a 25 mm circle at 0.05 m/s,
# about 11 mm over a 1 s window), ...
TURN_MIN_SPREAD_M = 0.004
# ... the circle fits the track four times as closely as the line did, its arc covers at least
# this much of a turn (a reversing shuttle's out-and-back fits no such arc) ...
TURN_MIN_ARC_RAD = 0.8
# ... the circle is no wider than this (a gentle curve is the mean motion's to follow) ...
TURN_MAX_RADIUS_M = 0.25
# ... and no two measurements lie farther apart on it than this: measured more sparsely, a fast
# turn aliases (a 25 mm circle at 0.5 m/s turns 4 rad in 0.2 s, which reads as 2.3 rad backwards).
TURN_MAX_STEP_RAD = 1.5


class TrackCourse:
    """The recent accepted centres of one hazard: their mean motion and spread, and the turn
    they make if they lie on an arc (`HazardEstimate.course`)."""

    def __init__(
        self, window_s: float, capacity: int = 64, min_share: float = 0.3, turns: bool = True
    ) -> None:
        """`min_share`: the share of the window the track must span before its mean is given. 0.3,
        not 0.5: a hazard circling at 0.3 m/s stalled the arm 0.55 s after the reset, before half
        a second of track, and the first plan took its tangent for its course (dev seed 3107, the
        two circling-hazard episodes lost at 0.3 m/s: both reach the goal, in 4.2 and 4.6 s).
        `turns`: fit the turn of a track that lies on an arc (off: the mean motion only)."""
        self.window_s = window_s
        self.min_share = min_share
        self.turns = turns
        self.times = np.full(capacity, -math.inf)
        self.centers = np.zeros((capacity, 3))
        self._n = 0

    def clear(self) -> None:
        self.times[:] = -math.inf
        self._n = 0

    def add(self, t: float, center: np.ndarray) -> Course:
        """Add an accepted centre; the course over the window up to t, or `NO_COURSE` when the
        window holds too little track (under `min_share` of it) to average."""
        if self.window_s <= 0:
            return NO_COURSE
        i = self._n % len(self.times)
        self.times[i], self.centers[i] = t, center
        self._n += 1
        inside = self.times >= t - self.window_s - 1e-9
        first = int(np.argmin(np.where(inside, self.times, math.inf)))
        span = t - self.times[first]
        if span < self.min_share * self.window_s:
            return NO_COURSE
        drift = (self.centers[i] - self.centers[first]) / span
        line = self.centers[i][None] + (self.times[inside] - t)[:, None] * drift[None]
        spread = float(np.sqrt(np.max(np.sum((self.centers[inside] - line) ** 2, axis=1))))
        if self.turns and spread >= TURN_MIN_SPREAD_M:
            order = np.argsort(self.times[inside])
            turn = _fit_turn(self.times[inside][order], self.centers[inside][order, :2], spread)
            if turn is not None:
                return Course(drift, turn[1], turn[0])
        return Course(drift, spread)


def _fit_turn(times: np.ndarray, xy: np.ndarray, line_spread: float) -> tuple[Turn, float] | None:
    """The circle through a track (least squares on x^2 + y^2 = 2ax + 2by + c) as a turn, and the
    track's largest distance from it; None unless the track lies on an arc (see the limits)."""
    if len(times) < 5:
        return None
    a = np.column_stack([2.0 * xy, np.ones(len(xy))])
    (px, py, c), *_ = np.linalg.lstsq(a, np.einsum("ij,ij->i", xy, xy), rcond=None)
    r2 = c + px * px + py * py
    if not r2 > 0.0 or r2 > TURN_MAX_RADIUS_M**2:
        return None
    rel = xy - (px, py)
    off = float(np.max(np.abs(np.hypot(rel[:, 0], rel[:, 1]) - math.sqrt(r2))))
    steps = np.remainder(np.diff(np.arctan2(rel[:, 1], rel[:, 0])) + math.pi, 2 * math.pi) - math.pi
    arc = float(np.sum(steps))
    if off > 0.25 * line_spread or abs(arc) < TURN_MIN_ARC_RAD or np.max(np.abs(steps)) > TURN_MAX_STEP_RAD:
        return None
    return Turn(np.array([px, py]), arc / float(times[-1] - times[0])), off
