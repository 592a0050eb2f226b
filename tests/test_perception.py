"""Perception: geometry round trips, the reset fit and its filters, the flow tracker and its gates."""

import cv2
import numpy as np
import pytest

from edge_runtime.perception.detector import Detection, SegmentationOracleDetector, select
from edge_runtime.perception.fit import FitConfig, FitRefused, fit_hazard
from edge_runtime.perception.flow import FlowConfig, FlowTracker, _ncc
from edge_runtime.perception.geometry import back_project, project, ray_plane
from edge_runtime.perception.namer import ConfiguredNamer, NamerUnavailable, VlmNamer
from edge_runtime.shield import Ellipsoid
from hardware.camera import Extrinsics, Intrinsics, RGBDFrame
from profiling.perception_report import rendered_sequence, track_episode

INTR = Intrinsics(400.0, 400.0, 319.5, 239.5, 640, 480)


def _look_down_camera():
    # Camera 1 m above the origin looking straight down: x right, y down(-y base), z forward(-z base).
    rot = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    return Extrinsics(rot, np.array([0.0, 0.0, 1.0]))


def _box_scene(outliers: int = 0, rng=None):
    """Synthetic registered depth: table at z = 0 and a 6 x 6 x 10 cm box at (0.05, 0.02)."""
    ext = _look_down_camera()
    depth = np.full((480, 640), 1.0, dtype=np.float32)
    corners = np.array([[0.02, -0.01, 0.1], [0.08, 0.05, 0.1]])
    uv, _ = project(corners, INTR, ext)
    (u0, v1), (u1, v0) = np.round(uv).astype(int)
    depth[v0:v1, u0:u1] = 0.9
    if outliers:
        rng = rng or np.random.default_rng(0)
        vs, us = rng.integers(v0, v1, outliers), rng.integers(u0, u1, outliers)
        depth[vs, us] = rng.uniform(0.3, 0.6, outliers)  # flying pixels in front of the box
    frame = RGBDFrame(np.zeros((480, 640, 3), np.uint8), depth, 0.0, INTR, ext)
    return frame, Detection((u0 - 10, v0 - 10, u1 + 10, v1 + 10), 0.9, "box")


def test_back_projection_round_trip(rng):
    ext = Extrinsics(np.linalg.qr(rng.normal(size=(3, 3)))[0] * [1, 1, 1], rng.normal(size=3))
    if np.linalg.det(ext.rotation) < 0:
        ext = Extrinsics(-ext.rotation, ext.translation)
    pts = ext.translation + ext.rotation @ np.array([0.1, -0.05, 0.8])
    uv, z = project(pts[None], INTR, ext)
    depth = np.zeros((480, 640), np.float32)
    u, v = np.round(uv[0]).astype(int)
    depth[v, u] = z[0]
    back = back_project(depth, INTR, ext)
    assert np.linalg.norm(back[0] - pts) < 3e-3  # pixel rounding only
    hit = ray_plane(uv[0], INTR, ext, pts[2])
    assert np.allclose(hit, pts, atol=1e-9)


def test_fit_recovers_the_box_top_and_rejects_planted_outliers():
    clean = fit_hazard([_box_scene()])
    noisy = fit_hazard([_box_scene(outliers=40)])
    # Only the top face is visible: the center lands on it, above the box's middle.
    for fit in (clean, noisy):
        assert np.allclose(fit.ellipsoid.center[:2], [0.05, 0.02], atol=4e-3)
        assert fit.ellipsoid.center[2] == pytest.approx(0.1, abs=5e-3)
    assert np.allclose(noisy.ellipsoid.semi_axes, clean.ellipsoid.semi_axes, atol=3e-3)
    assert noisy.kept_fraction < 1.0 and noisy.views == 1


def test_the_arm_in_front_of_the_hazard_is_left_out_of_the_fit():
    """A link at the hazard's depth inside its box (the arm reaching past it) is fitted as part of
    the hazard unless its guard ellipsoid is given: then its pixels are dropped first."""
    frame, det = _box_scene()
    depth = frame.depth.copy()
    strip = np.array([[0.02, 0.062, 0.1], [0.08, 0.076, 0.1]])  # 1.4 cm wide, 1.2 cm beside the box
    uv, _ = project(strip, INTR, frame.extrinsics)
    (u0, v1), (u1, v0) = np.round(uv).astype(int)
    depth[v0:v1, u0:u1] = 0.9
    seen = RGBDFrame(frame.color, depth, 0.0, INTR, frame.extrinsics)
    box = Detection((det.box[0], v0 - 10, det.box[2], det.box[3]), 0.9, "box")  # holds both
    link = Ellipsoid(np.array([0.05, 0.069, 0.1]), np.eye(3), np.array([0.035, 0.008, 0.02]))
    merged = fit_hazard([(seen, box)]).ellipsoid
    assert merged.center[1] > 0.02 + 0.008  # the link pulled the fit off the box
    alone = fit_hazard([(seen, box)], arm=[link]).ellipsoid
    assert np.allclose(alone.center[:2], [0.05, 0.02], atol=4e-3)
    assert np.allclose(alone.semi_axes, fit_hazard([(frame, det)]).ellipsoid.semi_axes, atol=3e-3)
    # the pad (1 cm) grows the guard: one 4 mm short of the link's edges still takes all of it
    short = Ellipsoid(link.center, np.eye(3), link.semi_axes - [0.0, 0.004, 0.0])
    assert np.allclose(fit_hazard([(seen, box)], arm=[short]).ellipsoid.center[:2], [0.05, 0.02], atol=4e-3)
    unpadded = fit_hazard([(seen, box)], FitConfig(arm_pad=0.0), arm=[short]).ellipsoid
    assert unpadded.center[1] > alone.center[1] + 3e-3  # without the pad the link's edges stay in


def test_fit_fuses_two_views():
    frame, det = _box_scene()
    # A second camera 10 cm to the side, same orientation: the same box seen from elsewhere.
    ext2 = Extrinsics(frame.extrinsics.rotation, frame.extrinsics.translation + np.array([0.1, 0.0, 0.0]))
    uv, _ = project(np.array([[0.02, -0.01, 0.1], [0.08, 0.05, 0.1]]), INTR, ext2)
    (u0, v1), (u1, v0) = np.round(uv).astype(int)
    depth2 = np.full((480, 640), 1.0, dtype=np.float32)
    depth2[v0:v1, u0:u1] = 0.9
    frame2 = RGBDFrame(frame.color, depth2, 0.0, INTR, ext2)
    det2 = Detection((u0 - 10, v0 - 10, u1 + 10, v1 + 10), 0.9, "box")
    single = fit_hazard([(frame, det)])
    fused = fit_hazard([(frame, det), (frame2, det2)])
    assert fused.views == 2 and fused.n_raw > single.n_raw
    assert np.allclose(fused.ellipsoid.center, single.ellipsoid.center, atol=3e-3)


def test_fit_bad_input():
    frame, det = _box_scene()
    with pytest.raises(FitRefused, match="empty or outside"):
        fit_hazard([(frame, Detection((700, 500, 800, 600), 0.9, "x"))])
    with pytest.raises(FitRefused, match="empty or outside"):
        fit_hazard([(frame, Detection((100, 100, 100, 140), 0.9, "x"))])
    nan = RGBDFrame(frame.color, np.full_like(frame.depth, np.nan), 0.0, INTR, frame.extrinsics)
    with pytest.raises(FitRefused, match="no valid depth"):
        fit_hazard([(nan, det)])
    with pytest.raises(FitRefused, match=r"only .* points survive"):
        fit_hazard([(frame, det)], FitConfig(min_points=10**6))
    with pytest.raises(FitRefused, match="no view"):
        fit_hazard([])


def test_oracle_detector_and_selection():
    seg = -np.ones((480, 640), int)
    seg[100:150, 200:260] = 7
    det = SegmentationOracleDetector(lambda: seg, [7])
    (d,) = det.detect(np.zeros((480, 640, 3)), "bottle")
    assert d.box == (200.0, 100.0, 260.0, 150.0) and "oracle" in d.label
    assert SegmentationOracleDetector(lambda: seg, [3]).detect(None, "x") == []
    assert select([Detection((0, 0, 1, 1), 0.2, "a"), Detection((0, 0, 1, 1), 0.6, "b")]).label == "b"
    assert select([Detection((0, 0, 1, 1), 0.2, "a")]) is None


def test_namers(tmp_path):
    n = ConfiguredNamer(candidates=["red mug", "bottle"])
    assert n.name_hazard("put the cube next to the bottle") == "bottle"
    assert n.name_hazard("stack the blocks") == "red mug"
    assert ConfiguredNamer(phrase="box").name_hazard("anything") == "box"
    with pytest.raises(NamerUnavailable, match=r"model directory .* not found"):
        VlmNamer(tmp_path / "no-model")


@pytest.mark.slow
def test_tracker_follows_known_motion_on_rendered_frames():
    r = track_episode(0, 6, "escape150")  # a blocked upper-arm scene
    assert r["fit_error_mm"] < 40
    assert np.median(r["track_errors_mm"]) < 15 and r["accepted"] >= 18


@pytest.fixture(scope="module")
def sequence():
    return rendered_sequence(0, key=6, condition="escape150", count=6)


def test_occlusion_holds_then_template_search_reseeds(sequence):
    frames, fit = sequence
    tr = FlowTracker()
    tr.reset(frames[0], fit)
    assert tr.update(frames[1]).accepted
    held = tr.center.copy()
    u, v = np.round(tr.last_uv).astype(int)
    occluded = frames[2].color.copy()
    occluded[v - 40 : v + 40, u - 40 : u + 40] = 90  # something passes in front of the hazard
    r = tr.update(
        RGBDFrame(occluded, frames[2].depth, frames[2].timestamp, frames[2].intrinsics, frames[2].extrinsics)
    )
    assert not r.accepted and np.allclose(r.center, held)
    r = tr.update(frames[3])  # visible again: found by the template search or tracked
    assert r.accepted


def test_a_hazard_that_turns_is_tracked_past_where_it_looks_like_its_reset_view(sequence):
    """A hazard turning 8 degrees a frame: by 40 degrees its patch no longer correlates with the
    reset view (NCC < 0.3), but every frame still looks like the one before, so it is kept."""
    frames, fit = sequence
    first = frames[0]
    tr = FlowTracker()
    tr.reset(first, fit)
    u, v = tr.uv0
    disc = np.zeros(first.color.shape[:2], np.uint8)
    cv2.circle(disc, (round(u), round(v)), 30, 1, -1)
    results = []
    for k in range(1, 9):
        turn = cv2.getRotationMatrix2D((float(u), float(v)), 8.0 * k, 1.0)
        size = (first.color.shape[1], first.color.shape[0])
        color = first.color.copy()
        color[disc > 0] = cv2.warpAffine(first.color, turn, size, borderMode=cv2.BORDER_REFLECT)[disc > 0]
        results.append(tr.update(RGBDFrame(color, first.depth, 0.25 * k, first.intrinsics, first.extrinsics)))
    gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    assert _ncc(tr._patch(gray, tr.last_uv), tr.template) < FlowConfig().ncc_min
    assert all(r.accepted for r in results), [r.reason for r in results]
    assert np.linalg.norm(results[-1].center - fit.center) < 0.01  # it turned in place


def test_jump_gate_fires_on_a_teleport(sequence):
    frames, fit = sequence
    tr = FlowTracker()
    tr.reset(frames[0], fit)
    shifted = np.roll(frames[1].color, 120, axis=1)  # the whole image jumps 120 px in 0.25 s
    depth = np.roll(frames[1].depth, 120, axis=1)
    r = tr.update(RGBDFrame(shifted, depth, frames[1].timestamp, frames[1].intrinsics, frames[1].extrinsics))
    assert not r.accepted
    assert r.reason.startswith(("jump", "lost", "appearance"))
    assert np.allclose(r.center, fit.center)


def test_appearance_gate_fires_when_the_hazard_looks_different(sequence):
    frames, fit = sequence
    tr = FlowTracker()
    tr.reset(frames[0], fit)
    u, v = np.round(tr.uv0).astype(int)
    changed = frames[1].color.copy()
    rng = np.random.default_rng(1)
    changed[v - 14 : v + 15, u - 14 : u + 15] = rng.integers(0, 255, (29, 29, 3))
    r = tr.update(
        RGBDFrame(changed, frames[1].depth, frames[1].timestamp, frames[1].intrinsics, frames[1].extrinsics)
    )
    assert not r.accepted
    assert tr.update(frames[2]).accepted  # the real appearance comes back
