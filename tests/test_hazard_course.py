"""A hazard's course over horizons longer than a step (`HazardEstimate.course`): the mean motion
of its recent track, widened by the track's spread, or the turn the track makes about an axis."""

import numpy as np
import pytest

from edge_runtime.loop.hazard_estimate import HazardEstimate, TrackCourse, UncertaintyConfig
from edge_runtime.shield import Ellipsoid


def test_the_course_follows_a_straight_hazard_and_averages_a_circling_one():
    dt = 0.05
    line, circle = TrackCourse(0.5), TrackCourse(0.5, turns=False)  # the mean motion alone
    v = np.array([0.3, 0.0, 0.0])
    w, r = 12.0, 0.025  # 0.3 m/s on a 25 mm circle
    for k in range(12):
        t = k * dt
        drift, spread, turn = line.add(t, v * t)
        around = circle.add(t, r * np.array([np.cos(w * t), np.sin(w * t), 0.0]))
        if k * dt < line.min_share * 0.5 - 1e-9:  # too little of the window of track: no mean yet
            assert drift is None and around == (None, 0.0, None)
        else:
            assert drift is not None and around.drift is not None
    np.testing.assert_allclose(drift, v, atol=1e-9)
    assert spread == pytest.approx(0.0, abs=1e-9) and turn is None
    c_drift, c_spread, _ = around
    assert np.linalg.norm(c_drift) < 0.1 and r < c_spread <= 2 * r + 1e-9  # about the circle, not along it
    # followed for 1.5 s, the tangent is 0.45 m off the circle; the course stays within its spread
    t_end = 11 * dt
    tangent = r * w * np.array([-np.sin(w * t_end), np.cos(w * t_end), 0.0])
    now = r * np.array([np.cos(w * t_end), np.sin(w * t_end), 0.0])
    est = HazardEstimate(Ellipsoid.sphere(now, 0.03), tangent, 0.01, drift=c_drift, spread=c_spread)
    times = np.linspace(0.0, 1.5, 4)
    centers, wider = est.course(times)
    assert wider[0] == 0.0 and wider[-1] == pytest.approx(c_spread)
    assert np.all(np.linalg.norm(centers, axis=1) <= 0.1 * np.abs(times) + r + 1e-9)
    plain = HazardEstimate(Ellipsoid.sphere(now, 0.03), tangent, 0.01)  # no track: the velocity
    np.testing.assert_allclose(plain.course(times)[0], now + times[:, None] * tangent)


def test_the_default_course_window_keeps_a_slow_circling_hazard_near_its_circle():
    """A 25 mm circle at 0.15 m/s takes 1.05 s: over half a turn (the old 0.5 s window) the mean
    motion is the chord's 0.1 m/s, which the planner's 1.5 s carries 150 mm off the circle; over
    the default window the course stays within the circle and the track's spread."""
    dt, r, speed = 0.05, 0.025, 0.15
    w = speed / r
    times = np.linspace(0.0, 1.5, 4)

    def farthest(window: float) -> float:
        course = TrackCourse(window, turns=False)
        for k in range(60):  # 3 s of track, one measurement a step
            t = k * dt
            now = r * np.array([np.cos(w * t), np.sin(w * t), 0.0])
            drift, spread, _ = course.add(t, now)
        tangent = r * w * np.array([-np.sin(w * t), np.cos(w * t), 0.0])
        est = HazardEstimate(Ellipsoid.sphere(now, 0.03), tangent, 0.01, drift=drift, spread=spread)
        centers, _ = est.course(times)
        return float(np.max(np.linalg.norm(centers, axis=1)))  # from the circle's centre

    assert farthest(UncertaintyConfig().course_window_s) < 2 * r
    assert farthest(0.5) > 0.1


def _circle_track(
    course: TrackCourse, speed: float, r: float, every: float, seconds: float, noise: float = 0.0
):
    """Feed `course` a hazard circling (counter-clockwise) on r about (0.2, 0.1), measured every
    `every` s with Gaussian noise; its last course, centre and velocity."""
    rng = np.random.default_rng(7)
    w, pivot = speed / r, np.array([0.2, 0.1, 0.05])
    for k in range(int(seconds / every) + 1):
        t = k * every
        now = pivot + r * np.array([np.cos(w * t), np.sin(w * t), 0.0])
        got = course.add(t, now + rng.normal(scale=noise, size=3) * [1, 1, 0])
    velocity = r * w * np.array([-np.sin(w * t), np.cos(w * t), 0.0])
    return got, now, velocity


def test_a_slow_circling_hazard_is_carried_on_around_its_circle():
    """At 0.05 m/s a 25 mm circle takes 3.1 s: over the 1 s window the mean motion is 0.042 m/s
    straight on, which the planner's horizon and a yield's wait carry far off the circle. The
    fitted turn keeps every predicted centre on it, at the hazard's own turn rate."""
    r, speed = 0.025, 0.05
    window = UncertaintyConfig().course_window_s
    times = np.linspace(0.0, 4.0, 17)
    for every, noise in [(0.2, 0.0), (0.25, 0.0005), (0.05, 0.001)]:
        (drift, spread, turn), now, velocity = _circle_track(TrackCourse(window), speed, r, every, 3.0, noise)
        assert turn is not None, (every, noise)
        assert np.linalg.norm(turn.pivot - [0.2, 0.1]) < 0.003 and turn.rate == pytest.approx(
            speed / r, rel=0.1
        )
        est = HazardEstimate(
            Ellipsoid.sphere(now, 0.03), velocity, 0.01, drift=drift, spread=spread, turn=turn
        )
        centers, wider = est.course(times)
        off_circle = np.abs(np.linalg.norm(centers[:, :2] - [0.2, 0.1], axis=1) - r)
        assert np.all(off_circle < 0.003) and np.all(centers[:, 2] == now[2])
        assert wider[0] == 0.0 and np.all(wider <= spread + 1e-12) and spread < 0.003
        assert est.at(0.05, True).turn is turn  # an aged estimate keeps its course
        # without the turn, the same track's course leaves the circle by centimetres
        (m_drift, m_spread, m_turn), *_ = _circle_track(
            TrackCourse(window, turns=False), speed, r, every, 3.0, noise
        )
        mean = HazardEstimate(Ellipsoid.sphere(now, 0.03), velocity, 0.01, drift=m_drift, spread=m_spread)
        assert (
            m_turn is None and np.max(np.linalg.norm(mean.course(times)[0][:, :2] - [0.2, 0.1], axis=1)) > 0.1
        )


def test_a_straight_reversing_or_aliased_track_fits_no_turn():
    """Noise on a straight track, a shuttle's reversal, a wide curve and a turn too fast for the
    measurements to resolve are no turn: their course stays the mean motion."""
    window = UncertaintyConfig().course_window_s
    rng = np.random.default_rng(3)
    line = TrackCourse(window)
    for k in range(40):
        t = 0.05 * k
        got = line.add(t, np.array([0.05 * t, 0.0, 0.0]) + rng.normal(scale=0.001, size=3))
    assert got.turn is None and got.drift is not None
    shuttle = TrackCourse(window)
    for k in range(40):
        t = 0.05 * k
        x = 0.05 * t if t < 1.2 else 0.05 * (2.4 - t)  # out and back along x
        got = shuttle.add(t, np.array([x, 0.3 * x, 0.0]))
        assert got.turn is None, t
    wide, *_ = _circle_track(TrackCourse(window), 0.3, 0.5, 0.05, 2.0)  # 0.5 m circle: a gentle curve
    assert wide.turn is None
    # 25 mm at 0.5 m/s measured every 0.2 s: 4 rad between measurements, which alias
    fast, *_ = _circle_track(TrackCourse(window), 0.5, 0.025, 0.2, 3.0)
    assert fast.turn is None
    resolved, *_ = _circle_track(TrackCourse(window), 0.5, 0.025, 0.05, 3.0)  # 1 rad a measurement
    assert resolved.turn is not None and resolved.turn.rate == pytest.approx(20.0, rel=0.05)
