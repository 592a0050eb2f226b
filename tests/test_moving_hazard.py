"""A hazard that moves fast: the radius that keeps up, the margin's growth in the row, the stride
that follows the speed, perception faults as estimate faults, and the loop's hold past the limit."""

import dataclasses
import itertools
import threading

import numpy as np
import pytest

from edge_runtime.loop.hazard_estimate import HazardEstimate, InnovationBound, UncertaintyConfig
from edge_runtime.loop.hazard_sources import FlowSource
from edge_runtime.loop.scheduler import LoopConfig
from edge_runtime.perception.flow import FlowTracker, TrackResult
from edge_runtime.robots import so101_shield
from edge_runtime.shield import Ellipsoid, ShieldConfig, max_separation
from edge_runtime.shield.chunk_pass import PredictedHazard
from edge_runtime.shield.hazard_input import HazardInput
from hardware.camera import RGBDFrame
from profiling.evaluate import parse_speeds
from profiling.perception_report import rendered_sequence


def test_radius_grows_at_the_speed_bound_without_a_cap():
    cfg = UncertaintyConfig(growth_mps=0.02, speed_error=0.5, max_speed=0.5, extrapolate=True)
    v = np.array([0.3, 0.0, 0.0])
    assert cfg.growth(v, stale=False) == pytest.approx(0.02 + 0.5 * 0.3)
    assert cfg.growth(v, stale=True) == pytest.approx(0.5)  # at least the assumed top speed
    assert cfg.growth(np.array([0.8, 0, 0]), stale=True) == pytest.approx(0.02 + 1.5 * 0.8)
    no_extrapolation = dataclasses.replace(cfg, extrapolate=False)
    assert no_extrapolation.growth(v, stale=False) == pytest.approx(0.02 + 1.5 * 0.3)
    ell = Ellipsoid.sphere([0.2, 0.0, 0.05], 0.03)
    est = HazardEstimate(ell, np.zeros(3), 0.01, 0.5, max_radius=0.15, age_s=0.1, stale=True)
    later = est.at(1.0, extrapolate=True)
    assert later.radius == pytest.approx(0.01 + 0.5 * 1.1)  # no cap the hazard could outrun
    assert later.growth_mps == pytest.approx(0.5)  # the rate travels with it: the row's d(delta)/dt
    assert later.too_uncertain and not est.at(0.1, extrapolate=True).too_uncertain


def test_the_stride_follows_the_hazard_speed():
    cfg = LoopConfig(period=0.05, hazard_stride=5, hazard_min_stride=1, hazard_travel=0.0125)
    ell = Ellipsoid.sphere([0.2, 0.0, 0.05], 0.03)

    def stride(speed: float, stale: bool = False) -> int:
        return cfg.stride_for(HazardEstimate(ell, np.array([speed, 0.0, 0.0]), stale=stale))

    assert stride(0.0) == 5 and stride(0.05) == 5  # still, or the paper's speed: every 5th step
    assert stride(0.1) == 2
    assert stride(0.3) == 1 and stride(2.0) == 1
    assert stride(0.0, stale=True) == 1  # a lost track is looked for at every step
    # At a shuttle's turn the smoothed velocity falls to nearly nothing while the hazard still
    # moves at full speed; the radius's growth (the recent prediction errors) keeps the stride short.
    turning = HazardEstimate(ell, np.array([0.02, 0.0, 0.0]), 0.01, growth_mps=0.5)
    assert cfg.stride_for(turning) == 1
    assert cfg.stride_for(HazardEstimate(ell, np.zeros(3), 0.01, growth_mps=0.02)) == 5  # the floor alone
    slow_camera = dataclasses.replace(cfg, hazard_min_stride=3)
    assert slow_camera.stride_for(HazardEstimate(ell, np.array([0.5, 0, 0]))) == 3


@pytest.mark.parametrize("compiled", [True, False])
def test_a_growing_margin_enters_the_row_as_rate_over_alpha(compiled):
    shield = so101_shield(ShieldConfig(step="compiled" if compiled else "numpy"))
    q = np.array([0.3, 0.2, 0.4, 0.1, 0.0])
    target = q + np.array([0.04, 0.03, -0.02, 0.0, 0.0])
    hazard = Ellipsoid.sphere(shield.guard_poses(q)[0].center + np.array([0.09, 0.0, 0.0]), 0.03)
    shield.reset(q, [hazard])
    z = shield.z.copy()
    grown, r1 = shield.filter_joint_target(q, target, [HazardInput(hazard, margin=0.01, margin_rate=0.3)])
    shield.z[:] = z
    same, r2 = shield.filter_joint_target(
        q, target, [HazardInput(hazard, margin=0.01 + 0.3 / shield.config.alpha)]
    )
    assert np.allclose(grown, same, atol=1e-12) and r1.status == r2.status
    shield.z[:] = z
    still, _ = shield.filter_joint_target(q, target, [HazardInput(hazard, margin=0.01)])
    assert not np.allclose(still, grown)  # the rate changes the certified command
    _, bad = shield.filter_joint_target(q, target, [HazardInput(hazard, margin=0.01, margin_rate=np.nan)])
    assert bad.status == "invalid_input"


def _approach(rates: bool, speed: float = 0.3, steps: int = 14) -> float:
    """A hazard comes at the gripper at `speed` while its estimate is stale: the estimate stays
    where it was last seen and its radius grows at the uncertainty model's stale rate. The arm's
    policy holds still; the shield (with or without the margin's growth in its row) may move it.
    Returns the smallest true separation (barrier h at the best plane) over the approach."""
    unc = UncertaintyConfig()
    shield = so101_shield(ShieldConfig(guards=("gripper", "wrist", "forearm_distal")))
    q = np.array([0.0, 0.6, 0.6, 0.2, 0.0])
    gripper = shield.guard_poses(q)[0].center
    direction = np.array([-1.0, 0.0, 0.0])
    start = gripper - 0.12 * direction
    seen = Ellipsoid.sphere(start, 0.025)
    rate = unc.growth(direction * speed, stale=True)
    worst = np.inf
    shield.reset(q, [seen])
    for k in range(steps):
        t = k * shield.config.dt
        radius = unc.fit_radius + rate * t
        q, _ = shield.filter_joint_target(
            q, q, [HazardInput(seen, margin=radius, margin_rate=rate if rates else 0.0)]
        )
        true = Ellipsoid.sphere(start + direction * speed * (t + shield.config.dt), 0.025)
        for g in shield.guard_poses(q):
            worst = min(worst, max_separation(g.center, g.shape_matrix, true.center, true.shape_matrix)[0])
    return float(worst)


def test_a_stale_estimate_of_a_fast_hazard_keeps_the_true_separation():
    """0.3 m/s toward the arm, never measured again: the growing margin backs the arm away in time."""
    with_rate = _approach(rates=True)
    assert with_rate >= 0.0
    assert _approach(rates=False) < with_rate  # the rate term is what buys the distance


class _Replay:
    """Recorded frames of a rendered episode, in order, then a fault injected by the test."""

    def __init__(self, frames, edit=None):
        self.frames, self.edit, self.i = frames, edit, 0

    def read(self) -> RGBDFrame:
        f = self.frames[min(self.i, len(self.frames) - 1)]
        self.i += 1
        if self.edit is not None and self.i > 3:
            f = self.edit(f, self.i)
        return f


@pytest.fixture(scope="module")
def sequence():
    return rendered_sequence(0, key=0, condition="escape150", count=6)


def _source(frames, fit, edit, arm_q=None):
    tracker = FlowTracker()
    tracker.reset(frames[0], fit)
    faults: list[str] = []
    camera = _Replay(frames[1:], edit)
    return FlowSource(tracker, camera, 5, UncertaintyConfig(), arm_q=arm_q, on_fault=faults.append), faults


def test_invalid_depth_makes_the_estimate_stale(sequence):
    frames, fit = sequence

    def nan_depth(f, i):
        return RGBDFrame(f.color, np.full_like(f.depth, np.nan), f.timestamp, f.intrinsics, f.extrinsics)

    src, faults = _source(frames, fit, nan_depth)
    settling = [src() for _ in range(3)]
    # the velocity is unknown until two measurements after the reset one: treated as stale
    assert [s.stale for s in settling] == [True, True, False] and faults == []
    assert settling[0].growth_mps >= UncertaintyConfig().max_speed
    est = src()
    assert est.stale and faults and faults[0].startswith("invalid depth")
    assert est.growth_mps >= UncertaintyConfig().max_speed
    assert est.age_s > 0  # counted from the last frame that was tracked


def test_a_frozen_image_while_the_arm_moves_makes_the_estimate_stale(sequence):
    frames, fit = sequence
    held = frames[3]

    def frozen(f, i):  # fresh timestamps, the same pixels
        return RGBDFrame(held.color, held.depth, f.timestamp + 0.25 * i, f.intrinsics, f.extrinsics)

    steps = iter(np.linspace(0.0, 1.0, 20))
    src, faults = _source(frames, fit, frozen, arm_q=lambda: np.full(5, next(steps)))
    states = [src() for _ in range(5)]
    assert not states[2].stale
    assert states[-1].stale and any(f.startswith("frozen image") for f in faults)
    # A still arm over a still hazard may well give identical frames: that is no fault.
    src, faults = _source(frames, fit, frozen, arm_q=lambda: np.zeros(5))
    states = [src() for _ in range(5)]
    assert faults == [] and not states[-1].stale


def test_no_new_frame_is_no_measurement(sequence):
    frames, fit = sequence
    src, faults = _source(frames, fit, lambda f, i: frames[3])  # the camera repeats one frame
    assert all(src() is not None for _ in range(3))
    assert src() is None and faults == []  # the loop keeps, and ages, what it has


def test_hazard_speeds_parse_with_the_offending_value_named():
    assert parse_speeds("0.05,0.15, 0.3,0.05") == [0.05, 0.15, 0.3]
    for bad, word in (("0.05,fast", "'fast'"), ("0", "0"), ("3", "3")):
        with pytest.raises(ValueError, match=word):
            parse_speeds(bad)


def _blank(f, i):
    """The hazard no longer looks like itself: every measurement is rejected (0.25 s a frame)."""
    return RGBDFrame(np.zeros_like(f.color), f.depth, 0.25 * i, f.intrinsics, f.extrinsics)


def _lost_source(frames, fit, **kwargs):
    """A flow source whose hazard is lost after three frames."""
    tracker = FlowTracker()
    tracker.reset(frames[0], fit)
    return FlowSource(tracker, _Replay(frames[1:], _blank), 5, UncertaintyConfig(), **kwargs)


def _fits(frames, fit):
    """What a detector would fit on each frame: the reset fit where a tracker that saw every
    (unblanked) frame has the hazard, by the frame's time (0.25 s apart; the last repeats)."""
    tracker = FlowTracker()
    tracker.reset(frames[0], fit)
    centers = [fit.center] + [tracker.update(f).center for f in frames[1:]]

    def at(frame) -> Ellipsoid:
        k = min(round(frame.timestamp / 0.25), len(centers) - 1)
        return Ellipsoid(centers[k], fit.rotation, fit.semi_axes)

    return at


def _on_the_table(frame, fit, shift):
    """A fit `shift` away from `fit` whose center pixel shows a surface where a hazard's near
    side would be (the table there): something the tracker can start on, just not the hazard."""
    from edge_runtime.perception.geometry import back_project_pixels, project

    uv, _ = project(fit.center + shift, frame.intrinsics, frame.extrinsics)
    u, v = (round(float(x)) for x in uv[0])
    point = back_project_pixels(frame.depth, frame.intrinsics, frame.extrinsics, (u, v, u + 1, v + 1))[0]
    axis = frame.extrinsics.rotation[:, 2]
    depth_of_half = 0.5 * float(np.linalg.norm(fit.semi_axes * (fit.rotation.T @ axis)))
    return Ellipsoid(point[0] + depth_of_half * axis, fit.rotation, fit.semi_axes)


def test_a_fit_whose_center_pixel_shows_something_else_is_not_tracked(sequence):
    """The seeds of a fresh fit must lie on the hazard's near side: a fit whose center pixel shows
    the table far behind it, or an arm link far in front, would be tracked as the hazard."""
    frames, fit = sequence
    tracker = FlowTracker()
    tracker.reset(frames[0], fit)
    axis = frames[0].extrinsics.rotation[:, 2]
    for off, word in ((0.15, "in front of"), (-0.15, "behind")):
        moved = fit.transformed(np.eye(3), off * axis)  # same pixel, 15 cm farther or nearer
        with pytest.raises(ValueError, match=f"mm {word} its center"):
            FlowTracker().reset(frames[0], moved)
    tracker.reset(frames[1], _fits(frames, fit)(frames[1]))  # where the hazard is: taken


def test_a_lost_hazard_is_detected_again_at_once_then_at_the_detector_cadence(sequence):
    """At 0.5 m/s a hazard lost for the 0.28 s the radius limit allows has gone 140 mm: the
    detection starts at the first rejected measurement, not once the limit is reached."""
    frames, fit = sequence
    calls = []
    fit_on = _fits(frames, fit)

    def reacquire(frame):
        calls.append(frame.timestamp)
        return fit_on(frame) if len(calls) > 1 else None  # the first detection finds nothing

    src = _lost_source(frames, fit, reacquire=reacquire)
    states = [src() for _ in range(4)]
    assert [s.stale for s in states[:3]] == [True, True, False]
    assert calls == [1.0] and src.reacquired == 0  # lost at t = 1.0 s: looked for at once
    assert states[3].stale and states[3].age_s > 0
    more = [src() for _ in range(3)]  # 1.25, 1.5, 1.75 s
    assert calls == [1.0, 1.5] and src.reacquired == 1  # again no sooner than reacquire_every_s
    fresh = more[1]
    assert fresh.age_s == 0.0 and fresh.radius == UncertaintyConfig().fit_radius
    assert fresh.stale  # its velocity is unknown again


def test_off_the_clock_a_fit_is_taken_up_once_the_detector_would_have_finished(sequence):
    """Inline, a detection takes no simulated time; `reacquire_latency_s` charges it as the real
    detector would: the fit lands that much frame time after the frame it was made on, aged from
    that frame, and no second detection starts while one is out."""
    frames, fit = sequence
    calls = []
    fit_on = _fits(frames, fit)
    src = _lost_source(
        frames, fit, reacquire=lambda f: calls.append(f.timestamp) or fit_on(f), reacquire_latency_s=0.4
    )
    [src() for _ in range(4)]  # lost at t = 1.0 s: the detection runs on that frame
    waiting = src()  # 1.25 s: the detector would still be running
    assert calls == [1.0] and src.reacquired == 0 and waiting.stale and waiting.age_s > 0
    landed = src()  # 1.5 s
    assert calls[0] == 1.0 and src.reacquired == 1
    # Carried through the 1.25 s frame, on which it was lost again, the estimate is aged from the
    # frame the fit was made on; the next detection starts only now that the first has landed.
    assert src.caught_up == 1 and landed.age_s == pytest.approx(0.5) and landed.stale
    assert calls == [1.0, 1.5]


class _Occluded(FlowTracker):
    """The real tracker, blind from `since` until it is restarted (the hazard behind an arm link):
    the loss the detector is called for, on frames in which the hazard is in fact in view."""

    def __init__(self, config, since: float) -> None:
        super().__init__(config)
        self.since, self.restarts, self.updated = since, -1, []

    def reset(self, frame, ellipsoid):
        self.restarts += 1
        self.updated.clear()
        return super().reset(frame, ellipsoid)

    def update(self, frame):
        self.updated.append(frame.timestamp)
        if self.restarts == 0 and frame.timestamp >= self.since:
            return TrackResult(self.center.copy(), False, "test: occluded", self.velocity.copy(), 0, 0.0)
        return super().update(frame)


@pytest.fixture(scope="module")
def escaping():
    """Seed 3101, escape at 0.3 m/s, one frame per 50 ms step; where a tracker that saw every
    frame has the hazard on each."""
    frames, fit = rendered_sequence(3101, 0, "escape300", count=14, stride=1, speed=0.3)
    config = dataclasses.replace(FlowTracker().config, max_speed=0.6)
    reference = FlowTracker(config)
    reference.reset(frames[0], fit)
    centers = {frames[0].timestamp: fit.center}
    for f in frames[1:]:
        r = reference.update(f)
        assert r.accepted, r.reason
        centers[f.timestamp] = r.center
    return frames, fit, config, centers


def test_a_late_fit_is_carried_to_the_newest_frame_one_frame_at_a_time(escaping):
    """A detection lands 0.45 s after the frame it was made on; at 0.3 m/s the hazard has moved
    about 130 mm since, more than one flow step is built to follow. The tracker restarts on the
    fit's frame and tracks through every frame measured while the detector ran, so the estimate
    it hands the loop is of the newest frame, fresh, and where a tracker that never lost the
    hazard has it."""
    frames, fit, config, centers = escaping
    tracker = _Occluded(config, since=frames[3].timestamp)
    tracker.reset(frames[0], fit)
    src = FlowSource(
        tracker,
        _Replay(frames[1:]),
        1,
        UncertaintyConfig(),
        reacquire=lambda f: Ellipsoid(centers[f.timestamp], fit.rotation, fit.semi_axes),
        reacquire_latency_s=0.45,
    )
    estimates = [src() for _ in frames[1:13]]
    assert src.reacquired == 1 and tracker.restarts == 1
    landed = estimates[-1]
    times = [f.timestamp for f in frames]
    assert tracker.updated == times[4:13]  # every frame since the fit's, in order, the newest last
    assert src.caught_up == 8
    assert landed.age_s == 0.0 and not landed.stale
    assert np.linalg.norm(landed.ellipsoid.center - centers[times[12]]) < 0.01
    assert np.linalg.norm(centers[times[12]] - centers[times[3]]) > 0.1  # it did move that far


def test_in_real_time_the_detection_thread_carries_the_late_fit(escaping):
    """In real time the loop must not spend a step tracking through a second of frames: the
    detection thread restarts a copy of the tracker on its fit and carries it through the frames
    measured while it ran; the loop adopts it (the tracker object it holds is the one that
    tracks) and tracks only the frames since."""
    frames, fit, config, centers = escaping
    tracker = _Occluded(config, since=frames[3].timestamp)
    tracker.reset(frames[0], fit)
    go = threading.Event()

    def detect(f):
        go.wait(30)  # the detector is still running while the loop measures frames 4 to 11
        return Ellipsoid(centers[f.timestamp], fit.rotation, fit.semi_axes)

    src = FlowSource(
        tracker, _Replay(frames[1:]), 1, UncertaintyConfig(), reacquire=detect, reacquire_in_background=True
    )
    lost = [src() for _ in frames[1:12]]
    assert lost[-1].stale and src.reacquired == 0
    go.set()
    src._pending.worker.join(30)
    assert len(src._pending.carried) == 8  # carried on the thread, off the loop
    landed = src()  # frame 12: the loop adopts the carried tracker, then tracks this frame
    times = [f.timestamp for f in frames]
    assert src.reacquired == 1 and src.tracker is tracker and tracker.restarts == 1
    assert tracker.updated == times[4:13] and src.caught_up == 8
    assert landed.age_s == 0.0 and not landed.stale
    assert np.linalg.norm(landed.ellipsoid.center - centers[times[12]]) < 0.01


def test_a_fit_older_than_the_tracker_s_own_recovery_is_dropped(sequence):
    """The tracker found the hazard again while the detector ran: restarting from the detector's
    older frame would throw the newer measurement away."""
    frames, fit = sequence
    calls = []
    fit_on = _fits(frames, fit)
    blank_at = {4, 7}  # 1.0 and 1.75 s

    def edit(f, i):
        return _blank(f, i) if i in blank_at else f

    tracker = FlowTracker()
    tracker.reset(frames[0], fit)
    src = FlowSource(
        tracker,
        _Replay(frames[1:], edit),
        5,
        UncertaintyConfig(),
        reacquire=lambda f: calls.append(f.timestamp) or fit_on(f),
        reacquire_latency_s=0.4,
    )
    states = [src() for _ in range(7)]
    assert states[3].stale and not states[4].stale and not states[5].stale  # tracked again at 1.25 s
    assert states[6].stale  # lost again at 1.75 s: the 1.0 s fit is older than the 1.5 s track
    assert src.reacquired == 0 and calls == [1.0, 1.75]  # dropped, and a fresh detection started


def test_in_real_time_the_hazard_is_detected_again_off_the_loop(sequence):
    """The detection takes as long as it takes on a thread of its own: the loop's calls return at
    once on the aged estimate, and the fit restarts the tracker from the frame it was made on."""
    frames, fit = sequence
    release = threading.Event()
    seen = []
    fit_on = _fits(frames, fit)

    def slow_reacquire(frame):
        seen.append(frame.timestamp)
        release.wait(30)  # a detector that takes longer than any step
        return fit_on(frame)

    src = _lost_source(frames, fit, reacquire=slow_reacquire, reacquire_in_background=True)
    states = [src() for _ in range(6)]  # lost: the detection has started, and waits
    assert len(seen) == 1 and src.reacquired == 0 and states[-1].stale and states[-1].age_s > 0.5
    release.set()
    src._pending.worker.join(30)
    fresh = src()
    assert src.reacquired == 1
    # aged from the frame the fit was made on (the first lost one), not from now
    assert fresh.age_s > 0 and fresh.age_s == pytest.approx(src.last_frame.timestamp - seen[0])


def test_a_fresh_fit_farther_than_the_hazard_could_move_is_refused_until_it_could(sequence):
    """A detection of something else (an arm link in front of the hazard, another object) is no
    reason to move the barrier's row: a fit 0.3 m from the lost estimate is refused while the
    hazard could not have gone that far at max_speed, then taken once it could have."""
    frames, fit = sequence
    far = _on_the_table(frames[0], fit, np.array([-0.3, 0.0, 0.0]))
    faults: list[str] = []
    src = _lost_source(
        frames, fit, on_fault=faults.append, reacquire=lambda frame: far, reacquire_every_s=0.25
    )
    tracker = src.tracker
    held = tracker.ellipsoid().center.copy()
    history = []
    for _ in range(12):
        est = src()
        history.append((src.implausible_fits, src.reacquired, est))
        if src.reacquired:
            break
    refused_at = next(k for k, (n, _, _) in enumerate(history) if n)
    taken_at = next(k for k, (_, r, _) in enumerate(history) if r)
    assert refused_at < taken_at  # refused first, while 0.3 m was out of reach ...
    assert any(f.startswith("implausible fit: ") and "mm is possible" in f for f in faults), faults
    assert history[refused_at][2].stale and history[refused_at][2].age_s > 0  # the row stayed put
    assert history[taken_at][2].age_s == 0.0  # ... then taken, once the hazard could have gone there
    assert np.linalg.norm(held - far.center) > 0.25
    assert np.allclose(tracker.ellipsoid().center, far.center, atol=0.02)


def test_a_fit_the_tracker_cannot_start_from_leaves_it_tracking_what_it_tracked(sequence):
    """A re-detection outside the image is refused by the tracker, which must go on as before: a
    half-started tracker (no template) crashed the next update."""
    frames, fit = sequence
    tracker = FlowTracker()
    tracker.reset(frames[0], fit)
    tracker.update(frames[1])
    center = tracker.ellipsoid().center.copy()
    outside = fit.transformed(np.eye(3), np.array([0.0, -1.5, 0.0]))
    with pytest.raises(ValueError, match=r"outside the image|behind the camera|seed pixels"):
        tracker.reset(frames[2], outside)
    assert np.allclose(tracker.ellipsoid().center, center)
    result = tracker.update(frames[2])
    assert result.accepted and np.linalg.norm(tracker.ellipsoid().center - center) < 0.05


def test_the_innovation_bound_is_the_largest_recent_prediction_error_rate():
    b = InnovationBound(3)
    v = np.array([0.1, 0.0, 0.0])
    assert b.update(np.zeros(3), v, 0.0, extrapolated=True) == 0.0  # nothing to score yet
    assert b.update(np.array([0.005, 0, 0]), v, 0.05, True) == pytest.approx(0.0)  # on the line
    assert b.update(np.array([0.010, 0.002, 0]), v, 0.10, True) == pytest.approx(0.002 / 0.05)
    b.gap()  # a rejected measurement: the held estimate predicted nothing
    assert b.update(np.array([0.5, 0, 0]), v, 0.15, True) == pytest.approx(0.04)
    assert b.update(np.array([0.6, 0, 0]), v, 0.20, True, score=False) == pytest.approx(0.04)  # kept only
    assert b.update(np.array([0.6, 0, 0]), v, 0.25, False) == pytest.approx(0.04)  # not moved: exact
    assert b.update(np.array([0.61, 0, 0]), v, 0.30, True) == pytest.approx(0.005 / 0.05)
    for t in (0.35, 0.40, 0.45):  # three exact predictions push the old errors out of the window
        b.update(np.array([0.61 + (t - 0.30) * 0.1, 0, 0]), v, t, True)
    assert b.rate == pytest.approx(0.0, abs=1e-9)
    assert InnovationBound(0).update(np.ones(3), v, 1.0, True) == 0.0  # off
    with pytest.raises(ValueError, match=r"uncertainty\.innovation_window"):
        UncertaintyConfig(innovation_window=True)


def test_the_radius_covers_where_a_circling_hazard_is_measured_next():
    """A 25 mm circle at 0.5 m/s turns a radian per 50 ms step: the velocity cannot predict the
    turn, and a radius grown at a share of the speed falls behind it. The growth is raised to
    the recent prediction errors, so each estimate's radius one step on covers the next
    measurement (flow on rendered frames, one per step)."""
    frames, fit = rendered_sequence(3101, 0, "orbit25", count=16, stride=1, speed=0.5)
    tracker = FlowTracker(dataclasses.replace(FlowTracker().config, max_speed=0.6))
    tracker.reset(frames[0], fit)
    source = FlowSource(tracker, _Replay(frames[1:]), 1, UncertaintyConfig())
    estimates = [source() for _ in frames[1:]]
    assert all(e is not None for e in estimates) and source.accepted == len(estimates)
    misses, covered = [], 0
    for prev, nxt in itertools.pairwise(estimates):
        if prev.stale:
            continue
        ahead = prev.at(0.05, extrapolate=True)
        miss = float(np.linalg.norm(nxt.ellipsoid.center - ahead.ellipsoid.center))
        covered += 1
        if miss > ahead.radius:
            misses.append((round(1e3 * miss), round(1e3 * ahead.radius)))
    assert covered >= 10 and not misses, misses
    # the speed-share model alone would not have covered it
    plain = UncertaintyConfig(innovation_window=0)
    speed = float(np.linalg.norm(estimates[-2].velocity))
    step_error = float(
        np.linalg.norm(estimates[-1].ellipsoid.center - estimates[-2].at(0.05, True).ellipsoid.center)
    )
    assert plain.fit_radius + plain.growth(estimates[-2].velocity, False) * 0.05 < step_error, speed


def test_a_tracked_estimate_grows_in_the_chunk_only_until_it_is_measured_again():
    est = HazardEstimate(Ellipsoid.sphere([0.2, 0.0, 0.05], 0.03), np.zeros(3), 0.01, 0.4)
    tracked = PredictedHazard.along(est, 10, 0.05, 0.02, remeasure_s=0.25)
    stale = PredictedHazard.along(dataclasses.replace(est, stale=True), 10, 0.05, 0.02, remeasure_s=0.25)
    np.testing.assert_allclose(tracked.margins[4:], 0.02 + 0.01 + 0.4 * 0.25)
    np.testing.assert_allclose(stale.margins, 0.02 + 0.01 + 0.4 * 0.05 * np.arange(1, 11))


@pytest.fixture(scope="module")
def leaving():
    """Seed 2129, key 22: a hazard escaping at 0.15 m/s toward the camera's side, out through the
    bottom of the image within 2 s (the arm held at its start pose)."""
    return rendered_sequence(2129, 22, "escape300", count=12, speed=0.15)


class _Counting(FlowTracker):
    """The real tracker, counting its updates."""

    def __init__(self, config) -> None:
        super().__init__(config)
        self.updates = 0

    def update(self, frame):
        self.updates += 1
        return super().update(frame)


def _leaving_source(frames, fit, reacquire):
    tracker = _Counting(dataclasses.replace(FlowTracker().config, max_speed=0.6))
    tracker.reset(frames[0], fit)
    said: list[str] = []
    src = FlowSource(
        tracker, _Replay(frames[1:]), 5, UncertaintyConfig(), reacquire=reacquire, on_left_view=said.append
    )
    return src, tracker, said


def test_a_hazard_gone_out_of_the_view_is_kept_where_it_left(leaving):
    """Lost at the border and found nowhere in the frame, the hazard went out of the view: its
    radius stops growing below the hold limit (the arm is not held for good by a hazard that is
    not there) and the tracker rests, so its template search cannot latch onto what is in view."""
    frames, fit = leaving
    src, tracker, said = _leaving_source(frames, fit, reacquire=lambda frame: None)
    states = [src() for _ in range(12)]
    gone = next(
        i
        for i, _ in enumerate(states)
        if src.left_view and i >= 0 and states[i].age_s == 0.0 and states[i].growth_mps == 0.0
    )
    assert src.left_view == 1 and len(said) == 1 and "bottom edge" in said[0]
    kept = states[gone:]
    assert len(kept) >= 5
    radii = {round(s.current_radius(1.0), 9) for s in kept}  # an hour on, it would be no wider
    assert len(radii) == 1 and not any(s.at(1.0, True).too_uncertain for s in kept)
    assert 0 < radii.pop() <= UncertaintyConfig().max_radius
    updates = tracker.updates
    src()
    assert tracker.updates == updates  # resting


def test_a_hazard_lost_inside_the_view_still_grows_until_the_arm_holds(sequence):
    """The same empty detection with the estimate in mid-image is a hazard hidden (behind the arm):
    nothing says where it went, so its radius grows at the speed bound past the hold limit."""
    frames, fit = sequence
    src = _lost_source(frames, fit, reacquire=lambda frame: None)
    states = [src() for _ in range(6)]
    assert src.left_view == 0
    last = states[-1]
    assert last.current_radius() > last.max_radius and last.growth_mps >= UncertaintyConfig().max_speed


def test_a_hazard_seen_again_after_leaving_the_view_is_tracked_afresh(leaving):
    """The frames played forward and back: the hazard leaves, then walks back to where it was
    fitted, where the detector finds it; the estimate is fresh again and grows as any does."""
    frames, fit = leaving
    there_and_back = frames[1:] + frames[-2::-1]
    timed = [
        RGBDFrame(f.color, f.depth, 0.25 * (i + 1), f.intrinsics, f.extrinsics)
        for i, f in enumerate(there_and_back)
    ]
    src, _, _ = _leaving_source(
        [frames[0]], fit, reacquire=lambda f: fit if f.color is frames[0].color else None
    )
    src.camera = _Replay(timed)
    states = [src() for _ in timed]
    assert src.left_view == 1 and src.reacquired == 1
    last = states[-1]
    assert last.age_s == 0.0 and last.radius == UncertaintyConfig().fit_radius and last.growth_mps > 0
